"""Settings for every test process.

x64 is on in every test process so that float64 references and finite differences are
possible; every float32 test passes explicit float32 arrays, which is exactly the
"float32 under jax_enable_x64" case that users hit. The x64-off default is covered by a
subprocess test in tests/test_dtypes.py.

A test process fits images of many padded sizes, as a long-running user's process does, so it
lets the fitters clear JAX's caches before the memory maps run out
(`conefit.clear_when_maps_run_out`; tests/test_jit_cache.py tests both settings).
"""

import jax

jax.config.update("jax_enable_x64", True)

import conefit  # noqa: E402  (after x64 is on)

conefit.clear_when_maps_run_out()
