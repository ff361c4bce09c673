"""Failure detection: `fit_depth` on adversarial scenes never answers `converged=True` with a
wrong cone. For each scene it must return the right cone within the tolerances below, or say
that it did not converge (`converged=False`, with what is unidentified where it knows), or
refuse with a ValueError naming `depth`. Where the honest outcome is known, the test asks for
it.

One camera model for every scene, the 320x240, f = 250 one of tests/test_fit.py, and scenes
placed so that most of them (plane, outliers, two cones) fall in the same
padded pixel buckets (2048 < n <= 3072 valid pixels and band pixels) as test_fit.py's scenes:
they share its solver compilation. The along-the-axis scene (2048, 2048), the cut one (3072,
1536) and the few-pixel cone (256, 256) compile once each; the needle is refused before the
solver.

Tolerances for a converged fit of a noise-free float64 image, issue 4's targets: apex, axis
and opening angle to 1e-6 relative (apex relative to the height; the axis error is an angle,
radians), height and radius to 0.25 of a pixel's footprint at the base centre's depth (where
the pixel grid cuts the rim; RESULTS.md's fitting target). tests/test_fit.py holds its own
scenes to 0.1 footprint; the view along the axis here lands at 0.18.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import conefit
from conefit._disc import disc_height_bound
from conefit._noise import is_planar
from conefit._observation import observe_depth

# The scenes of tests/test_fit.py: its 320x240 camera, its cone, its cap-hidden view (2837 cone
# pixels, 2109 band pixels).
from .test_fit import HIDDEN, TRUTH, H, W, camera, depth_of, footprint, unit  # noqa: E402


def buckets(depth, cam):
    obs = observe_depth(depth, cam, 1.0)
    return int(obs.valid.sum()), int(obs.band.sum())


def fit_or_refusal(depth, cam, **kwargs):
    """The FitResult, or the ValueError's message (which must name `depth`)."""
    try:
        return conefit.fit_depth(depth, cam, **kwargs)
    except ValueError as err:
        assert "`depth`" in str(err), err
        return str(err)


def errors(fit_cone, truth):
    u_fit, u_true = np.asarray(fit_cone.direction), np.asarray(truth.direction)
    angle = lambda c: math.atan(float(c.radius) / float(c.height))
    return dict(
        apex=float(np.linalg.norm(np.asarray(fit_cone.apex) - np.asarray(truth.apex))),
        axis=float(math.atan2(np.linalg.norm(np.cross(u_fit, u_true)), float(u_fit @ u_true))),
        angle=abs(angle(fit_cone) - angle(truth)),
        height=abs(float(fit_cone.height) - float(truth.height)),
        radius=abs(float(fit_cone.radius) - float(truth.radius)),
    )


def assert_right(fit, truth, cam):
    h = float(truth.height)
    z = float(np.asarray(cam.world_to_camera(truth.base))[2])
    fp = z / float(cam.fx)
    err = errors(fit.cone, truth)
    assert err["apex"] <= 1e-6 * h, err
    assert err["axis"] <= 1e-6, err
    assert err["angle"] <= 1e-6 * math.atan(float(truth.radius) / h), err
    assert err["height"] <= 0.25 * fp and err["radius"] <= 0.25 * fp, (err, fp)


def assert_honest(outcome, truth=None, cam=None):
    """Never converged=True with a wrong cone (a scene with no right cone has truth None)."""
    if isinstance(outcome, str) or not outcome.converged:
        return
    assert truth is not None, f"converged on a scene no cone explains: {outcome.cone}"
    assert_right(outcome, truth, cam)


