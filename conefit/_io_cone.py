"""Cones and fits as JSON: `read_cone` (a cone, or a fit's output read back as a guess),
`cone_to_dict` and `write_json`."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from ._io import InputError, json_number, parse_json, read_bytes, unknown_keys, write_bytes

_CONE_KEYS = ("base", "axis", "height", "radius")
# A fit's JSON output describes a cone too, so that it can be passed back as an initial guess:
# these of its keys are known and ignored (`apex` is checked against the others).
_FIT_OUTPUT_KEYS = ("apex", "std", "converged", "message", "steps", "rms", "unidentified")


def read_cone(path: str | os.PathLike):
    """Read a `conefit.Cone` from JSON `{"base": [x, y, z], "axis": [x, y, z], "height": h,
    "radius": r}` (metres; `axis` any non-zero length, pointing from the base to the apex).

    The output of `write_json(path, cone_to_dict(cone))` and a fit's JSON output are read too:
    their `apex` must agree with the other fields, and the fit's statistics are ignored. Any
    other key is an error naming it (so that `"hieght"` is not silently dropped), as are
    missing keys, wrong lengths, non-numbers and values `Cone` refuses (zero axis, height or
    radius <= 0, non-finite).
    """
    data = read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(path, "not a text file (expected a cone as JSON)") from err
    content = parse_json(path, text)
    if not isinstance(content, dict):
        raise InputError(path, 'a cone must be a JSON object {"base", "axis", "height", "radius"}')
    unknown = [k for k in content if k not in _CONE_KEYS + _FIT_OUTPUT_KEYS]
    if unknown:
        raise InputError(path, unknown_keys(unknown, _CONE_KEYS))
    missing = [k for k in _CONE_KEYS if k not in content]
    if missing:
        raise InputError(path, f"missing key{'s' * (len(missing) > 1)} {', '.join(missing)}")
    base, axis = (_vector3(path, k, content[k]) for k in ("base", "axis"))
    height, radius = (json_number(path, k, content[k]) for k in ("height", "radius"))

    from ._cone import Cone

    try:
        cone = Cone(base, axis, height, radius)
    except ValueError as err:
        raise InputError(path, str(err)) from err
    if "apex" in content:
        apex = np.asarray(_vector3(path, "apex", content["apex"]))
        expected = np.asarray(base) + height * np.asarray(axis) / np.linalg.norm(axis)
        # The apex is written from float32 or float64 values and rounded to ~17 digits; a
        # mismatch beyond float32 rounding of the cone's size means someone edited one of them.
        scale = np.linalg.norm(base) + height + radius
        tol = 16 * np.finfo(np.float32).eps * scale
        if not np.all(np.abs(apex - expected) <= tol):
            raise InputError(
                path,
                f"`apex` {apex.tolist()} disagrees with base + height * axis/|axis| = "
                f"{expected.tolist()}; remove it or fix it",
            )
    return cone


def _vector3(path, key: str, value: Any) -> list[float]:
    if not isinstance(value, list) or len(value) != 3:
        raise InputError(path, f"`{key}` must be a list of 3 numbers, got {value!r}")
    return [json_number(path, key, v) for v in value]


def cone_to_dict(cone) -> dict[str, Any]:
    """A Cone as plain Python: `base`, `axis` (unit length), `height`, `radius`, `apex`.

    Lists of floats (nested for a batched cone) and floats, ready for `write_json`.
    """
    return {
        "base": np.asarray(cone.base, dtype=np.float64).tolist(),
        "axis": np.asarray(cone.direction, dtype=np.float64).tolist(),
        "height": np.asarray(cone.height, dtype=np.float64).tolist(),
        "radius": np.asarray(cone.radius, dtype=np.float64).tolist(),
        "apex": np.asarray(cone.apex, dtype=np.float64).tolist(),
    }


def _json_default(value):
    # NumPy and JAX arrays and scalars; anything else is the caller's mistake.
    if hasattr(value, "__array__"):
        return np.asarray(value).tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write `obj` as indented JSON atomically; NumPy and JAX arrays become lists.

    Non-finite floats are written as `NaN` / `Infinity`, as Python's `json` reads them back
    (an unidentified field's standard deviation may be inf).
    """
    text = json.dumps(obj, indent=2, default=_json_default) + "\n"
    write_bytes(path, text.encode("utf-8"))
