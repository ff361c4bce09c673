"""The reported std covers the error: coverage of |error / std| on a small seeded set of scenes
(`benchmarks/bench_coverage.py` measures it over many random ones).

Each scene is one cone seen from one direction, the camera rolled about its line of sight by a
random angle and its principal point moved by up to half a pixel each way: the pixel grid cuts
the silhouette at another angle and place in every scene, while the padded problem sizes stay
the same (one compilation for the set). For a calibrated std, |z| = |error / std| of a
component is within 2 with probability 0.954 and within 3 with 0.997.

Tolerances: the fraction within 2 over n components has a binomial spread of
sqrt(0.954 * 0.046 / n); the components of one fit are correlated (base, height and radius move
together along the slide), so n is taken as half the count, and the bound is three of those
spreads below 0.954. The RMS of z is at least 1 / 1.5 (the issue's "no more than 1.5x what the
spread calls for") less three of its own sampling spreads, 1 / sqrt(2 n). No |z| above 6.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

import conefit

from .test_fit import SIGMA, TRUTH, unit

_render_depth = jax.jit(conefit.render_depth)
_render_mask = jax.jit(conefit.render_mask)
SIZE, FOCAL, DISTANCE = (320, 240), 300.0, 1.0


def rolled_camera(view, roll, shift, distance=DISTANCE, size=SIZE, focal=FOCAL):
    """A camera `distance` from the origin along `view`, looking at it, rolled by `roll`
    radians about its line of sight, its principal point moved by `shift` pixels."""
    d = unit(view)
    a = unit(np.cross(d, [0.0, 0.0, 1.0]))
    b = np.cross(d, a)
    up = math.cos(roll) * b + math.sin(roll) * a
    w, h = size
    return conefit.Camera.look_at(
        distance * d, np.zeros(3), up, focal, focal,
        (w - 1) / 2 + shift[0], (h - 1) / 2 + shift[1], w, h,
    )  # fmt: skip


def components(fit, truth):
    """z = (fit - truth) / std for every component of base, unit axis, height and radius that
    the fit reports determined."""
    z = []
    for name in ("base", "axis", "height", "radius"):
        get = lambda c, std=False, name=name: np.atleast_1d(
            np.asarray(c.direction if name == "axis" and not std else getattr(c, name), float)
        )
        err, s = get(fit.cone) - get(truth), get(fit.std, std=True)
        z.extend((err / s)[np.isfinite(s) & (s > 0)])
    return np.asarray(z)


def assert_covers(z):
    n = len(z)
    n_eff = n / 2
    within2 = float(np.mean(np.abs(z) <= 2))
    rms = float(np.sqrt(np.mean(z**2)))
    floor2 = 0.954 - 3 * math.sqrt(0.954 * 0.046 / n_eff)
    floor_rms = 1 / 1.5 - 3 / math.sqrt(2 * n_eff)
    summary = dict(n=n, within2=within2, rms=rms, max=float(np.abs(z).max()))
    assert within2 >= floor2, (summary, floor2)
    assert rms >= floor_rms, (summary, floor_rms)
    assert np.abs(z).max() <= 6, summary


def test_depth_std_covers_the_error_over_rolls_and_placements():
    """fit_depth, 1 mm noise, 8 rolls and placements of a view with the cap hidden: the std
    covers the error where the pixel grid's cut of the rim sets height, radius and the base
    along the axis. Without the grid's error in the std, 83% of these components were within
    2 std, the RMS of z 2.4 and the worst at 11. (The cap in view, which the depth alone
    calibrates, is measured by bench_coverage.)"""
    rng = np.random.default_rng(20261220)
    z = []
    for _ in range(8):
        cam = rolled_camera((1.0, 0.3, 0.6), rng.uniform(0, 2 * math.pi), rng.uniform(-0.5, 0.5, 2))
        clean = np.asarray(_render_depth(TRUTH, cam))
        hit = clean > 0
        depth = np.where(hit, clean + SIGMA * rng.standard_normal(clean.shape), 0)
        fit = conefit.fit_depth(depth.astype(np.float32), cam)
        assert fit.converged, fit.message
        z.append(components(fit, TRUTH))
    assert_covers(np.concatenate(z))


def test_demo_shows_the_truth_within_its_error_bars():
    """`conefit demo`'s scene (cap hidden, 160x120, 2 mm noise, seed 0, as the command runs it):
    every component of the fit within 2 of its reported std of the truth. Before the grid's
    error was in the std, the base was 0.2 mm off along z at 2.9 of its std (0.07 mm)."""
    from conefit._cli_render import _add_noise, _demo_scene
    from conefit._overlay import render_images

    camera, truth = _demo_scene()
    depth, _ = render_images(truth, camera, capped=True)
    fit = conefit.fit_depth(_add_noise(depth, 2e-3, 0).astype(np.float32), camera)
    assert fit.converged, fit.message
    z = components(fit, truth)
    assert len(z) == 8 and np.abs(z).max() <= 2, z


def test_grid_forces_match_the_grid_moved_exactly(monkeypatch):
    """`_covariance.depth_grid_forces` moves each band pixel's signed distance (read back from
    its residual) along the edge normal (by differences between neighbouring band pixels) and
    rescales its Jacobian row by the sigmoid's slope; the reference moves the band pixels
    themselves, measures their exact signed distances to the fitted silhouette, and
    differentiates the band's cost there (`jax.grad`). The first-order move is exact for a
    straight edge and off by s^2 / (2 R) px for an edge of curvature radius R px (here R > 20
    px, s < 0.71 px: under 0.013 px), so the grid terms they give should agree closely; measured
    here, the std each implies per parameter within 0.8% and the matrices within 1.0%
    (Frobenius); the tolerances, 5% and 10%, leave room for other scenes' curvature."""
    from conefit import _covariance, _fit
    from conefit._render import signed_distance, silhouette

    seen = {}
    cone_jacobian, outcome, grid_forces = (
        _fit.cone_jacobian,
        _fit.depth_outcome,
        _fit.depth_grid_forces,
    )

    def spy_jacobian(model, theta):  # the parameterisation J is in, at the solution
        seen.update(model=model, theta=theta)
        return cone_jacobian(model, theta)

    def spy_outcome(problem, J, res, Jc, cone, data, *rest):
        seen["data"] = data
        return outcome(problem, J, res, Jc, cone, data, *rest)

    def spy_forces(*args, **kwargs):
        seen["forces"] = grid_forces(*args, **kwargs)[0]
        return grid_forces(*args, **kwargs)

    monkeypatch.setattr(_fit, "cone_jacobian", spy_jacobian)
    monkeypatch.setattr(_fit, "depth_outcome", spy_outcome)
    monkeypatch.setattr(_fit, "depth_grid_forces", spy_forces)
    cam = rolled_camera((1.0, 0.3, 0.6), 0.3, (0.2, -0.1))
    clean = np.asarray(_render_depth(TRUTH, cam))
    noise = SIGMA * np.random.default_rng(5).standard_normal(clean.shape)
    conefit.fit_depth(np.where(clean > 0, clean + noise, 0), cam)
    model, data, theta = seen["model"], seen["data"], seen["theta"]

    @jax.jit
    def exact(shift):
        px, py = data.band_px + shift[0], data.band_py + shift[1]

        def half_cost(th):
            sil = silhouette(model.cone(th, th.dtype), data.camera, th.dtype)
            sd = signed_distance(sil, px, py)
            observed = jax.lax.stop_gradient(sd < 0).astype(sd.dtype)
            r = (jax.nn.sigmoid(-sd / data.sigma) - observed) * data.band_w
            return 0.5 * jnp.sum((r * data.silhouette_weight) ** 2)

        return jax.grad(half_cost)(theta)

    reference = np.stack([np.asarray(exact(s)) for s in _covariance.GRID_SHIFTS])
    got = np.asarray(seen["forces"])
    B, B_ref = _covariance.grid_term(got), _covariance.grid_term(reference)
    # The std each parameter's pulls imply, and the whole matrix.
    ratio = np.sqrt(np.diag(B) / np.diag(B_ref))
    frobenius = np.linalg.norm(B - B_ref) / np.linalg.norm(B_ref)
    print("std ratio", ratio, "relative Frobenius", frobenius)
    assert np.all(np.abs(ratio - 1) <= 0.05) and frobenius <= 0.1, (ratio, frobenius)