def test_plane():
    """A plane patch (the world plane z = 0 inside the cone's silhouette): no cone explains it
    (its outline is not a cap's ellipse)."""
    x, y = (np.asarray(a) for a in HIDDEN.pixel_rays())
    R, t = np.asarray(HIDDEN.R), np.asarray(HIDDEN.t)
    n = R @ np.array([0.0, 0.0, 1.0])  # camera-frame normal; the plane is n . (X - t) = 0
    z = (n @ t) / (n[0] * x + n[1] * y + n[2])
    depth = np.where(depth_of(TRUTH, HIDDEN) > 0, z, 0.0)
    assert buckets(depth, HIDDEN) == (2837, 2109)
    outcome = fit_or_refusal(depth, HIDDEN)
    assert_honest(outcome)
    assert isinstance(outcome, str) or not outcome.converged


def test_cut_by_the_border():
    """The cone cut in half by the image's right border (2895 of its 5505 pixels seen; the
    principal point moved 160 px so that the axis projects onto the border): right, or an
    admission of what the visible part leaves open."""
    c0 = camera((1.0, 0.3, 0.8), 0.9)
    cam = conefit.Camera(c0.fx, c0.fy, c0.cx + 160, c0.cy, W, H, R=c0.R, t=c0.t)
    depth = depth_of(TRUTH, cam)
    assert buckets(depth, cam) == (2895, 1221)
    assert np.count_nonzero(depth[:, -1]) == 116  # cut by the border
    outcome = fit_or_refusal(depth, cam)
    assert_honest(outcome, TRUTH, cam)


def test_few_dozen_pixels():
    """The cone 12 m away: 31 pixels. The fit's noise estimate is then curvature, and the
    start found is off by 7 of its own standard deviations in the axis: must not claim
    convergence (or must refuse)."""
    cam = camera((1.0, 0.3, 0.8), 12.0)
    depth = depth_of(TRUTH, cam)
    assert buckets(depth, cam)[0] == 31
    outcome = fit_or_refusal(depth, cam)
    assert_honest(outcome, TRUTH, cam)
    assert isinstance(outcome, str) or not outcome.converged


@pytest.mark.parametrize("robust", [None, "huber"])
def test_thirty_percent_outliers(robust):
    """30% of the cone's pixels replaced by depths uniform in [0.5, 2] m (seeded)."""
    depth = depth_of(TRUTH, HIDDEN)
    hit = np.flatnonzero(depth > 0)
    rng = np.random.default_rng(3)
    pick = rng.choice(hit, size=int(0.3 * len(hit)), replace=False)
    bad = depth.reshape(-1).copy()
    bad[pick] = rng.uniform(0.5, 2.0, size=len(pick))
    outcome = fit_or_refusal(bad.reshape(depth.shape), HIDDEN, robust=robust)
    assert_honest(outcome, TRUTH, HIDDEN)


def test_two_cones():
    """Two cones in one image (2678 pixels between them): no single cone explains it. (The
    background between them lies inside the hull of their pixels and is taken as lost depth,
    `_observation.enclosed_pixels`, and the band leaves out its pixels near where that lost
    depth meets the background outside the hull, so it holds 1353 pixels, not the 2875 of both
    silhouettes' edges.)"""
    cam = camera((1.0, 0.3, 0.8), 1.6)
    other = conefit.Cone(np.array([0.0, 0.45, 0.0]), np.array([0.0, 0.0, 1.0]), 0.3, 0.1)
    d1, d2 = depth_of(TRUTH, cam), depth_of(other, cam)
    depth = np.where((d1 > 0) & ((d2 == 0) | (d1 < d2)), d1, d2)
    assert buckets(depth, cam) == (2678, 1353)
    outcome = fit_or_refusal(depth, cam)
    assert_honest(outcome)
    assert isinstance(outcome, str) or not outcome.converged


def test_needle():
    """r / h = 1e-3 (0.4 m by 0.4 mm) from 0.3 m: 80 pixels one or two wide, with no
    measurable surface normal: refused with a ValueError naming `depth` (not numpy's
    LinAlgError from an empty covariance)."""
    needle = conefit.Cone(np.zeros(3), np.array([0.1, 0.0, 1.0]), 0.4, 4e-4)
    cam = camera((1.0, 0.3, 0.8), 0.3)
    depth = depth_of(needle, cam)
    assert np.count_nonzero(depth) == 80
    with pytest.raises(
        ValueError, match="`depth`: only 0 of its 80 valid pixels have a measurable surface normal"
    ):
        conefit.fit_depth(depth, cam)


