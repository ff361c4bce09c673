"""The options every fitter takes, checked and resolved once: `FitOptions.resolve`."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from . import _solvers
from ._camera import Camera
from ._cone import Cone
from ._intersect import check_capped
from ._model import Free
from ._result import FIELDS

# A round that lowers the cost by less than this share ends the rounds (`_rounds`).
_PROGRESS = {True: 1e-5, False: 1e-10}
# The solvers' tolerances by residual dtype: float32's rounding of ~1e4 residuals leaves no
# finer level than 1e-3 of the noise.
_TOLERANCE = {True: 1e-3, False: 1e-6}


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """The options shared by `fit_depth`, `fit_masks` and `fit_depth_batch`, checked."""

    dtype: Any  # the residuals' dtype
    param_dtype: Any  # the solver's parameter vector's (JAX's default float)
    solver: Any
    fixed: tuple[str, ...]
    free: Free
    capped: bool
    max_steps: int
    max_rounds: int
    progress: float  # see `_PROGRESS`
    min_reduction: float  # see `MIN_REDUCTION`

    @classmethod
    def resolve(
        cls, *, dtype, data_dtype=None, solver=None, rtol=None, atol=None, verbose=False,
        fixed=(), init=None, capped=True, max_steps=100, max_rounds=6,
    ) -> FitOptions:  # fmt: skip
        """Check and resolve the shared options. `dtype` None takes `data_dtype` where it is
        float32 or float64, else JAX's default float; float64 without `jax_enable_x64` is
        float32. `init` is not checked here (`check_init`), only whether `fixed` has one."""
        capped = check_capped(capped)
        for name, value in (("max_steps", max_steps), ("max_rounds", max_rounds)):
            if (
                isinstance(value, (bool, np.bool_))
                or not isinstance(value, (int, np.integer))
                or value < 1
            ):
                raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")
        fixed = check_fixed(fixed, init)
        if dtype is None:
            ok = data_dtype in (np.float32, np.float64)
            dtype = data_dtype if ok else jnp.result_type(float)
        dtype = jnp.dtype(dtype)
        if dtype == jnp.float64 and not jax.config.jax_enable_x64:
            dtype = jnp.dtype(jnp.float32)
        # Tolerances for any dtype narrower than float64; the stall threshold is float32's
        # rounding (`MIN_REDUCTION`), the floor float32's (`LOSS_FLOOR`).
        single = bool(dtype != jnp.float64)
        tol = _TOLERANCE[single]
        rtol, atol = tol if rtol is None else rtol, tol if atol is None else atol
        return cls(
            dtype=dtype,
            param_dtype=jnp.dtype(jnp.result_type(float)),
            solver=make_solver(solver, rtol, atol, verbose, dtype),
            fixed=fixed,
            free=Free.without(fixed),
            capped=capped,
            max_steps=int(max_steps),
            max_rounds=int(max_rounds),
            progress=_PROGRESS[single],
            min_reduction=MIN_REDUCTION[bool(dtype == jnp.float32)],
        )


def check_camera(camera, name="camera") -> None:
    if not isinstance(camera, Camera):
        raise ValueError(f"`{name}` must be a conefit.Camera, got {type(camera).__name__}.")


def check_init(init) -> None:
    """`init`: None or a single Cone with finite fields, a non-zero axis, height, radius > 0."""
    if init is None:
        return
    if not isinstance(init, Cone):
        raise ValueError(f"`init` must be a conefit.Cone or None, got {type(init).__name__}.")
    if init.batch_shape != ():
        raise ValueError(
            f"`init` must be a single cone, got one with batch shape {init.batch_shape}."
        )
    leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(init)]
    # A Cone built by tree operations skips Cone's own checks; these are the ones a fit needs.
    if not all(np.all(np.isfinite(x)) for x in leaves) or not (
        float(init.height) > 0 and float(init.radius) > 0 and np.any(leaves[1] != 0)
    ):
        raise ValueError("`init` must have finite fields, a non-zero axis and height, radius > 0.")


def make_solver(solver, rtol, atol, verbose, residual_dtype=jnp.float64):
    if solver is None or solver in ("lm", "levenberg-marquardt"):
        cls = _solvers.LevenbergMarquardt
    elif solver in ("gn", "gauss-newton"):
        cls = optx.GaussNewton
    elif solver == "dogleg":
        cls = _solvers.Dogleg
    elif isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        return solver
    else:
        raise ValueError(
            f"`solver` must be None, 'lm', 'gauss-newton', 'dogleg' or an optimistix "
            f"least-squares solver, got {solver!r}."
        )
    # Normal equations with Cholesky: the Jacobian has a handful of columns and is scaled to
    # unit column norms (see `_solve.solve_scaled`), so squaring its condition number costs
    # little, and it runs at twice the speed of QR on the tall matrix.
    kwargs = dict(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    if cls is not optx.GaussNewton:
        single = jnp.dtype(residual_dtype) == jnp.float32
        kwargs["min_reduction"], kwargs["floor"] = MIN_REDUCTION[single], LOSS_FLOOR[single]
    if verbose:
        kwargs["verbose"] = True
    return cls(**kwargs)


# The fitters' losses are in units of the residuals' rms at the start of a round (the noise
# level, in a refinement round), where a step that would move the fit by s standard deviations
# predicts a reduction of s^2 / 2.
#
# A rejected step that predicted less than this ends a solve (the stall stop, `_solvers`), and
# a round whose end the Gauss-Newton step would improve by less than this is not followed by
# another (`_rounds.depth_rounds`): 0.1 sigma for float32 residuals, whose rounding leaves the
# loss uncertain by about that much (1e-2 of 1.4e4 for 2.5e4 residuals, measured), 1e-4 sigma
# for float64.
MIN_REDUCTION = {True: 0.5 * 0.1**2, False: 0.5 * 1e-4**2}


# The solvers' loss floor (`_solvers.floor_steps`): two accepted steps in a row that each
# lower the loss by less than this, and by less than the linear model predicted, while the
# Gauss-Newton step promises less than 2, end a solve. 0.2: a step moving the fit by 0.63
# standard deviations. The loss is piecewise smooth where pixels cross the model's rim or
# limb, and near the minimum of bench_fit's 640x480 float32 scenes the steps wander with
# gains of 0.004-0.4 while the Gauss-Newton step promises 0.04-1.6 that does not come true.
# float64 keeps its stall threshold as its floor (a floor of 0.2 would leave the float64 fit
# 0.6 std from the float32 one along the height's slide).
LOSS_FLOOR = {True: 0.2, False: MIN_REDUCTION[False]}


def check_noise(noise) -> float | None:
    """`noise` as fit_depth takes it: None, or a positive finite number of metres (a 0-d array
    too)."""
    if noise is None:
        return None
    if (
        isinstance(noise, (np.ndarray, jax.Array))
        and noise.ndim == 0
        and np.issubdtype(noise.dtype, np.floating)
    ):
        noise = float(noise)
    return positive_number(
        "noise", noise, "None or the depth noise level, a positive number of metres"
    )


# Initial trust-region size of a refinement round (`_solvers.with_initial_step`): Levenberg-
# Marquardt damping 1e-6 on the unit-norm scaled Jacobian, i.e. Gauss-Newton's step first.
WARM_STEP_SIZE = 1e6


def positive_number(name, value, what) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise ValueError(f"`{name}` must be {what}, got {value!r}.")
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"`{name}` must be {what}, got {value}.")
    return float(value)


def check_fixed(fixed, init):
    if isinstance(fixed, str):
        fixed = (fixed,)
    try:
        fixed = tuple(fixed)
    except TypeError:
        raise ValueError(f"`fixed` must be a sequence of field names, got {fixed!r}.") from None
    unknown = [f for f in fixed if f not in FIELDS]
    if unknown:
        raise ValueError(f"`fixed` names unknown fields {unknown}; the fields are {list(FIELDS)}.")
    if fixed and init is None:
        raise ValueError(f"`fixed={fixed}` needs an `init` cone to take the fixed values from.")
    if len(set(fixed)) == len(FIELDS):
        raise ValueError("`fixed` holds every field: there is nothing to fit.")
    return fixed
