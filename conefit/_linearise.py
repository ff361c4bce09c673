"""Linearisations of the depth residuals driven from the host: the residuals joined
(`depth_residuals_at`), the float32 height polish as calls of `linearise_depth`
(`polished_jacobian`), a linearisation re-based on a new axis without a new Jacobian
(`rebased`), and the Gauss-Newton gain the rounds stop on (`gauss_newton_gain`)."""

from __future__ import annotations

import math

import jax
import numpy as np

from ._cone import to_device
from ._depth_data import count_real_host
from ._model import flat_fields
from ._polish import POLISH_STEPS, polish_start, polishes
from ._programs import (
    cone_jacobian,
    depth_residual_parts_at,
    depth_sees_height_at,
    linearise_depth,
    matmul_at,
    polish_keeps_at,
    polish_update_at,
)
from ._solvers import gauss_newton_promise


def depth_residuals_at(model, data, theta) -> np.ndarray:
    """The residuals, compiled (evaluated eagerly they dispatch some hundreds of small
    operations one by one, each compiled on first use) and joined on the host: XLA CPU runs
    the concatenation of the depth and gap residuals slower than it computes them. The values
    agree with `depth_residuals` to float32 rounding."""
    return np.concatenate([np.asarray(r) for r in depth_residual_parts_at(model, data, theta)])


def polished_jacobian(model, data, theta, lin=None):
    """`polished_linearisation` on the host: its passes as calls of `linearise_depth`, the
    executable the solves' starting linearisations use, instead of a compile of its own for
    the same arithmetic (tests/test_fit.py::test_polish_from_the_host_matches_the_jitted_loop).
    `lin`: `linearise_depth` at theta, if the caller has it."""
    lin = linearise_depth(model, data, theta) if lin is None else lin
    if not polishes(data, model.free) or bool(depth_sees_height_at(lin[0], lin[1], data)):
        return (theta,) + tuple(lin[:2])
    n_real = to_device(count_real_host(data), np.int32)
    state = polish_start(theta)
    for k in range(POLISH_STEPS + 2):
        J, r = (lin if k == 0 else linearise_depth(model, data, state[0]))[:2]
        if k == 0:
            J0, r0 = J, r
        state = polish_update_at(to_device(k), state, J, r, n_real)
    if bool(polish_keeps_at(theta, state, r)):
        return state[1], J, r
    return theta, J0, r0


def rebased(lin, old, theta_old, new, theta_new):
    """`linearise_depth(new, data, theta_new)` from `lin = linearise_depth(old, data,
    theta_old)`, where both parameter vectors give the same cone (a round's end and the next
    round's start, re-based on the fitted axis): the residuals are the same, J_new = J_old A
    (and the normal equations A^T J^T J A, A^T J^T r) with A = d theta_old / d theta_new, from
    the two maps' Jacobians into the cone's fields (both of full column rank). Three small
    compiled calls (the two maps' Jacobians and J A) instead of a Jacobian of the residuals.
    Equal to a fresh `linearise_depth` to rounding: the apex, log(r / h) and log h columns are
    the same functions of the cone in both, and only the axis's two tangent coordinates
    turn."""
    J_old, r, G, g = lin
    A = np.linalg.lstsq(
        flat_fields(cone_jacobian(old, theta_old)[0]),
        flat_fields(cone_jacobian(new, theta_new)[0]),
        rcond=None,
    )[0]
    G, g = np.asarray(G, np.float64), np.asarray(g, np.float64)
    dtype = jax.dtypes.canonicalize_dtype(G.dtype)
    return (
        matmul_at(J_old, to_device(A, dtype)),
        r,
        to_device(A.T @ G @ A, dtype),
        to_device(A.T @ g, dtype),
    )


def gauss_newton_gain(JtJ, Jtr) -> float:
    """How much a Gauss-Newton step from the normal equations (J^T J, J^T residuals) would
    lower the sum of squares, |J d|^2 for d = argmin |res + J d|: the gradient in the model's
    own metric, 0 at a stationary point. Columns scaled to unit norm; directions below 1e-12
    of the largest eigenvalue of the scaled J^T J (none seen by the data) contribute nothing.
    From `linearise_depth`'s products, not J: no pass over the whole J on the host."""
    G, Jtr = np.asarray(JtJ, np.float64), np.asarray(Jtr, np.float64)
    if not (np.all(np.isfinite(G)) and np.all(np.isfinite(Jtr))):
        return math.inf
    norms = np.sqrt(np.maximum(np.diag(G), 0))
    inv = 1 / np.where(norms > 0, norms, 1)
    return 2 * float(gauss_newton_promise(np, G * np.outer(inv, inv), Jtr * inv))
