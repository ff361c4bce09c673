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


# Rows up to this long take their medians from one sort of the batch (`median_rows`); longer
# ones each from a partition of its own entries (a sort of every padded row costs more than the
# loop).
_SORT_MEDIAN_ROWS = 512


def median_rows(values, mask):
    """Each row's median of its entries where `mask`, for a (K, M) batch (`median` row by row:
    NaN where one of them is NaN or there are none)."""
    if values.shape[-1] > _SORT_MEDIAN_ROWS:
        return np.array([median(row[m]) for row, m in zip(values, mask)])
    count = mask.sum(-1)
    nan = np.isnan(np.where(mask, values, 0.0)).any(-1) | (count == 0)
    s = np.sort(np.where(mask, values, np.inf), axis=-1)
    k = (count // 2)[..., None]
    hi = np.take_along_axis(s, k, -1)[..., 0]
    lo = np.take_along_axis(s, np.maximum(k - 1, 0), -1)[..., 0]
    return np.where(nan, np.nan, np.where(count % 2 == 1, hi, (lo + hi) / 2))


# The standard deviation of Gaussian residuals over their median absolute value.
_MAD_TO_STD = 1.4826
# `irls_weights` takes its scale from about this many of the residuals.
_IRLS_SAMPLE = 1000


def robust_scale(res, floor, step=1) -> float:
    """The residuals' scale, _MAD_TO_STD times their median absolute value (the standard
    deviation for Gaussian residuals), from every `step`-th of them, at least `floor`."""
    return max(_MAD_TO_STD * median(np.abs(np.asarray(res)[::step])), floor)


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
    return tukey(res, robust_scale(res, scale_floor, max(1, len(res) // _IRLS_SAMPLE)), 3)


def irls_weights_rows(res, mask, scale_floor):
    """`irls_weights` of each row's residuals where `mask`, for a (K, M) batch (0 elsewhere):
    the scale from every max(1, count // _IRLS_SAMPLE)-th of a row's residuals in `mask`."""
    step = np.maximum(1, mask.sum(-1) // _IRLS_SAMPLE)[..., None]
    sampled = mask & ((np.cumsum(mask, -1) - 1) % step == 0)
    scale = np.maximum(_MAD_TO_STD * median_rows(np.abs(res), sampled), scale_floor)
    return np.where(mask, tukey(res, scale[..., None], 3), 0.0)


def robust_weights(kind, res):
    """`fit_depth(robust=kind)`'s weights of the depth residuals: "huber" or "cauchy"."""
    x = np.abs(res) / robust_scale(res, 1e-12)
    if kind == "huber":
        return np.where(x <= _HUBER, 1.0, _HUBER / np.maximum(x, 1e-300))
    return 1 / (1 + (x / _CAUCHY) ** 2)
