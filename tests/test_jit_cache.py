"""`conefit._jit_cache`: a long-running process may clear JAX's compiled programs before their
memory mappings reach the kernel's vm.max_map_count, only where its user opted in; by default
the library never clears and warns once near the limit. The counts are stubbed here."""

from __future__ import annotations

import warnings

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
    monkeypatch.setattr(_jit_cache, "_enabled", False)
    monkeypatch.setattr(_jit_cache, "_warned", False)
    return state


@pytest.fixture
def opted_in(counts):
    _jit_cache.clear_when_maps_run_out()
    return counts


def _compiled_once():
    f = jax.jit(lambda x: x + 1)
    f(jnp.ones(3))
    assert f._cache_size() == 1
    return f


def test_default_never_clears_and_warns_once(counts):
    """Without the opt-in the caller's compiled programs survive a count above the threshold;
    one warning names the opt-in, and later sizes are neither counted nor warned about."""
    f = _compiled_once()
    counts["count"] = 700  # above 0.6 of the limit
    with pytest.warns(RuntimeWarning, match="clear_when_maps_run_out"):
        assert not _jit_cache.before_compiling(np.ones(6))
    assert f._cache_size() == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not _jit_cache.before_compiling(np.ones(7))
    assert f._cache_size() == 1


def test_opted_in_clears_caches_near_the_limit(opted_in):
    f = _compiled_once()
    assert not _jit_cache.before_compiling(np.ones(5))  # 100 of 1000: nothing to do
    assert f._cache_size() == 1
    opted_in["count"] = 700  # above 0.6 of the limit
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _jit_cache.before_compiling(np.ones(6))  # a new size: counted, cleared
    assert f._cache_size() == 0
    assert float(f(jnp.ones(3))[0]) == 2.0  # compiles again and still works


def test_opting_out_again_never_clears(opted_in):
    _jit_cache.clear_when_maps_run_out(False)
    f = _compiled_once()
    opted_in["count"] = 700
    with pytest.warns(RuntimeWarning):
        assert not _jit_cache.before_compiling(np.ones(6))
    assert f._cache_size() == 1


def test_counts_only_for_new_sizes(opted_in, monkeypatch):
    reads = []
    monkeypatch.setattr(_jit_cache, "_map_count", lambda: reads.append(1) or opted_in["count"])
    for _ in range(3):
        _jit_cache.before_compiling({"a": np.ones((4, 2), np.float32)})
    assert len(reads) == 1
    # Another dtype is another program.
    _jit_cache.before_compiling({"a": np.ones((4, 2), np.float64)})
    assert len(reads) == 2


def test_no_proc_filesystem(opted_in, monkeypatch):
    """Where /proc is missing (macOS, Windows) nothing is counted and nothing cleared."""
    monkeypatch.setattr(_jit_cache, "_max_map_count", lambda: None)
    assert not _jit_cache.before_compiling(np.ones(7))


def test_real_counts_readable():
    """On Linux the two counts are read from /proc; elsewhere both are None."""
    limit, count = _jit_cache._max_map_count(), _jit_cache._map_count()
    if limit is not None:
        assert count is not None and 0 < count < limit
