"""`conefit._jit_cache`: a long-running process clears JAX's compiled programs before their
memory mappings reach the kernel's vm.max_map_count (a process fitting images of a dozen
padded sizes died in LLVM with "Cannot allocate memory": ~5000 mappings a size, 65530 allowed).
The counts are stubbed here; the unmapping itself was measured (5231 -> 89 mappings after
`jax.clear_caches()`, see the module docstring)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conefit import _jit_cache


@pytest.fixture
def counts(monkeypatch):
    state = {"limit": 1000, "count": 100}
    monkeypatch.setattr(_jit_cache, "_max_map_count", lambda: state["limit"])
    monkeypatch.setattr(_jit_cache, "_map_count", lambda: state["count"])
    monkeypatch.setattr(_jit_cache, "_seen", set())
    return state


def test_clears_caches_near_the_limit(counts):
    f = jax.jit(lambda x: x + 1)
    f(jnp.ones(3))
    assert f._cache_size() == 1
    assert not _jit_cache.before_compiling(np.ones(5))  # 100 of 1000: nothing to do
    assert f._cache_size() == 1
    counts["count"] = 700  # above 0.6 of the limit
    assert _jit_cache.before_compiling(np.ones(6))  # a new size: counted, cleared
    assert f._cache_size() == 0
    assert float(f(jnp.ones(3))[0]) == 2.0  # compiles again and still works


def test_counts_only_for_new_sizes(counts, monkeypatch):
    reads = []
    monkeypatch.setattr(_jit_cache, "_map_count", lambda: reads.append(1) or counts["count"])
    for _ in range(3):
        _jit_cache.before_compiling({"a": np.ones((4, 2), np.float32)})
    assert len(reads) == 1
    _jit_cache.before_compiling(
        {"a": np.ones((4, 2), np.float64)}
    )  # another dtype is another program
    assert len(reads) == 2


def test_no_proc_filesystem(monkeypatch):
    """Where /proc is missing (macOS, Windows) nothing is counted and nothing cleared."""
    monkeypatch.setattr(_jit_cache, "_max_map_count", lambda: None)
    monkeypatch.setattr(_jit_cache, "_seen", set())
    assert not _jit_cache.before_compiling(np.ones(7))


def test_real_counts_readable():
    """On Linux the two counts are read from /proc; elsewhere both are None."""
    limit, count = _jit_cache._max_map_count(), _jit_cache._map_count()
    if limit is not None:
        assert count is not None and 0 < count < limit
