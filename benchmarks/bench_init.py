"""How often `conefit.fit_depth` finds the cone from no starting guess, over randomised scenes.

Each scene (seeded: scene `i` of seed `s` is drawn from `numpy.random.default_rng([s, i])`,
so any one can be rebuilt alone with `--scene i`):

- a cone of height h ~ U(0.1, 0.6) m and shape r/h log-uniform in [0.05, 3] (0.05: a thin
  needle, 3: a flat lid), its axis uniform on the sphere, the middle of its axis at the world
  origin;
- a 640x480 camera, f = 500 px, principal point at the centre, no distortion, at distance
  D ~ U(0.6, 3) m from the middle of the axis, looking at it (`Camera.look_at`, random roll), on
  the apex side of the base plane (cap hidden) or the other side (cap visible), 50/50; the
  direction is uniform on the sphere within that half-space;
- kept only if the whole cone is in the image with a 2-pixel margin and in front of the
  camera (rim sampled at 720 points plus the apex, projected; and no rendered pixel in the
  2-pixel border); otherwise it is redrawn from the same generator, and the redraws are
  counted;
- rendered with `render_depth` (float32, x64 off), 1 mm Gaussian noise added to the cone's
  pixels, background 0, the depth array float32.

Each is fitted with `conefit.fit_depth(depth, camera)` (no init, defaults). A fit **succeeds**
when all of:

- apex error |V_fit - V| < max(5 mm, 1% of the camera-apex distance): 5 mm is five times
  the depth noise and several times the Cramer-Rao bound of all but the smallest scenes, so a
  fit in the right basin passes and one in a wrong basin (errors of centimetres) does not;
  the 1% term keeps the test from asking more of a distant cone than its pixels hold;
- axis error angle(u_fit, u) < 1 degree;
- relative height and radius errors |h_fit - h| / h < 5% and |r_fit - r| / r < 5%
  (where the cap is hidden these come from the silhouette only, about a pixel's footprint,
  which is well under 5% for any cone spanning more than ~20 pixels).

A scene whose camera sees only the base disc (the eye inside the cone continued past the
base, `lateral_margin_deg` < 0) cannot succeed: nothing in its image fixes the height. There
the most a fit can do is counted apart (`disc_recovered`): the base, axis and radius right
(base within max(5 mm, 1% of the camera-base distance), axis 1 degree, radius 5%) and the
height named in `unidentified`. The report gives both the strict success rate and "success,
or the disc recovered".

Each scene is also fitted from the true cone (`oracle_fit`, `init` the truth), which parts the
failures in two: where that fit fails the success test too, no start would pass it (the image
does not determine the cone to the test's tolerances); where it passes and the fit from no
guess does not, the start is to blame. The report gives the success rate over the scenes where
the fit from the truth succeeds: the initialisation's own rate.

Also reported: the `converged` flag's rate, false convergences (`converged=True` but not a
success), `unidentified`, the fit's own standard deviations against its errors (|error| /
std: a failure at a few std is a hard scene, one at hundreds a wrong basin), and fit times.
The first fit of each padded problem size compiles (`fit_depth` pads pixel counts to a
ladder of sizes); the timing table separates those calls from the warm ones.

Every new padded problem size compiles (about a minute on a loaded 2-core machine; 200 scenes
have ~46 sizes) and leaves an executable, and its memory mappings, in the process: one process
fitting them all runs out of vm.max_map_count after about 50 scenes (LLVM "Unable to allocate
section memory"). So the scenes run in child processes of `--chunk` scenes each (a child
that dies hands the scenes it did not finish to the next one); `--cache DIR` (JAX's
persistent compilation cache) lets later children load what earlier ones compiled; `--jsonl`
keeps every scene's record, `--resume` skips scenes already in such files, `--from-jsonl`
rebuilds the report without fitting.

Run: `python benchmarks/bench_init.py [--n 200] [--seed 0] [--cache /tmp/jaxcache]
[--jsonl scenes.jsonl] [--results benchmarks/RESULTS.md]`; one scene, verbose:
`python benchmarks/bench_init.py --scene 17`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time

import jax
import numpy as np

import conefit

W, H, FOCAL = 640, 480, 500.0
NOISE = 1e-3
MARGIN_PX = 2


# ----------------------------------------------------------------------------- scenes


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _perp_pair(u):
    helper = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = _unit(np.cross(u, helper))
    return e1, np.cross(u, e1)


def make_camera(eye, target, up, width=W, height=H, focal=FOCAL, dtype=np.float32):
    c = lambda x: np.asarray(x, dtype)
    return conefit.Camera.look_at(
        c(eye),
        c(target),
        c(up),
        c(focal),
        c(focal),
        c((width - 1) / 2),
        c((height - 1) / 2),
        width,
        height,
    )


def in_view(camera, base, axis, h, r, margin=MARGIN_PX):
    """Whether the whole cone (rim and apex) projects inside the image with `margin` px and
    lies in front of the camera."""
    R = np.asarray(camera.R, np.float64)
    t = np.asarray(camera.t, np.float64)
    e1, e2 = _perp_pair(axis)
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    pts = base + r * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    pts = np.concatenate([pts, (base + h * axis)[None]])
    pc = pts @ R.T + t
    if np.any(pc[:, 2] <= 0.05):
        return False
    f, cx, cy = float(camera.fx), float(camera.cx), float(camera.cy)
    u = f * pc[:, 0] / pc[:, 2] + cx
    v = f * pc[:, 1] / pc[:, 2] + cy
    return bool(
        u.min() >= margin
        and v.min() >= margin
        and u.max() <= camera.width - 1 - margin
        and v.max() <= camera.height - 1 - margin
    )


_render = jax.jit(conefit.render_depth)


def draw_scene(seed, index, width=W, height=H, focal=FOCAL):
    """Scene `index` of `seed`: (params dict, camera, clean depth (float32), noisy depth
    (float32), number of redraws)."""
    rng = np.random.default_rng([seed, index])
    redraws = 0
    while True:
        h = rng.uniform(0.1, 0.6)
        ratio = math.exp(rng.uniform(math.log(0.05), math.log(3.0)))
        r = h * ratio
        axis = _unit(rng.normal(size=3))
        base = -0.5 * h * axis
        apex = base + h * axis
        distance = rng.uniform(0.6, 3.0)
        cap_visible = bool(rng.random() < 0.5)
        # A view direction (from the axis middle to the eye) in the required half-space:
        # (eye - base) . axis = h / 2 + D d . axis is < 0 for a visible cap.
        while True:
            d = _unit(rng.normal(size=3))
            side = 0.5 * h + distance * (d @ axis)
            if (side < 0) == cap_visible:
                break
        eye = distance * d
        while True:
            up = _unit(rng.normal(size=3))
            if abs(up @ d) < 0.95:
                break
        camera = make_camera(eye, np.zeros(3), up, width, height, focal)
        if not in_view(camera, base, axis, h, r):
            redraws += 1
            continue
        cone = conefit.Cone(
            base.astype(np.float32), axis.astype(np.float32), np.float32(h), np.float32(r)
        )
        clean = np.asarray(_render(cone, camera))
        hit = clean > 0
        border = np.zeros_like(hit)
        border[:MARGIN_PX], border[-MARGIN_PX:], border[:, :MARGIN_PX], border[:, -MARGIN_PX:] = (
            True,
        ) * 4
        if not hit.any() or (hit & border).any():
            redraws += 1
            continue
        noise = rng.normal(0, NOISE, clean.shape)
        noisy = np.where(hit, clean + noise, 0).astype(np.float32)
        # Elevation of the eye over the base plane, as seen from the base centre (degrees;
        # negative: below, cap visible). Near 0 the cap is seen edge-on.
        elevation = math.degrees(math.asin(np.clip(_unit(eye - base) @ axis, -1, 1)))
        cam_apex = float(np.linalg.norm(eye - apex))
        params = dict(
            index=index,
            height=h,
            radius=r,
            ratio=ratio,
            axis=axis.tolist(),
            base=base.tolist(),
            distance=distance,
            cam_apex=cam_apex,
            cap_visible=cap_visible,
            elevation_deg=elevation,
            eye=eye.tolist(),
            up=up.tolist(),
            pixels=int(hit.sum()),
            redraws=redraws,
        )
        return params, camera, clean, noisy, redraws


# ----------------------------------------------------------------------------- scoring


def errors(fit_cone, params):
    base = np.asarray(params["base"])
    axis = np.asarray(params["axis"])
    h, r = params["height"], params["radius"]
    apex = base + h * axis
    fa = np.asarray(fit_cone.apex, np.float64)
    fu = np.asarray(fit_cone.direction, np.float64)
    fh, fr = float(fit_cone.height), float(fit_cone.radius)
    return dict(
        apex_mm=1e3 * float(np.linalg.norm(fa - apex)),
        base_mm=1e3 * float(np.linalg.norm(np.asarray(fit_cone.base, np.float64) - base)),
        axis_deg=math.degrees(math.acos(float(np.clip(fu @ axis, -1, 1)))),
        height_rel=abs(fh - h) / h,
        radius_rel=abs(fr - r) / r,
    )


def success(err, params):
    apex_tol_mm = max(5.0, 10.0 * params["cam_apex"])  # 1% of the distance, in mm
    return (
        err["apex_mm"] < apex_tol_mm
        and err["axis_deg"] < 1.0
        and err["height_rel"] < 0.05
        and err["radius_rel"] < 0.05
    )


def disc_recovered(err, params, fit_unidentified, converged):
    """On a scene whose camera sees the base disc only (`lateral_margin_deg` < 0: nothing in
    the image fixes the height), the most a fit can do: base within max(5 mm, 1% of the
    camera-base distance), axis within 1 degree, radius within 5%, and the height reported
    unidentified (so converged=False)."""
    if lateral_margin_deg(params) >= 0 or "base_mm" not in err:
        return False
    cam_base = float(np.linalg.norm(np.asarray(params["eye"]) - np.asarray(params["base"])))
    return (
        err["base_mm"] < max(5.0, 10.0 * cam_base)
        and err["axis_deg"] < 1.0
        and err["radius_rel"] < 0.05
        and "height" in fit_unidentified
        and not converged
    )


def std_ratio(fit, params):
    """Largest |error| / reported std over apex (norm vs norm of stds), height, radius."""
    try:
        std = fit.std
        base = np.asarray(params["base"])
        apex = base + params["height"] * np.asarray(params["axis"])
        # The apex std is not a field; the base std and the height std bound it loosely.
        e_h = abs(float(fit.cone.height) - params["height"]) / max(float(std.height), 1e-30)
        e_r = abs(float(fit.cone.radius) - params["radius"]) / max(float(std.radius), 1e-30)
        e_b = float(
            np.linalg.norm(
                np.asarray(fit.cone.base) - (apex - params["height"] * np.asarray(params["axis"]))
            )
        )
        e_b /= max(float(np.linalg.norm(np.asarray(std.base))), 1e-30)
        return max(e_h, e_r, e_b)
    except Exception:  # noqa: BLE001 - a diagnostic only
        return float("nan")


def problem_size(depth, camera):
    """fit_depth's padded problem size (depth pixels, silhouette band pixels), which decides
    whether a call compiles; None if the private helpers have moved."""
    try:
        from conefit import _depth_data, _observation

        obs = _observation.observe_depth(depth, camera, 1.0)
        return (_depth_data.bucket(int(obs.valid.sum())), _depth_data.bucket(int(obs.band.sum())))
    except Exception:  # noqa: BLE001
        return None


_SIZES_SEEN = set()


def oracle_fit(noisy, camera, params):
    """The same fit started at the true cone (`init=truth`): what the estimator gives where
    the start is perfect. Where this fails the success test, no start would pass it: the
    image does not determine the cone to the test's tolerances (noise, few pixels, the
    height of a disc seen alone), and the scene measures the estimator, not the start."""
    truth = conefit.Cone(
        np.asarray(params["base"], np.float32),
        np.asarray(params["axis"], np.float32),
        np.float32(params["height"]),
        np.float32(params["radius"]),
    )
    try:
        fit = conefit.fit_depth(noisy, camera, init=truth)
        jax.block_until_ready(fit.cone)
    except Exception as e:  # noqa: BLE001 - recorded
        return dict(ok=False, disc_ok=False, error=f"{type(e).__name__}: {e}")
    err = errors(fit.cone, params)
    return dict(
        ok=success(err, params),
        disc_ok=disc_recovered(err, params, fit.unidentified_names, bool(fit.converged)),
        err=err,
        rms_mm=1e3 * float(fit.rms),
        converged=bool(fit.converged),
        steps=int(fit.steps),
    )


def fit_scene(seed, index, verbose=False):
    params, camera, clean, noisy, redraws = draw_scene(seed, index)
    size = problem_size(noisy, camera)
    new_size = size is None or size not in _SIZES_SEEN
    _SIZES_SEEN.add(size)
    t0 = time.perf_counter()
    try:
        fit = conefit.fit_depth(noisy, camera, verbose=verbose)
        jax.block_until_ready(fit.cone)
        seconds = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 - recorded as a failure with its reason
        seconds = time.perf_counter() - t0
        return dict(
            params=params,
            size=size,
            new_size=new_size,
            seconds=seconds,
            error=f"{type(e).__name__}: {e}",
            ok=False,
            converged=False,
            false_conv=False,
            oracle=oracle_fit(noisy, camera, params),
        )
    err = errors(fit.cone, params)
    ok = success(err, params)
    return dict(
        params=params,
        size=size,
        new_size=new_size,
        seconds=seconds,
        err=err,
        ok=ok,
        converged=bool(fit.converged),
        false_conv=bool(fit.converged) and not ok,
        message=fit.message,
        steps=int(fit.steps),
        rms_mm=1e3 * float(fit.rms),
        unidentified=list(fit.unidentified_names),
        std_ratio=std_ratio(fit, params),
        disc_ok=disc_recovered(err, params, fit.unidentified_names, bool(fit.converged)),
        fit=dict(
            apex=np.asarray(fit.cone.apex, np.float64).tolist(),
            axis=np.asarray(fit.cone.direction, np.float64).tolist(),
            height=float(fit.cone.height),
            radius=float(fit.cone.radius),
        ),
        oracle=oracle_fit(noisy, camera, params),
    )


# ----------------------------------------------------------------------------- report


def machine_lines(argv):
    import importlib.metadata as md

    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    v = lambda p: md.version(p) if _installed(p) else "n/a"
    load = "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    try:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        git = lambda *a: subprocess.run(
            ["git", "-C", root, *a], capture_output=True, text=True
        ).stdout.strip()
        commit = git("rev-parse", "--short", "HEAD")
        if git("status", "--porcelain", "conefit"):
            import hashlib

            diff = hashlib.sha1(git("diff", "HEAD", "--", "conefit").encode()).hexdigest()[:8]
            commit += f" plus uncommitted changes to conefit/ (diff sha1 {diff})"
        here = os.path.dirname(os.path.abspath(conefit.__file__))
        if not here.startswith(root + os.sep):
            stamp = os.path.join(os.path.dirname(here), "COMMIT")
            commit = (
                open(stamp).read().strip()
                if os.path.exists(stamp)
                else f"unknown, imported from {here}"
            )
    except OSError:
        commit = "unknown"
    return [
        f"- CPU: {model}, {os.cpu_count()} logical cores "
        f"(shared with other jobs; load average at start {load})",
        f"- Python {platform.python_version()}, jax {jax.__version__}, jaxlib {v('jaxlib')}, "
        f"optimistix {v('optimistix')}, equinox {v('equinox')}, lineax {v('lineax')}, "
        f"numpy {np.__version__}, "
        f"scipy {v('scipy')}, backend {jax.default_backend()}, "
        f"x64 {'on' if jax.config.jax_enable_x64 else 'off'}",
        f"- conefit commit {commit}; date: {time.strftime('%Y-%m-%d %H:%M %Z')}",
        f"- command: `python {' '.join(argv)}`",
    ]


def _installed(name):
    import importlib.metadata as md

    try:
        md.version(name)
        return True
    except md.PackageNotFoundError:
        return False


def table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def replace_section(path, name, text):
    """Put `text` between `<!-- name -->` markers in the markdown file `path`, keeping the
    rest (the other script's section)."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    old = open(path).read() if os.path.exists(path) else "# Fitting benchmarks\n"
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in old and end in old:
        new = old[: old.index(start)] + block + old[old.index(end) + len(end) :]
    else:
        new = old.rstrip() + "\n\n" + block + "\n"
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(new)
    os.replace(tmp, path)


def lateral_margin_deg(p):
    """How far (degrees) the eye lies outside the infinite cone continued past the base, seen
    from the apex: negative means the eye is inside it, below the base, and sees the base
    disc only (the lateral surface is hidden behind the cap): apex and height are then not in
    the image at all."""
    axis = np.asarray(p["axis"])
    apex = np.asarray(p["base"]) + p["height"] * axis
    w = np.asarray(p["eye"]) - apex
    s = -(w @ axis)  # distance below the apex along the axis
    rho = float(np.linalg.norm(w + s * axis))
    return math.degrees(math.atan2(rho, s) - math.atan(p["ratio"]))


def _percent(k, n):
    """k / n in percent, truncated (not rounded) to 2 decimals: 189 of 191 is 98.95%,
    not 99.0%."""
    return f"{math.floor(10000 * k / max(n, 1)) / 100:.2f}%"


def report(rows, args, argv, lines_machine, wall):
    for r in rows:
        r["params"]["lateral_margin_deg"] = lateral_margin_deg(r["params"])
    n = len(rows)
    ok = sum(r["ok"] for r in rows)
    conv = sum(r["converged"] for r in rows)
    false_conv = sum(r["false_conv"] for r in rows)
    errored = sum("error" in r for r in rows)
    redraws = sum(r["params"]["redraws"] for r in rows)
    unident = sum(bool(r.get("unidentified")) for r in rows)
    seen = {r["size"] for r in rows if r["size"] is not None}
    warm = [r["seconds"] for r in rows if not r.get("new_size", True)]
    cold = [r["seconds"] for r in rows if r.get("new_size", True)]
    steps = [r["steps"] for r in rows if "steps" in r]
    disc_ok = sum(bool(r.get("disc_ok")) for r in rows)  # only ever true on disc-only scenes
    n_either = ok + disc_ok
    md = lambda xs: f"{1e3 * statistics.median(xs):.0f} ms" if xs else "n/a"
    # Against the fit started at the truth (`oracle_fit`): which failures are the start's.
    with_oracle = [r for r in rows if "oracle" in r]
    o_ok = [r for r in with_oracle if r["oracle"]["ok"] or r["oracle"].get("disc_ok")]
    got = [r for r in o_ok if r["ok"] or r.get("disc_ok")]
    missed = [r["params"]["index"] for r in o_ok if not (r["ok"] or r.get("disc_ok"))]
    beyond = [r["params"]["index"] for r in with_oracle if r not in o_ok]
    lucky = [
        r["params"]["index"] for r in with_oracle if r not in o_ok and (r["ok"] or r.get("disc_ok"))
    ]
    out = [f"## Initialisation: {n} random scenes, `fit_depth(depth, camera)` with no init", ""]
    out += (
        lines_machine
        + ([f"- total wall time {wall / 60:.1f} min"] if math.isfinite(wall) else [])
        + [""]
    )
    out += [
        "Scenes and the success test: see the docstring of `benchmarks/bench_init.py` "
        "(h 0.1-0.6 m, "
        "r/h 0.05-3 log-uniform, random axis, camera 0.6-3 m away, cap visible/hidden 50/50, "
        "640x480 f=500, "
        "1 mm noise, float32). Success: apex error < max(5 mm, 1% of the camera-apex distance), "
        "axis "
        "< 1 deg, height and radius within 5%.",
        "",
        table(
            [
                "scenes",
                "redrawn (not fully in view)",
                "success",
                "success or disc recovered (disc-only scenes)",
                "the same, where the fit from the true cone does so",
                "converged flag",
                "false convergence",
                "raised",
                "unidentified non-empty",
                "target",
            ],
            [
                [
                    n,
                    redraws,
                    f"{ok} ({100 * ok / n:.1f}%)",
                    f"{n_either} ({100 * n_either / n:.1f}%)",
                    f"{len(got)} of {len(o_ok)} ({_percent(len(got), len(o_ok))})"
                    if with_oracle
                    else "n/a",
                    f"{conv} ({100 * conv / n:.1f}%)",
                    false_conv,
                    errored,
                    unident,
                    ">= 99% success",
                ]
            ],
        ),
        "",
    ]

    # Breakdown.
    def group(name, pred):
        sel = [r for r in rows if pred(r["params"])]
        if not sel:
            return [name, 0, "-", "-"]
        k = sum(r["ok"] for r in sel)
        return [
            name,
            len(sel),
            f"{k} ({100 * k / len(sel):.0f}%)",
            sum(r["false_conv"] for r in sel),
        ]

    disc = [r for r in rows if r["params"]["lateral_margin_deg"] < 0]
    ident = [r for r in rows if r["params"]["lateral_margin_deg"] >= 0]
    ok_i = sum(r["ok"] for r in ident)
    refused = sum(not r["converged"] for r in disc)
    out += [
        "Scenes whose camera sees the base disc only "
        "(the eye inside the cone continued past the base: the "
        "lateral surface is hidden behind the cap, "
        "so nothing in the image fixes the apex or the height): "
        f"{len(disc)}; the fit said so (converged=False) on {refused} of them, "
        f"and on {disc_ok} of them it "
        "recovered the disc (base within max(5 mm, 1% of the distance), axis within 1 deg, "
        "radius within 5%) "
        "and named the height unidentified (`disc_recovered` in bench_init.py; "
        "no strict success is possible "
        f"there). Over the other {len(ident)} scenes: success {ok_i} "
        f"({100 * ok_i / max(len(ident), 1):.1f}%), "
        f"false convergence {sum(r['false_conv'] for r in ident)}. "
        "Success, or the disc recovered on a disc-only "
        f"scene: {n_either} of {n} ({100 * n_either / n:.1f}%).",
        "",
    ]
    if with_oracle:
        out += [
            "**Against a perfect start.** Each scene is fitted a second time "
            "with `init` the true cone "
            "(`oracle_fit`): the estimator's answer where the start is perfect. "
            "That fit passes the success "
            "test, or recovers the disc on a disc-only scene, "
            f"on {len(o_ok)} of {len(with_oracle)} scenes; from no "
            f"guess the fit does so on **{len(got)} of those {len(o_ok)} "
            f"({_percent(len(got), len(o_ok))})**"
            + (
                f" (missed: scene{'s' * (len(missed) > 1)} {', '.join(map(str, missed))})"
                if missed
                else ""
            )
            + f". On the other {len(beyond)} scenes ("
            + ", ".join(map(str, beyond))
            + ") the fit from the truth fails "
            "the test too: no start passes it there, "
            "because the image does not determine the cone to the test's "
            "tolerances (few pixels under 1 mm noise, a lateral surface seen edge-on)"
            + (
                f"; the fit from no guess passed on {len(lucky)} of them "
                f"({', '.join(map(str, lucky))})"
                if lucky
                else ""
            )
            + ".",
            "",
        ]
    out += [
        table(
            ["subset", "scenes", "success", "false conv."],
            [
                group("cap visible", lambda p: p["cap_visible"]),
                group("cap hidden", lambda p: not p["cap_visible"]),
                group("r/h < 0.2 (thin)", lambda p: p["ratio"] < 0.2),
                group("0.2 <= r/h < 1", lambda p: 0.2 <= p["ratio"] < 1),
                group("r/h >= 1 (flat)", lambda p: p["ratio"] >= 1),
                group("< 2000 pixels", lambda p: p["pixels"] < 2000),
                group(">= 2000 pixels", lambda p: p["pixels"] >= 2000),
                group(
                    "elevation within 10 deg of the base plane (cap edge-on)",
                    lambda p: abs(p["elevation_deg"]) < 10,
                ),
                group("disc only (lateral surface hidden)", lambda p: p["lateral_margin_deg"] < 0),
                group(
                    "cap visible, lateral surface in view",
                    lambda p: p["cap_visible"] and p["lateral_margin_deg"] >= 0,
                ),
                group(
                    "lateral surface in view by < 1 deg (seen edge-on past the cap)",
                    lambda p: 0 <= p["lateral_margin_deg"] < 1,
                ),
                group("< 300 pixels (fit_depth's small-object rule)", lambda p: p["pixels"] < 300),
                group(
                    "lateral surface in view by >= 1 deg, >= 300 pixels",
                    lambda p: p["lateral_margin_deg"] >= 1 and p["pixels"] >= 300,
                ),
            ],
        ),
        "",
        table(
            ["fit time", "calls", "median", "min", "max"],
            [
                [
                    "warm (problem size compiled before)",
                    len(warm),
                    md(warm),
                    md([min(warm)]) if warm else "n/a",
                    md([max(warm)]) if warm else "n/a",
                ],
                [
                    "first call of a problem size in its process "
                    "(compile, or a load from the persistent cache)",
                    len(cold),
                    md(cold),
                    md([min(cold)]) if cold else "n/a",
                    md([max(cold)]) if cold else "n/a",
                ],
            ],
        ),
        "",
        f"Solver steps (all rounds): median {statistics.median(steps):.0f}, max {max(steps)}; "
        f"{len(seen)} distinct padded problem sizes "
        "(each compiles once per process; the persistent cache, when "
        "given, serves later processes)."
        if steps
        else "",
        "",
    ]
    fails = [r for r in rows if not r["ok"]]
    if fails:
        out += [
            f"### Failures ({len(fails)}); rebuild one with "
            f"`python benchmarks/bench_init.py --seed {args.seed} --scene INDEX`",
            "",
        ]
        hdr = [
            "index",
            "h m",
            "r m",
            "r/h",
            "dist m",
            "cap",
            "elev deg",
            "lateral margin deg",
            "pixels",
            "apex err mm",
            "axis err deg",
            "h err %",
            "r err %",
            "converged",
            "steps",
            "err/std",
            "disc recovered",
            "from the truth: passes",
            "depth rms mm: no guess / from the truth",
            "message",
        ]
        trs = []
        for r in fails:
            p = r["params"]
            if "error" in r:
                e = ["-"] * 4
                conv, st, ratio, msg = "raised", "-", "-", r["error"][:80]
            else:
                x = r["err"]
                e = [
                    f"{x['apex_mm']:.1f}",
                    f"{x['axis_deg']:.2f}",
                    f"{100 * x['height_rel']:.1f}",
                    f"{100 * x['radius_rel']:.1f}",
                ]
                conv, st, ratio, msg = (
                    r["converged"],
                    r["steps"],
                    f"{r['std_ratio']:.0f}",
                    r["message"],
                )
            dsc = "-" if p["lateral_margin_deg"] >= 0 else ("yes" if r.get("disc_ok") else "no")
            o = r.get("oracle")
            if o is None:
                o_pass, o_rms = "-", "-"
            elif "error" in o:
                o_pass, o_rms = "raised", "-"
            else:
                o_pass = "yes" if o["ok"] else ("disc" if o.get("disc_ok") else "no")
                o_rms = (
                    f"{r['rms_mm']:.3f} / {o['rms_mm']:.3f}"
                    if "rms_mm" in r
                    else f"- / {o['rms_mm']:.3f}"
                )
            trs.append(
                [
                    p["index"],
                    f"{p['height']:.3f}",
                    f"{p['radius']:.3f}",
                    f"{p['ratio']:.2f}",
                    f"{p['distance']:.2f}",
                    "visible" if p["cap_visible"] else "hidden",
                    f"{p['elevation_deg']:.0f}",
                    f"{p['lateral_margin_deg']:.0f}",
                    p["pixels"],
                    *e,
                    conv,
                    st,
                    ratio,
                    dsc,
                    o_pass,
                    o_rms,
                    msg,
                ]
            )
        out += [table(hdr, trs), ""]
        out += [
            "Scene parameters of each failure "
            "(axis, base, eye, up in world metres; camera looks at the origin):",
            "",
            "```",
        ]
        for r in fails:
            p = r["params"]
            out.append(
                json.dumps(
                    {
                        k: (np.round(v, 6).tolist() if isinstance(v, list) else v)
                        for k, v in p.items()
                    }
                )
            )
        out += ["```", ""]
    return "\n".join(out)


def _load_jsonl(path):
    """Scene rows of a --jsonl file (header lines skipped), each marked with whether its
    problem size was new in the process that fitted it (the file is in that process's order)."""
    rows, seen = [], set()
    for l in open(path):
        if not l.strip():
            continue
        r = json.loads(l)
        if "header" in r:
            seen = set()  # a file written by a driver holds rows of several processes
            continue
        r["size"] = tuple(r["size"]) if r.get("size") else None
        if "new_size" not in r:
            r["new_size"] = r["size"] is None or r["size"] not in seen
        seen.add(r["size"])
        rows.append(r)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="See the module docstring for the scenes and the success test.",
    )
    ap.add_argument("--n", type=int, default=200, help="number of scenes (default 200)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scene generator (default 0)")
    ap.add_argument("--only", type=int, nargs="*", default=None, help=argparse.SUPPRESS)
    ap.add_argument(
        "--scene",
        type=int,
        nargs="*",
        help="fit only these scene indices, verbosely, and print them",
    )
    ap.add_argument(
        "--results",
        default=None,
        help="markdown file to write the section into (e.g. benchmarks/RESULTS.md)",
    )
    ap.add_argument(
        "--jsonl", default=None, help="write one JSON line per scene here as it finishes"
    )
    ap.add_argument(
        "--chunk",
        type=int,
        default=25,
        help="fit this many scenes per child process (default 25; 0: all in this process). "
        "Every new "
        "padded problem size leaves a compiled executable and its memory mappings behind; one "
        "process runs out of vm.max_map_count (LLVM 'Unable to allocate section memory') after "
        "~50 scenes",
    )
    ap.add_argument(
        "--resume",
        nargs="*",
        default=(),
        help="--jsonl files of earlier runs: their scenes are kept, not fitted again",
    )
    ap.add_argument("--start", type=int, default=0, help="first scene index (default 0)")
    ap.add_argument(
        "--reverse",
        action="store_true",
        help="fit the scenes from the last to the first (a second process can then share the work: "
        "merge both --jsonl files with --from-jsonl A B)",
    )
    ap.add_argument(
        "--from-jsonl",
        default=None,
        nargs="+",
        help="rebuild the report from a --jsonl file of an earlier (possibly interrupted) run, "
        "fitting nothing",
    )
    ap.add_argument(
        "--cache",
        default=None,
        help="JAX persistent compilation cache directory "
        "(speeds up reruns; compile times then drop)",
    )
    args = ap.parse_args(argv)
    conefit.clear_when_maps_run_out()  # many problem sizes in one process
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    argv_s = [os.path.relpath(sys.argv[0])] + sys.argv[1:]
    lines_machine = machine_lines(argv_s)

    if args.scene:
        for i in args.scene:
            r = fit_scene(args.seed, i, verbose=True)
            print(json.dumps(r, indent=1, default=str))
        return

    if args.from_jsonl:
        headers = [
            json.loads(l) for path in args.from_jsonl for l in open(path) if '"header"' in l[:12]
        ]
        by_index = {}
        for path in args.from_jsonl:
            for r in _load_jsonl(path):
                by_index.setdefault(r["params"]["index"], r)
        rows = [by_index[i] for i in sorted(by_index)]
        if headers:  # the machine lines of the run that fitted the scenes
            lines_machine = (
                headers[0]["header"]
                + [f"- report rebuilt with `python {' '.join(argv_s)}`"]
                + [
                    f"- also: {h['header'][2][2:]}"
                    for h in headers[1:]
                    if h["header"][2] != headers[0]["header"][2]
                ]
            )
        else:
            lines_machine.append(
                f"- report rebuilt from `{args.from_jsonl}`; "
                "the lines above describe the rebuild, not the run"
            )
        args.n = len(rows)
        text = report(rows, args, argv_s, lines_machine, float("nan"))
        print(text)
        if args.results:
            replace_section(args.results, "bench_init", text)
        return

    rows = []
    done = {}
    for path in args.resume:
        for r in _load_jsonl(path):
            done.setdefault(r["params"]["index"], r)
    sink = open(args.jsonl, "w") if args.jsonl else None
    if sink:
        sink.write(json.dumps({"header": lines_machine}) + "\n")
        for path in args.resume:  # keep the earlier runs' own machine lines
            for l in open(path):
                if l.strip() and "header" in json.loads(l):
                    sink.write(l if l.endswith("\n") else l + "\n")
                    break
        for r in done.values():  # the resumed scenes, so that this file alone holds the whole run
            sink.write(json.dumps(r, default=str) + "\n")
        sink.flush()
    order = [i for i in range(args.start, args.n)]
    order = order[::-1] if args.reverse else order
    todo = [i for i in order if i not in done]
    t_start = time.perf_counter()
    lost = []
    if args.chunk and len(todo) > args.chunk:
        import tempfile

        # A child that dies (vm.max_map_count, see --chunk) hands the scenes it did not finish
        # back to the next child; a scene that a fresh child dies on is lost (and reported).
        pending = list(todo)
        while pending:
            part = pending[: args.chunk]
            with tempfile.NamedTemporaryFile("r", suffix=".jsonl", delete=False) as tmp:
                cmd = [
                    sys.executable,
                    os.path.abspath(__file__),
                    "--seed",
                    str(args.seed),
                    "--chunk",
                    "0",
                    "--jsonl",
                    tmp.name,
                    "--only",
                    *map(str, part),
                ]
                if args.cache:
                    cmd += ["--cache", args.cache]
                subprocess.run(cmd, check=False)
                got = set()
                for r in _load_jsonl(tmp.name):
                    done[r["params"]["index"]] = r
                    got.add(r["params"]["index"])
                    if sink:  # at once: a driver stopped midway keeps the chunks it finished
                        sink.write(json.dumps(r, default=str) + "\n")
                if sink:
                    sink.flush()
            os.unlink(tmp.name)
            missing = [i for i in part if i not in got]
            if missing and not got:
                lost.append(missing.pop(0))
            pending = missing + pending[len(part) :]
        todo = []
    if lost:
        lines_machine.append(f"- scenes lost (a fresh child process died on them): {lost}")
    rows = [r for i, r in done.items() if args.start <= i < args.n]
    if args.only is not None:
        todo = args.only
    for i in todo:
        r = fit_scene(args.seed, i)
        rows.append(r)
        if sink:
            sink.write(json.dumps(r, default=str) + "\n")
            sink.flush()
        p = r["params"]
        e = r.get("err", {})
        print(
            f"[scene {i}] {'ok  ' if r['ok'] else 'FAIL'} h={p['height']:.3f} r/h={p['ratio']:.2f} "
            f"D={p['distance']:.2f} cap={'vis' if p['cap_visible'] else 'hid'} px={p['pixels']} "
            f"apex={e.get('apex_mm', float('nan')):.2f}mm "
            f"axis={e.get('axis_deg', float('nan')):.3f}deg "
            f"h={100 * e.get('height_rel', float('nan')):.2f}% "
            f"r={100 * e.get('radius_rel', float('nan')):.2f}% "
            f"conv={r['converged']} t={r['seconds']:.2f}s {r.get('error', '')}",
            flush=True,
        )
    wall = time.perf_counter() - t_start
    rows.sort(key=lambda r: r["params"]["index"])
    if args.only is not None:
        return
    if done and args.resume:
        lines_machine.append(
            f"- scenes resumed from {', '.join(args.resume)}: their header lines are in the JSONL"
        )
    text = report(rows, args, argv_s, lines_machine, wall)
    print(text)
    if args.results:
        replace_section(args.results, "bench_init", text)


if __name__ == "__main__":
    main()
