"""A fit as text: the fields with their standard deviations, the rms and the verdict, and a note
on what the standard deviations leave out."""

from __future__ import annotations

import numpy as np

from ._cli_options import FIELDS


def _format_vector(v) -> str:
    """`[+0.12345, -0.00010, ...]`: metres or unit-vector components to five decimals."""
    return "[" + ", ".join(f"{x:+.5f}" for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def format_value(v) -> str:
    """A field's value (a vector or a scalar) as `fit_summary` prints it."""
    v = np.asarray(v, dtype=np.float64)
    return _format_vector(v) if v.ndim else f"{float(v):.5f}"


def fit_summary(record: dict, rms_unit: str = "m") -> list[str]:
    """The fit as lines of text; `rms_unit` "m" (a depth residual, printed in mm) or "px"
    (fit_masks' distance from the observed edges to the fitted silhouette)."""
    std = record["std"]
    units = {"base": " m", "axis": "", "height": " m", "radius": " m"}
    lines = [
        f"{name:<7}{format_value(record[name])} ± {format_value(std[name])}{units[name]}"
        for name in FIELDS
    ]
    lines.append(f"{'apex':<7}{format_value(record['apex'])} m")
    lines.append(
        (
            f"rms {record['rms'] * 1e3:.3f} mm"
            if rms_unit == "m"
            else f"rms {record['rms']:.3f} px (edge distance)"
        )
        + f", {record['steps']} steps, "
        f"converged: {'yes' if record['converged'] else 'no'} ({record['message']})"
    )
    if record["unidentified"]:
        lines.append(f"unidentified: {', '.join(record['unidentified'])}")
    return lines
