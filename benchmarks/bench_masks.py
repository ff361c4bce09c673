"""`conefit.fit_masks`: convergence from no guess over randomised scenes; time and error against
the number of views and the resolution.

    python benchmarks/bench_masks.py --scenes 200            # convergence over 200 scenes
    python benchmarks/bench_masks.py --table                  # time/error vs views, resolution
    python benchmarks/bench_masks.py --scene 17               # rebuild and fit one scene

Scenes (scene `i` of seed `s` is drawn from `numpy.random.default_rng([s, i])`):

- a cone of height h ~ U(0.1, 0.6) m and shape r/h log-uniform in [0.1, 2], its axis uniform
  on the sphere, the middle of its axis at the world origin;
- V = 3 cameras (640x480, f = 500 px, no distortion) looking at the origin from distance
  D ~ U(0.8, 2.5) m, at azimuths 120 degrees apart plus U(-20, 20) degrees each, elevations
  U(-60, 60) degrees, random roll;
- kept only if the cone is in front of every camera and wholly inside every image with a
  2-pixel margin (redrawn otherwise, counted);
- masks from `render_mask`, 2% of the pixels flipped at random when `--flip 0.02`.

A fit **succeeds** when the apex and base centre are within max(3 mm, 0.2% of D) of the
truth, the axis within 0.5 degrees, and height and radius within 2%, or, for cones too small,
thin or far for the masks' pixels to reach those, every field within 5 of the fit's own
standard deviations (a fit in the right basin is far inside these, a wrong basin far
outside). Where the apex's image lies inside the rim's image in every view, the masks are
ellipses that say nothing of the apex: such a scene counts as right when the fit says so
(`converged=False`, the axis or height in `.unidentified`). Reported beside it: the
`converged` flag and false convergences (`converged` true but not a success).
Writes its sections into `benchmarks/RESULTS.md` (`--out`), between
`<!-- bench_masks_... -->` markers.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine_lines  # noqa: E402
from bench_init import replace_section  # noqa: E402

import conefit  # noqa: E402

render_mask = jax.jit(conefit.render_mask)


def random_rotation_about(forward, rng):
    up = rng.normal(size=3)
    up -= forward * (up @ forward)
    return up / np.linalg.norm(up)


def draw_scene(seed, i, *, views=3, size=(640, 480), f=500.0):
    rng = np.random.default_rng([seed, i])
    redraws = 0
    while True:
        h = rng.uniform(0.1, 0.6)
        r = h * math.exp(rng.uniform(math.log(0.1), math.log(2.0)))
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        cone = conefit.Cone(-0.5 * h * u, u, h, r)
        D = rng.uniform(0.8, 2.5)
        az0 = rng.uniform(0, 2 * math.pi)
        cams = []
        for k in range(views):
            az = az0 + 2 * math.pi * k / views + math.radians(rng.uniform(-20, 20))
            el = math.radians(rng.uniform(-60, 60))
            eye = D * np.array(
                [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
            )
            fwd = -eye / np.linalg.norm(eye)
            up = random_rotation_about(fwd, rng)
            w, hh = size
            cams.append(
                conefit.Camera.look_at(
                    eye=eye,
                    target=np.zeros(3),
                    up=up,
                    fx=f,
                    fy=f,
                    cx=(w - 1) / 2,
                    cy=(hh - 1) / 2,
                    width=w,
                    height=hh,
                )
            )
        if all(in_view(cone, c) for c in cams):
            return cone, cams, D, redraws
        redraws += 1


def rim_points(cone, n=720):
    """n points of the cone's rim (world frame)."""
    u = np.asarray(cone.direction)
    e1 = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.asarray(cone.base) + float(cone.radius) * (
        np.outer(np.cos(a), e1) + np.outer(np.sin(a), e2)
    )


