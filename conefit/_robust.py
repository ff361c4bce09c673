"""Robust weights of residuals: the scale estimate and the weight functions every fitter uses."""

from __future__ import annotations

import math

import numpy as np

# Tukey's biweight constant of 95% efficiency under Gaussian noise, in residual scales.
TUKEY_EFFICIENT = 4.685
# Huber's and Cauchy's constants of 95% efficiency.
_HUBER = 1.345
_CAUCHY = 2.385


def median(a) -> float:
    """`np.median` of a 1-D array, the same number (NaN if any is), without its generic
    machinery (the starts take about a thousand medians of a thousand residuals)."""
    m = len(a)
    if m == 0 or np.isnan(a).any():
        return math.nan
    k = m // 2
    part = np.partition(a, k)  # one pivot: every entry before k is at most part[k]
    if m % 2:
        return float(part[k])
    return float((part[:k].max() + part[k]) / 2)


def robust_scale(res, floor, step=1) -> float:
    """The residuals' scale, 1.4826 times their median absolute value (the standard deviation
    for Gaussian residuals), from every `step`-th of them, at least `floor`."""
    return max(1.4826 * median(np.abs(np.asarray(res)[::step])), floor)


def tukey(res, scale, c) -> np.ndarray:
    """Tukey's biweight of `res` at `c` scales: 1 at 0, 0 from c scales on."""
    x = np.abs(res) / (c * scale)
    return np.where(x < 1, (1 - x**2) ** 2, 0.0)


def tukey_curvature(res, scale, c) -> np.ndarray:
    """How much each residual's row of J^T J counts in the curvature of a fit re-weighted by
    `tukey(res, scale, c)` until the weights settle: psi'(r) / w(r)^2, with w Tukey's weight.

    The solver minimises sum (w r)^2 at fixed weights, so the settled fit solves
    sum psi(r_i) j_i = 0 with psi(r) = w(r)^2 r, and its sensitivity to the data is that of
    this M-estimator: psi'(r) = w^2 (1 - 9 x^2) / (1 - x^2), x = |r| / (c scale). A residual
    far out on the weight's slope counts less than its weight says (negative beyond x = 1/3:
    moving the fit towards it lowers its weight faster than it closes the gap), and 0 from
    c scales on."""
    x = np.abs(res) / (c * scale)
    return np.where(x < 1, (1 - 9 * x**2) / np.maximum(1 - x**2, 1e-300), 0.0)


def irls_weights(res, scale_floor):
    """Tukey weights at 3 scales, the scale from about a thousand of the residuals (within a
    few per cent of the full median, all that a cut-off at 3 scales needs): the starts'
    plane and line fits."""
    return tukey(res, robust_scale(res, scale_floor, max(1, len(res) // 1000)), 3)


def robust_weights(kind, res):
    """`fit_depth(robust=kind)`'s weights of the depth residuals: "huber" or "cauchy"."""
    x = np.abs(res) / robust_scale(res, 1e-12)
    if kind == "huber":
        return np.where(x <= _HUBER, 1.0, _HUBER / np.maximum(x, 1e-300))
    return 1 / (1 + (x / _CAUCHY) ** 2)
