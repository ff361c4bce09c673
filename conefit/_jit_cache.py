"""Keeping a long-running process's compiled programs within the kernel's memory-map limit.

Every padded problem size a fitter meets compiles its programs once, and XLA's CPU backend
maps each compiled kernel's code, constants and data separately: about 5000 memory mappings for
one `fit_depth` problem size (~1700 kernels; measured with /proc/self/maps). Linux refuses a
process more than vm.max_map_count mappings (65530 by default), so a process that fitted images
of a dozen different sizes died inside LLVM ("Cannot allocate memory"; `benchmarks/bench_init.py`
lost scenes that way, and so would `conefit fit` on many images of objects of many sizes).
`jax.clear_caches()` unmaps them (measured: 5231 -> 89). The fitters call `before_compiling`
with their padded inputs; on a size not seen since the last clearing it counts the process's
mappings and, above `_FRACTION` of the limit, clears JAX's caches first. The price is that
programs compiled earlier (the caller's own jitted functions too) compile again when next used,
or load from the persistent compilation cache where that is on (the CLI turns it on).
"""

from __future__ import annotations

import jax
import numpy as np

# Clear above this share of vm.max_map_count: 0.6 of 65530 leaves room for about five more
# problem sizes before the next check.
_FRACTION = 0.6

_seen: set = set()


def _max_map_count() -> int | None:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


def _map_count() -> int | None:
    try:
        with open("/proc/self/maps", "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return None


def before_compiling(*trees) -> bool:
    """Call before running compiled programs on these inputs (pytrees of arrays, padded to
    the sizes the programs are compiled for). Returns whether JAX's caches were cleared.

    Reading /proc/self/maps costs a few ms per 10^4 mappings, so it is read only for inputs of
    shapes and dtypes not seen since the last clearing, where a compilation is likely anyway.
    """
    key = tuple(
        (np.shape(x), str(getattr(x, "dtype", type(x).__name__))) for x in jax.tree.leaves(trees)
    )
    if key in _seen:
        return False
    _seen.add(key)
    limit, count = _max_map_count(), _map_count()
    if limit is None or count is None or count <= _FRACTION * limit:
        return False
    jax.clear_caches()
    _seen.clear()
    _seen.add(key)
    return True
