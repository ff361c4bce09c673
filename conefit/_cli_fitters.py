"""The fitters as the command line calls them.

Each fitter is imported where a command calls it (`conefit._fit.fit_depth`,
`conefit._batch.fit_depth_batch`, `conefit._fit_masks.fit_masks`), so that a build without one
says so in one line. A fitter's refusal of its inputs becomes a `UsageError`, and its advice
reaches the user as `conefit fit`'s options (`cli_words`, the one place the CLI rewords a
fitter's message).
"""

from __future__ import annotations

import numpy as np

from ._cli_options import FIELDS, UsageError, one_line
from ._io import InputError
from ._io_cone import cone_to_dict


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
    except ValueError as err:
        raise UsageError(cli_words(one_line(err))) from err


# The fitters' advice in their own keywords, and the same advice as options of `conefit fit`.
CLI_WORDS = (
    (
        "pass `init` with `fixed=('height',)` (or 'radius')",
        "pass --init CONE.json with --fix height (or radius)",
    ),
    ("pass `init` with fixed=('height',)", "pass --init CONE.json with --fix height"),
    ("pass `init`", "pass --init CONE.json"),
    ("try an `init`", "try --init CONE.json"),
    ("robust='huber'", "--robust huber"),
    ("pass `noise`", "pass --noise SIGMA"),
)


def cli_words(message: str) -> str:
    """A fitter's message with its advice put as `conefit fit`'s options."""
    for library, option in CLI_WORDS:
        message = message.replace(library, option)
    return message


def fit_record(result) -> dict:
    """A FitResult as the JSON the API names (readable back by `read_cone` as a guess)."""
    record = cone_to_dict(result.cone)
    record["std"] = {
        name: np.asarray(getattr(result.std, name), dtype=np.float64).tolist() for name in FIELDS
    }
    record["converged"] = bool(result.converged)
    record["message"] = cli_words(str(result.message))
    record["steps"] = int(result.steps)
    record["rms"] = float(result.rms)
    record["unidentified"] = [str(name) for name in result.unidentified]
    return record
