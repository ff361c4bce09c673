"""The ranking every fitter applies to its candidate starts: cheapest first, less near repeats
(`rank_starts`, `distinct_starts`), at most MAX_STARTS; and a start's camera-frame fields in the
world frame (`to_world`)."""

from __future__ import annotations

import math

import numpy as np

from ._camera import Camera

# Starts tried, best first, until one ends with noise-like residuals: up to 6 of the ranked
# candidates, skipping any that nearly repeat one already taken (`distinct_starts`). Each axis
# gives two candidates (`_cones_given_axes`, `cones_from_widths`), and the few best-ranked can
# all be too short and end in one wrong minimum.
MAX_STARTS = 6


def distinct_starts(ranked, n, fields=lambda c: c):
    """The first `n` of `ranked` (best first; `fields(item)` gives `(base, axis, height,
    radius)`) that do not nearly repeat an earlier pick: the axes within 2 degrees, the apices
    within 2% of the height, heights and radii within 5%. Such twins (one axis found by two
    of the candidates' methods) end in the same minimum, and each would cost a refinement."""
    picked = []
    for cone in ranked:
        b, u, h, r = (np.asarray(x, np.float64) for x in fields(cone))
        u = u / np.linalg.norm(u)
        apex = b + h * u
        if not any(
            u @ u2 > math.cos(math.radians(2))
            and np.linalg.norm(apex - a2) < 0.02 * max(h, h2)
            and abs(h / h2 - 1) < 0.05
            and abs(r / r2 - 1) < 0.05
            for u2, a2, h2, r2 in picked
        ):
            picked.append((u, apex, float(h), float(r)))
            yield cone
            if len(picked) == n:
                return


def to_world(camera: Camera, base_c, u_c):
    """A start's base point and axis direction from `camera`'s frame to the world frame."""
    R = np.asarray(camera.R, np.float64)
    t = np.asarray(camera.t, np.float64)
    return R.T @ (base_c - t), R.T @ u_c


def rank_starts(candidates, costs, n, fields=lambda c: c) -> list:
    """The candidates with a finite cost, cheapest first (ties in their order), less near
    repeats (`distinct_starts`), at most `n`: the starts every fitter tries in turn."""
    ranked = sorted((c, k) for k, c in enumerate(costs) if math.isfinite(c))
    return list(distinct_starts([candidates[k] for _, k in ranked], n, fields))
