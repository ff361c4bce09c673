"""Regenerate the measured sections of `benchmarks/RESULTS.md` with one command.

    python benchmarks/run_all.py            # everything (hours on 2 cores: the 200-scene runs)
    python benchmarks/run_all.py --quick    # fewer repeats and draws, no 200-scene runs
                                            # or bench_unseen (~20 min)
    python benchmarks/run_all.py --only fit masks_table   # some steps

Each step runs one benchmark script in a child process (so that compiled programs and their
memory do not pile up in one process) and puts what it measured between `<!-- name -->` and
`<!-- /name -->` markers in RESULTS.md, replacing that section's previous figures and keeping
the hand-written text around them. Every section states its own command, machine, load
average and versions. Steps:

- `intersect`: `bench_intersect.py` (the primitive against the vectorised numpy textbook path;
  float32 accuracy, far cameras);
- `render`: `bench_render.py` (render_depth / render_mask / render_soft_mask rays per second
  at 320x240 to 1280x960, float32 and float64, beside numpy and Open3D when it imports);
- `residual`: `bench_residual.py` (the fit's residual evaluation and Jacobian against the same
  residuals in numpy + OpenCV);
- `fit`: `bench_fit.py` (fit time, compile time and error against the Cramer-Rao bound for
  float32 vs float64, 320x240 / 640x480 / 1280x960, LM / Gauss-Newton / Dogleg, tolerances,
  a scipy point-fit baseline, peak memory) and the Pareto plot `benchmarks/pareto.png`;
- `track`: `bench_track.py` (fit_depth on a moving cone, each frame from the previous fit,
  beside the same frames from no guess; about 10 minutes);
- `starts`: `bench_starts.py` (fit_depth from no guess with its early start and with every
  starting cone ranked first, alternated; about 5 minutes);
- `batch`: `bench_batch.py` (fit_depth_batch images per second for batch 1, 8, 64, one and two
  host devices, peak memory of a batch of 64);
- `cli_batch`: `bench_cli_batch.py` (`conefit fit` over 16 images, in batches and one by one,
  with an empty and a filled compilation cache; about 3 minutes);
- `masks_table`, `masks_scenes`: `bench_masks.py` (time and error against views and
  resolution; convergence over 200 random scenes);
- `init`: `bench_init.py` (fit_depth from no guess over 200 random scenes);
- `unseen`: `bench_unseen.py` (fit_depth from no guess through other cameras, and on
  sensor-like depth; about 20 minutes);
- `mesh`: `bench_mesh.py` (fit_depth on the cone drawn as a triangle mesh, by Open3D when it
  imports, else by numpy ray-triangle tests; about 2 minutes).

A step that fails is reported and the others still run; the exit code is then 1.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "RESULTS.md")
# bench_init's children share their compilations through JAX's persistent cache (each of its
# 200 scenes is one of ~46 padded problem sizes).
CACHE = os.path.join(tempfile.gettempdir(), "conefit-bench-init-cache")

sys.path.insert(0, HERE)


def steps(quick: bool):
    """(name, argv after the script, how its output reaches RESULTS.md)."""
    r = RESULTS
    return [
        ("intersect", ["bench_intersect.py", "--repeats", "5" if quick else "30"], "stdout"),
        ("render", ["bench_render.py", "--repeats", "5" if quick else "20"], "stdout"),
        (
            "residual",
            ["bench_residual.py", "--repeats", "10" if quick else "30", "--results", r],
            "file",
        ),
        (
            "fit",
            [
                "bench_fit.py",
                "--draws",
                "5" if quick else "20",
                "--draws-large",
                "2" if quick else "6",
                "--results",
                r,
            ],
            "file",
        ),
        (
            "track",
            ["bench_track.py", "--frames", "4" if quick else "16", "--results", r],
            "file",
        ),
        (
            "starts",
            ["bench_starts.py", "--draws", "3" if quick else "10", "--results", r],
            "file",
        ),
        (
            "batch",
            ["bench_batch.py", "--results", r]
            + (["--repeats", "1", "--sizes", "1", "8", "64"] if quick else []),
            "file",
        ),
        ("cli_batch", ["bench_cli_batch.py", "--results", r], "file"),
        (
            "masks_table",
            ["bench_masks.py", "--table", "--repeats", "1" if quick else "3", "--out", r],
            "file",
        ),
        ("masks_scenes", ["bench_masks.py", "--scenes", "200", "--out", r], "file"),
        ("init", ["bench_init.py", "--n", "200", "--results", r, "--cache", CACHE], "file"),
        ("unseen", ["bench_unseen.py", "--results", r], "file"),
        ("mesh", ["bench_mesh.py", "--results", r], "file"),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--quick", action="store_true", help="fewer repeats and draws; skip the 200-scene runs"
    )
    ap.add_argument("--only", nargs="+", metavar="STEP", help="run only these steps")
    args = ap.parse_args(argv)
    from bench_init import replace_section

    plan = steps(args.quick)
    names = [n for n, _, _ in plan]
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            ap.error(f"unknown step(s) {unknown}; the steps are {names}")
        plan = [s for s in plan if s[0] in args.only]
    elif args.quick:
        plan = [s for s in plan if s[0] not in ("masks_scenes", "init", "unseen")]
    failed = []
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    for name, cmd, sink in plan:
        t0 = time.perf_counter()
        print(f"== {name}: python benchmarks/{' '.join(cmd)}", flush=True)
        proc = subprocess.run(
            [sys.executable, os.path.join(HERE, cmd[0])] + cmd[1:],
            env=env,
            cwd=os.path.dirname(HERE),
            stdout=subprocess.PIPE,
            text=True,
        )
        dt = time.perf_counter() - t0
        if proc.returncode != 0:
            failed.append(name)
            print(proc.stdout[-2000:])
            print(f"== {name}: FAILED (exit {proc.returncode}) after {dt:.0f} s", flush=True)
            continue
        if sink == "stdout":
            replace_section(
                RESULTS,
                f"run_all_{name}",
                f"### `{name}`: `python benchmarks/{' '.join(cmd)}`\n\n{proc.stdout.strip()}",
            )
        print(f"== {name}: done in {dt:.0f} s", flush=True)
    if failed:
        print(f"failed steps: {failed}")
        return 1
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
