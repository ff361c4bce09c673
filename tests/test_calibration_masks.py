"""fit_masks' reported std against its error over placements of the pixel grid (kept apart
from tests/test_calibration.py, whose scenes and tolerances it shares, so that the test run's
two workers share the compile time)."""

from __future__ import annotations

import math

import cv2
import jax.numpy as jnp
import numpy as np

import conefit
from conefit._robust import tukey, tukey_curvature

from .test_calibration import TRUTH, _render_mask, components, rolled_camera


def test_mask_std_matches_the_error_over_placements_of_the_grid():
    """fit_masks, three clean 640x480 views 1.6 m away (rolled at random, then held), the pixel
    grid placed anew 10 times: the RMS of z over the components is within [0.41, 1.39], so the std
    neither misses the error nor is more than 1.5x what it calls for. Tolerance: 10 placements
    of about 3 independent directions each give the RMS a sampling spread of about
    1 / sqrt(2 * 30) = 13%; the bounds are 1 / 1.5 and 1, three of those outside. Measured:
    1.14, max 2.4. Treating the edge points as independent, as the std
    did before the grid's cut of each edge was counted as one error along it
    (`_covariance.mask_grid_forces`), gave 3.1, and a worst |z| of 7.8.
    (Over random geometries the error's distribution has heavier tails than a Gaussian: a
    single placement may land at 4 std; bench_coverage measures that.)"""
    z = _z_over_placements(20261221, 10)
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.41 <= rms <= 1.39 and np.abs(z).max() <= 6, (rms, float(np.abs(z).max()))


def _z_over_placements(seed, placements, edit=None):
    """z of fit_masks on three 640x480 views of TRUTH 1.6 m away, rolled at random and then
    held, the pixel grid placed anew `placements` times; each mask passed through
    `edit(mask, rng)` first where given."""
    rng = np.random.default_rng(seed)
    views = ((1.0, 0.3, 0.6), (-0.6, 0.9, 0.2), (-0.5, -0.9, 0.4))
    rolls = rng.uniform(0, 2 * math.pi, len(views))
    z = []
    for _ in range(placements):
        cams = [
            rolled_camera(v, a, rng.uniform(-0.5, 0.5, 2), 1.6, (640, 480), 500.0)
            for v, a in zip(views, rolls)
        ]
        masks = [np.asarray(_render_mask(TRUTH, c)) for c in cams]
        if edit is not None:
            masks = [edit(m, rng) for m in masks]
        fit = conefit.fit_masks(masks, cams, dtype=jnp.float32)
        assert fit.converged, fit.message
        z.append(components(fit, TRUTH))
    return np.concatenate(z)


def test_tukey_curvature_is_the_reweighted_fits_psi_prime():
    """`tukey_curvature(r) * tukey(r)^2` is the derivative of psi(r) = tukey(r)^2 r, the
    estimating function of a fit re-weighted until its weights settle, against float64 central
    differences with a step h of 1e-6 of the cut-off (truncation ~h^2 ~ 1e-12, rounding
    ~eps |psi| / h ~ 1e-10; the bound 1e-7 is a thousand times that). Checked across the
    weight's support (negative past a third of the cut-off) and 0 beyond it."""
    scale, c = 0.3, 4.685
    r = np.linspace(-1.3, 1.3, 521) * c * scale
    r = r[np.abs(np.abs(r) - c * scale) > 1e-3]  # off the cut-off's kink
    psi = lambda x: tukey(x, scale, c) ** 2 * x
    h = 1e-6 * c * scale
    numeric = (psi(r + h) - psi(r - h)) / (2 * h)
    analytic = tukey_curvature(r, scale, c) * tukey(r, scale, c) ** 2
    assert np.max(np.abs(analytic - numeric)) <= 1e-7, np.max(np.abs(analytic - numeric))
    x = np.abs(r) / (c * scale)
    assert np.all(tukey_curvature(r, scale, c)[(x > 1 / 3 + 1e-9) & (x < 1)] < 0)
    assert np.all(tukey_curvature(r, scale, c)[x > 1] == 0)


def _flip_edge_pixels(mask, fraction, rng):
    """`mask` with `fraction` of its edge pixels (those with a neighbour of the other value)
    flipped at random, as bench_coverage flips them."""
    m = mask.astype(np.uint8)
    edge = cv2.dilate(m, np.ones((3, 3), np.uint8)) != cv2.erode(m, np.ones((3, 3), np.uint8))
    return mask ^ (edge & (rng.random(mask.shape) < fraction))


def test_regression_mask_std_counts_the_reweighting_of_flipped_edge_pixels():
    """fit_masks, the three views above with a tenth of their edge pixels flipped, the grid and
    the flips drawn anew 8 times: the RMS of z within [0.41, 1.39] (the bounds above, 8 fits
    of about 3 independent directions giving a spread of about 1 / sqrt(2 * 24) = 14%).
    Measured: 1.32, max 3.3. The flipped pixels' edge points sit past the sawtooth's reach,
    far out on Tukey's weight; a sandwich whose curvature took each point at its weight, as if
    the weights did not follow the residuals, gave 2.07 and a max of 5.3 (the re-weighted
    fit's curvature: `_robust.tukey_curvature`, `_covariance.mask_grid_forces`)."""
    z = _z_over_placements(20261222, 8, lambda m, rng: _flip_edge_pixels(m, 0.1, rng))
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.41 <= rms <= 1.39 and np.abs(z).max() <= 6, (rms, float(np.abs(z).max()))
