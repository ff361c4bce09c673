"""What a depth image's values say of its noise: the noise level from second differences
(`image_noise`), the rounding step of depths stored on a grid (`depth_step`), the misfit of
residuals against that level (`depth_misfit`), and whether a plane explains the depth
(`is_planar`)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ._observation import Observation


# Below this many valid pixels the noise estimate is not trusted (`_verdict.DEPTH`): such a
# fit must explain the depth to a thousandth of the estimated noise level, as the right cone
# does on a noise-free image, to count as converged. 300 is a ~17x17-pixel object: on smaller
# ones the image's noise estimate is the surface's curvature, and wrong minima pass the misfit
# test (tests/test_init.py::test_regression_small_object_keeps_the_best_of_its_starts).
MIN_CONVERGED_PIXELS = 300


# `depth_step`: the most levels a grid of depth steps is taken for (a 16-bit image's), the
# points it reads, and how far (in steps) a depth may lie from the grid.
_STEP_MAX_LEVELS = 65536
_STEP_SAMPLES = 20000
_STEP_TOLERANCE = 0.02


def depth_step(z) -> float:
    """The rounding step of depths `z` (valid, > 0) stored on a grid, or 0 if they are not on
    one: a grid of depth (a 16-bit PNG read with a depth scale s: step 1 / s), or of inverse
    depth (a stereo sensor's disparity d = f B / z rounded to 1/k pixel: steps of z^2 / (k f B)
    in depth, taken at the median depth). See `_grid_step`."""
    z = np.asarray(z, np.float64)
    if len(z) > _STEP_SAMPLES:
        z = z[:: len(z) // _STEP_SAMPLES]
    levels = np.unique(z)
    step = _grid_step(levels, len(z))
    if step == 0 and len(z) and np.all(z > 0):
        # np.unique(1 / z) from z's own levels: 1 / x is monotone in floating point too, so
        # the reversed reciprocals are sorted, and only their repeats need to go.
        inverse = 1 / levels[::-1]
        inverse = inverse[np.concatenate([[True], inverse[1:] != inverse[:-1]])]
        step = _grid_step(inverse, len(z)) * float(np.median(z)) ** 2
    return step


def _grid_step(levels, n) -> float:
    """The step q of the grid that n values lie on (`levels`: their distinct values, sorted),
    every one of them a + k q for an integer k (k up to 65535), or 0 if they are not on one.
    The step is read from the gaps between distinct values: their mean among those under 1.5x
    the least (a float32 copy rounds each level by up to 6e-8 relative, 1e-4 of a millimetre
    step at 1 m and 1e-3 of a 0.1 mm one; the mean of adjacent gaps telescopes, where their
    median is off by one rounding), then a line through (k, level) fixes it; the levels must
    lie within _STEP_TOLERANCE steps of that line. Values with float noise have a least gap
    near their rounding, and more than 65536 such gaps across their span: 0."""
    if len(levels) == 2 and n >= 20:
        return float(levels[1] - levels[0])  # a flat patch square to the view, in two steps
    if len(levels) < 3:
        return 0.0
    gaps = np.diff(levels)
    gap = float(gaps.min())
    span = float(levels[-1] - levels[0])
    if not (gap > 0 and span / gap < _STEP_MAX_LEVELS):
        return 0.0
    q0 = float(np.mean(gaps[gaps < 1.5 * gap]))
    k = np.round((levels - levels[0]) / q0)
    q, a = np.polyfit(k, levels, 1)
    if not q > 0:
        return 0.0
    off = np.abs(levels - (a + q * k)) / q
    return float(q) if float(off.max()) < _STEP_TOLERANCE else 0.0


def image_noise(depth, valid) -> float:
    """The depth image's own noise level, from second differences along rows and columns
    (var(z[i-1] - 2 z[i] + z[i+1]) = 6 sigma^2 for white noise on a surface whose curvature
    is negligible at the pixel scale), with a median against edges and creases."""
    d2 = []
    for z, v in ((depth, valid), (depth.T, valid.T)):
        ok = v[:, :-2] & v[:, 1:-1] & v[:, 2:]
        d2.append((z[:, :-2] - 2 * z[:, 1:-1] + z[:, 2:])[ok])
    d2 = np.concatenate(d2)
    return 1.4826 * float(np.median(np.abs(d2))) / math.sqrt(6) if len(d2) else 0.0


def depth_misfit(res, weights, noise) -> float:
    """rms of the depth residuals over the image's own noise level (`image_noise`): about 1
    (or less, for noise-free images) when the model explains the data; a wrong minimum leaves
    residuals far above the noise. Robust fits count only the pixels they kept."""
    res = np.asarray(res, np.float64)
    if weights is not None:
        keep = np.asarray(weights) > 0.5
        res = res[keep] / np.sqrt(np.asarray(weights)[keep])
    if len(res) == 0:
        return np.inf
    rms = float(np.sqrt(np.mean(res**2)))
    floor = 1e3 * np.finfo(np.float32).eps * float(np.median(np.abs(res)) + 1e-300)
    return rms / max(noise, floor, 1e-300)


# Depth explained by a plane to within this many times the image's noise (`depth_misfit`) is a
# disc seen alone (or any flat patch): a flat cone of any small height fits it as well as the
# cap of any cone, so neither the height nor which way the axis points is determined.
_PLANE_MISFIT = 1.5
# The plane tests read a uniform subsample of about this many valid pixels (`disc_start` four
# times as many): a plane's three parameters need no more.
PLANE_SAMPLES = 6000


def is_planar(obs: Observation, refit: bool = False) -> bool:
    """Whether a plane explains the valid depths as well as noise allows (see _PLANE_MISFIT):
    the plane of least perpendicular distance through a subsample of the points (`refit`:
    then refitted to the 90% nearest it), its depth along each pixel's ray, and the rms of the
    90% smallest depth residuals. Both answers come from one pass (the refit's first plane is
    the plain test's), kept on `obs`: `fit_depth` asks for both."""
    if obs.planar is None:
        obs.planar = _plane_tests(obs)
    return obs.planar[refit]


def _plane_tests(obs: Observation) -> tuple[bool, bool]:
    """`is_planar(obs)` and `is_planar(obs, refit=True)`."""
    vi, ui = obs.valid_rc
    if len(vi) < 3:
        return False, False
    step = max(1, len(vi) // PLANE_SAMPLES)
    vi, ui = vi[::step], ui[::step]
    z = obs.depth[vi, ui]
    rays = np.stack([obs.ray_x[vi, ui], obs.ray_y[vi, ui], np.ones_like(z)], 1)
    p = rays * z[:, None]
    keep = np.ones(len(z), bool)
    out = []
    for _ in range(2):
        # The refit: a second fit to the 90% of the points nearest the first plane, as outlier
        # depths (5% of the pixels at random depths) tilt a least-squares plane; it passes a
        # cone whose lateral surface covers under a tenth of the pixels too.
        centre = p[keep].mean(0)
        n = np.linalg.svd(p[keep] - centre, full_matrices=False)[2][2]
        along = rays @ n
        if not np.all(np.abs(along) > 1e-12):
            break  # a plane through the camera: not a plane seen
        res = np.abs(z - (centre @ n) / along)
        keep = res <= np.quantile(res, 0.9)
        best = np.sort(res)[: max(1, int(0.9 * len(res)))]
        out.append(bool(depth_misfit(best, None, obs.noise) <= _PLANE_MISFIT))
    return tuple(out + [False] * (2 - len(out)))
