"""Throughput of `conefit.fit_depth_batch` against a loop of `conefit.fit_depth`.

The images: the 640x480 (f = 500) camera of `benchmarks/bench_fit.py` and its cone with the cap
hidden, each image's cone moved a little (base by N(0, 1 cm) per coordinate, axis by N(0, 3
degrees) about two tangent directions; image k seeded `default_rng([seed, k])`), rendered in
float64, 1 mm Gaussian noise added on the cone's pixels, handed over as float32. The fitter
then works in float32 (x64 on, the solver's 7 parameters in float64, as in bench_fit).

Measured in one run, after warm-up (every compilation done first: the loop fits every image
once before it is timed; each batch size is fitted once before it is timed):

- loop: `fit_depth(depths[k], camera)` over the first `--loop` images, one after another;
- batch B for each `--sizes` entry: `fit_depth_batch(depths[:B], camera)`, on the devices
  JAX sees (one CPU device unless XLA_FLAGS says otherwise);
- the same with `--devices N` host devices (a child process run with
  `XLA_FLAGS=--xla_force_host_platform_device_count=N`), for the batch sizes of `--sizes-devices`;
- peak memory of a child process fitting one batch of `--memory-batch` images: its VmHWM (its
  own peak resident set; `ru_maxrss` of a child carries the parent's high-water mark across
  fork + exec, so it is printed beside it only for reference). The parent and its children
  share a persistent compilation cache in a fresh temporary directory (the parent's first
  calls compile; the memory child loads the programs the parent compiled, so its peak is
  that of the fit, without the compiler's).

Images per second are given for wall time and for CPU time (user + system of this process):
the machine is shared, and under load wall time measures the other jobs as much as this one.

Run: `python benchmarks/bench_batch.py [--sizes 1 8 64] [--loop 8] [--repeats 2]
[--devices 2] [--sizes-devices 8] [--memory-batch 64] [--results benchmarks/RESULTS.md]`.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import os  # noqa: E402
import tempfile  # noqa: E402

if "CONEFIT_BENCH_CACHE" not in os.environ:
    os.environ["CONEFIT_BENCH_CACHE"] = tempfile.mkdtemp(prefix="bench_batch_cache_")
jax.config.update("jax_compilation_cache_dir", os.environ["CONEFIT_BENCH_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import conefit  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_fit import AXES, BASE, HEIGHT, NOISE, RADIUS, camera, unit  # noqa: E402
from bench_init import machine_lines, replace_section, table  # noqa: E402

RES = "640x480"


def images(count, seed):
    """`count` float32 depth images of slightly different cones, and the cones."""
    cam = camera(RES)
    render = jax.jit(conefit.render_depth)
    u0 = unit(AXES["hidden"])
    e1 = unit(np.cross(u0, [1.0, 0, 0]))
    e2 = np.cross(u0, e1)
    depths, cones = [], []
    for k in range(count):
        rng = np.random.default_rng([seed, k])
        du = np.radians(3.0) * rng.normal(size=2)
        cone = conefit.Cone(
            jnp.asarray(BASE + rng.normal(0, 0.01, 3)),
            jnp.asarray(unit(u0 + du[0] * e1 + du[1] * e2)),
            jnp.asarray(HEIGHT),
            jnp.asarray(RADIUS),
        )
        clean = np.asarray(render(cone, cam))
        noisy = np.where(clean > 0, clean + rng.normal(0, NOISE, clean.shape), 0.0)
        depths.append(noisy.astype(np.float32))
        cones.append(cone)
    return cam, np.stack(depths), cones


def clock():
    t = os.times()
    return time.perf_counter(), t.user + t.system


def timed(fn, repeats):
    """(wall seconds, cpu seconds) of each of `repeats` calls of `fn`, JAX outputs waited for."""
    out = []
    for _ in range(repeats):
        w0, c0 = clock()
        jax.block_until_ready(fn())
        w1, c1 = clock()
        out.append((w1 - w0, c1 - c0))
    return out


def apex_errors(fit_cones, cones):
    return [
        float(np.linalg.norm(np.asarray(f.apex) - np.asarray(c.apex)))
        for f, c in zip(fit_cones, cones)
    ]


def run_batches(sizes, loop, repeats, seed, with_loop=True):
    cam, depths, cones = images(max(list(sizes) + [loop]), seed)
    rows = {}
    if with_loop and loop:
        fits = [conefit.fit_depth(d, cam) for d in depths[:loop]]  # warm-up: compiles every bucket
        t0 = time.perf_counter()
        runs = timed(lambda: [conefit.fit_depth(d, cam).cone for d in depths[:loop]], repeats)
        med_w = statistics.median(r[0] for r in runs)
        med_c = statistics.median(r[1] for r in runs)
        rows["loop"] = dict(
            images=loop,
            wall=med_w,
            cpu=med_c,
            converged=sum(bool(f.converged) for f in fits),
            apex=max(apex_errors([f.cone for f in fits], cones)),
            steps=[int(f.steps) for f in fits],
        )
        print(f"  loop of {loop}: {med_w:.2f} s wall, {med_c:.2f} s cpu", flush=True)
        del t0
    for b in sizes:
        w0, c0 = clock()
        fit = conefit.fit_depth_batch(depths[:b], cam)  # compile + run
        jax.block_until_ready(fit.cone)
        w1, c1 = clock()
        runs = timed(lambda b=b: conefit.fit_depth_batch(depths[:b], cam).cone, repeats)
        med_w = statistics.median(r[0] for r in runs)
        med_c = statistics.median(r[1] for r in runs)
        fit_cones = [
            conefit.Cone(fit.cone.base[k], fit.cone.axis[k], fit.cone.height[k], fit.cone.radius[k])
            for k in range(b)
        ]
        rows[f"batch {b}"] = dict(
            images=b,
            wall=med_w,
            cpu=med_c,
            first=w1 - w0,
            converged=int(np.sum(np.asarray(fit.converged))),
            apex=max(apex_errors(fit_cones, cones[:b])),
            steps=np.asarray(fit.steps).tolist(),
            devices=len(jax.devices()),
        )
        print(
            f"  batch {b}: first call {w1 - w0:.1f} s, then {med_w:.2f} s wall, {med_c:.2f} s cpu",
            flush=True,
        )
    return rows


def probe_memory(b, seed):
    cam, depths, _ = images(b, seed)
    fit = conefit.fit_depth_batch(depths, cam)
    jax.block_until_ready(fit.cone)
    with open("/proc/self/status") as f:
        hwm = next(int(l.split()[1]) for l in f if l.startswith("VmHWM"))
    print("MAXRSS_KB", hwm, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def child(args, env=None):
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__), *args],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    return out.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument(
        "--loop", type=int, default=8, help="images fitted one by one with fit_depth (the baseline)"
    )
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--devices",
        type=int,
        default=2,
        help="host devices of the multi-device child run (0: none)",
    )
    ap.add_argument("--sizes-devices", type=int, nargs="*", default=[8])
    ap.add_argument(
        "--memory-batch", type=int, default=64, help="batch size of the peak-memory child (0: none)"
    )
    ap.add_argument("--results", default=os.path.join(HERE, "RESULTS.md"))
    ap.add_argument("--child-json", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--probe-memory", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe_memory:
        return probe_memory(args.probe_memory, args.seed)
    if args.child_json:
        print(
            "JSON", json.dumps(run_batches(args.sizes, 0, args.repeats, args.seed, with_loop=False))
        )
        return None

    header = machine_lines(sys.argv)
    print("\n".join(header), flush=True)
    rows = run_batches(args.sizes, args.loop, args.repeats, args.seed)
    if args.devices > 1 and args.sizes_devices:
        env = dict(
            os.environ,
            XLA_FLAGS=(
                os.environ.get("XLA_FLAGS", "")
                + f" --xla_force_host_platform_device_count={args.devices}"
            ).strip(),
        )
        out = child(
            [
                "--child-json",
                "--sizes",
                *map(str, args.sizes_devices),
                "--repeats",
                str(args.repeats),
                "--seed",
                str(args.seed),
            ],
            env,
        )
        for name, row in json.loads(out.splitlines()[-1][5:]).items():
            rows[f"{name}, {args.devices} host devices"] = row
            print(f"  {name} on {args.devices} host devices: {row['wall']:.2f} s wall", flush=True)
    memory = None
    if args.memory_batch:
        line = [
            l
            for l in child(
                ["--probe-memory", str(args.memory_batch), "--seed", str(args.seed)]
            ).splitlines()
            if l.startswith("MAXRSS_KB")
        ][-1]
        memory = [int(x) / 1024 for x in line.split()[1:]]
        print(f"  peak memory, batch of {args.memory_batch}: {memory[0]:.0f} MiB", flush=True)

    loop = rows.get("loop")
    body = []
    for name, r in rows.items():
        speed = (
            f"{loop['wall'] / loop['images'] / (r['wall'] / r['images']):.2f}x" if loop else "n/a"
        )
        speed_c = (
            f"{loop['cpu'] / loop['images'] / (r['cpu'] / r['images']):.2f}x" if loop else "n/a"
        )
        body.append(
            (
                name,
                r["images"],
                f"{r['wall']:.2f}",
                f"{r['images'] / r['wall']:.2f}",
                speed,
                f"{r['cpu']:.2f}",
                f"{r['images'] / r['cpu']:.2f}",
                speed_c,
                f"{r['first']:.0f}" if "first" in r else "-",
                f"{r['converged']}/{r['images']}",
                f"{1e3 * r['apex']:.2f}",
                f"{min(r['steps'])}-{max(r['steps'])}",
            )
        )
    text = "\n".join(
        [
            "## `fit_depth_batch` against a loop of `fit_depth` (`benchmarks/bench_batch.py`)",
            "",
            *header,
            "",
            f"{RES} float32 depth, 1 mm noise, each image's cone moved slightly "
            "(see the script's docstring); "
            f'median of {args.repeats} timed runs after warm-up. "vs loop": '
            "seconds per image of the loop over "
            'those of the row (above 1: faster than the loop). "first call": '
            "the batch's first call, "
            "compilation included.",
            "",
            table(
                (
                    "run",
                    "images",
                    "wall s",
                    "images/s",
                    "vs loop (wall)",
                    "cpu s",
                    "images/cpu-s",
                    "vs loop (cpu)",
                    "first call s",
                    "converged",
                    "max apex error mm",
                    "steps",
                ),
                body,
            ),
            "",
            (
                f"Peak memory of a process fitting one batch of {args.memory_batch} {RES} "
                "float32 images (its "
                "programs loaded from the compilation cache the run above filled, "
                "so the compiler's own peak "
                f"is not in it): {memory[0]:.0f} MiB (VmHWM; ru_maxrss {memory[1]:.0f} MiB, "
                "which Linux "
                "carries over from the parent)."
                if memory
                else ""
            ),
        ]
    )
    if not os.path.exists(args.results):
        with open(args.results, "w") as f:
            f.write("# Batch-fitting benchmarks\n")
    replace_section(args.results, "bench_batch", text)
    print(f"wrote {args.results}")
    return None


if __name__ == "__main__":
    main()
