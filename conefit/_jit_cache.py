"""Keeping a long-running process's compiled programs within the kernel's memory-map limit.

Every padded problem size a fitter meets compiles its programs once, and XLA's CPU backend
maps each compiled kernel's code, constants and data separately: thousands of memory mappings
for one `fit_depth` problem size. Linux refuses a process more than vm.max_map_count mappings
(65530 by default), so a process that fits images of a dozen different sizes fails inside LLVM
("Cannot allocate memory"). `jax.clear_caches()` unmaps them, but it also drops every program
the caller compiled, so the library clears only where its user opted in
(`clear_when_maps_run_out`; the `conefit` command does). Otherwise it warns once, near the
limit. The fitters call `before_compiling` with their padded inputs.
"""

from __future__ import annotations

import warnings

import jax
import numpy as np

# Act above this share of vm.max_map_count: 0.6 of 65530 leaves room for several more problem
# sizes before the next check.
_FRACTION = 0.6

_seen: set = set()
_enabled = False
_warned = False


def clear_when_maps_run_out(enabled: bool = True) -> None:
    """Let conefit's fitters clear JAX's caches when this process runs short of memory maps.

    XLA's CPU backend maps every compiled kernel separately, and each padded problem size a
    fitter meets compiles programs of its own; Linux allows a process `vm.max_map_count`
    mappings (65530 by default), and a process that fits images of many sizes then fails
    inside LLVM with "Cannot allocate memory". Enabled, a fitter meeting a new problem size
    first counts the process's mappings and, above 0.6 of the limit, calls
    `jax.clear_caches()`: every compiled program, the caller's own too, then compiles again
    when next used (or loads from JAX's persistent compilation cache where that is on).
    Off by default (a fitter then only warns, once, near the limit); the `conefit` command
    turns it on. Where /proc is missing (macOS, Windows) nothing is counted or cleared.

    **Arguments:**

    - `enabled`: True to clear JAX's caches when the mappings run short, False never to.
    """
    global _enabled
    _enabled = bool(enabled)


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
    the sizes the programs are compiled for). Returns whether JAX's caches were cleared: only
    where `clear_when_maps_run_out` enabled it and the process is near its mapping limit.

    Reading /proc/self/maps costs a few ms per 10^4 mappings, so it is read only for inputs of
    shapes and dtypes not seen since the last clearing, where a compilation is likely anyway.
    """
    global _warned
    key = tuple(
        (np.shape(x), str(getattr(x, "dtype", type(x).__name__))) for x in jax.tree.leaves(trees)
    )
    if key in _seen or (_warned and not _enabled):
        return False
    _seen.add(key)
    limit, count = _max_map_count(), _map_count()
    if limit is None or count is None or count <= _FRACTION * limit:
        return False
    if not _enabled:
        _warned = True
        warnings.warn(
            f"this process holds {count} of the {limit} memory mappings Linux allows it "
            "(vm.max_map_count), most of them JAX's compiled programs; compiling more may fail "
            "with 'Cannot allocate memory'. conefit.clear_when_maps_run_out() lets conefit's "
            "fitters clear JAX's caches when this happens.",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    jax.clear_caches()
    _seen.clear()
    _seen.add(key)
    return True