def test_along_the_axis():
    """The camera on the axis, 1.1 m above the apex, looking down it: concentric depth rings
    and a circular rim. Everything is determined; the fit must be right."""
    cam = camera(
        np.asarray(TRUTH.direction), 1.1, target=np.asarray(TRUTH.apex), up=(0.0, 1.0, 0.0)
    )
    depth = depth_of(TRUTH, cam)
    assert buckets(depth, cam) == (1976, 1556)
    outcome = fit_or_refusal(depth, cam)
    assert_honest(outcome, TRUTH, cam)
    assert not isinstance(outcome, str) and outcome.converged, outcome


# ----------------------------------------------------------------------------- needles far off


def _needle_scene():
    """A scene of benchmarks/bench_init.py's generator (seed 0; its index, 37, seeds the noise
    here), its numbers rounded to 6 digits: a needle (r/h 0.098, 685 pixels) 2 m from a
    640x480 f = 500 camera, the cap hidden."""
    axis = np.array([-0.310433, -0.353135, -0.882569])
    cone = conefit.Cone(
        np.array([0.050279, 0.057195, 0.142944]), axis / np.linalg.norm(axis), 0.323926, 0.031779
    )
    cam = conefit.Camera.look_at(
        np.array([0.912782, -1.711033, 0.247388], np.float32),
        np.zeros(3, np.float32),
        np.array([-0.260532, 0.218369, -0.940446], np.float32),
        np.float32(500),
        np.float32(500),
        np.float32(319.5),
        np.float32(239.5),
        640,
        480,
    )
    clean = np.asarray(conefit.render_depth(cone, cam))
    rng = np.random.default_rng(37)
    depth = np.where(clean > 0, clean + rng.normal(0, 1e-3, clean.shape), 0).astype(np.float32)
    return cone, cam, depth


def test_regression_hinges_zero_at_truth_and_positive_past_the_silhouette():
    """The containment hinges are 0 at the true cone and positive past the observed silhouette.

    `_depth_residuals.hull_hinge` and `_depth_residuals.front_hinge`, terms of fit_depth's
    residual, are exactly 0 for the true cone, so they bias nothing, and positive for two wrong
    models that the depth residuals alone would accept as converged: the needle four times too
    long (apex beyond the observed tip) and one reaching behind the camera."""
    import jax.numpy as jnp

    from conefit import _depth_data, _depth_residuals, _model, _observation, _render

    cone, cam, depth = _needle_scene()
    obs = _observation.observe_depth(depth, cam, 1.0)
    data = _depth_data.make_depth_data(obs, cam, jnp.float64, None, True, 5e-5, 1.0)

    def hinges(c):
        c = _model.make_cone(
            *(jnp.asarray(x, jnp.float64) for x in (c.base, c.axis, c.height, c.radius))
        )
        sil = _render.silhouette(c, data.camera, jnp.float64)
        frame = _render.camera_frame(c, data.camera, jnp.float64)
        return np.asarray(_depth_residuals.hull_hinge(sil, data, jnp.float64)), np.asarray(
            _depth_residuals.front_hinge(frame, data)
        )

    hull, front = hinges(cone)
    assert np.all(hull == 0) and np.all(front == 0), (hull, front)
    u = np.asarray(cone.direction)
    long = conefit.Cone(np.asarray(cone.base), u, 4 * float(cone.height), 4 * float(cone.radius))
    hull, front = hinges(long)
    assert hull[0] > 10, hull  # the apex's image, pixels past the observed silhouette (27 here)
    eye = -np.asarray(cam.R).T @ np.asarray(cam.t)
    to_eye = eye - np.asarray(cone.base)
    behind = conefit.Cone(
        np.asarray(cone.base),
        to_eye / np.linalg.norm(to_eye),
        1.5 * float(np.linalg.norm(to_eye)),
        float(cone.radius),
    )
    assert np.any(_render.camera_frame(behind, cam, jnp.float64)["apex"][2] < 0)
    _, front = hinges(behind)
    assert front[0] > 0.5, front  # metres


