"""`fit_depth` at camera rate on a moving cone: each frame fitted from the previous frame's fit
(`init=`), beside the same frame fitted from no guess.

A robot tracking a cone fits a stream of depth images in which the cone moves little from one
frame to the next; the previous frame's fit is then a start inside the basin, and the fit skips
the starting candidates and their ranking (some 45-60 ms of a 640x480 fit from no guess,
benchmarks/RESULTS.md's bench_fit breakdown). This measures what that buys and what it costs.

The scenes: bench_fit's two cones (cap hidden, cap in view) at 640x480 (f = 500 px), float32
depth with 1 mm Gaussian noise on the cone's pixels. Between frames the cone moves by `--step`
metres (default 5 mm) along a fixed direction and its axis turns by `--turn` degrees (default
1) about a fixed direction across it: at 30 frames a second, 15 cm/s and 30 deg/s.

For each frame, alternated so that the machine's load falls on both alike:

- tracked: `fit_depth(depth, camera, init=previous.cone, **kw)`; where that fit is not
  converged, the same frame again from no guess (a fallback, counted; its time included), and
  a frame whose fit is not converged hands no start to the next, which is then fitted from no
  guess;
- baseline: `fit_depth(depth, camera, **kw)` from no guess.

`kw`: every pixel, and `max_pixels=2000` (the fast end of bench_fit's trade). Reported per
mode: median and best wall time per frame (after one warm-up frame that compiles), converged
frames, fallbacks, and the errors over each frame's Cramer-Rao bound (bench_fit's `crb`,
computed at each frame's true cone): the RMS over frames of (error / bound) for the apex
(3-D norm against sqrt(trace)), the axis angle and the opening angle; the height's RMS error
in pixel footprints at the base (cap hidden, where no depth pixel sees it) or over its bound
(cap in view); and the RMS over frames and components of the base's error over its reported
std (1 where the std is right).

Run: `python benchmarks/bench_track.py [--frames 16] [--results benchmarks/RESULTS.md]`.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import conefit  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_fit import (  # noqa: E402
    BASE,
    HEIGHT,
    NOISE,
    RADIUS,
    bound_ratios,
    camera,
    crb,
    ratio_cells,
    rms,
    truth,
    unit,
)
from bench_init import machine_lines, replace_section, table  # noqa: E402

# The motion's directions: the base's, and the axis of the axis's turn (made orthogonal to
# each frame's axis).
_MOVE = unit([1.0, -0.5, 0.8])
_TURN_ABOUT = unit([0.3, 0.2, 1.0])


def frame_cone(cap, k, step, turn_deg):
    """The true cone of frame k: the base moved k steps, the axis turned k times."""
    u = np.asarray(truth(cap).axis, np.float64)
    w = _TURN_ABOUT - (_TURN_ABOUT @ u) * u
    w = w / np.linalg.norm(w)
    a = math.radians(turn_deg) * k
    u_k = math.cos(a) * u + math.sin(a) * np.cross(w, u)
    base = BASE + k * step * _MOVE
    return conefit.Cone(jnp.asarray(base), jnp.asarray(unit(u_k)), jnp.asarray(HEIGHT),
                        jnp.asarray(RADIUS))  # fmt: skip


def noisy_frame(cone, cam, seed, k, render):
    clean = np.asarray(render(cone, cam))
    rng = np.random.default_rng([seed, k])
    return np.where(clean > 0, clean + rng.normal(0, NOISE, clean.shape), 0.0).astype(np.float32)


def _timed(depth, cam, **kw):
    t0 = time.perf_counter()
    fit = conefit.fit_depth(depth, cam, **kw)
    jax.block_until_ready(fit.cone)
    return fit, time.perf_counter() - t0


def base_z(fit, cone):
    err = np.asarray(fit.cone.base, np.float64) - np.asarray(cone.base, np.float64)
    std = np.asarray(fit.std.base, np.float64)
    return list(err / std) if np.all(np.isfinite(std)) and np.all(std > 0) else []


def run_scene(cap, frames, step, turn, seed, kw, cam, render):
    """Per-frame records of the tracked fits and the baseline's, on the same frames."""
    rec = {"tracked": [], "no guess": []}
    fallbacks, prev = 0, None
    footprint = None
    for k in range(frames + 1):  # frame 0 warms up (compiles) and is not counted
        cone = frame_cone(cap, k, step, turn)
        depth = noisy_frame(cone, cam, seed, k, render)
        if prev is None:
            fit, dt = _timed(depth, cam, **kw)
            fell = False
        else:
            fit, dt = _timed(depth, cam, init=prev, **kw)
            fell = not bool(fit.converged)
            if fell:
                fit, dt2 = _timed(depth, cam, **kw)
                dt += dt2
        base_fit, base_dt = _timed(depth, cam, **kw)
        prev = fit.cone if bool(fit.converged) else None
        if k == 0:
            continue
        fallbacks += fell
        bound = crb(cone, cam)
        footprint = float(np.asarray(cam.world_to_camera(cone.base))[2]) / float(cam.fx)
        for mode, f, t in (("tracked", fit, dt), ("no guess", base_fit, base_dt)):
            rec[mode].append(dict(
                time=t, converged=bool(f.converged), z=base_z(f, cone),
                **bound_ratios(f.cone, cone, bound, footprint),
            ))  # fmt: skip
    return rec, fallbacks