def test_regression_silhouette_holds_against_centimetre_depth_noise():
    """A small far cone (0.22 m at 2.6 m, 1160 pixels, a pixel 5.2 mm there; cap hidden, so the
    silhouette alone fixes the slide of the base along the cone) under 10 mm depth noise:
    with the band weighted as for 1 mm noise, the depth residuals' bias at the grazing limb
    slid the fitted silhouette half a pixel outward in every draw (radius 2.4-3.4 mm too
    large, 10-14 std). The band's weight now grows with the noise (`_depth_data.band_weight`):
    the radius within a quarter of a pixel's footprint, every component within 3 std.
    The scene is bench_coverage's (seed 11, scene 21), rebuilt here."""
    eye = [-1.0500240670532666, -2.2537685472696607, -0.812704807286803]
    up = [0.23225381855487548, -0.7877493321525466, -0.5705340949144895]
    f32 = lambda x: np.asarray(x, np.float32)
    camera = conefit.Camera.look_at(
        f32(eye), f32([0, 0, 0]), f32(up), f32(500), f32(500), f32(319.5), f32(239.5), 640, 480
    )
    truth = conefit.Cone(
        f32([0.037287804986507064, 0.09620981045193938, -0.03284157020654915]),
        f32([-0.34435410722674326, -0.8885007684582201, 0.30329298258486803]),
        f32(0.216566634194112),
        f32(0.11025814804319681),
    )
    clean = np.asarray(_render_depth(truth, camera), np.float64)
    hit = clean > 0
    footprint = float(np.median(clean[hit])) / 500
    for k in range(3):
        rng = np.random.default_rng([99, k])
        depth = np.where(hit, clean + rng.normal(0, 10e-3, clean.shape), 0).astype(np.float32)
        fit = conefit.fit_depth(depth, camera)
        assert bool(fit.converged), fit.message
        assert abs(float(fit.cone.radius - truth.radius)) < 0.25 * footprint
        z = components(fit, truth)
        assert len(z) == 8 and np.all(np.abs(z) < 3), z
