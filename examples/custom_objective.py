"""The ray-cone primitive inside your own JAX objective.

`conefit.intersect` is an ordinary differentiable JAX function: this script casts a small
grid of rays from a pinhole camera, writes its own residual (the ray parameter where both the
data and the model hit), weights it with its own robust loss (Huber, by iteratively
reweighted Gauss-Newton steps built from `jax.jacfwd`), and recovers a cone's radius and base
offset, with `jax.grad` of the robust loss printed as it goes. No conefit fitter is involved:
swap the loop for optax or your own solver as you like.

    python examples/custom_objective.py [--steps N]
"""

import argparse

import jax
import jax.numpy as jnp

import conefit


def camera_rays(width=48, height=36, f=40.0, eye=(0.0, -1.2, 0.35)):
    """World-frame origins and unit-free directions of a pinhole camera looking along +y."""
    u, v = jnp.meshgrid(jnp.arange(width) - (width - 1) / 2, jnp.arange(height) - (height - 1) / 2)
    # Camera x right = world x, camera y down = world -z, camera z forward = world +y.
    directions = jnp.stack([u / f, jnp.ones_like(u), -v / f], axis=-1)
    origins = jnp.broadcast_to(jnp.asarray(eye), directions.shape)
    return origins, directions


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=8, help="Gauss-Newton steps (default 8)")
    args = parser.parse_args()

    origins, directions = camera_rays()
    truth = conefit.Cone(
        base=jnp.array([0.03, 0.0, 0.0]), axis=jnp.array([0.0, 0.0, 1.0]), height=0.5, radius=0.18
    )
    observed = conefit.intersect(truth, origins, directions)
    seen = observed.part > 0

    def unpack(params):
        offset, log_radius = params[:3], params[3]
        return conefit.Cone(offset, truth.axis, truth.height, jnp.exp(log_radius))

    def residual(params):
        hit = conefit.intersect(unpack(params), origins, directions)
        both = seen & (hit.part > 0)
        return jnp.where(both, hit.t - jnp.where(seen, observed.t, 0), 0).ravel()

    def huber_loss(params, delta=0.01):
        r = residual(params)
        return jnp.sum(
            jnp.where(jnp.abs(r) < delta, 0.5 * r**2, delta * (jnp.abs(r) - 0.5 * delta))
        )

    @jax.jit
    def step(params, delta=0.01):
        r, J = residual(params), jax.jacfwd(residual)(params)
        w = jnp.where(jnp.abs(r) < delta, 1.0, delta / jnp.maximum(jnp.abs(r), 1e-12))  # Huber IRLS
        Jw = J * jnp.sqrt(w)[:, None]
        update = jnp.linalg.lstsq(Jw, -r * jnp.sqrt(w))[0]
        return params + update, huber_loss(params), jax.grad(huber_loss)(params)

    params = jnp.array([0.0, 0.0, 0.0, jnp.log(0.15)])
    for i in range(args.steps):
        params, value, grad = step(params)
        print(
            f"step {i}  huber loss {float(value):.3e}  |grad| {float(jnp.linalg.norm(grad)):.2e}  "
            f"radius {float(jnp.exp(params[3])):.5f} m"
        )
    offset, log_radius = params[:3], params[3]
    print(f"radius: fitted {float(jnp.exp(log_radius)):.4f} m, true {float(truth.radius):.4f} m")
    print(f"base x: fitted {float(offset[0]):+.4f} m, true {float(truth.base[0]):+.4f} m")


if __name__ == "__main__":
    main()
