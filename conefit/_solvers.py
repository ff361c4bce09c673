"""optimistix's trust-region least-squares solvers with the changes the fits need (a stall
stop, a chosen first trust region, and, see `_TrustRegion`, a ceiling on its size and a
faster shrink on consecutive rejections).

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

from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from optimistix._misc import default_verbose
from optimistix._solver.dogleg import DoglegDescent
from optimistix._solver.levenberg_marquardt import DampedNewtonDescent
from equinox.internal import ω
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

    initial_step_size: jnp.ndarray = eqx.field(default_factory=lambda: jnp.array(1.0), converter=jnp.asarray)
    max_step_size: float = _MAX_STEP_SIZE
    rejected_step_size: float = _REJECTED_STEP_SIZE

    def init(self, y, f_info_struct):
        del f_info_struct
        dtype = jnp.result_type(float)
        return _TrustRegionState(
            jnp.asarray(self.initial_step_size, dtype), jnp.zeros((), dtype), jnp.zeros((), jnp.int32)
        )

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        predicted = self.predict_reduction((y_eval**ω - y**ω).ω, f_info)
        step_size, accept, result, _ = super().step(
            first_step, y, y_eval, f_info, f_eval_info, _OptxState(step_size=state.step_size)
        )
        rejections = jnp.where(accept, 0, state.rejections + 1)
        # The k-th rejection in a row shrinks by low_constant^k (Nielsen's doubling of the
        # damping factor, in this trust region's terms).
        step_size = jnp.where(accept, step_size, state.step_size * self.low_constant ** rejections.astype(step_size.dtype))
        # A rejected step also brings the size down to `rejected_step_size` at once: above it
        # the damping is too small to change the step (see _REJECTED_STEP_SIZE).
        step_size = jnp.where(accept, step_size, jnp.minimum(step_size, self.rejected_step_size))
        step_size = jnp.minimum(step_size, self.max_step_size)
        dtype = state.predicted_reduction.dtype
        return step_size, accept, result, _TrustRegionState(step_size.astype(state.step_size.dtype), jnp.asarray(predicted, dtype), rejections)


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

    def __init__(self, rtol, atol, linear_solver=lx.QR(), verbose=False, norm=optx.max_norm, min_reduction=0.0):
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
        return eqx.tree_at(lambda s: s.search.initial_step_size, solver, jnp.asarray(step_size, jnp.result_type(float)))
    return solver
