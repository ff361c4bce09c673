"""Whether the reported std covers the error: coverage of |error / std| over random scenes.

    python benchmarks/bench_coverage.py --fitter depth --scenes 30 --draws 3
    python benchmarks/bench_coverage.py --fitter depth --max-pixels 2000
    python benchmarks/bench_coverage.py --fitter masks --scenes 20
    python benchmarks/bench_coverage.py --fitter batch --scenes 16
    python benchmarks/bench_coverage.py --report        # the tables from the --jsonl records

Scenes:

- `depth`: bench_init's scenes (`bench_init.draw_scene`: random size, shape r/h in [0.05, 3],
  axis, distance 0.6-3 m, roll, cap hidden or in view 50/50, 640x480, sub-pixel placement as
  it falls), each with `--draws` noise draws: 1 mm Gaussian noise (`gauss`), and the sensor-like
  depth of `bench_unseen` (`sensor`: noise 1.5e-3 z^2, rounded to 1 mm).
- `masks`: bench_masks' scenes (`bench_masks.draw_scene`) seen by 1, 2 and 3 of their views,
  clean and with a tenth of the edge pixels (those with a 4-neighbour of the other value)
  flipped at random (`flipped`).
- `batch`: the depth scenes' first gauss draws, fitted by `fit_depth_batch` in batches of 8.

Scored over converged fits: for every component of base (3), axis (3, of the unit direction),
height and radius that the fit reports determined (finite std), z = (fit - truth) / std. A
calibrated std has |z| within 1, 2, 3 for 68.3%, 95.4%, 99.7% of components and an RMS z of 1;
an RMS z under 1 / 1.5 means a std more than 1.5 times what the spread calls for.

Each fit is a line of `--jsonl` (default `benchmarks/coverage.jsonl` is not kept in git;
`--report` rebuilds the tables from it). `--results benchmarks/RESULTS.md` writes the tables
between `<!-- bench_coverage -->` markers.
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
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import bench_init  # noqa: E402
import bench_masks  # noqa: E402
from _common import machine_lines  # noqa: E402

import conefit  # noqa: E402

COMPONENTS = (
    ("base", 0), ("base", 1), ("base", 2), ("axis", 0), ("axis", 1), ("axis", 2),
    ("height", None), ("radius", None),
)  # fmt: skip
FLIP_EDGE = 0.1


def field(cone, name, std=False):
    """A field of a Cone as a float64 vector; the axis as the unit direction unless `std` (a
    Cone of standard deviations, whose axis is not a direction)."""
    value = cone.direction if name == "axis" and not std else getattr(cone, name)
    return np.atleast_1d(np.asarray(value, np.float64))


def scores(fit, truth):
    """{field: [z, ...]} for the components the fit reports determined."""
    out = {}
    for name, k in COMPONENTS:
        s = field(fit.std, name, std=True)[k or 0]
        if not math.isfinite(s) or s <= 0:
            continue
        e = field(fit.cone, name)[k or 0] - field(truth, name)[k or 0]
        out.setdefault(name, []).append(float(e / s))
    return out


def record(fitter, scene, variant, fit, truth, seconds, extra=None):
    return dict(
        fitter=fitter,
        scene=scene,
        variant=variant,
        converged=bool(fit.converged),
        message=fit.message,
        unidentified=list(fit.unidentified_names),
        z=scores(fit, truth),
        std={n: field(fit.std, n, std=True).tolist() for n in ("base", "axis", "height", "radius")},
        err={
            n: (field(fit.cone, n) - field(truth, n)).tolist()
            for n in ("base", "axis", "height", "radius")
        },
        seconds=seconds,
        **(extra or {}),
    )


def truth_cone(params):
    return conefit.Cone(
        np.asarray(params["base"]), np.asarray(params["axis"]), params["height"], params["radius"]
    )


def depth_variants(clean, rng, draws):
    hit = clean > 0
    for d in range(draws):
        yield f"gauss{d}", np.where(hit, clean + rng.normal(0, 1e-3, clean.shape), 0)
    z = clean + rng.normal(0, 1, clean.shape) * 1.5e-3 * clean.astype(np.float64) ** 2
    yield "sensor", np.where(hit, np.round(z * 1000) / 1000, 0)


def run_depth(args, out):
    for i in range(args.first, args.first + args.scenes):
        params, camera, clean, _, _ = bench_init.draw_scene(args.seed, i)
        truth = truth_cone(params)
        rng = np.random.default_rng([args.seed, i, 2])
        for variant, depth in depth_variants(clean, rng, args.draws):
            t0 = time.perf_counter()
            try:
                fit = conefit.fit_depth(
                    depth.astype(np.float32), camera, max_pixels=args.max_pixels
                )
            except ValueError as e:  # too few pixels: refused, nothing to score
                print(f"scene {i} {variant}: {e}", flush=True)
                continue
            extra = dict(
                cap_visible=params["cap_visible"],
                distance=params["distance"],
                pixels=int(np.count_nonzero(depth)),
            )
            fitter = "depth" if args.max_pixels is None else f"depth max_pixels={args.max_pixels}"
            out(record(fitter, i, variant, fit, truth, time.perf_counter() - t0, extra))


def run_batch(args, out):
    scenes = [
        bench_init.draw_scene(args.seed, i) for i in range(args.first, args.first + args.scenes)
    ]
    # fit_depth_batch refuses a batch with an image under 20 valid pixels (fit_depth's
    # minimum): those scenes are left out, as run_depth's refusals are.
    scenes = [s for s in scenes if int((s[2] > 0).sum()) >= 20]
    for k in range(0, len(scenes), 8):
        chunk = scenes[k : k + 8]
        depths, cams, truths = [], [], []
        for i, (params, camera, clean, _, _) in enumerate(chunk, start=args.first + k):
            rng = np.random.default_rng([args.seed, i, 2])
            depths.append(next(depth_variants(clean, rng, 1))[1].astype(np.float32))
            cams.append(camera)
            truths.append((i, params))
        t0 = time.perf_counter()
        fits = conefit.fit_depth_batch(np.stack(depths), cams)
        dt = (time.perf_counter() - t0) / len(chunk)
        for j, (i, params) in enumerate(truths):
            extra = dict(cap_visible=params["cap_visible"], distance=params["distance"])
            out(record("batch", i, "gauss0", fits[j], truth_cone(params), dt, extra))


def flip_edges(mask, fraction, rng):
    m = mask.astype(np.uint8)
    edge = cv2.dilate(m, np.ones((3, 3), np.uint8)) != cv2.erode(m, np.ones((3, 3), np.uint8))
    return mask ^ (edge & (rng.random(mask.shape) < fraction))


def run_masks(args, out):
    for i in range(args.first, args.first + args.scenes):
        truth, cams, D, _ = bench_masks.draw_scene(args.seed, i)
        clean = [np.asarray(bench_masks.render_mask(truth, c)) for c in cams]
        rng = np.random.default_rng([args.seed, i, 3])
        for views in (1, 2, 3):
            # One mask leaves the scale along the camera ray free: the height is given (and a
            # start near the truth, which `fixed` requires).
            one_view = {}
            if views == 1:
                start = conefit.Cone(
                    np.asarray(truth.base) + rng.normal(0, 0.01 * float(truth.height), 3),
                    np.asarray(truth.direction) + rng.normal(0, 0.02, 3),
                    truth.height,
                    float(truth.radius) * rng.uniform(0.95, 1.05),
                )
                one_view = dict(init=start, fixed=("height",))
            for kind in ("clean", "flipped"):
                masks = clean[:views]
                if kind == "flipped":
                    masks = [flip_edges(m, FLIP_EDGE, rng) for m in masks]
                t0 = time.perf_counter()
                try:
                    fit = conefit.fit_masks(masks, cams[:views], dtype=jnp.float32, **one_view)
                except ValueError as e:  # refused: nothing to score
                    print(f"scene {i} {views} views {kind}: {e}", flush=True)
                    continue
                out(
                    record(
                        "masks", i, f"{views}v-{kind}", fit, truth, time.perf_counter() - t0,
                        dict(views=views, distance=D),
                    )
                )  # fmt: skip


# ----------------------------------------------------------------------------- report


def coverage_row(label, zs):
    z = np.abs(np.asarray(zs, np.float64))
    if len(z) == 0:
        return [label, "0", "", "", "", "", ""]
    rms = float(np.sqrt(np.mean(z**2)))
    within = [f"{np.mean(z <= k):.1%}" for k in (1, 2, 3)]
    return [label, str(len(z)), *within, f"{z.max():.1f}", f"{rms:.2f}"]


def report(records, title):
    lines = [f"### {title}", ""]
    conv = [r for r in records if r["converged"]]
    lines.append(
        f"{len(records)} fits, {len(conv)} converged (scored); "
        f"{sum(len(r['unidentified']) > 0 for r in conv)} of these with a field reported "
        "unidentified (its components left out)."
    )
    lines.append("")
    header = ["components", "n", "|z| <= 1", "<= 2", "<= 3", "max |z|", "RMS z"]
    groups = {}
    for r in conv:
        key = r["variant"].rstrip("0123456789") if r["fitter"] != "masks" else r["variant"]
        if r["fitter"] != "masks":
            key = f"{key}, cap {'in view' if r['cap_visible'] else 'hidden'}"
        for name, zs in r["z"].items():
            groups.setdefault(("all", "all"), []).extend(zs)
            groups.setdefault(("all", name), []).extend(zs)
            groups.setdefault((key, "all"), []).extend(zs)
    rows = [
        coverage_row(f"all, {f}", groups[("all", f)])
        for f in ("all", "base", "axis", "height", "radius")
        if ("all", f) in groups
    ]
    rows += [coverage_row(k, v) for (k, f), v in sorted(groups.items()) if k != "all"]
    lines.append(bench_init.table(header, rows))
    worst = sorted(
        (
            (abs(z), r["scene"], r["variant"], name)
            for r in conv
            for name, zs in r["z"].items()
            for z in zs
        ),
        reverse=True,
    )[:5]
    lines += [
        "",
        "Largest |z|: " + "; ".join(f"{z:.1f} ({n}, scene {s} {v})" for z, s, v, n in worst),
        "",
    ]
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fitter", choices=("depth", "masks", "batch"), default="depth")
    p.add_argument("--scenes", type=int, default=30)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--draws", type=int, default=3)
    p.add_argument(
        "--max-pixels", type=int, default=None, help="`fit_depth`'s max_pixels (--fitter depth)"
    )
    p.add_argument("--jsonl", default=os.path.join(os.path.dirname(__file__), "coverage.jsonl"))
    p.add_argument("--report", action="store_true", help="tables from --jsonl, no fitting")
    p.add_argument("--results", default=None, help="write the tables into this RESULTS.md")
    p.add_argument("--cache", default=None, help="JAX persistent compilation cache directory")
    args = p.parse_args(argv)
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    conefit.clear_when_maps_run_out()
    if not args.report:
        t0 = time.perf_counter()
        with open(args.jsonl, "a") as f:

            def out(rec):
                f.write(json.dumps(rec) + "\n")
                f.flush()
                zmax = max((abs(z) for zs in rec["z"].values() for z in zs), default=float("nan"))
                print(
                    f"{rec['fitter']} scene {rec['scene']:3d} {rec['variant']:10s} "
                    f"conv={rec['converged']!s:5} max|z|={zmax:6.2f} {rec['seconds']:5.1f} s "
                    f"{rec['message'][:50]}",
                    flush=True,
                )

            {"depth": run_depth, "masks": run_masks, "batch": run_batch}[args.fitter](args, out)
        print(f"wall {time.perf_counter() - t0:.0f} s")
    with open(args.jsonl) as f:
        records = [json.loads(line) for line in f]
    lines = ["## Coverage of the reported std (`bench_coverage.py`)", ""] + machine_lines() + [""]
    subsampled = sorted({r["fitter"] for r in records if r["fitter"].startswith("depth ")})
    titled = [(f, f"fit_depth, {f.removeprefix('depth ')}") for f in subsampled]
    for fitter, title in (
        ("depth", "fit_depth"), *titled, ("batch", "fit_depth_batch"), ("masks", "fit_masks"),
    ):  # fmt: skip
        recs = [r for r in records if r["fitter"] == fitter]
        if recs:
            lines += report(recs, title)
    text = "\n".join(lines)
    print(text)
    if args.results:
        bench_init.replace_section(args.results, "bench_coverage", text)


if __name__ == "__main__":
    main()