def in_view(cone, cam, margin=2):
    rim = rim_points(cone)
    pts = np.vstack([rim, np.asarray(cone.apex)[None]])
    Xc = pts @ np.asarray(cam.R).T + np.asarray(cam.t)
    if np.any(Xc[:, 2] <= 0.05):
        return False
    uv = np.asarray(cam.project(jnp.asarray(pts)))
    return bool(
        np.all(
            (uv[:, 0] >= margin)
            & (uv[:, 0] <= cam.width - 1 - margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 1] <= cam.height - 1 - margin)
        )
    )


def apex_inside_rim(cone, cam):
    """Whether the apex's image falls inside the rim's image: that view's silhouette is then
    the rim's ellipse alone and says nothing about the apex."""
    rim = rim_points(cone)
    poly = np.asarray(cam.project(jnp.asarray(rim)), np.float32)
    apex = np.asarray(cam.project(jnp.asarray(cone.apex)[None]))[0]
    return cv2.pointPolygonTest(poly.reshape(-1, 1, 2), (float(apex[0]), float(apex[1])), False) > 0


def errors(fit, truth):
    # In float64: the float32 cosine of an angle under 0.03 degrees rounds to 1.
    uf = np.asarray(fit.direction, np.float64)
    ut = np.asarray(truth.direction, np.float64)
    cos = float(np.dot(uf / np.linalg.norm(uf), ut / np.linalg.norm(ut)))
    ang = math.degrees(math.acos(min(1.0, abs(cos))))
    same = cos > 0
    return dict(
        apex=float(np.linalg.norm(np.asarray(fit.apex) - np.asarray(truth.apex))),
        base=float(np.linalg.norm(np.asarray(fit.base) - np.asarray(truth.base))),
        axis=ang if same else 180 - ang,
        height=abs(float(fit.height) / float(truth.height) - 1),
        radius=abs(float(fit.radius) / float(truth.radius) - 1),
    )


def success(e, D, fit=None, truth=None):
    tol = max(3e-3, 2e-3 * D)
    if (
        e["apex"] < tol
        and e["base"] < tol
        and e["axis"] < 0.5
        and e["height"] < 0.02
        and e["radius"] < 0.02
    ):
        return True
    # Small, thin or distant cones: the masks' resolution does not reach the fixed thresholds;
    # a fit within 5 of its own standard deviations on every field is in the right basin.
    if fit is None:
        return False
    z = within_std(fit, truth)
    return z is not None and z < 5


def within_std(res, truth):
    """The largest |error| / std over the fields (None where a std is 0 or not finite)."""
    zs = []
    for name in ("base", "axis", "height", "radius"):
        f = np.atleast_1d(np.asarray(getattr(res.cone, name), np.float64))
        t = np.atleast_1d(
            np.asarray(truth.direction if name == "axis" else getattr(truth, name), np.float64)
        )
        s = np.atleast_1d(np.asarray(getattr(res.std, name), np.float64))
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            return None
        zs.append(float(np.max(np.abs(f - t) / s)))
    return max(zs)


def flip(masks, fraction, rng):
    return [m ^ (rng.random(m.shape) < fraction) for m in masks] if fraction > 0 else masks


