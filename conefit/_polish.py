"""The float32 height polish, traced: Newton steps along log h after a solve on float32
residuals, where the cap is hidden and only the silhouette band sees the height
(`polished_linearisation`; `_linearise.polished_jacobian` runs the same passes from the host)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._depth_residuals import count_real
from ._solve import linearise_traced

# Newton steps along log h after a solve on float32 residuals (`polished_linearisation`), and
# how far they may move log h in all: half the Gauss-Newton standard deviation of log h at the
# start, in the loss's own units (the float32 solve stops within about 0.1 of it). A polish that
# would go further is not next to the solve's minimum, and the solve is left as it is. The
# curvature's first secant is taken over _POLISH_PROBE of that std.
POLISH_STEPS = 2
_POLISH_MAX_SIGMA = 0.5
_POLISH_PROBE = 0.05


# No polish where the depth carries at least this share of the information on log h (the cap
# in view: `depth_sees_height`).
_POLISH_DEPTH_SHARE = 0.5


def polished_linearisation(model, data, theta):
    """(theta, J, residuals) at the end of a solve, theta polished along log h (the last
    parameter) where `polishes` (to be called inside a jit: `fit_depth_batch`; `fit_depth`
    runs the same passes from the host, `polished_jacobian`).

    With the cap hidden only the silhouette band sees h, on a weight far below the depth's, so
    a move of h by its own standard deviation changes the loss by much less than its float32
    rounding (see `_options.MIN_REDUCTION`): Levenberg-Marquardt cannot tell such a step from
    no progress and stops anywhere in a slab along h. A Newton step needs no loss: it reads
    the gradient g = j.r (j: the residuals' derivative along log h, J's last column), whose
    rows are the band's and are computed to float32 precision relative to themselves.
    Newton, not Gauss-Newton: the band's residuals are not small (a soft mask against a
    binary one), r.k is about half of j.j (k: the second derivative), and Gauss-Newton steps
    along h overshoot by that much and oscillate. A polished float32 fit's height lies well
    within its std of the float64 fit's of the same image
    (tests/test_fit_noise.py::test_float32_height_polished_to_float64).

    The curvature j.j + r.k is g's secant (first over a probe step of _POLISH_PROBE std, then
    between Newton iterates while they are at least half a probe apart), not `jax.jvp` of
    `jax.jvp`, and every point, the probe's and the iterates', is evaluated by the one
    `jacfwd` in a loop whose last pass is also the linearisation returned: each copy of the
    residual's tangent graph costs XLA seconds to compile, and this loop holds one
    (`polished_jacobian`, which reuses `linearise_depth`, none). Where the steps stop depends
    on g alone; the curvature sets only how fast they get there.
    """
    lin = lambda t: linearise_traced(model, data, t)
    if not polishes(data, model.free):
        return (theta,) + lin(theta)
    n_real = count_real(data)

    # One `lin` call site: one compile of the Jacobian.
    def body(k, carry):
        state, _, _, J0, r0 = carry
        J, r = lin(state[0])
        J0, r0 = jnp.where(k == 0, J, J0), jnp.where(k == 0, r, r0)
        return polish_update(k, state, J, r, n_real), J, r, J0, r0

    J_like, r_like = (jnp.zeros(a.shape, a.dtype) for a in jax.eval_shape(lin, theta))
    carry = (polish_start(theta), J_like, r_like, J_like, r_like)
    state, J, r, J0, r0 = jax.lax.fori_loop(0, POLISH_STEPS + 2, body, carry)
    keep = polish_keeps(theta, state, r) & ~depth_sees_height(J0, r0, data)
    return jnp.where(keep, state[1], theta), jnp.where(keep, J, J0), jnp.where(keep, r, r0)


def depth_sees_height(J, r, data):
    """Whether the depth rows carry at least _POLISH_DEPTH_SHARE of the Fisher information on
    log h (J's last column; each block of rows in units of its own residuals' variance): the
    cap is in view, Levenberg-Marquardt's loss resolves moves of h by its std (a loss change
    of 1/4 and more against float32's rounding of about 1e-2), and the polish, three more
    Jacobians, is left out. The share is near 1 with the cap in view and near 0 with it
    hidden (tests/test_fit.py::test_polish_left_out_where_the_depth_sees_the_height)."""
    nd = data.depth_obs.shape[0]
    nb = data.band_w.shape[0]
    j = J[:, -1].astype(r.dtype)
    tiny = jnp.finfo(r.dtype).tiny
    d_real, b_real = data.depth_w > 0, data.band_w > 0
    var_d = jnp.sum(jnp.where(d_real, r[:nd] ** 2, 0)) / jnp.maximum(jnp.sum(d_real), 1)
    var_s = jnp.sum(jnp.where(b_real, r[2 * nd : 2 * nd + nb] ** 2, 0)) / jnp.maximum(
        jnp.sum(b_real), 1
    )
    depth = jnp.sum(j[: 2 * nd] ** 2) / jnp.maximum(var_d, tiny)
    rest = jnp.sum(j[2 * nd :] ** 2) / jnp.maximum(var_s, tiny)
    return depth >= _POLISH_DEPTH_SHARE * (depth + rest)


def polish_start(theta):
    """The polish's state before pass 0: (point to evaluate next, last point evaluated, g
    there, curvature, the Gauss-Newton std of log h at theta)."""
    zero = jnp.zeros((), theta.dtype)
    return theta, theta, zero, zero, zero


def polish_update(k, state, J, r, n_real):
    """The polish's state after pass k, given (J, r) at the point it evaluated, `state[0]`.
    Pass 0 evaluates theta, pass 1 the probe point theta + probe e (its secant against theta
    gives the first curvature), passes 2.. the Newton iterates."""
    x, x_prev, g_prev, curv, sigma_h = state
    e = jnp.zeros_like(x).at[-1].set(1)
    j = J[:, -1].astype(r.dtype)  # `linearise_depth`'s J is in the residuals' dtype
    g, gn = j @ r, j @ j
    first = k == 0
    # The Gauss-Newton std of log h in the loss's own units, at theta.
    pos = gn > 0
    sigma_h = jnp.where(first, jnp.sqrt(r @ r / n_real / jnp.where(pos, gn, jnp.inf)), sigma_h)
    probe = _POLISH_PROBE * sigma_h
    dx = x[-1] - x_prev[-1]
    secant = (g - g_prev) / jnp.where(dx != 0, dx, 1)
    curv = jnp.where(~first & (jnp.abs(dx) >= 0.5 * probe), secant, curv)
    # Kept within [1/4, oo) of Gauss-Newton's (positive wherever h is seen at all): no step
    # beyond 4 Gauss-Newton steps, none uphill.
    curv = jnp.maximum(curv, 0.25 * gn)
    newton = jnp.where(pos, g / jnp.where(pos, curv, 1), 0)
    x_next = x - jnp.where(first, -probe, newton) * e
    return x_next, x, g, curv, sigma_h


def polish_keeps(theta, state, r):
    """Whether the last point evaluated, `state[1]` (with residuals r), replaces theta: finite,
    and within _POLISH_MAX_SIGMA of the height's std of theta."""
    _, x_last, _, _, sigma_h = state
    keep = (sigma_h > 0) & jnp.all(jnp.isfinite(x_last)) & jnp.all(jnp.isfinite(r))
    return keep & (jnp.abs(x_last[-1] - theta[-1]) <= _POLISH_MAX_SIGMA * sigma_h)


def polishes(data, free) -> bool:
    """Whether a solve ends with the height polish: float32 residuals, h free (static)."""
    return data.depth_obs.dtype == jnp.float32 and free.height
