"""A fit as text: the fields with their standard deviations, the rms and the verdict, and a note
on what the standard deviations leave out."""

from __future__ import annotations

import jax.numpy as jnp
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


def grid_note(cone, camera) -> str | None:
    """A line on what the ± leaves out, for a fit whose cap the camera does not see: height,
    radius and the base along the axis then come from the silhouette alone, and where the pixel
    grid cuts the rim is a fixed error (the same in every noise draw) that `FitResult.std` does
    not cover: up to ~0.1 of a pixel's footprint at the base, as tests/test_fit.py's
    noise-free fits show. Pinned by tests/test_cli.py::test_demo_grid_note."""
    base = np.asarray(cone.base, np.float64)
    axis = np.asarray(cone.axis, np.float64)
    centre = np.asarray(camera.center, np.float64)
    if not (centre - base) @ axis > 0:  # the camera is on the base's side: the cap is seen
        return None
    z = float(np.asarray(camera.world_to_camera(jnp.asarray(base)))[2])
    if not z > 0:
        return None
    footprint = z / float(camera.fx)
    return (
        f"(± is the spread the depth noise leaves. The cap is hidden: height, radius and the base "
        f"along the axis come from the silhouette, and where the pixel grid cuts the rim adds a "
        f"fixed error of up to ~0.1 px, {0.1 * footprint * 1e3:.2g} mm here, "
        "that ± does not include.)"
    )
