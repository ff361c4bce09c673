"""`conefit.fit_depth` from no guess on what `bench_init.py` never draws: other cameras, and
depth images degraded the way sensors degrade them.

**Other cameras** (scene `i` from `numpy.random.default_rng([7, i])`): bench_init's cone
distribution (h ~ U(0.1, 0.6) m, r/h log-uniform in [0.05, 3], axis uniform on the sphere, cap
visible or hidden 50/50), seen through, in turn, 1280x720, 848x480, 320x240, 640x480 and
1024x768 cameras with f = U(0.6, 1.2) x width, fy/fx = U(0.98, 1.02), the principal point up to
6% of the image off centre, OpenCV distortion (k1 ~ U(-0.15, 0.1), k2 ~ U(-0.05, 0.05),
p1, p2 ~ U(-1e-3, 1e-3)), and the camera aimed up to 12% of its distance away from the cone
(the cone off the optical axis). The distance is bench_init's U(0.6, 3) m scaled by f / 500 x
640 / width, so that the cone covers about as many pixels as there. Kept only where the lateral
surface is in view by at least 1 degree (a disc seen alone has no strict answer; bench_init
covers it), the cone covers at least 300 pixels (fit_depth's small-object rule), and no
rendered pixel lies within 3 pixels of the border; otherwise redrawn. Rendered with
`render_depth` (float32), 1 mm Gaussian noise, float32. Success is bench_init's test (apex
within max(5 mm, 1% of the camera-apex distance), axis 1 degree, height and radius 5%).
The first `--n-variants` scenes are also fitted two more ways: **open** (the same cone rendered
and fitted with `capped=False`: where the cap was visible, the camera looks into the open end),
and **outliers** (5% of the cone's pixels replaced by depths uniform over the object's depth
range widened by 0.1 m, fitted with `robust="huber"`); the noise and outliers of scene `i`
come from `numpy.random.default_rng([99, i])`.

**Sensor-like depth** on bench_fit's two 640x480 scenes (cap hidden and visible, f = 500, the
cone ~1 m away), each fitted with `robust=None` and `robust="huber"`:
- the noise-free render rounded to 1 mm (a 16-bit PNG at depth scale 1000);
- noise 1.5e-3 z^2 (a structured-light sensor's growth with depth), then rounded to 1 mm;
- 1 mm noise with 2% of the cone's pixels dropped at random (holes, set to 0);
- 1 mm noise with an 8x8-pixel hole in the middle of the object;
- 1 mm noise with 30% of the object's edge pixels "flying" (depth x U(1.05, 2));
- 1 mm noise with a 32x32-pixel hole in the middle of the object;
- 1 mm noise with a vertical bar 20 pixels wide through the object's middle set to 0 (an
  occluder masked out; it crosses the silhouette's edge at the top and bottom).
Errors are against the truth; the fit's own height std is shown beside the height error.

Run: `python benchmarks/bench_unseen.py [--n 24] [--n-variants 12] [--results
benchmarks/RESULTS.md] [--cache DIR]`; about 20 minutes on 2 cores (each problem size compiles
once).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import cv2
import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_fit  # noqa: E402
import bench_init  # noqa: E402

import conefit  # noqa: E402

SIZES = [(1280, 720), (848, 480), (320, 240), (640, 480), (1024, 768)]
BORDER_PX = 3
_render = jax.jit(conefit.render_depth, static_argnames=("capped",))


def draw_camera_scene(index, seed=7):
    """Scene `index`: (params dict, camera, noisy float32 depth)."""
    rng = np.random.default_rng([seed, index])
    W, H = SIZES[index % len(SIZES)]
    f = rng.uniform(0.6, 1.2) * W
    aspect = rng.uniform(0.98, 1.02)
    cx = (W - 1) / 2 + rng.uniform(-0.06, 0.06) * W
    cy = (H - 1) / 2 + rng.uniform(-0.06, 0.06) * H
    dist = np.array(
        [
            rng.uniform(-0.15, 0.1),
            rng.uniform(-0.05, 0.05),
            rng.uniform(-1e-3, 1e-3),
            rng.uniform(-1e-3, 1e-3),
            0.0,
        ]
    )
    redraws = 0
    while True:
        h = rng.uniform(0.1, 0.6)
        ratio = math.exp(rng.uniform(math.log(0.05), math.log(3.0)))
        r = h * ratio
        axis = bench_init._unit(rng.normal(size=3))
        base = -0.5 * h * axis
        distance = rng.uniform(0.6, 3.0) * f / 500 * 640 / W
        cap_visible = bool(rng.random() < 0.5)
        while True:
            d = bench_init._unit(rng.normal(size=3))
            if ((0.5 * h + distance * (d @ axis)) < 0) == cap_visible:
                break
        eye = distance * d
        up = bench_init._unit(rng.normal(size=3))
        target = rng.uniform(-0.12, 0.12, 3) * distance
        if abs(up @ bench_init._unit(target - eye)) > 0.95:
            redraws += 1
            continue
        c = lambda x: np.asarray(x, np.float32)
        camera = conefit.Camera.look_at(
            c(eye), c(target), c(up), c(f), c(f * aspect), c(cx), c(cy), W, H, dist=c(dist)
        )
        cone = conefit.Cone(c(base), c(axis), np.float32(h), np.float32(r))
        clean = np.asarray(_render(cone, camera))
        hit = clean > 0
        border = np.zeros_like(hit)
        border[:BORDER_PX] = border[-BORDER_PX:] = True
        border[:, :BORDER_PX] = border[:, -BORDER_PX:] = True
        apex = base + h * axis
        params = dict(
            index=index,
            height=h,
            radius=r,
            ratio=ratio,
            axis=axis.tolist(),
            base=base.tolist(),
            distance=distance,
            cam_apex=float(np.linalg.norm(eye - apex)),
            cap_visible=cap_visible,
            eye=eye.tolist(),
            pixels=int(hit.sum()),
            width=W,
            height_px=H,
            f=f,
            dist=dist.tolist(),
            redraws=redraws,
        )
        if hit.sum() < 300 or (hit & border).any() or bench_init.lateral_margin_deg(params) < 1.0:
            redraws += 1
            continue
        noisy = np.where(hit, clean + rng.normal(0, bench_init.NOISE, clean.shape), 0).astype(
            np.float32
        )
        return params, camera, noisy


def variant_depth(index, params, camera, noisy, variant):
    """The depth image and `fit_depth` options of scene `index`'s variant ("closed", "open",
    "outliers")."""
    if variant == "closed":
        return noisy, {}
    rng = np.random.default_rng([99, index])
    if variant == "open":
        cone = conefit.Cone(
            *(np.asarray(params[k], np.float32) for k in ("base", "axis", "height", "radius"))
        )
        clean = np.asarray(_render(cone, camera, capped=False))
        return np.where(clean > 0, clean + rng.normal(0, bench_init.NOISE, clean.shape), 0).astype(
            np.float32
        ), {"capped": False}
    depth = noisy.copy()
    vi, ui = np.nonzero(depth > 0)
    pick = rng.choice(len(vi), int(0.05 * len(vi)), replace=False)
    lo, hi = float(depth[vi, ui].min()), float(depth[vi, ui].max())
    depth[vi[pick], ui[pick]] = rng.uniform(lo - 0.1, hi + 0.1, len(pick)).astype(np.float32)
    return depth, {"robust": "huber"}


def fit_camera_scene(index, variant="closed"):
    params, camera, noisy = draw_camera_scene(index)
    noisy, options = variant_depth(index, params, camera, noisy, variant)
    t0 = time.perf_counter()
    try:
        fit = conefit.fit_depth(noisy, camera, **options)
    except Exception as e:  # noqa: BLE001 - recorded as a failure with its reason
        return dict(
            params=params,
            ok=False,
            converged=False,
            error=f"{type(e).__name__}: {e}",
            seconds=time.perf_counter() - t0,
            variant=variant,
        )
    err = bench_init.errors(fit.cone, params)
    ok = bench_init.success(err, params)
    return dict(
        params=params,
        ok=ok,
        converged=bool(fit.converged),
        err=err,
        message=fit.message,
        unidentified=list(fit.unidentified_names),
        seconds=time.perf_counter() - t0,
        variant=variant,
    )


def sensor_cases(clean, rng):
    hit = clean > 0
    noisy = np.where(hit, clean + rng.normal(0, 1e-3, clean.shape), 0)
    cases = {"rounded to 1 mm, no noise": np.round(clean * 1000) / 1000}
    z = clean + rng.normal(0, 1, clean.shape) * 1.5e-3 * clean**2
    cases["noise 1.5e-3 z^2, rounded to 1 mm"] = np.where(hit, np.round(z * 1000) / 1000, 0)
    holes = noisy.copy()
    holes[rng.random(clean.shape) < 0.02] = 0
    cases["1 mm noise, 2% of the pixels dropped"] = holes
    block = noisy.copy()
    ys, xs = np.nonzero(hit)
    cy, cx = int(ys.mean()), int(xs.mean())
    block[cy - 4 : cy + 4, cx - 4 : cx + 4] = 0
    cases["1 mm noise, an 8x8 hole inside"] = block
    edge = hit & ~cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    fly = noisy.copy()
    m = edge & (rng.random(clean.shape) < 0.3)
    fly[m] = noisy[m] * rng.uniform(1.05, 2.0, int(m.sum()))
    cases["1 mm noise, 30% of the edge pixels flying"] = fly
    # Lost depth the valid pixels enclose (no random draws: the cases above keep theirs).
    big = noisy.copy()
    big[cy - 16 : cy + 16, cx - 16 : cx + 16] = 0
    cases["1 mm noise, a 32x32 hole inside"] = big
    bar = noisy.copy()
    bar[:, cx - 10 : cx + 10] = 0
    cases["1 mm noise, a 20-pixel bar across (an occluder)"] = bar
    return cases


def run_sensor_cases():
    camera = bench_fit.camera("640x480")
    rows = []
    for cap in ("hidden", "visible"):
        cone = bench_fit.truth(cap)
        clean = np.asarray(_render(cone, camera), np.float64)
        for name, depth in sensor_cases(clean, np.random.default_rng(1)).items():
            for robust in (None, "huber"):
                t0 = time.perf_counter()
                fit = conefit.fit_depth(depth.astype(np.float32), camera, robust=robust)
                rows.append(
                    dict(
                        cap=cap,
                        case=name,
                        robust=robust,
                        converged=bool(fit.converged),
                        message=fit.message,
                        apex_mm=1e3
                        * float(np.linalg.norm(np.asarray(fit.cone.apex) - np.asarray(cone.apex))),
                        axis_deg=math.degrees(
                            math.acos(
                                min(
                                    1.0,
                                    float(
                                        np.asarray(fit.cone.direction) @ np.asarray(cone.direction)
                                    ),
                                )
                            )
                        ),
                        height_mm=1e3 * (float(fit.cone.height) - float(cone.height)),
                        radius_mm=1e3 * (float(fit.cone.radius) - float(cone.radius)),
                        std_height_mm=1e3 * float(fit.std.height),
                        seconds=time.perf_counter() - t0,
                    )
                )
                print(json.dumps(rows[-1]), flush=True)
    return rows


def report(cam_rows, sensor_rows, argv, wall):
    lines = ["## Scenes, cameras and inputs bench_init does not draw (`bench_unseen.py`)", ""]
    lines += bench_init.machine_lines(argv) + [f"- wall time {wall / 60:.1f} min", ""]
    lines += [
        "What is drawn and how success is judged: the docstring of `benchmarks/bench_unseen.py`.",
        "",
    ]
    titles = {
        "closed": "Other cameras",
        "open": "Other cameras, open cones (`capped=False`)",
        "outliers": 'Other cameras, 5% outliers, `robust="huber"`',
    }
    for variant in ("closed", "open", "outliers"):
        rows = [r for r in cam_rows if r.get("variant", "closed") == variant]
        if rows:
            lines += _camera_table(titles[variant], rows)
    lines += [
        "The seconds include compiling each new problem size (most scenes have their own).",
        "",
    ]
    lines += _sensor_table(sensor_rows)
    return "\n".join(lines) + "\n"


def _camera_table(title, cam_rows):
    ok = sum(r["ok"] for r in cam_rows)
    conv = sum(r["converged"] for r in cam_rows)
    false_conv = sum(r["converged"] and not r["ok"] for r in cam_rows)
    lines = [
        f"### {title}: {len(cam_rows)} scenes; success {ok}, converged flag {conv}, "
        f"false convergence {false_conv}",
        "",
    ]
    lines += [
        "| scene | camera | f px | k1 | cap | r/h | pixels | apex err mm | axis err deg "
        "| h err % | r err % | success | converged | s | message |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in cam_rows:
        p = r["params"]
        e = r.get("err")
        cells = [
            str(p["index"]),
            f"{p['width']}x{p['height_px']}",
            f"{p['f']:.0f}",
            f"{p['dist'][0]:+.3f}",
            "visible" if p["cap_visible"] else "hidden",
            f"{p['ratio']:.3f}",
            str(p["pixels"]),
        ]
        if e is None:
            cells += ["-"] * 4
        else:
            cells += [
                f"{e['apex_mm']:.3f}",
                f"{e['axis_deg']:.3f}",
                f"{100 * e['height_rel']:.2f}",
                f"{100 * e['radius_rel']:.2f}",
            ]
        msg = r.get("message", r.get("error", ""))
        cells += [
            "yes" if r["ok"] else "**no**",
            "yes" if r["converged"] else "no",
            f"{r['seconds']:.1f}",
            msg if len(msg) < 90 else msg[:87] + "...",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def _sensor_table(sensor_rows):
    lines = [
        "### Sensor-like depth, bench_fit's 640x480 scenes",
        "",
        "| cap | depth | robust | converged | apex err mm | axis err deg | h err mm | h std mm "
        "| r err mm | message |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sensor_rows:
        msg = r["message"] if len(r["message"]) < 90 else r["message"][:87] + "..."
        lines.append(
            f"| {r['cap']} | {r['case']} | {r['robust']} | {'yes' if r['converged'] else 'no'} | "
            f"{r['apex_mm']:.3f} | {r['axis_deg']:.3f} | {r['height_mm']:+.3f} | "
            f"{r['std_height_mm']:.3f} | "
            f"{r['radius_mm']:+.3f} | {msg} |"
        )
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=24, help="camera scenes (default 24)")
    parser.add_argument(
        "--n-variants",
        type=int,
        default=12,
        help="of those, how many are also fitted open and with outliers (default 12)",
    )
    parser.add_argument("--results", help="markdown file to write the section into")
    parser.add_argument("--cache", help="JAX persistent compilation cache directory")
    args = parser.parse_args(argv)
    conefit.clear_when_maps_run_out()  # many problem sizes in one process
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    t0 = time.perf_counter()
    cam_rows = []
    for i in range(args.n):
        cam_rows.append(fit_camera_scene(i))
        r = cam_rows[-1]
        print(
            json.dumps(
                dict(
                    index=i,
                    ok=r["ok"],
                    converged=r["converged"],
                    seconds=round(r["seconds"], 1),
                    err=r.get("err"),
                    message=r.get("message", r.get("error")),
                )
            ),
            flush=True,
        )
    for variant in ("open", "outliers"):
        for i in range(min(args.n_variants, args.n)):
            cam_rows.append(fit_camera_scene(i, variant))
            r = cam_rows[-1]
            print(
                json.dumps(
                    dict(
                        index=i,
                        variant=variant,
                        ok=r["ok"],
                        converged=r["converged"],
                        seconds=round(r["seconds"], 1),
                        err=r.get("err"),
                        message=r.get("message", r.get("error")),
                    )
                ),
                flush=True,
            )
    sensor_rows = run_sensor_cases()
    text = report(
        cam_rows,
        sensor_rows,
        ["benchmarks/bench_unseen.py"] + (argv if argv is not None else sys.argv[1:]),
        time.perf_counter() - t0,
    )
    print(text)
    if args.results:
        bench_init.replace_section(args.results, "bench_unseen", text)


if __name__ == "__main__":
    main()
