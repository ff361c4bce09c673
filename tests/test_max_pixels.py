"""`fit_depth(max_pixels=...)`: the fit on a uniform subsample of the pixels, the fast end of the
speed-accuracy trade (issue 25).

The statistical test uses tests/test_fit_noise.py's 640x480 scene (cap hidden, 1 mm noise, the
pixel grid placed anew each draw); the others tests/test_fit.py's 320x240 scenes, whose
compilations they share.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import conefit
from conefit import _covariance, _depth_data, _linearise, _options, _programs

from .test_fit import HIDDEN, TRUTH, depth_of
from .test_fit_noise import STD_NAMES, placed_noisy_depths


@pytest.fixture(scope="module")
def hidden_scene():
    return depth_of(TRUTH, HIDDEN), HIDDEN


@pytest.mark.parametrize("bad", [_depth_data.COARSE_PIXELS - 1, 0, -5, 2500.0, True, "2000"])
def test_max_pixels_is_checked(bad, hidden_scene):
    depth, cam = hidden_scene
    with pytest.raises(ValueError, match="`max_pixels` must be None or an integer of at least"):
        conefit.fit_depth(depth, cam, max_pixels=bad)


def test_strides_leave_at_most_max_pixels():
    """The fit's stride is the least that leaves at most `max_pixels`; the coarse stage's is
    never finer than the fit's."""
    for n_valid in (300, 1999, 2000, 5000, 21999, 22000, 307200):
        for max_pixels in (None, 2000, 2001, 6000, 10**6):
            coarse, fit = _depth_data.strides(n_valid, max_pixels)
            taken = len(range(0, n_valid, fit))
            if max_pixels is None:
                assert fit == 1
            else:
                assert taken <= max_pixels
                assert fit == 1 or len(range(0, n_valid, fit - 1)) > max_pixels
            assert coarse == max(fit, n_valid // _depth_data.COARSE_PIXELS)


def test_subsample_reads_one_pixel_in_k(hidden_scene):
    """With `max_pixels` at the coarse stage's size, the fit's data are its coarse data:
    one valid pixel in k, in order, and ceil(nb / k) distinct band pixels drawn at random."""
    depth, cam = hidden_scene
    options = _options.FitOptions.resolve(dtype=np.float64)
    build = lambda m: _depth_data.DepthProblem.build(
        depth, cam, options, sigma=1.0, silhouette_weight=5e-5, robust=None, noise=None,
        max_pixels=m,
    )  # fmt: skip
    whole, sub = build(None), build(2000)
    k = sub.fit_stride
    assert k == math.ceil(whole.n_valid / 2000) > 1 and sub.n_fit <= 2000
    assert sub.coarse is sub.data and not sub.has_coarse_stage
    real_d = np.asarray(sub.data.depth_w) > 0
    assert int(real_d.sum()) == sub.n_fit
    np.testing.assert_array_equal(
        np.asarray(sub.data.depth_obs)[: sub.n_fit],
        np.asarray(whole.data.depth_obs)[: whole.n_valid : k],
    )
    band = np.stack([np.asarray(sub.data.band_px), np.asarray(sub.data.band_py)], 1)
    band = band[np.asarray(sub.data.band_w) > 0]
    n_band = int((np.asarray(whole.data.band_w) > 0).sum())
    assert len(band) == math.ceil(n_band / k)
    assert len(np.unique(band, axis=0)) == len(band)
    # Drawn, not every k-th: the rows the lattice would take are not the ones taken.
    lattice = np.stack([np.asarray(whole.data.band_px), np.asarray(whole.data.band_py)], 1)
    assert not np.array_equal(band, lattice[:n_band:k])


def test_band_edges_against_the_band_distances_finite_differences(hidden_scene):
    """`band_edges_at` (the silhouette's exact distances and edge normals, for a band
    subsample) against `band_distances` (the distances read back from the residuals, the
    normals from their differences between neighbouring band pixels) on the whole band."""
    depth, cam = hidden_scene
    options = _options.FitOptions.resolve(dtype=np.float64)
    problem = _depth_data.DepthProblem.build(
        depth, cam, options, sigma=1.0, silhouette_weight=5e-5, robust=None, noise=None
    )
    data = problem.data
    model = problem.model(TRUTH, options.free)
    theta = _programs.initial_at(model, options.param_dtype)
    res = _linearise.depth_residuals_at(model, data, theta)
    nd, nb = len(data.depth_obs), len(data.band_px)
    rows, cols = problem.obs.band_rc
    sd, nx, ny = _covariance.band_distances(
        res[2 * nd : 2 * nd + nb], np.asarray(data.band_obs, np.float64), rows, cols,
        problem.obs.band.shape, 1.0, problem.silhouette_weight,
    )  # fmt: skip
    exact = [np.asarray(a, np.float64) for a in _programs.band_edges_at(TRUTH, data)]
    live = np.asarray(data.band_w) > 0
    # The residuals give the distance back to the float64 rounding of the sigmoid's inverse.
    np.testing.assert_allclose(exact[0][live], sd[live], atol=1e-6)
    # Central differences of a distance field whose edge has a curvature radius above 30 px are
    # exact to well under 0.1 degree; at the band's border a pixel lacks the neighbours along
    # one axis and its finite-difference normal is off by up to tens of degrees (the 10% worst
    # here by more than 9). The exact normals agree with the interior's.
    cos = exact[1][live] * nx[live] + exact[2][live] * ny[live]
    assert np.quantile(cos, 0.25) > math.cos(math.radians(0.1)), np.quantile(cos, 0.25)


N_DRAWS = 64
MAX_PIXELS = 2000


@pytest.fixture(scope="module")
def subsample_draws():
    """N_DRAWS seeded draws of 1 mm noise on CRB_CAMERA's scene (18533 cone pixels), the grid
    placed anew each draw (tests/test_fit_noise.py's `noise_draws`), each fitted with no init
    on MAX_PIXELS of its pixels: per draw base (3), unit axis (3), height, radius, and their
    reported std."""
    rows, stds, failed = [], [], []
    for k, (cam, noisy) in enumerate(placed_noisy_depths(N_DRAWS, 20261221, 20261222)):
        fit = conefit.fit_depth(noisy.astype(np.float32), cam, max_pixels=MAX_PIXELS)
        if not fit.converged:
            failed.append((k, fit.message))
        c, s = fit.cone, fit.std
        rows.append(np.concatenate([c.base, c.direction, [c.height, c.radius]]))
        stds.append(np.concatenate([s.base, s.axis, [s.height, s.radius]]))
    return dict(rows=np.array(rows, np.float64), stds=np.array(stds, np.float64), failed=failed)


@pytest.mark.slow
def test_max_pixels_error_bars_cover_the_error(subsample_draws):
    """On MAX_PIXELS of the scene's pixels every draw converges, and the reported std of each
    field is within 30% of the observed spread (tests/test_fit_noise.py's tolerance for the
    whole image's fit; a 64-draw sample std scatters by 1 / sqrt(2 * 63) = 9% about the true
    one), with the RMS of (error / std) over every component between 0.75 and 1.3 (its 512
    components come from 64 draws, each draw's correlated)."""
    assert not subsample_draws["failed"], subsample_draws["failed"]
    rows, stds = subsample_draws["rows"], subsample_draws["stds"]
    truth = np.concatenate([TRUTH.base, TRUTH.direction, [TRUTH.height, TRUTH.radius]])
    spread = np.std(rows, axis=0, ddof=1)
    ratio = stds.mean(axis=0) / spread - 1
    print("std / spread - 1:", dict(zip(STD_NAMES, ratio.round(3))))
    assert np.all(np.abs(ratio) <= 0.3), dict(zip(STD_NAMES, ratio.round(3)))
    z = (rows - truth) / stds
    rms_z = float(np.sqrt(np.mean(z**2)))
    assert 0.75 <= rms_z <= 1.3, rms_z