def test_regression_far_needle_fitted_right():
    """A needle 2 m away is fitted from no guess and converged: its width gives the start.

    The normals cannot place a needle's apex, so every start from them lies in a wrong basin
    (one reaching behind the camera, where the model has no silhouette residual, ends with the
    apex 1.2 m off and the height 377% too long, which the hinges and the rendered-mask check
    refuse); `_starts.cone_from_widths` gives a start in the right one. Tolerance:
    bench_init's success test (apex 5 mm, axis 1 degree, height and radius 5%), and
    converged."""
    cone, cam, depth = _needle_scene()
    assert_bench_init_success(conefit.fit_depth(depth, cam), cone)


def assert_bench_init_success(fit, cone):
    """benchmarks/bench_init.py's success test (apex 5 mm, axis 1 degree, height and radius
    5%; its 1%-of-distance apex term is looser at these distances), and converged."""
    apex_err = float(np.linalg.norm(np.asarray(fit.cone.apex) - np.asarray(cone.apex)))
    axis_err = math.degrees(
        math.acos(min(1.0, float(np.asarray(fit.cone.direction) @ np.asarray(cone.direction))))
    )
    h_err = abs(float(fit.cone.height) / float(cone.height) - 1)
    r_err = abs(float(fit.cone.radius) / float(cone.radius) - 1)
    assert fit.converged, fit.message
    assert apex_err < 5e-3 and axis_err < 1 and h_err < 0.05 and r_err < 0.05, (
        apex_err,
        axis_err,
        h_err,
        r_err,
    )


def _disc_scene():
    """A flat cone (r/h = 1.81) seen from 66 degrees below its base plane, which shows only its
    cap, as in many of bench_init's scenes: (cone, camera, noise-free depth, depth with 1 mm
    noise)."""
    flat = conefit.Cone(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.28, 0.507)
    e = math.radians(-66.0)
    cam = camera((math.cos(e), 0.3 * math.cos(e), math.sin(e)), 3.0, target=(0.0, 0.0, 0.14))
    clean = depth_of(flat, cam)
    assert buckets(clean, cam) == (5536, 2600)
    rng = np.random.default_rng(17)
    return (
        flat,
        cam,
        clean,
        np.where(clean > 0, clean + 1e-3 * rng.standard_normal(clean.shape), 0.0),
    )


def _disc_errors(fit, truth):
    return dict(
        base=float(np.linalg.norm(np.asarray(fit.cone.base) - np.asarray(truth.base))),
        axis=errors(fit.cone, truth)["axis"],
        radius=abs(float(fit.cone.radius) - float(truth.radius)),
    )


def test_disc_seen_alone_fits_the_disc_not_the_height():
    """A disc seen alone is fitted with its height held: the height unidentified, not converged.

    The camera sees the base disc alone, a plane to within the 1 mm noise. A flat cone pointing
    the other way (axis reversed, h ~ 3e-6 m) explains a disc too, and fits over all four
    fields wander along the free height (the radius 7-180% off). With the height held, base,
    axis and radius come out right and the height is named unidentified (std inf).

    Tolerances: the axis is the plane's normal, fixed by the depth: 5 of its reported std. The
    disc's centre and radius in its plane are fixed by the silhouette alone, which the pixel
    grid cuts: a quarter of a pixel's footprint (issue 4's bound for silhouette-determined
    fields), as the reported std holds only the depth noise."""
    flat, cam, _, depth = _disc_scene()
    assert is_planar(observe_depth(depth, cam, 1.0))
    fit = conefit.fit_depth(depth, cam)
    assert not fit.converged and fit.unidentified_names == ("height",), (
        fit.unidentified_names,
        fit.message,
    )
    assert "does not determine the height" in fit.message, fit.message
    assert math.isinf(float(fit.std.height))
    err = _disc_errors(fit, flat)
    fp = footprint(flat, cam)
    assert err["axis"] <= 5 * float(np.linalg.norm(np.asarray(fit.std.axis))), err
    assert err["base"] <= 0.25 * fp and err["radius"] <= 0.25 * fp, (err, fp)


