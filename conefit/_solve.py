"""Least squares in scaled coordinates inside a trace (`solve_scaled`, shared by the depth and
mask fitters' traced solves), and the one-pass forward Jacobians (`jacfwd_in`,
`linearise_normal`) the fitters linearise with."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optimistix as optx

from ._depth_residuals import depth_residuals


def solve_scaled(
    residuals, solver, model, data, theta0, max_steps, n_real, linearised=None, eval_dtype=None
):
    """Least squares on `residuals(theta, (model, data))` from theta0, in scaled coordinates
    (to be called inside a jit; the fitters share it with their own residual functions).

    theta = theta0 + scale * phi and residuals divided by their rms at theta0: each column
    of the Jacobian in phi then has unit norm at the start, and both phi and the residuals
    are in units of the noise level, so one tolerance reads "a small fraction of a standard
    deviation" for both. Without the column scaling Levenberg-Marquardt's damping swamps
    the silhouette-only direction (whose column is ~1e-4 of the depth-determined ones) and
    stops "converged" far along the slide. `n_real`: the number of non-padding residuals.
    `linearised`: (J, residuals) at theta0 if the caller has them, from a separately compiled
    `jacfwd` of the same function (see `solve_depth`); else they are formed here. `eval_dtype`: the
    dtype the residuals are computed in, if narrower than theta0's (see `jacfwd_in`).

    Returns (theta, result, steps, cost at theta0, cost at theta).
    """
    eval_dtype = theta0.dtype if eval_dtype is None else eval_dtype
    f = lambda t: residuals(t, (model, data))
    # (`linearise_depth`'s J is in the residuals' dtype.)
    J, r0 = (
        jacfwd_in(f, theta0, eval_dtype)
        if linearised is None
        else (linearised[0].astype(theta0.dtype), linearised[1])
    )
    tiny = jnp.finfo(r0.dtype).tiny
    rms0 = jnp.maximum(jnp.sqrt(jnp.sum(r0 * r0) / n_real), jnp.sqrt(tiny))
    norms = jnp.linalg.norm(J, axis=0)
    scale = rms0 / jnp.where(norms > 0, norms, 1)

    def scaled_value(phi, args):
        model, data, theta0, scale, rms0, _, _ = args
        return residuals(theta0 + scale * phi, (model, data)) / rms0

    # The solver linearises the residuals (`jax.linearize`) at every step, then materialises
    # that linear map (J^T J for the normal equations) and transposes it (J^T r): three
    # copies of the residual's tangent graph for XLA to compile. A custom JVP that forms J
    # once with `jacfwd` hands it a matrix product instead, J @ dphi, whose transpose is
    # J^T @ r.
    @jax.custom_jvp
    def scaled(phi, args):
        return scaled_value(phi, args)

    @scaled.defjvp
    def _(primals, tangents):
        phi, args = primals
        dphi, _ = tangents
        model, data, theta0, scale, rms0, J0, r0 = args
        # The solver's first step linearises at phi = 0, where (J, r) are known already: one
        # Jacobian fewer per solve. A `cond` runs one branch (under `vmap`, as in
        # `fit_depth_batch`, both, with the same result).
        at = lambda p: jacfwd_in(
            lambda t: residuals(t, (model, data)), theta0 + scale * p, eval_dtype
        )
        J, r = jax.lax.cond(jnp.all(phi == 0), lambda p: (J0, r0), at, phi)
        return r / rms0, (J * (scale / rms0)) @ dphi

    sol = optx.least_squares(
        scaled,
        solver,
        jnp.zeros_like(theta0),
        args=(model, data, theta0, scale, rms0, J, r0),
        max_steps=max_steps,
        throw=False,
    )
    theta = theta0 + scale * sol.value
    # A Gauss-Newton-type solver's state holds the (scaled) residuals at its last accepted
    # point, `sol.value`: no evaluation needed. Other solvers (a minimiser) recompute them.
    f_info = getattr(sol.state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac):
        cost1 = rms0 * rms0 * jnp.sum(f_info.residual * f_info.residual)
    else:
        r1 = residuals(theta, (model, data))
        cost1 = jnp.sum(r1 * r1)
    return theta, sol.result, sol.stats["num_steps"], jnp.sum(r0 * r0), cost1


def jacfwd_in(residuals, theta, eval_dtype):
    """(J, residuals) of `residuals` at theta, both in theta's dtype, with the forward pass in
    `eval_dtype`. A float32 fit under `jax_enable_x64` keeps its parameters in float64 (see
    `fit_depth`'s `dtype`) but evaluates the residuals in float32, which `residuals` casts
    theta to first: the Jacobian's tangents are then float32 either way, and taking them from
    a float32 theta leaves XLA one cast of J instead of a float64 copy of every piece and
    their concatenation, for the same J to rounding
    (tests/test_fit.py::test_float32_jacobian_under_x64_is_the_float64_tangents_one)."""
    J, r = _jacfwd_eval(residuals, theta, eval_dtype)
    return J.astype(theta.dtype), r.astype(theta.dtype)


def _jacfwd_eval(residuals, theta, eval_dtype):
    """`jacfwd_in`'s (J, residuals) before the cast to theta's dtype: both in `eval_dtype`."""

    def with_value(t):
        r = residuals(t)
        return r, r

    return jax.jacfwd(with_value, has_aux=True)(theta.astype(eval_dtype))


def linearise_traced(model, data, theta):
    """(J, residuals) at theta, from one forward pass: the residuals as `jacfwd`'s aux, not
    a second evaluation (whose concatenation of the depth and gap residuals XLA CPU runs
    slower than the pieces), in the residuals' dtype (`jacfwd_in`)."""
    return jacfwd_in(lambda t: depth_residuals(t, (model, data)), theta, data.depth_obs.dtype)


def linearise_normal(model, data, theta):
    """`linearise_traced` and its normal equations: (J, residuals, J^T J, J^T residuals), J in
    the residuals' dtype and the other three in theta's.

    The host-driven solver (`_solvers.levenberg_marquardt_on_host`) needs the products at
    every step. XLA forms them here, on its own threads: formed by numpy they would run on
    OpenBLAS's threads, which spin for a while after each call and take the cores from XLA's
    next Jacobian.

    J itself is returned as the residuals computed it (float32 for a float32 fit under x64):
    the solver's steps read only the products, and a float64 copy of J would be written out
    for nothing (the products are formed from J in theta's dtype, the same numbers either
    way). Whoever reads J casts it."""
    J_eval, r = _jacfwd_eval(
        lambda t: depth_residuals(t, (model, data)), theta, data.depth_obs.dtype
    )
    r = r.astype(theta.dtype)
    # One Gram of [J r] gives both products, to float64 rounding: XLA CPU forms the one
    # product 2-3x faster than the two (benchmarks/RESULTS.md, bench_residual's reading).
    A = jnp.concatenate([J_eval.astype(theta.dtype), r[:, None]], axis=1)
    M = A.T @ A
    p = J_eval.shape[1]
    return J_eval, r, M[:p, :p], M[:p, p]
