"""The default configuration, x64 off, in a fresh interpreter (the other tests run with x64
on, see conftest.py): Python floats become float32 everywhere and nothing promotes."""

import os
import subprocess
import sys
import textwrap


def test_x64_off_defaults_to_float32():
    code = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        assert not jax.config.jax_enable_x64
        import conefit
        cone = conefit.Cone([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.4, 0.15)
        assert cone.dtype == jnp.float32, cone.dtype
        hit = conefit.intersect(cone, jnp.array([0.5, 0.0, 0.1]), jnp.array([-1.0, 0.0, 0.0]))
        assert hit.t.dtype == jnp.float32 and abs(float(hit.t) - (0.5 - 0.15 * 0.75)) < 1e-6
        o, d = jnp.array([0.5, 0, 0.1]), jnp.array([-1.0, 0, 0])
        g = jax.grad(lambda c: conefit.intersect(c, o, d).t)(cone)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g))
        cam = conefit.Camera.look_at(eye=[0.6, -0.6, 0.5], target=[0, 0, 0.1], up=[0, 0, 1],
                                     fx=40.0, fy=40.0, cx=23.5, cy=17.5, width=48, height=36)
        depth = conefit.render_depth(cone, cam)
        assert depth.dtype == jnp.float32 and depth.shape == (36, 48) and float(depth.max()) > 0
        print("ok")
        """
    )
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
