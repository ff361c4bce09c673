"""`fit_depth` from no guess with its early start (a tangent-plane cone, or the cap's, that
already explains the image is refined before the other starting cones are derived) against the
same fits with it switched off, alternated draw by draw in one process.

The early start (`conefit._depth_starts.EARLY_COST`): `fit_depth` derives the tangent-plane
cones first, then the cap's (`_starts.staged_candidates`' stages), and where one of them
explains the coarse pixels to within the misfit test's 3x of the noise in rms, it is refined
before the per-axis candidates (and their coarse linearisations) are derived; they are derived
and ranked only if its fit is refused. Switched off (EARLY_COST set to -inf) every candidate is
derived and ranked first: the code before the early start, the same candidates and the same
fits bit for bit.

The scenes: bench_fit's two cones (cap hidden, cap in view) at 640x480 (f = 500 px), float32
depth with 1 mm Gaussian noise on the cone's pixels, `--draws` noise draws each; every pixel,
and `max_pixels=2000`. Each draw is fitted with the early start on and off, in turns (the order
flipped from draw to draw, so that the machine's load falls on both alike), after a warm-up
draw that compiles. Reported per mode: median and best wall time, the draws whose early start
was taken, converged draws, and the errors over bench_fit's Cramer-Rao bound (RMS over the
draws: apex, axis and opening angle; the height in pixel footprints at the base with the cap
hidden, over its bound with it in view).

Run: `python benchmarks/bench_starts.py [--draws 10] [--results benchmarks/RESULTS.md]`.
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

import numpy as np  # noqa: E402

import conefit  # noqa: E402
from conefit import _depth_starts  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_fit import (  # noqa: E402
    NOISE,
    bound_ratios,
    camera,
    crb,
    noisy_depths,
    ratio_cells,
    truth,
)
from bench_init import machine_lines, replace_section, table  # noqa: E402

MODES = ("early start", "all ranked first")


def _fit(depth, cam, mode, kw, taken):
    """One timed fit with the early start on or off; `taken` records whether it was taken."""
    cost = _depth_starts.EARLY_COST if mode == MODES[0] else -math.inf
    real = _depth_starts.early_start
    chosen = []

    def spy(problem, costs):
        k = real(problem, costs)
        chosen.append(k is not None)
        return k

    saved = _depth_starts.EARLY_COST
    _depth_starts.EARLY_COST, _depth_starts.early_start = cost, spy
    try:
        t0 = time.perf_counter()
        fit = conefit.fit_depth(depth, cam, **kw)
        jax.block_until_ready(fit.cone)
        dt = time.perf_counter() - t0
    finally:
        _depth_starts.EARLY_COST, _depth_starts.early_start = saved, real
    taken.append(any(chosen))
    return fit, dt


def run_scene(cap, draws, seed, kw, cam):
    cone = truth(cap)
    bound = crb(cone, cam)
    footprint = float(np.asarray(cam.world_to_camera(cone.base))[2]) / float(cam.fx)
    _, depths = noisy_depths(cone, cam, draws + 1, seed)
    depths = [d.astype(np.float32) for d in depths]
    rec = {m: dict(time=[], err=[], converged=0, taken=[]) for m in MODES}
    for k, depth in enumerate(depths):  # draw 0 warms up (compiles) and is not counted
        order = MODES if k % 2 else MODES[::-1]
        for mode in order:
            taken = []
            fit, dt = _fit(depth, cam, mode, kw, taken)
            if k == 0:
                continue
            r = rec[mode]
            r["time"].append(dt)
            r["err"].append(bound_ratios(fit.cone, cone, bound, footprint))
            r["converged"] += bool(fit.converged)
            r["taken"].append(taken[0])
    rows = []
    for mode in MODES:
        r = rec[mode]
        rows.append([
            f"cap {cap}", "every pixel" if not kw else f"max_pixels {kw['max_pixels']}", mode,
            f"{1e3 * statistics.median(r['time']):.0f}", f"{1e3 * min(r['time']):.0f}",
            f"{sum(r['taken'])}/{len(r['taken'])}", f"{r['converged']}/{len(r['time'])}",
            *ratio_cells(r["err"], cap),
        ])  # fmt: skip
    ratio = statistics.median(rec[MODES[0]]["time"]) / statistics.median(rec[MODES[1]]["time"])
    return rows, ratio


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=10, help="noise draws per scene, after a warm-up")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--results", default=None, help="write the section into this markdown file")
    args = ap.parse_args(argv)
    argv_s = [os.path.relpath(sys.argv[0])] + (sys.argv[1:] if argv is None else list(argv))
    lines = machine_lines(argv_s)
    cam = camera("640x480")
    rows, ratios = [], []
    t_start = time.perf_counter()
    for cap in ("hidden", "visible"):
        for kw in ({}, dict(max_pixels=2000)):
            scene_rows, ratio = run_scene(cap, args.draws, args.seed, kw, cam)
            rows += scene_rows
            ratios.append(f"{scene_rows[0][0]}, {scene_rows[0][1]}: {ratio:.2f}x")
            for row in scene_rows:
                print("  " + " | ".join(row), flush=True)
    header = [
        "scene", "pixels", "starts", "median ms", "best ms", "early start taken", "converged",
        "apex / CRB", "axis / CRB", "opening / CRB", "height",
    ]  # fmt: skip
    text = "\n".join(
        [
            "### `starts`: the early start against every candidate ranked first",
            "",
            *lines,
            f"- {args.draws} draws per scene after a warm-up draw, each fitted both ways in "
            f"turns; 640x480 float32, {1e3 * NOISE:g} mm noise; wall "
            f"{time.perf_counter() - t_start:.0f} s",
            "",
            table(header, rows),
            "",
            "Median time with the early start over the median with every candidate ranked "
            "first: " + "; ".join(ratios) + ". Errors are RMS over the draws, over bench_fit's "
            "Cramer-Rao bound; the height in pixel footprints at the base where the cap is "
            "hidden (no depth pixel sees it), over its bound where it is in view.",
        ]
    )
    print(text)
    if args.results:
        replace_section(args.results, "bench_starts", text)


if __name__ == "__main__":
    main()
