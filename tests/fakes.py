"""Stand-in FitResults for the CLI's tests: what a fitter returns, without fitting."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from conefit import FIELDS, RESULTS, FitResult
from conefit._model import make_cone
from conefit._result import details
from conefit._result import stacked as _stacked


def fake_result(cone, std, *, converged=True, steps=9, rms=0.0015, unidentified=()):
    """A single fit's FitResult: converged, or stopped at the solver's step limit."""
    return FitResult(
        cone=cone,
        std=make_cone(*(jnp.asarray(std[f], jnp.float64) for f in FIELDS)),
        result=RESULTS.converged if converged else RESULTS.max_steps_reached,
        converged=np.asarray(converged),
        steps=np.asarray(steps, np.int64),
        rms=np.asarray(rms, np.float64),
        unidentified=np.asarray([f in unidentified for f in FIELDS]),
        details=details(),
    )


def stacked(results):
    """A batch FitResult of single ones."""
    return _stacked(results)


MAX_STEPS_MESSAGE = "solver stopped: the maximum number of steps was reached"
STD = {"base": np.full(3, 1e-3), "axis": np.full(3, 2e-3), "height": 3e-3, "radius": np.inf}
