"""Test-session settings.

x64 is on for the whole session so that float64 references and finite differences are
possible; every float32 test passes explicit float32 arrays, which is exactly the
"float32 under jax_enable_x64" case that users hit. The x64-off default is covered by a
subprocess test in tests/test_dtypes.py.
"""

import jax

jax.config.update("jax_enable_x64", True)
