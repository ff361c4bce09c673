"""fit_masks' reported std against its error over placements of the pixel grid (kept apart
from tests/test_calibration.py, whose scenes and tolerances it shares, so that the test run's
two workers share the compile time)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

import conefit

from .test_calibration import TRUTH, _render_mask, components, rolled_camera


def test_mask_std_matches_the_error_over_placements_of_the_grid():
    """fit_masks, three clean 640x480 views 1.6 m away (rolled at random, then held), the pixel
    grid placed anew 10 times: the RMS of z over the components is within [0.41, 1.39], so the std
    neither misses the error nor is more than 1.5x what it calls for. Tolerance: 10 placements
    of about 3 independent directions each give the RMS a sampling spread of about
    1 / sqrt(2 * 30) = 13%; the bounds are 1 / 1.5 and 1, three of those outside. Measured:
    1.36 (the std a little small here). Treating the edge points as independent, as the std
    did before the grid's cut of each edge was counted as one error along it
    (`_covariance.mask_grid_forces`), gave 3.1, and a worst |z| of 7.8.
    (Over random geometries the error's distribution has heavier tails than a Gaussian: a
    single placement may land at 4 std; bench_coverage measures that.)"""
    rng = np.random.default_rng(20261221)
    views = ((1.0, 0.3, 0.6), (-0.6, 0.9, 0.2), (-0.5, -0.9, 0.4))
    rolls = rng.uniform(0, 2 * math.pi, len(views))
    z = []
    for _ in range(10):
        cams = [
            rolled_camera(v, a, rng.uniform(-0.5, 0.5, 2), 1.6, (640, 480), 500.0)
            for v, a in zip(views, rolls)
        ]
        masks = [np.asarray(_render_mask(TRUTH, c)) for c in cams]
        fit = conefit.fit_masks(masks, cams, dtype=jnp.float32)
        assert fit.converged, fit.message
        z.append(components(fit, TRUTH))
    z = np.concatenate(z)
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.41 <= rms <= 1.39 and np.abs(z).max() <= 6, (rms, float(np.abs(z).max()))
