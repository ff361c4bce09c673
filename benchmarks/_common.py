"""Shared pieces of the benchmark scripts: the scene, timing, and the machine description."""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time

import jax
import numpy as np

# The scene: a pinhole camera at the origin of the world frame (R = I, t = 0, so camera and
# world frames coincide), f = 500 px, and a cone about 1 m in front of it whose axis is tilted
# up (image y is down) and away from the camera, so that both the lateral surface and the
# base cap are seen.
FOCAL = 500.0
BASE = (0.0, 0.12, 1.0)
AXIS = (0.2, -0.9, 0.4)
HEIGHT = 0.4
RADIUS = 0.15


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def pixel_directions(width, height, focal, dtype):
    """Camera-frame directions (x, y, 1) of every pixel centre, `(height * width, 3)`, rows
    first; built in float64 and rounded once to `dtype` (the same rays in both dtypes, up to
    that rounding)."""
    cx, cy = (width - 1) / 2, (height - 1) / 2
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d = np.stack([(u - cx) / focal, (v - cy) / focal, np.ones_like(u)], axis=-1)
    return d.reshape(-1, 3).astype(dtype)


def timed_compile(fn, *args):
    """`jax.jit(fn)` lowered and compiled for `args`: (compiled, seconds)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def run_times(fn, *args, repeats, warmup=2):
    """Wall-clock seconds of `fn(*args)` (JAX outputs waited for), after `warmup` calls."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def summary(times, n):
    """(median seconds, rays/s at the median, rays/s at the best run)."""
    med = statistics.median(times)
    return med, n / med, n / min(times)


def machine_lines():
    """Markdown lines naming the CPU, cores, load and versions."""
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        load = "n/a"
    import jaxlib

    lines = [
        f"- CPU: {model}, {os.cpu_count()} logical cores visible; "
        f"load average before the run {load}",
        f"- Python {platform.python_version()}, jax {jax.__version__}, "
        f"jaxlib {jaxlib.__version__}, numpy {np.__version__}, "
        f"backend {jax.default_backend()} ({jax.devices()[0].device_kind})",
        f"- XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        f"- command: `{' '.join([os.path.basename(sys.executable)] + sys.argv)}`",
        f"- date: {time.strftime('%Y-%m-%d %H:%M %Z')}",
    ]
    return lines


def table(header, rows):
    """A markdown table from a header tuple and rows of already formatted strings."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def fmt_rate(x):
    return f"{x / 1e6:.1f} M" if x >= 1e5 else f"{x / 1e3:.1f} k"
