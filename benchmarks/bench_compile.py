"""Compile time and fit time of `conefit.fit_depth`, for comparing two commits on one machine.

bench_fit.py's scene (640x480, f = 500, cap hidden, 1 mm noise; draws seeded as there), one
fresh process: the first fit's wall time, the XLA backend compile time it contains (summed
per jitted function, from JAX's monitoring events), then the median and least wall time of
`--draws` more fits from no guess, with their solver steps; float32 and float64 depth, x64 on.
No persistent compilation cache unless `--cache DIR` (then a second run shows what a process
that finds its programs there spends: tracing, lowering and loading).

Run: `python benchmarks/bench_compile.py [--checkout PATH] [--draws 5]`. For a before/after
on a loaded machine, run two checkouts (`git worktree add /tmp/base REV`) alternately, twice,
each as `PYTHONPATH=PATH python PATH/benchmarks/bench_compile.py --checkout PATH`.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import collections  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from jax._src import monitoring  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--checkout", default=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    )
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument(
        "--cache",
        default=None,
        help="JAX's persistent compilation cache directory (run twice: the second process "
        "loads what the first compiled)",
    )
    args = ap.parse_args(argv)
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    sys.path.insert(0, os.path.join(args.checkout, "benchmarks"))
    import bench_fit as bf

    import conefit

    compiles = collections.defaultdict(float)
    stages = collections.defaultdict(float)  # tracing, lowering, compiling or loading

    def listener(name, duration, **kwargs):
        if name.endswith("backend_compile_duration"):
            compiles[kwargs.get("fun_name", "?")] += duration
        stages[name.rsplit("/", 1)[-1]] += duration

    monitoring.register_event_duration_secs_listener(listener)
    cone, cam = bf.truth("hidden"), bf.camera("640x480")
    depths = bf.noisy_depths(cone, cam, args.draws + 1, 0)[1]
    print(
        f"conefit from {os.path.dirname(conefit.__file__)}; load average {os.getloadavg()[0]:.2f}"
    )
    for dtype in (np.float32, np.float64):
        compiles.clear()
        stages.clear()
        t0 = time.perf_counter()
        conefit.fit_depth(depths[0].astype(dtype), cam)
        first = time.perf_counter() - t0
        top = sorted(compiles.items(), key=lambda kv: -kv[1])[:4]
        times, steps = [], []
        for d in depths[1:]:
            t0 = time.perf_counter()
            fit = conefit.fit_depth(d.astype(dtype), cam)
            times.append(time.perf_counter() - t0)
            steps.append(int(fit.steps))
        print(
            f"{dtype.__name__}: first fit {first:.1f} s, "
            f"XLA compile {sum(compiles.values()):.1f} s "
            f"({', '.join(f'{k} {v:.1f}' for k, v in top)}); "
            f"fit median {1e3 * statistics.median(times):.0f} ms, "
            f"min {1e3 * min(times):.0f} ms, steps {steps}",
            flush=True,
        )
        print(
            "  first fit's stages: "
            + ", ".join(f"{k} {v:.2f} s" for k, v in sorted(stages.items(), key=lambda kv: -kv[1])),
            flush=True,
        )


if __name__ == "__main__":
    main()
