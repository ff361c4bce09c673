"""optimistix's trust-region least-squares solvers with the changes the fits need (a stall
stop, a chosen first trust region, and, see `_TrustRegion`, a ceiling on its size and a
faster shrink on consecutive rejections), and `levenberg_marquardt_on_host`, the same
Levenberg-Marquardt iterates driven from the host around a compiled Jacobian (what
`fit_depth` and `fit_masks` run: no solve program of their own to compile).

The first two come from traces of `fit_depth` on float32 depth (`verbose=True`, 640x480, 1 mm noise):

- **Stop when the proposed step is below the tolerance, accepted or not.** optimistix applies
  its Cauchy test only to accepted steps. Near the minimum of a float32 residual the loss is
  known only to its rounding (about 1e-6 relative for some 10^4 residuals), so a step that
  should lower it is as likely to raise it: the trust region rejects it, shrinks by 4 and
  tries again, until a step so small that the loss is bitwise unchanged is accepted. That
  took 22 of a round's 36 steps, each rejected. Here a rejected step whose parameter change
  already passes the Cauchy test's parameter part (`norm(dy) < atol + rtol norm(y)`) ends the
  solve at the last accepted point: no step the solver could still propose would move the
  parameters by more than the tolerance.
- **An initial trust region of the caller's choice** (`initial_step_size`). optimistix starts
  at 1, i.e. Levenberg-Marquardt damping lambda = 1 on a Jacobian whose columns the fitters
  scale to unit norm. A refinement round starts next to the minimum, where the undamped
  Gauss-Newton step is right, but with lambda = 1 on a problem whose correlated directions
  have eigenvalues far below 1 it took ten steps, the damping falling 3.5x a step, before the
  solver moved at full speed. A large initial size makes the first step Gauss-Newton's; a bad
  one is rejected and the region shrinks as usual.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from equinox.internal import ω
from optimistix import RESULTS
from optimistix._misc import default_verbose
from optimistix._solver.dogleg import DoglegDescent
from optimistix._solver.levenberg_marquardt import DampedNewtonDescent
from optimistix._solver.trust_region import _TrustRegionState as _OptxState

# Levenberg-Marquardt damping never below 1e-6 of the (unit) diagonal of the scaled normal
# equations, Madsen, Nielsen and Tingleff's recommendation for a start near the minimum:
# uncapped, optimistix grew the size 3.5x every good step, to 5e8 in one round, and then
# needed 14 rejected steps, each bringing it down 4x, before the damping took effect.
_MAX_STEP_SIZE = 1e6
# The trust region's size after a rejected step is at most this. A refinement round starts at
# _MAX_STEP_SIZE (damping 1e-6, Gauss-Newton's step); where that step is rejected, shrinking
# 4x, 16x, 64x gave the same step again, every time rejected, until the damping reached the
# scale of the weak directions' eigenvalues (about 1e-2 of the unit diagonal): 4 of the 6
# steps of a round in a trace of bench_fit's 640x480 float32 draw 3. Damping 1/16 is where
# the step first shrinks. Over 8 draws of that scene: float64 steps 343 -> 327, float32
# 177 -> 174, the same errors.
_REJECTED_STEP_SIZE = 16.0


class _TrustRegionState(eqx.Module):
    step_size: jnp.ndarray
    predicted_reduction: jnp.ndarray  # of the step just evaluated (negative: a decrease)
    rejections: jnp.ndarray  # consecutive rejected steps


class _TrustRegion(optx.ClassicalTrustRegion):
    """`optx.ClassicalTrustRegion` with a (dynamic) first step size, a ceiling on the step
    size, a faster shrink on consecutive rejections, a cap on the size after any rejection,
    and the predicted reduction of the step it judged kept in its state (for `_StallStop`)."""

    initial_step_size: jnp.ndarray = eqx.field(
        default_factory=lambda: jnp.array(1.0), converter=jnp.asarray
    )
    max_step_size: float = _MAX_STEP_SIZE
    rejected_step_size: float = _REJECTED_STEP_SIZE

    def init(self, y, f_info_struct):
        del f_info_struct
        dtype = jnp.result_type(float)
        return _TrustRegionState(
            jnp.asarray(self.initial_step_size, dtype),
            jnp.zeros((), dtype),
            jnp.zeros((), jnp.int32),
        )

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        predicted = self.predict_reduction((y_eval**ω - y**ω).ω, f_info)
        step_size, accept, result, _ = super().step(
            first_step, y, y_eval, f_info, f_eval_info, _OptxState(step_size=state.step_size)
        )
        rejections = jnp.where(accept, 0, state.rejections + 1)
        # The k-th rejection in a row shrinks by low_constant^k (Nielsen's doubling of the
        # damping factor, in this trust region's terms).
        step_size = jnp.where(
            accept,
            step_size,
            state.step_size * self.low_constant ** rejections.astype(step_size.dtype),
        )
        # A rejected step also brings the size down to `rejected_step_size` at once: above it
        # the damping is too small to change the step (see _REJECTED_STEP_SIZE).
        step_size = jnp.where(accept, step_size, jnp.minimum(step_size, self.rejected_step_size))
        step_size = jnp.minimum(step_size, self.max_step_size)
        dtype = state.predicted_reduction.dtype
        return (
            step_size,
            accept,
            result,
            _TrustRegionState(
                step_size.astype(state.step_size.dtype), jnp.asarray(predicted, dtype), rejections
            ),
        )


class _StallStop(optx.AbstractGaussNewton):
    """A Gauss-Newton-type solver with this module's trust region and the rejected-step
    termination (module docstring); subclasses name their descent in `_descent`."""

    rtol: float
    atol: float
    norm: Callable
    descent: optx.AbstractDescent
    search: _TrustRegion
    verbose: Callable
    min_reduction: float
    _descent: ClassVar[type]

    def __init__(
        self,
        rtol,
        atol,
        linear_solver=lx.QR(),
        verbose=False,
        norm=optx.max_norm,
        min_reduction=0.0,
    ):
        self.rtol = rtol
        self.atol = atol
        self.min_reduction = min_reduction
        self.norm = norm
        self.descent = self._descent(linear_solver=linear_solver)
        self.search = _TrustRegion()
        self.verbose = default_verbose(verbose)

    def step(self, fn, y, args, options, state, tags):
        y_new, new_state, aux = super().step(fn, y, args, options, state, tags)
        rejected = new_state.num_steps_since_acceptance > 0
        predicted = new_state.search_state.predicted_reduction
        stalled = rejected & (-predicted <= self.min_reduction)
        new_state = eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | stalled)
        return y_new, new_state, aux


class LevenbergMarquardt(_StallStop):
    """`optx.LevenbergMarquardt` with the changes of this module."""

    _descent: ClassVar[type] = DampedNewtonDescent


class Dogleg(_StallStop):
    """`optx.Dogleg` with the changes of this module."""

    _descent: ClassVar[type] = DoglegDescent


def with_initial_step(solver, step_size):
    """`solver` with its trust region starting at `step_size` (solvers of this module only;
    any other solver is returned unchanged)."""
    if isinstance(solver, (LevenbergMarquardt, Dogleg)):
        return eqx.tree_at(
            lambda s: s.search.initial_step_size,
            solver,
            jnp.asarray(step_size, jnp.result_type(float)),
        )
    return solver


# ----------------------------------------------------------------------------- on the host


def levenberg_marquardt_on_host(linearise, theta0, lin0, n_real, solver, max_steps):
    """`LevenbergMarquardt` (this module's, with the normal equations) run from the host
    around a compiled `linearise(theta) -> (J, residuals)`, in `fit_depth`'s scaled
    coordinates (`_fit._solve_scaled`): the same iterates as optimistix's loop inside a jit,
    to rounding, without an executable of their own.

    Each step of the solver inside a jit evaluates one Jacobian (and the residuals with it),
    accepted or not, and does O(columns^2) work besides, so the loop costs about the same from
    the host (640x480 float32: a 7 ms Jacobian and 0.9 ms of dispatch, the Cauchy test's pass
    over the residuals and the small solve); but a jitted solve is one more
    copy of the residual's tangent graph to compile (about 6 s of XLA and 2.5 s of tracing
    each on 2 cores, and `fit_depth` needed two, for its coarse and its full-size pixels),
    where `linearise` is the executable the fit compiles anyway (`_fit._jacobian`: the
    polish, the covariance and each round's start).

    `linearise(theta)` returns (J, residuals) or (J, residuals, J^T J, J^T residuals): the
    products are best formed by XLA with the Jacobian. numpy's BLAS (OpenBLAS) runs them on
    threads that spin for a while after each call, and on 2 cores they took the cores from
    the next Jacobian (`_fit._linearise_normal`).

    `theta0`: the start; `lin0`: `linearise(theta0)`; `n_real`: the number of non-padding
    residuals; `solver`: a `LevenbergMarquardt` whose `rtol`, `atol`, `min_reduction`,
    trust region (`initial_step_size` and the rest) and `verbose` are read.

    Returns (theta, result, steps, cost at theta0, cost at theta, `linearise` at theta) with
    theta in theta0's dtype.
    """
    if not isinstance(solver, LevenbergMarquardt):
        raise TypeError("levenberg_marquardt_on_host runs this module's LevenbergMarquardt only")
    dtype = np.dtype(jnp.asarray(theta0).dtype)
    search = solver.search
    high_cutoff, low_cutoff = float(search.high_cutoff), float(search.low_cutoff)
    high_constant, low_constant = float(search.high_constant), float(search.low_constant)
    rtol, atol, min_reduction = float(solver.rtol), float(solver.atol), float(solver.min_reduction)
    eps = np.finfo(jnp.result_type(float)).eps

    def normal_equations(lin):
        """J^T J, J^T r (float64) from `lin`, or from its J and r (numpy's BLAS: see the
        docstring) when `linearise` returns (J, r) only."""
        if len(lin) >= 4:
            return np.asarray(lin[2], np.float64), np.asarray(lin[3], np.float64)
        J, r = (np.asarray(a, np.float64) for a in lin[:2])
        return J.T @ J, J.T @ r

    def sum_squares(r):
        return float(np.einsum("i,i->", r, r))  # numpy's own loop: no BLAS threads

    r = np.asarray(lin0[1], np.float64)
    r_dtype = np.dtype(jnp.asarray(lin0[1]).dtype)
    theta0_h = np.asarray(theta0, np.float64)
    cost0 = sum_squares(r)
    rms0 = max(math.sqrt(cost0 / int(n_real)), math.sqrt(np.finfo(r_dtype).tiny))
    norms = np.sqrt(np.maximum(np.diag(normal_equations(lin0)[0]), 0))
    scale = rms0 / np.where(norms > 0, norms, 1)
    col = scale / rms0  # the scaled Jacobian is J * col, the scaled residuals r / rms0

    # The last accepted point: phi, its unscaled residuals, and the scaled normal equations'
    # J^T J and J^T r (the unscaled ones from `linearise`, scaled here by col).
    n = len(theta0_h)
    y = np.zeros(n)
    r_acc, gram, grad, loss = None, np.zeros((n, n)), np.zeros(n), 0.0
    raw = lin0
    y_eval = y
    step_size = float(search.initial_step_size)
    rejections = 0
    first = True
    terminate = False
    steps = 0
    result = RESULTS.successful
    while not terminate and steps < max_steps:
        if first:
            raw_eval = lin0
        elif np.all(np.isfinite(y_eval)):
            raw_eval = linearise(jnp.asarray(theta0_h + scale * y_eval, dtype))
        else:  # a singular linear system (see below): nowhere left to step
            result = RESULTS.singular
            break
        r_eval = np.asarray(raw_eval[1], np.float64)
        loss_eval = 0.5 * sum_squares(r_eval) / (rms0 * rms0)
        # The trust region (optx.ClassicalTrustRegion with `_TrustRegion`'s changes); the
        # predicted reduction 0.5 (|J dy + r|^2 - |r|^2) from the normal equations.
        dy = y_eval - y
        predicted = float(0.5 * dy @ gram @ dy + dy @ grad)
        f_min_diff = loss_eval - loss
        accept = first or f_min_diff <= low_cutoff * predicted
        good = (not first) and f_min_diff < high_cutoff * predicted and predicted < 0
        mul = (high_constant if good else 1.0) if accept else low_constant
        rejections = 0 if accept else rejections + 1
        if accept:
            step_size = mul * step_size
        else:
            step_size = min(step_size * low_constant**rejections, search.rejected_step_size)
        step_size = min(step_size, search.max_step_size)
        solver.verbose(  # optimistix's fields, as its `verbose=True` prints them
            num_steps=("Step", steps),
            accepted=("Accepted", accept),
            loss_this_step=("Loss on this step", loss_eval),
            loss_last_accepted_step=("Loss on the last accepted step", loss),
            step_size=("Step size", step_size),
        )
        if accept:
            # optimistix's Cauchy test, on the step and on the change of the scaled residuals
            # (both sides of the latter multiplied by rms0); before the first step the last
            # residuals are zeros.
            terminate = bool(np.max(np.abs(dy) / (atol + rtol * np.abs(y_eval)), initial=0) < 1)
            if terminate:  # the residuals' part only where the step's passes
                change = np.abs(r_eval) if r_acc is None else np.abs(r_eval - r_acc)
                terminate = bool(
                    np.max(change / (atol * rms0 + rtol * np.abs(r_eval)), initial=0) < 1
                )
            JtJ, Jtr = normal_equations(raw_eval)
            gram, grad = JtJ * np.outer(col, col), Jtr * (col / rms0)
            y, r_acc, loss, raw = y_eval, r_eval, loss_eval, raw_eval
        else:
            # `_StallStop`: a rejected step that promised less than the solver acts on.
            terminate = -predicted <= min_reduction
        # The damped Newton step from the last accepted point (`DampedNewtonDescent`).
        lm = 1 / step_size if step_size > eps else np.finfo(np.float64).max
        try:
            chol = np.linalg.cholesky(gram + lm * np.eye(n))
            y_eval = y - np.linalg.solve(chol.T, np.linalg.solve(chol, grad))
        except np.linalg.LinAlgError:
            y_eval = np.full(n, np.nan)
        first = False
        steps += 1
    else:
        if not terminate:
            result = RESULTS.nonlinear_max_steps_reached
    theta = jnp.asarray(theta0_h + scale * y, dtype)
    return theta, result, steps, cost0, 2 * rms0 * rms0 * loss, raw