def test_regression_disc_seen_alone_with_outliers_is_fitted_as_a_disc():
    """A disc seen alone with 5% outliers is fitted as the disc by a robust fit, height held.

    The disc scene with 5% of its pixels replaced by random depths (2-4 m; issue 4's outlier
    test). The outliers tilt `is_planar`'s one least-squares plane; its refit to the 90%
    nearest (`refit=True`) is the test on which `fit_depth` takes the disc's start (the cone's
    own starts follow where the disc does not explain the image). The start's own residuals
    weigh the first round (unweighted, it drags the disc 7000 pixels off), and robust fits
    take no sliver start (a sliver of lateral surface "converges" on a cone 6x too tall).
    Tolerances: a quarter of a pixel's footprint for base and radius, as in
    `test_disc_seen_alone_fits_the_disc_not_the_height`; the axis within 1e-3 rad. (Cauchy
    takes the same path with other weights: on a float32 version of this scene, base 0.68 mm
    off against huber's 0.66 mm, measured once; it is left out to keep the suite's time.)"""
    flat, cam, clean, depth = _disc_scene()
    rng = np.random.default_rng(5)
    idx = np.flatnonzero(clean > 0)
    out = depth.copy()
    out.flat[rng.choice(idx, int(0.05 * len(idx)), replace=False)] = rng.uniform(
        2.0, 4.0, int(0.05 * len(idx))
    )
    assert not is_planar(observe_depth(out, cam, 1.0)) and is_planar(
        observe_depth(out, cam, 1.0), refit=True
    )
    fp = footprint(flat, cam)
    for robust in ("huber",):
        fit = conefit.fit_depth(out, cam, robust=robust)
        assert not fit.converged and fit.unidentified_names == ("height",), (robust, fit.message)
        err = _disc_errors(fit, flat)
        assert err["base"] <= 0.25 * fp and err["radius"] <= 0.25 * fp and err["axis"] < 1e-3, (
            robust,
            err,
            fp,
        )


def test_regression_disc_cut_by_the_border_is_fitted_from_its_visible_arc():
    """A disc cut by the image border is fitted from its visible arc, as well as uncut.

    The disc scene's base seen from 1 m with the bottom of the disc past the image border (196
    border pixels). The containment hinge (`_depth_residuals.hull_hinge`) leaves out rim points
    past the border of an object that touches it: tested against the observed hull's
    half-planes extended beyond the image, one such point lies 6 px "outside" at the truth,
    and the fit shrinks the disc to match (radius 10.7 mm and base 13.8 mm off, 2.1 and 2.7
    pixel footprints, with a radius std of 0.015 mm). Tolerances: a quarter of a pixel's
    footprint for base and radius, as uncut; the axis within 1e-3 rad."""
    flat, _, _, _ = _disc_scene()
    e = math.radians(-66.0)
    cam = camera((math.cos(e), 0.3 * math.cos(e), math.sin(e)), 1.0, target=(0.6, 0.2, 0.0))
    clean = depth_of(flat, cam)
    rng = np.random.default_rng(3)
    depth = np.where(clean > 0, clean + 1e-3 * rng.standard_normal(clean.shape), 0.0)
    valid = depth > 0
    assert valid[-1].sum() == 196 and not (
        valid[0].any() or valid[:, 0].any() or valid[:, -1].any()
    )
    fit = conefit.fit_depth(depth, cam)
    assert not fit.converged and fit.unidentified_names == ("height",), fit.message
    err = _disc_errors(fit, flat)
    fp = footprint(flat, cam)
    assert err["base"] <= 0.25 * fp and err["radius"] <= 0.25 * fp and err["axis"] < 1e-3, (err, fp)


