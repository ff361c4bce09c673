"""The compiled calls of `fit_depth_batch`: one program a stage for the whole batch.

Every function takes cones (a Cone with a leading batch axis, in the parameters' dtype) and
builds the solver's `Model` inside the trace, so that the tangent basis of each axis is
computed there too. `_over_batch` maps a one-image function over the leading axis: vmap on each
device's slice, shard_map over the mesh.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

from ._depth_residuals import depth_residuals
from ._model import Model, make_cone, tangent_basis
from ._polish import polished_linearisation
from ._programs import solve_depth

AXIS = "batch"
SPEC = PartitionSpec(AXIS)


def _over_batch(fn, mesh, sequential):
    """`fn` (one image) mapped over the leading axis of its arguments, that axis sharded over
    `mesh`. XLA's partitioner gives each device its slice.

    `sequential` (CPU devices): each device runs its images one after another (`lax.map`), each
    image's solver loop for its own number of steps. Otherwise `vmap`: the whole slice in lock
    step, which is what an accelerator wants, but on a CPU it costs several times the CPU time
    of the sequential map (`benchmarks/bench_batch.py`): a vmapped solver loop runs the
    slowest image's steps for every image, and optimistix's accept/reject `cond` becomes a
    `select` that evaluates both branches (the Jacobian at every step). With several CPU
    devices the batch is a `(devices, B / devices)` grid: vmap over the sharded first axis
    (one row per device), `lax.map` along the second.

    (Not `jax.shard_map`: inside it, lineax's operator-structure checks in optimistix 0.1.0
    fail, "Incompatible linear operator structures".)
    """
    sharding = NamedSharding(mesh, SPEC)
    constrain = lambda tree: jax.tree.map(
        lambda x: jax.lax.with_sharding_constraint(x, sharding), tree
    )
    one = lambda args: fn(*args)

    def run(*args):
        args = constrain(args)
        if not sequential:
            return constrain(jax.vmap(fn)(*args))
        if mesh.size == 1:
            return constrain(jax.lax.map(one, args))
        grid = jax.tree.map(lambda x: x.reshape((mesh.size, -1) + x.shape[1:]), args)
        out = jax.vmap(lambda a: jax.lax.map(one, a))(constrain(grid))
        return constrain(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out))

    return run


def _model(cone, free):
    """The parameterisation about `cone`, as `DepthProblem.model` makes it."""
    return Model(cone, tangent_basis(cone.direction), free)


def _next_cone(model, theta):
    """The Cone of theta, built without `Cone.__init__` (`make_cone`) for the next stage."""
    c = model.cone(theta, theta.dtype)
    return make_cone(c.base, c.axis, c.height, c.radius)


@eqx.filter_jit
def solve_all(solver, mesh, sequential, free, max_steps, cones, data):
    """One round for every image: (next cone, whether it is finite, result, steps, cost at
    the start, cost at the end)."""

    def one(cone, d):
        model = _model(cone, free)
        theta, result, steps, cost0, cost1 = solve_depth(
            solver, model, d, model.initial(cone.height.dtype), max_steps
        )
        return _next_cone(model, theta), jnp.all(jnp.isfinite(theta)), result, steps, cost0, cost1

    return _over_batch(one, mesh, sequential)(cones, data)


@eqx.filter_jit
def rank_all(mesh, free, cones, data):
    """The fit's cost at each of every image's candidates: cones `(B, K)`, data `(B,)`."""

    def one(cands, d):
        def cost(cone):
            model = _model(cone, free)
            r = depth_residuals(model.initial(cone.height.dtype), (model, d))
            return jnp.sum(r * r)

        return jax.vmap(cost)(cands)

    return _over_batch(one, mesh, False)(cones, data)


@eqx.filter_jit
def linearise_all(mesh, free, cones, data):
    """Every image's residual Jacobian and residuals at its cone (re-linearised there), the
    Jacobian of the Cone's fields with respect to the parameters, and the Cone itself."""

    def one(cone, d):
        model = _model(cone, free)
        theta = model.initial(cone.height.dtype)
        theta, J, res = polished_linearisation(model, d, theta)  # as `fit_depth` does
        Jc = jax.jacfwd(lambda th: model.cone(th, th.dtype))(theta)
        return J, res, Jc, _next_cone(model, theta)

    return _over_batch(one, mesh, False)(cones, data)