def summarise(cap, config, mode, recs, fallbacks):
    t = [r["time"] for r in recs]
    z = [v for r in recs for v in r["z"]]
    return [
        f"cap {cap}", config, mode,
        f"{1e3 * statistics.median(t):.0f}", f"{1e3 * min(t):.0f}",
        f"{sum(r['converged'] for r in recs)}/{len(recs)}",
        str(fallbacks) if mode == "tracked" else "-",
        *ratio_cells(recs, cap),
        f"{rms(z):.2f}",
    ]  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=16, help="frames per scene, after a warm-up")
    ap.add_argument("--step", type=float, default=5e-3, help="base motion per frame, metres")
    ap.add_argument("--turn", type=float, default=1.0, help="axis turn per frame, degrees")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--results", default=None, help="write the section into this markdown file")
    args = ap.parse_args(argv)
    argv_s = [os.path.relpath(sys.argv[0])] + (sys.argv[1:] if argv is None else list(argv))
    lines = machine_lines(argv_s)
    cam = camera("640x480")
    render = jax.jit(conefit.render_depth)
    rows = []
    t_start = time.perf_counter()
    for cap in ("hidden", "visible"):
        for config, kw in (("every pixel", {}), ("max_pixels 2000", dict(max_pixels=2000))):
            rec, fallbacks = run_scene(cap, args.frames, args.step, args.turn, args.seed, kw,
                                       cam, render)  # fmt: skip
            for mode in ("tracked", "no guess"):
                rows.append(summarise(cap, config, mode, rec[mode], fallbacks))
                print("  " + " | ".join(rows[-1]), flush=True)
    header = [
        "scene", "pixels", "start", "median ms", "best ms", "converged", "fallbacks",
        "apex / CRB", "axis / CRB", "opening / CRB", "height", "base RMS z",
    ]  # fmt: skip
    text = "\n".join(
        [
            "### `track`: `fit_depth` on a moving cone, each frame from the previous fit",
            "",
            *lines,
            f"- {args.frames} frames per scene after a warm-up frame; per frame the base moves "
            f"{1e3 * args.step:g} mm and the axis turns {args.turn:g} deg; 640x480 float32, "
            f"{1e3 * NOISE:g} mm noise; wall {time.perf_counter() - t_start:.0f} s",
            "",
            table(header, rows),
            "",
            "Errors are RMS over frames of each frame's error over its own Cramer-Rao bound; "
            "the height in pixel footprints at the base where the cap is hidden (no depth "
            "pixel sees it), over its bound where it is in view. `tracked`: from the previous "
            "frame's fit, falling back to no guess where that fit is not converged (its time "
            "included); `no guess`: the same frames from no guess, alternated with them.",
        ]
    )
    print(text)
    if args.results:
        replace_section(args.results, "bench_track", text)


if __name__ == "__main__":
    main()