def test_disc_seen_alone_at_a_known_height_converges():
    """With the height given (`init`, fixed=("height",)) a disc seen alone determines the rest:
    from a start 1 cm, 1.7 degrees and 5% off, the noise-free float64 fit converges, the axis
    to 1e-6 rad (the plane's normal, to rounding and the silhouette's pull on it), base and
    radius to 0.1 of a pixel's footprint (issue 4's noise-free bound where the grid cuts the
    rim)."""
    flat, cam, clean, _ = _disc_scene()
    init = conefit.Cone(np.array([0.01, -0.01, 0.005]), np.array([0.03, 0.0, 1.0]), 0.28, 0.53)
    fit = conefit.fit_depth(clean, cam, init=init, fixed=("height",))
    assert fit.converged and fit.unidentified_names == (), fit.message
    assert float(fit.cone.height) == 0.28
    err = _disc_errors(fit, flat)
    fp = footprint(flat, cam)
    assert err["axis"] <= 1e-6, err
    assert err["base"] <= 0.1 * fp and err["radius"] <= 0.1 * fp, (err, fp)


def test_disc_height_bound_against_the_renderer():
    """`disc_height_bound` (the tallest cone on a disc whose lateral surface the camera does
    not see) against `render_depth`, on the disc scene's base with two radii: a cone 0.95x the
    bound renders exactly the depth of one 0.01x the bound (the disc alone), and one 1.2x the
    bound covers pixels past the rim (its lateral surface; measured: none at 0.99x, 6-8 at
    1.01-1.05x, 72-74 at 1.2x). The scene's own cone lies below the bound."""
    flat, cam, _, _ = _disc_scene()
    R, t = np.asarray(cam.R), np.asarray(cam.t)
    base_c, u_c = R @ np.asarray(flat.base) + t, R @ np.asarray(flat.direction)
    for r in (0.507, 1.0):
        bound = disc_height_bound(base_c, u_c, r)
        assert math.isfinite(bound) and float(flat.height) < bound
        depth = {
            k: depth_of(conefit.Cone(flat.base, flat.axis, k * bound, r), cam)
            for k in (0.01, 0.95, 1.2)
        }
        np.testing.assert_array_equal(depth[0.95] > 0, depth[0.01] > 0)
        np.testing.assert_allclose(depth[0.95], depth[0.01], rtol=0, atol=1e-12)
        assert ((depth[1.2] > 0) & ~(depth[0.01] > 0)).sum() > 20


def test_planar_check_passes_a_cone():
    """`is_planar` is false for the cone of these tests with its lateral surface in view (noisy
    and noise-free), and for the cut cone: their depth is curved far above the noise."""
    depth = depth_of(TRUTH, HIDDEN)
    rng = np.random.default_rng(0)
    noisy = np.where(depth > 0, depth + 1e-3 * rng.standard_normal(depth.shape), 0.0)
    for d in (depth, noisy):
        assert not is_planar(observe_depth(d, HIDDEN, 1.0))


def test_small_needle_that_looks_planar_is_not_fitted_as_a_disc():
    """A small needle whose depth looks planar is not fitted as a disc: below 300 pixels, no disc.

    A needle (r/h = 0.07) 2.8 m away (float32, 1 mm noise) covers 87 pixels, too few for the
    second-difference noise estimate to be anything but the surface's curvature, and
    `is_planar` takes its depth for a plane (for every noise draw tried); fitted as a disc seen
    alone, its axis would come out 93 degrees off. Below 300 pixels (the small-object rule) the
    disc route is not taken. Tolerance: the cone's own starts give the axis to within 2 degrees
    (measured 0.75); the fit says not converged, being this small."""
    axis = unit((-0.724116, -0.540495, -0.428394))
    h, r = 0.20156358162146534, 0.014387899525071914
    f = lambda x: np.asarray(x, np.float32)
    cam = conefit.Camera.look_at(
        f((0.859396, -1.015177, -2.487891)),
        f((0, 0, 0)),
        f((-0.692098, -0.192785, 0.695582)),
        f(500.0),
        f(500.0),
        f(319.5),
        f(239.5),
        640,
        480,
    )
    needle = conefit.Cone(f(-0.5 * h * axis), f(axis), np.float32(h), np.float32(r))
    clean = np.asarray(conefit.render_depth(needle, cam))
    rng = np.random.default_rng(0)
    depth = np.where(clean > 0, clean + rng.normal(0, 1e-3, clean.shape), 0).astype(np.float32)
    assert int((depth > 0).sum()) == 87 and is_planar(observe_depth(depth, cam, 1.0))
    fit = conefit.fit_depth(depth, cam)
    assert "plane" not in fit.message and not fit.converged, fit.message
    assert math.degrees(errors(fit.cone, needle)["axis"]) < 2.0, errors(fit.cone, needle)


