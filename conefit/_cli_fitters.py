"""The fitters as the command line calls them.

Each fitter is imported where a command calls it (`conefit._fit.fit_depth`,
`conefit._batch.fit_depth_batch`, `conefit._fit_masks.fit_masks`), so that a build without one
says so in one line. A fitter's refusal of its inputs becomes a `UsageError`, and its advice
reaches the user as `conefit fit`'s options (`CLI_ADVICE`: the fitters' results and errors
carry their advice as keys, `FitResult.describe` and `AdvisedError.describe` put it in words).
"""

from __future__ import annotations

import numpy as np

from ._cli_options import FIELDS, UsageError, one_line
from ._io import InputError
from ._io_cone import cone_to_dict
from ._result import AdvisedError


def load_fit_depth():
    """`conefit._fit.fit_depth`, or None where this build has no fitter."""
    try:
        from ._fit import fit_depth
    except ImportError as err:
        # Only the fitter's own absence; an import failing inside it is a bug to show.
        if err.name != f"{__package__}._fit":
            raise
        return None
    return fit_depth


def load_fit_depth_batch():
    """`conefit._batch.fit_depth_batch`, or None where this build has no batch fitter."""
    try:
        from ._batch import fit_depth_batch
    except ImportError as err:
        if err.name != f"{__package__}._batch":
            raise
        return None
    return fit_depth_batch


def load_fit_masks():
    """`conefit._fit_masks.fit_masks`, or None where this build has no mask fitter."""
    try:
        from ._fit_masks import fit_masks
    except ImportError as err:
        if err.name != f"{__package__}._fit_masks":
            raise
        return None
    return fit_masks


def call_fitter(fitter, *args, **kwargs):
    """`fitter(*args, **kwargs)`, with the fitter's refusal of its inputs (too few valid pixels,
    every field fixed, one view with nothing fixed) turned into an expected failure."""
    try:
        return fitter(*args, **kwargs)
    except (InputError, np.linalg.LinAlgError):
        # LinAlgError is a ValueError too, but a failure inside the fitter: a bug to show.
        raise
    except AdvisedError as err:
        raise UsageError(one_line(err.describe(CLI_ADVICE))) from err
    except ValueError as err:
        raise UsageError(one_line(err)) from err


# The fitters' advice (`conefit.FitResult.describe`'s keys) as options of `conefit fit`.
CLI_ADVICE = {
    "init": "pass --init CONE.json",
    "try_init": "try --init CONE.json",
    "robust": "try --robust huber",
    "noise": "pass --noise SIGMA, the depth error to accept, in metres",
    "fix_height": "pass --init CONE.json with --fix height to fit the rest at a known height",
    "init_fix_scale": "pass --init CONE.json with --fix height (or radius)",
}


def fit_record(result) -> dict:
    """A FitResult as the JSON the API names (readable back by `read_cone` as a guess)."""
    record = cone_to_dict(result.cone)
    record["std"] = {
        name: np.asarray(getattr(result.std, name), dtype=np.float64).tolist() for name in FIELDS
    }
    record["converged"] = bool(result.converged)
    record["message"] = result.describe(CLI_ADVICE)
    record["steps"] = int(result.steps)
    record["rms"] = float(result.rms)
    record["unidentified"] = list(result.unidentified_names)
    return record