def run_scenes(args):
    rows = []
    for i in range(args.first, args.first + args.scenes):
        truth, cams, D, redraws = draw_scene(args.seed, i)
        masks = flip(
            [np.asarray(render_mask(truth, c)) for c in cams],
            args.flip,
            np.random.default_rng([args.seed, i, 1]),
        )
        t0 = time.perf_counter()
        try:
            res = conefit.fit_masks(masks, cams, dtype=jnp.float32)
            e = errors(res.cone, truth)
            ok, conv, msg = success(e, D, res, truth), bool(res.converged), res.message
        except ValueError as err:
            e, ok, conv, msg = None, False, False, f"ValueError: {err}"
        dt = time.perf_counter() - t0
        hidden = all(apex_inside_rim(truth, c) for c in cams)
        if hidden:  # nothing shows the apex: the right answer is "not determined"
            ok = e is not None and (
                ok or (not conv and bool({"axis", "height"} & set(res.unidentified_names)))
            )
        rows.append(
            dict(
                i=i,
                ok=ok,
                hidden=hidden,
                converged=conv,
                e=e,
                time=dt,
                D=D,
                rh=float(truth.radius / truth.height),
                h=float(truth.height),
                msg=msg,
            )
        )
        flag = ("ok " if ok else "BAD") + ("(apex hidden in every view)" if hidden else "")
        es = (
            ""
            if e is None
            else f"apex {e['apex'] * 1e3:7.3f} mm axis {e['axis']:7.3f} deg "
            f"h {e['height']:.2%} r {e['radius']:.2%}"
        )
        print(
            f"scene {i:3d} {flag} conv={conv!s:5} {dt:6.1f} s D={D:.2f} "
            f"r/h={rows[-1]['rh']:.2f} {es} {msg[:60]}",
            flush=True,
        )
    n = len(rows)
    n_ok = sum(r["ok"] for r in rows)
    hidden = [r for r in rows if r["hidden"]]
    seen = [r for r in rows if not r["hidden"]]
    n_ok_seen = sum(r["ok"] for r in seen)
    false_conv = [r for r in rows if r["converged"] and not r["ok"]]
    flagged = sum((not r["converged"]) for r in rows)
    warm = sorted(r["time"] for r in rows)
    lines = [
        f"### Convergence from no guess: {n} scenes "
        f"(seed {args.seed}, scenes {args.first}-{args.first + n - 1}, "
        f"{args.flip:.0%} flipped)",
        "",
        f"`python benchmarks/bench_masks.py --scenes {args.scenes} --first {args.first} "
        f"--flip {args.flip}`",
        "",
        f"- scenes where some view shows the apex: {len(seen)}; "
        "succeeded (apex/base within max(3 mm, 0.2% D), "
        "axis 0.5 deg, h and r 2%, or every field within 5 std): "
        f"**{n_ok_seen}/{len(seen)} = {n_ok_seen / max(len(seen), 1):.1%}**",
        "- scenes whose apex image lies inside the rim's image in every view "
        "(silhouettes are ellipses "
        f"only, so axis sign and height are not determined): {len(hidden)}; reported as such "
        "(`converged=False`, axis or height in `unidentified`): "
        f"{sum(r['ok'] for r in hidden)}/{len(hidden)}",
        "- all scenes, each counted right when it succeeded or, apex hidden, was flagged: "
        f"{n_ok}/{n} = {n_ok / n:.1%}",
        f"- `converged=False` (flagged): {flagged}; "
        f"false convergences (converged but wrong): {len(false_conv)}"
        + (f" (scenes {', '.join(str(r['i']) for r in false_conv)})" if false_conv else ""),
        f"- fit time per scene, compiles included: median {warm[n // 2]:.1f} s, "
        f"min {warm[0]:.1f} s, max {warm[-1]:.1f} s",
        "",
    ]
    bad = [r for r in rows if not r["ok"]]
    if bad:
        lines += [
            "| scene | D (m) | r/h | h (m) | converged | apex err (mm) | axis err (deg) "
            "| message |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in bad:
            e = r["e"] or {}
            lines.append(
                f"| {r['i']} | {r['D']:.2f} | {r['rh']:.2f} | {r['h']:.2f} | {r['converged']} | "
                f"{e.get('apex', float('nan')) * 1e3:.2f} | {e.get('axis', float('nan')):.2f} | "
                f"{r['msg'][:70]} |"
            )
        lines.append("")
    return lines


def the_scene(views, size, f):
    truth = conefit.Cone(np.array([0.02, -0.01, 0.0]), np.array([0.1, 0.05, 1.0]), 0.4, 0.15)
    target = np.array([0.0, 0.0, 0.15])
    cams = []
    for k in range(views):
        a = 2 * math.pi * k / views
        eye = target + 1.2 * np.array([0.9 * math.cos(a), 0.9 * math.sin(a), 0.45])
        w, h = size
        cams.append(
            conefit.Camera.look_at(
                eye=eye,
                target=target,
                up=[0, 0, 1],
                fx=f,
                fy=f,
                cx=(w - 1) / 2,
                cy=(h - 1) / 2,
                width=w,
                height=h,
            )
        )
    return truth, cams


def run_table(args):
    lines = [
        "### Time and error against views and resolution",
        "",
        "The reference scene (0.4 m cone, cameras 1.2 m away, evenly spaced azimuths, "
        "27 deg above the "
        "base plane), clean masks, no guess "
        "(one view: `fixed=('height',)` from a start 2 cm and 5 deg "
        f"off), float32. Fit time: median of {args.repeats} fits after the first (which compiles); "
        "compile: the first call minus a warm one.",
        "",
        f"`python benchmarks/bench_masks.py --table --repeats {args.repeats}`",
        "",
        "| views | resolution | f (px) | edge points | fit (s) | first call (s) | steps "
        "| apex err (mm) | axis err (deg) | height err (mm) | radius err (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    configs = [(v, (640, 480), 500.0) for v in (1, 2, 3, 4, 6)] + [
        (3, (320, 240), 250.0),
        (3, (1280, 960), 1000.0),
    ]
    for views, size, f in configs:
        truth, cams = the_scene(views, size, f)
        masks = [np.asarray(render_mask(truth, c)) for c in cams]
        kw = dict(dtype=jnp.float32)
        if views == 1:
            u = np.asarray(truth.direction)
            perp = np.cross(u, [1.0, 0, 0])
            perp /= np.linalg.norm(perp)
            tilted = math.cos(math.radians(5)) * u + math.sin(math.radians(5)) * perp
            kw.update(
                init=conefit.Cone(np.asarray(truth.base) + [0.02, 0, 0], tilted, 0.4, 0.17),
                fixed=("height",),
            )
        t0 = time.perf_counter()
        res = conefit.fit_masks(masks, cams, **kw)
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = conefit.fit_masks(masks, cams, **kw)
            times.append(time.perf_counter() - t0)
        e = errors(res.cone, truth)
        n_edges = sum(int(np.sum(m[:, 1:] != m[:, :-1]) + np.sum(m[1:] != m[:-1])) for m in masks)
        med = float(np.median(times))
        lines.append(
            f"| {views} | {size[0]}x{size[1]} | {f:g} | {n_edges} | {med:.2f} | {first:.1f} | "
            f"{int(res.steps)} | "
            f"{e['apex'] * 1e3:.3f} | {e['axis']:.4f} | {e['height'] * 0.4e3:.3f} | "
            f"{e['radius'] * 0.15e3:.3f} |"
        )
        print(lines[-1], flush=True)
    lines.append("")
    return lines


def main():
    conefit.clear_when_maps_run_out()  # many problem sizes in one process
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scenes", type=int, default=0)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flip", type=float, default=0.0)
    p.add_argument("--scene", type=int, default=None, help="fit one scene and print it")
    p.add_argument("--table", action="store_true")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--out",
        default=os.path.join(os.path.dirname(__file__), "RESULTS.md"),
        help="markdown file whose bench_masks sections are replaced "
        "(default benchmarks/RESULTS.md)",
    )
    args = p.parse_args()
    if args.scene is not None:
        args.first, args.scenes = args.scene, 1
        run_scenes(args)
        return
    header = (
        [
            f"- written by `python benchmarks/bench_masks.py {' '.join(sys.argv[1:])}` on "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
        ]
        + machine_lines()
        + [""]
    )
    if args.table:
        lines = run_table(args)
        replace_section(
            args.out, "bench_masks_table", "\n".join(lines[:1] + [""] + header + lines[1:])
        )
    if args.scenes:
        lines = run_scenes(args)
        replace_section(
            args.out, "bench_masks_scenes", "\n".join(lines[:1] + [""] + header + lines[1:])
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