@pytest.mark.parametrize("capped", [True, False], ids=["capped", "open"])
def test_needle_seen_from_the_side_that_looks_planar_is_determined(capped):
    """A side-on needle whose depth looks planar converges with nothing unidentified.

    A needle 10 mm in radius and 164 mm long, 0.55 m away and seen from the side (1125 pixels;
    float32, 1 mm noise; a scene of bench_unseen's kind, bench_init-like scenes through other
    cameras), passes `is_planar` (its depth relief across the pixels is a few noise levels,
    and the plane test drops the worst 10%). Capped, the disc's starts are tried first and
    rejected by their outlines; open, none are tried; either way the cone's own start explains
    the image. Planar depth alone does not make axis and height unidentified: the apex is seen
    far outside the rim's ellipse, and the silhouette determines both
    (`_disc.planar_ambiguous`).

    Tolerances: axis within 5 reported std (its angle against the norm of the axis std; this
    draw 0.086 degrees, 1.0 std); radius and base, which the depth determines, within 5
    reported std (measured 0.7 and 0.8); the height, which the needle's sub-pixel tip sets,
    within 4 reported std and 5% (bench_init's test; measured -3.9 mm, 2.9 std, 2.4%: the
    worst of 4 noise draws, the others 0.2-0.7 std)."""
    axis = unit((-0.016484, -0.408164, 0.91276))
    h, r = 0.16384303343633835, 0.009922121128315335
    f = lambda x: np.asarray(x, np.float32)
    cam = conefit.Camera.look_at(
        f((0.368752, -0.406092, -0.252538)),
        f((0, 0, 0)),
        f((-0.38776, 0.206538, -0.898323)),
        f(500.0),
        f(500.0),
        f(319.5),
        f(239.5),
        640,
        480,
    )
    needle = conefit.Cone(f(-0.5 * h * axis), f(axis), np.float32(h), np.float32(r))
    clean = np.asarray(conefit.render_depth(needle, cam, capped=capped))
    rng = np.random.default_rng(0)
    depth = np.where(clean > 0, clean + rng.normal(0, 1e-3, clean.shape), 0).astype(np.float32)
    obs = observe_depth(depth, cam, 1.0, capped)
    assert is_planar(obs) and (is_planar(obs, refit=True) or not capped)
    assert int((depth > 0).sum()) == 1125
    fit = conefit.fit_depth(depth, cam, capped=capped)
    assert fit.converged and fit.unidentified_names == () and "plane" not in fit.message, (
        fit.message,
        fit.unidentified_names,
    )
    err = errors(fit.cone, needle)
    std = fit.std
    assert err["axis"] < 5 * float(np.linalg.norm(np.asarray(std.axis))), (err, std.axis)
    assert err["radius"] < 5 * float(std.radius), (err, std.radius)
    base_err = float(np.linalg.norm(np.asarray(fit.cone.base) - np.asarray(needle.base)))
    assert base_err < 5 * float(np.linalg.norm(np.asarray(std.base))), (base_err, std.base)
    assert err["height"] < min(4 * float(std.height), 0.05 * h), (err, std.height)
