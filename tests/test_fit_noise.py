"""`conefit.fit_depth` under sensor noise against the Cramer-Rao bound (issue 4, target 3):
50 draws of 1 mm noise on a 640x480 image, the RMS error of each depth-determined parameter
against its bound, and the reported std against the observed spread.

Kept apart from tests/test_fit.py (whose module docstring states the scenes and tolerances)
so that the test run's two worker processes (pytest-xdist, one file a worker) share the
fitting tests' compile time evenly: this file's 50 fits are about a third of it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import conefit

from .test_fit import SIGMA, TRUTH, camera, footprint, opening_angle, unit

CRB_CAMERA = camera((1.0, 0.3, 0.6), 1.0, f=500.0, size=(640, 480))  # 18533 cone pixels
N_DRAWS = 50
_render = jax.jit(conefit.render_depth)


def render_at(cone, cam):
    return np.asarray(_render(cone, cam))


def _tangent_basis(u):
    e1 = unit(np.cross(u, [0.0, 1.0, 0.0]))
    return np.stack([e1, np.cross(u, e1)], axis=1)  # (3, 2)


def _crb_cone(theta, u0, basis):
    """theta = (apex (3), axis tangent (2), opening angle, height) -> Cone."""
    apex, delta, alpha, h = theta[:3], theta[3:5], theta[5], theta[6]
    u = u0 + basis @ delta
    u = u / jnp.linalg.norm(u)
    return conefit.Cone(apex - h * u, u, h, h * jnp.tan(alpha))


def _parts(cone, cam):
    """`conefit.intersect`'s part for every pixel's world ray."""
    x, y = cam.pixel_rays(jnp.float64)
    d_cam = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)
    directions = cam.rotate_to_world(d_cam)
    origin = cam.camera_to_world(jnp.zeros(3))
    return conefit.intersect(cone, origin, directions).part


@pytest.fixture(scope="module")
def crb():
    """The Cramer-Rao bound of (apex, axis tangent, opening angle) for CRB_CAMERA, computed
    here from `render_depth` alone.

    J is the float64 depth Jacobian w.r.t. theta = (apex, axis tangent, alpha, height) over
    every pixel that keeps its surface part when each parameter moves by +-1e-6 (relative to
    its scale): the pixels where depth is a smooth function of the parameters. With the cap
    hidden the height column is zero (sliding the base along the infinite cone changes no
    lateral depth), so the bound is the marginal one of the other six: sigma^2 (J6^T J6)^-1.
    """
    u0 = np.asarray(TRUTH.direction)
    basis = _tangent_basis(u0)
    theta0 = np.concatenate(
        [np.asarray(TRUTH.apex), [0.0, 0.0], [opening_angle(TRUTH)], [float(TRUTH.height)]]
    )
    depth_fn = jax.jit(lambda th: conefit.render_depth(_crb_cone(th, u0, basis), CRB_CAMERA))
    parts_fn = jax.jit(lambda th: _parts(_crb_cone(th, u0, basis), CRB_CAMERA))
    part0 = np.asarray(parts_fn(theta0))
    keep = part0 > 0
    scales = np.array(
        [float(TRUTH.height)] * 3 + [1.0, 1.0, opening_angle(TRUTH), float(TRUTH.height)]
    )
    for i in range(7):
        for sign in (1, -1):
            th = theta0.copy()
            th[i] += sign * 1e-6 * scales[i]
            keep &= np.asarray(parts_fn(th)) == part0
    assert np.all(part0[keep] == 1)  # the cap is hidden: every kept pixel is lateral
    J = np.asarray(
        jax.jit(jax.jacfwd(lambda th: conefit.render_depth(_crb_cone(th, u0, basis), CRB_CAMERA)))(
            theta0
        )
    )
    J = J[keep]
    norms = np.linalg.norm(J, axis=0)
    assert norms[6] <= 1e-9 * norms[:6].min(), norms  # height is not depth-determined
    cov = SIGMA**2 * np.linalg.inv(J[:, :6].T @ J[:, :6])
    depth0 = np.asarray(depth_fn(theta0))
    return dict(
        bound=np.sqrt(np.diag(cov)),
        basis=basis,
        depth=depth0,
        n_kept=int(keep.sum()),
        n_hit=int((part0 > 0).sum()),
    )


def placed_noisy_depths(draws, noise_seed, placement_seed):
    """`draws` (camera, depth) pairs of CRB_CAMERA's scene: 1 mm of seeded noise on its
    pixels, the pixel grid placed anew in each (the principal point moved by up to half a pixel
    each way, seeded)."""
    rng = np.random.default_rng(noise_seed)
    placement = np.random.default_rng(placement_seed).uniform(-0.5, 0.5, (draws, 2))
    for k in range(draws):
        cam = dataclasses.replace(
            CRB_CAMERA, cx=CRB_CAMERA.cx + placement[k, 0], cy=CRB_CAMERA.cy + placement[k, 1]
        )
        depth0 = render_at(TRUTH, cam)
        yield cam, np.where(depth0 > 0, depth0 + SIGMA * rng.standard_normal(depth0.shape), 0.0)


@pytest.fixture(scope="module")
def noise_draws(crb):
    """50 seeded draws of 1 mm noise on CRB_CAMERA's image (cap hidden), each with the pixel
    grid placed anew (the principal point moved by up to half a pixel each way, in the camera
    that renders and the one that fits: the same cone, cut by the grid elsewhere), each
    fitted with no init. Per draw: apex (3), axis components along the truth's tangent basis
    (2), opening angle, height, radius, base (3), unit axis (3); and the reported std of base
    (3), axis (3), height and radius. (The bound, computed at the unmoved grid, changes by
    far less than the tests' tolerances under a half-pixel move.)"""
    basis = crb["basis"]
    rows, stds, failed = [], [], []
    for k, (cam, noisy) in enumerate(placed_noisy_depths(N_DRAWS, 20240604, 20261220)):
        # float32, as a sensor delivers it (and twice as fast): its rounding, ~6e-8 m at 1 m,
        # is 1e-4 of the noise, far below what the bound comparison can see.
        fit = conefit.fit_depth(noisy.astype(np.float32), cam)
        if not fit.converged:
            failed.append((k, fit.message))
        c = fit.cone
        u = np.asarray(c.direction)
        rows.append(
            np.concatenate(
                [
                    np.asarray(c.apex),
                    u @ basis,
                    [opening_angle(c)],
                    [float(c.height), float(c.radius)],
                    np.asarray(c.base),
                    u,
                ]
            )
        )
        s = fit.std
        stds.append(
            np.concatenate(
                [np.asarray(s.base), np.asarray(s.axis), [float(s.height), float(s.radius)]]
            )
        )
    return dict(rows=np.array(rows), stds=np.array(stds), failed=failed)


@pytest.mark.slow
def test_noise_cramer_rao(crb, noise_draws):
    """1 mm noise, 640x480, f = 500, cone about 1 m away, cap hidden, 50 seeded draws, no init
    (about 2-5 s a fit on a loaded 2-core machine: this test takes minutes; `-m "not slow"`
    skips it).

    - Depth-determined (apex x/y/z, the axis's components along the truth's tangent basis,
      opening angle): RMS error <= 1.5 x the CRB (issue 4). With 50 draws an efficient
      estimator's sample RMS has a relative spread of about 1/sqrt(2 * 50) = 10%, so 1.5x is
      five of those above the bound.
    - Silhouette-determined (height, radius): RMS error <= a quarter of a pixel's footprint at
      the base centre's depth (issue 4).
    """
    rows = noise_draws["rows"]
    assert not noise_draws["failed"], noise_draws["failed"]
    truth = np.concatenate(
        [
            np.asarray(TRUTH.apex),
            [0.0, 0.0],
            [opening_angle(TRUTH)],
            [float(TRUTH.height), float(TRUTH.radius)],
        ]
    )
    rms = np.sqrt(np.mean((rows[:, :8] - truth) ** 2, axis=0))
    ratio = rms[:6] / crb["bound"]
    names = ["apex x", "apex y", "apex z", "axis t1", "axis t2", "angle"]
    fp = footprint(TRUTH, CRB_CAMERA)
    print(
        "RMS / CRB:",
        dict(zip(names, ratio.round(3))),
        "height, radius RMS / footprint:",
        (rms[6:8] / fp).round(4),
    )
    assert np.all(ratio <= 1.5), dict(zip(names, ratio.round(3)))
    assert rms[6] <= 0.25 * fp, (rms[6], fp)
    assert rms[7] <= 0.25 * fp, (rms[7], fp)


def _std_vs_spread(noise_draws):
    """Reported std (mean over the draws) / observed spread (sample std over the draws) - 1
    for base x/y/z, axis x/y/z, height, radius: the fields `FitResult.std` reports (it has no
    apex or opening angle)."""
    rows, stds = noise_draws["rows"], noise_draws["stds"]
    observed = np.std(np.concatenate([rows[:, 8:14], rows[:, 6:8]], axis=1), axis=0, ddof=1)
    return stds.mean(axis=0) / observed - 1


STD_NAMES = ["base x", "base y", "base z", "axis x", "axis y", "axis z", "height", "radius"]


@pytest.mark.slow
def test_noise_reported_std_depth_determined(noise_draws):
    """Issue 4: the reported std within 30% of the observed spread. The sample std of 50 draws
    itself scatters by about 10%, so 30% is three of those. Here the fields whose spread the
    depth residuals set: base x and y (the axis is nearly along z, so the slide moves them by
    only 0.1 of the height's) and the three axis components."""
    rel = _std_vs_spread(noise_draws)
    pick = [0, 1, 3, 4, 5]
    assert np.all(np.abs(rel[pick]) <= 0.3), {STD_NAMES[i]: round(float(rel[i]), 3) for i in pick}


@pytest.mark.slow
def test_noise_reported_std_silhouette_determined(noise_draws):
    """Base z, height and radius, which the silhouette sets: the reported std (mean over the
    draws) against the RMS error about the truth over the noise and the grid's placement, at
    least 1 / 1.3 of it (the sample's 10% scatter three times: the std covers the error) and
    at most 1.5x (no more than the error calls for). Measured over these 50 draws: 1.05x for
    base z, 1.04x for height and radius. (Against the draws' spread alone the std is 1.2-1.34x:
    the grid's error has a part the placements share, a bias, which the std counts.)

    Three parts of the fit meet it. The covariance counts the band residuals' error as the
    pixel grid's cut of the rim (`_covariance.grid_term`), not as noise of their own variance
    (which gives 1.7x / 5.6x / 11.5x the spread of height / radius / base z over noise draws at
    one placement); with the band's own curvature in the Hessian (without it, 1.5-1.6x). And
    float32 fits are polished along h (`_polish.polished_linearisation`): unpolished, they stop
    anywhere in a slab along h that the float32 loss cannot resolve, a spread 3.6x / 9.4x / 17x
    the float64 fits'."""
    rows, stds = noise_draws["rows"], noise_draws["stds"]
    fitted = np.stack([rows[:, 10], rows[:, 6], rows[:, 7]], axis=1)  # base z, height, radius
    truth = np.array([float(TRUTH.base[2]), float(TRUTH.height), float(TRUTH.radius)])
    rms = np.sqrt(np.mean((fitted - truth) ** 2, axis=0))
    ratio = stds[:, [2, 6, 7]].mean(axis=0) / rms
    names = ("base z", "height", "radius")
    assert np.all((ratio >= 1 / 1.3) & (ratio <= 1.5)), dict(zip(names, ratio.round(3)))


@pytest.mark.slow
def test_float32_height_polished_to_float64(crb):
    """A float32 fit's height is polished to within 0.25 std of the float64 fit of the image.

    Unpolished, a float32 fit stops anywhere in a slab along the height slide that its loss
    cannot resolve: on draw 26 of `noise_draws` 95 um from the float64 fit of the same image,
    2.7x the height's std (35 um). Polished (`_polish.polished_linearisation`), the gap
    measured over 11 of the draws is 0.037 of the height's std rms (about 1.3 um). Tolerance:
    0.25 of the float64 fit's reported std of height, which the tests above check against the
    spread over draws."""
    depth0 = crb["depth"]
    hit = depth0 > 0
    rng = np.random.default_rng(20240604)  # noise_draws' generator: draw 26
    for _ in range(27):
        noisy = np.where(hit, depth0 + SIGMA * rng.standard_normal(depth0.shape), 0.0)
    f64 = conefit.fit_depth(noisy, CRB_CAMERA)
    f32 = conefit.fit_depth(noisy.astype(np.float32), CRB_CAMERA)
    assert f64.converged and f32.converged, (f64.message, f32.message)
    gap = abs(float(f32.cone.height) - float(f64.cone.height))
    assert gap <= 0.25 * float(f64.std.height), (gap, float(f64.std.height))


@pytest.mark.slow
def test_regression_no_draw_reports_an_outlier_std(noise_draws):
    """No draw reports a std of base z, height or radius over twice the draws' median.

    In draws 40 and 49 of the 50 one rim pixel's ray grazes the model at the solution: its
    depth derivative in log h is 0.52 (at most 5e-7 for every other pixel). Counted in the
    covariance, that one pixel would "measure" the height, and the std of base z, height and
    radius would be 98x, 22x and 57x the other draws' while the fitted cones are as close as
    theirs; `_covariance.without_lone_pixels` leaves such pixels out. Over the other draws
    these stds range over 0.65-1.15x their median, so 2x is well clear of that and far below
    22x."""
    stds = noise_draws["stds"]
    for i in (2, 6, 7):
        ratio = stds[:, i] / np.median(stds[:, i])
        assert ratio.max() <= 2.0, (STD_NAMES[i], int(np.argmax(ratio)), float(ratio.max()))
