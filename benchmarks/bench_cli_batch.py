"""`conefit fit` over many depth images: one by one against batches, end to end.

    python benchmarks/bench_cli_batch.py [--images 16] [--results benchmarks/RESULTS.md]

The images are `bench_batch.py`'s (640x480 float32, each cone moved slightly), written as
`.npy` files with a JSON camera into a temporary directory. Each run is a new `conefit fit
'DIR/*.npy' --camera cam.json --json-dir OUT --quiet` process, with `--batch-size 8` and with
`--batch-size 1`, each first with an empty compilation cache (its own `XDG_CACHE_HOME`: "cold")
and then again with the cache that run filled ("warm"): the wall time a user waits, import,
compile or cache load, and the fits together. This is the measurement behind `conefit fit`'s
default batch size (`conefit._cli_many.batch_size_for`); `bench_batch.py` gives the fits' own
throughput once compiled.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bench_batch import images  # noqa: E402
from bench_init import machine_lines, replace_section, table  # noqa: E402


def conefit_fit(directory, batch_size, cache, out):
    """Seconds of one `conefit fit` process over the directory's images, and its exit code."""
    env = dict(os.environ, XDG_CACHE_HOME=cache)
    argv = [
        sys.executable, "-m", "conefit", "fit", os.path.join(directory, "*.npy"),
        "--camera", os.path.join(directory, "cam.json"), "--json-dir", out,
        "--batch-size", str(batch_size), "--quiet",
    ]  # fmt: skip
    t0 = time.perf_counter()
    done = subprocess.run(argv, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, done.returncode


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--results", default=None, help="markdown file to write the section into")
    args = ap.parse_args(argv)
    argv_s = [os.path.relpath(sys.argv[0])] + sys.argv[1:]
    lines = machine_lines(argv_s)

    work = tempfile.mkdtemp(prefix="bench_cli_batch_")
    try:
        cam, depths, _ = images(args.images, args.seed)
        for k, depth in enumerate(depths):
            np.save(os.path.join(work, f"img{k:03d}.npy"), depth)
        with open(os.path.join(work, "cam.json"), "w") as f:
            json.dump(
                {
                    "fx": float(cam.fx), "fy": float(cam.fy), "cx": float(cam.cx),
                    "cy": float(cam.cy), "width": int(cam.width), "height": int(cam.height),
                },
                f,
            )  # fmt: skip
        rows = []
        for batch_size in (8, 1):
            cache = os.path.join(work, f"cache-{batch_size}")
            os.mkdir(cache)
            for run in ("cold", "warm"):
                out = os.path.join(work, f"out-{batch_size}-{run}")
                seconds, code = conefit_fit(work, batch_size, cache, out)
                written = len(os.listdir(out)) if os.path.isdir(out) else 0
                rows.append([batch_size, run, f"{seconds:.1f}", f"{seconds / args.images:.2f}",
                             code, f"{written}/{args.images}"])  # fmt: skip
                print(f"  --batch-size {batch_size}, {run} cache: {seconds:.1f} s, exit {code}")
    finally:
        shutil.rmtree(work, ignore_errors=True)

    text = "\n".join(
        ["## `conefit fit` over many images: batches against one by one "
         "(`benchmarks/bench_cli_batch.py`)", ""]
        + lines
        + ["", f"{args.images} 640x480 float32 depth images (`bench_batch.py`'s), one `conefit "
           "fit` process per row; \"cold\": an empty compilation cache, \"warm\": the cache the "
           "cold run filled.", ""]
        + [table(["--batch-size", "cache", "wall s", "s per image", "exit code", "JSONs"], rows)]
    )  # fmt: skip
    print(text)
    if args.results:
        replace_section(args.results, "bench_cli_batch", text)


if __name__ == "__main__":
    main()
