"""`conefit.fit_masks` against the targets of issue 5.

Scene (the issue's): a cone 0.4 m high, radius 0.15 m, about 1.2 m from three 640x480 cameras
(f = 500) spaced 120 degrees around it and looking down on it from 27 degrees above the base
plane. Masks come from `render_mask` (ray intersection at pixel centres), which shares no algebra
with the fitter's residual (signed distance to the convex hull of the rim's and apex's images).

Tolerances are the issue's targets: apex and base within 1 mm, axis within 0.2 degrees, height and
radius within 1 mm with clean masks; 3 mm with 2% of the pixels flipped; 3 mm from one view with
the height known and a start 2 cm and 5 degrees off. For scale: a pixel's footprint at 1.2 m is
2.4 mm, and an edge point of a binary mask is quantised to +-1/2 pixel, so 1 mm asks for the
fit to average the quantisation over the edge (a few thousand points a view).

The fits run in float32 (the fast setting); the float32 scene shares one compilation across
the clean and flipped fits where their edge counts fall in the same padded bucket.
"""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import conefit
from conefit import _fit_masks, _programs
from conefit._mask_observation import clean_mask, edge_points

TRUTH = conefit.Cone(np.array([0.02, -0.01, 0.0]), np.array([0.1, 0.05, 1.0]), 0.4, 0.15)
TARGET = np.array([0.0, 0.0, 0.15])
render_mask = jax.jit(conefit.render_mask, static_argnames="capped")
render_depth = jax.jit(conefit.render_depth, static_argnames="capped")


def make_camera(azimuth_deg, *, distance=1.2, elevation=0.45, size=(640, 480), f=500.0):
    a = math.radians(azimuth_deg)
    eye = TARGET + distance * np.array([0.9 * math.cos(a), 0.9 * math.sin(a), elevation])
    w, h = size
    return conefit.Camera.look_at(
        eye=eye,
        target=TARGET,
        up=[0, 0, 1],
        fx=f,
        fy=f,
        cx=(w - 1) / 2,
        cy=(h - 1) / 2,
        width=w,
        height=h,
    )


@pytest.fixture(scope="module")
def scene():
    cams = [make_camera(az) for az in (0, 120, 240)]
    masks = [np.asarray(render_mask(TRUTH, c)) for c in cams]
    return cams, masks


def errors(cone):
    """Errors in metres (base, apex, height, radius) and degrees (axis)."""
    c = cone
    return dict(
        base=float(np.linalg.norm(np.asarray(c.base) - np.asarray(TRUTH.base))),
        apex=float(np.linalg.norm(np.asarray(c.apex) - np.asarray(TRUTH.apex))),
        axis=math.degrees(
            math.acos(min(1.0, float(np.dot(np.asarray(c.direction), np.asarray(TRUTH.direction)))))
        ),
        height=abs(float(c.height) - float(TRUTH.height)),
        radius=abs(float(c.radius) - float(TRUTH.radius)),
    )


def assert_within(cone, metres, degrees=0.2):
    e = errors(cone)
    for k in ("base", "apex", "height", "radius"):
        assert e[k] < metres, (k, e)
    assert e["axis"] < degrees, e


# ----------------------------------------------------------------------------- the targets


def test_three_views_no_guess(scene):
    cams, masks = scene
    r = conefit.fit_masks(masks, cams, dtype=jnp.float32)
    assert r.converged, r.message
    assert r.unidentified_names == ()
    assert_within(r.cone, 1e-3)
    # A right fit leaves the edge points at the quantisation level (0.29 px nominal).
    assert r.rms < 0.5
    assert all(
        np.all(np.isfinite(np.asarray(x))) and np.all(np.asarray(x) > 0)
        for x in (r.std.base, r.std.height, r.std.radius)
    )


def test_kept_edge_normals_load_with_the_programs_output_structure(scene, monkeypatch):
    # `edge_normals` is kept on disk (`_executables.KeptOnDisk`), and a kept executable loads
    # with the output structure `_edge_normals_structure` gives, without tracing: it must be
    # the traced program's, one triple per edge group of the views.
    cams, masks = scene
    calls = []
    real = _fit_masks.edge_normals
    monkeypatch.setattr(_fit_masks, "edge_normals", lambda *a: calls.append(a) or real(*a))
    conefit.fit_masks(masks, cams, dtype=jnp.float32)
    assert calls
    for args in calls:
        traced = jax.tree.structure(jax.eval_shape(_programs._edge_normals, *args))
        assert traced == _programs._edge_normals_structure(*args)


def test_three_views_flipped_pixels(scene):
    cams, masks = scene
    rng = np.random.default_rng(5)
    flipped = [m ^ (rng.random(m.shape) < 0.02) for m in masks]
    r = conefit.fit_masks(flipped, cams, dtype=jnp.float32)
    assert r.converged, r.message
    assert_within(r.cone, 3e-3)
    assert "ignored" in r.message  # the specks outside the cone were dropped, and it says so


def perturbed_init():
    """A start 2 cm off in the base and 5 degrees off in the axis, height right."""
    u = np.asarray(TRUTH.direction)
    perp = np.cross(u, [1.0, 0, 0])
    perp /= np.linalg.norm(perp)
    tilted = math.cos(math.radians(5)) * u + math.sin(math.radians(5)) * perp
    return conefit.Cone(np.asarray(TRUTH.base) + [0.02, 0.0, 0.0], tilted, 0.4, 0.17)


def test_one_view_known_height(scene):
    cams, masks = scene
    r = conefit.fit_masks(
        masks[:1], cams[:1], init=perturbed_init(), fixed=("height",), dtype=jnp.float32
    )
    assert r.converged, r.message
    assert_within(r.cone, 3e-3, degrees=0.5)
    assert float(r.std.height) == 0.0


def test_one_view_scale_is_reported_unidentified(scene):
    """One mask, nothing fixed: scaling about the camera centre changes no pixel, so base,
    height and radius must be reported as not determined, and `converged` false."""
    cams, masks = scene
    r = conefit.fit_masks(masks[:1], cams[:1], init=perturbed_init(), dtype=jnp.float32)
    assert not r.converged
    assert {"base", "height", "radius"} <= set(r.unidentified_names), r.unidentified_names
    assert "fix 'height'" in r.message
    assert np.isinf(float(r.std.height))


def test_one_view_no_init_refuses(scene):
    cams, masks = scene
    with pytest.raises(ValueError, match="one view does not determine.*fixed"):
        conefit.fit_masks(masks[:1], cams[:1])


def test_silhouette_does_not_move_under_scaling_about_the_camera(scene):
    """The fact behind the two tests above, checked on the renderer (issue 5, measured)."""
    cams, masks = scene
    cam = cams[0]
    C = np.asarray(cam.center)
    for s in (0.5, 0.8, 1.25):
        scaled = conefit.Cone(C + s * (np.asarray(TRUTH.base) - C), TRUTH.axis, s * 0.4, s * 0.15)
        assert np.array_equal(np.asarray(render_mask(scaled, cam)), masks[0])


def test_depth_and_masks_in_one_fit(scene):
    """A depth image for view 0 (no mask: its valid pixels are the mask), masks for 1 and 2."""
    cams, masks = scene
    rng = np.random.default_rng(2)
    depth = np.asarray(render_depth(TRUTH, cams[0]), np.float64)
    depth = np.where(depth > 0, depth + 1e-3 * rng.standard_normal(depth.shape), 0.0)
    r = conefit.fit_masks(
        [None, masks[1], masks[2]],
        cams,
        depths=[depth.astype(np.float32), None, None],
        dtype=jnp.float32,
    )
    assert r.converged, r.message
    assert_within(r.cone, 1e-3)


def test_depth_noise_given(scene, monkeypatch):
    """`noise` reaches the depth view's observation (its weight, 1 / noise, against the edges'),
    and the fit of test_depth_and_masks_in_one_fit with its true noise level given is as good;
    a bad level is a ValueError naming `noise`."""
    from conefit import _fit_masks

    cams, masks = scene
    seen = []
    observe = _fit_masks.observe_depth
    monkeypatch.setattr(
        _fit_masks, "observe_depth", lambda *a, **k: seen.append(k.get("noise")) or observe(*a, **k)
    )
    rng = np.random.default_rng(2)
    depth = np.asarray(render_depth(TRUTH, cams[0]), np.float64)
    depth = np.where(depth > 0, depth + 1e-3 * rng.standard_normal(depth.shape), 0.0)
    r = conefit.fit_masks(
        [None, masks[1], masks[2]],
        cams,
        depths=[depth.astype(np.float32), None, None],
        dtype=jnp.float32,
        noise=1e-3,
    )
    assert seen == [1e-3]
    assert r.converged, r.message
    assert_within(r.cone, 1e-3)
    with pytest.raises(ValueError, match="`noise` must be None or the depth noise level"):
        conefit.fit_masks([None, masks[1], masks[2]], cams, depths=[depth, None, None], noise=0.0)


class _Stop(Exception):
    """Raised by a spy once it has seen what a test asks of it."""


def _noisy_depth(cam):
    rng = np.random.default_rng(2)
    depth = np.asarray(render_depth(TRUTH, cam), np.float64)
    return np.where(depth > 0, depth + 1e-3 * rng.standard_normal(depth.shape), 0.0)


def test_float32_mask_fit_stops_at_float32s_loss_floor(scene, monkeypatch):
    """A float32 mask fit's solver stops on float32's stall threshold (a rejected step that
    predicts less than 0.1 sigma of progress) and float32's loss floor, not float64's: the
    options resolve once for every fitter (`FitOptions.resolve`)."""
    from conefit import _options, _solvers

    cams, masks = scene
    seen = []

    def spy(linearise, theta0, lin0, n_real, solver, max_steps):
        seen.append((solver.min_reduction, solver.search.floor))
        raise _Stop

    monkeypatch.setattr(_solvers, "levenberg_marquardt_on_host", spy)
    with pytest.raises(_Stop):
        conefit.fit_masks(masks, cams, init=TRUTH, dtype=jnp.float32)
    assert seen == [(_options.MIN_REDUCTION[True], _options.LOSS_FLOOR[True])]
    assert _options.LOSS_FLOOR[True] != _options.LOSS_FLOOR[False]


def test_open_cone_depth_view_starts_as_an_open_cone(scene, monkeypatch):
    """A depth view's starting cones are derived for the cone asked for: `capped=False` reaches
    them (an open cone's apex is found from the inner wall it shows)."""
    from conefit import _mask_starts

    cams, masks = scene
    seen = []

    def spy(obs, rng, capped=True):
        seen.append(capped)
        raise _Stop

    monkeypatch.setattr(_mask_starts, "initial_candidates", spy)
    with pytest.raises(_Stop):
        conefit.fit_masks(
            [None, masks[1], masks[2]], cams, depths=[_noisy_depth(cams[0]), None, None],
            capped=False,
        )  # fmt: skip
    assert seen == [False]


def test_mask_starts_are_distinct(scene):
    """No start of a mask fit nearly repeats an earlier one (axes within 2 degrees, apices
    within 2% of the height, heights and radii within 5%: `_ranking.distinct_starts`), and there
    are at most as many as the docstring of fit_masks says it tries."""
    from conefit._fit_masks import MaskProblem
    from conefit._mask_starts import MAX_MASK_STARTS, mask_starts
    from conefit._options import FitOptions

    cams, masks = scene
    problem = MaskProblem.build(masks, cams, [None] * 3, None, FitOptions.resolve(dtype=None))
    starts = mask_starts(problem, None)
    assert 1 <= len(starts) <= MAX_MASK_STARTS
    for k, a in enumerate(starts):
        for b in starts[:k]:
            ua, ub = np.asarray(a.direction), np.asarray(b.direction)
            h = max(float(a.height), float(b.height))
            twins = (
                ua @ ub > math.cos(math.radians(2))
                and np.linalg.norm(np.asarray(a.apex) - np.asarray(b.apex)) < 0.02 * h
                and abs(float(a.height) / float(b.height) - 1) < 0.05
                and abs(float(a.radius) / float(b.radius) - 1) < 0.05
            )
            assert not twins, (k, a, b)
    words = {4: "four", 6: "six", 8: "eight"}
    assert f"up to {words[MAX_MASK_STARTS]} distinct starts" in conefit.fit_masks.__doc__


# ----------------------------------------------------------------------------- bad input


def test_counts_must_match(scene):
    cams, masks = scene
    with pytest.raises(ValueError, match="`masks` has 3 views but `cameras` has 2"):
        conefit.fit_masks(masks, cams[:2])
    with pytest.raises(ValueError, match="`depths` has 1 entries"):
        conefit.fit_masks(masks, cams, depths=[None])
    with pytest.raises(ValueError, match="`masks` is empty"):
        conefit.fit_masks([], [])


def test_bad_masks(scene):
    cams, masks = scene
    small = masks[0][::2, ::2]
    with pytest.raises(ValueError, match=r"`masks\[1\]` is 320x240 but its camera is 640x480"):
        conefit.fit_masks([masks[0], small, masks[2]], cams)
    with pytest.raises(ValueError, match=r"`masks\[0\]` is empty"):
        conefit.fit_masks([np.zeros_like(masks[0])] + masks[1:], cams)
    with pytest.raises(ValueError, match=r"`masks\[2\]` touches all four image borders"):
        conefit.fit_masks(masks[:2] + [np.ones_like(masks[0])], cams)
    with pytest.raises(ValueError, match=r"`masks\[0\]` must be a bool"):
        conefit.fit_masks([masks[0].astype(np.float32)] + masks[1:], cams)
    with pytest.raises(ValueError, match=r"`masks\[1\]` is None but the view has no depth"):
        conefit.fit_masks([masks[0], None, masks[2]], cams)
    with pytest.raises(ValueError, match=r"`cameras\[0\]` must be a conefit.Camera"):
        conefit.fit_masks(masks, ["calib.yaml"] + cams[1:])
    with pytest.raises(ValueError, match="`fixed=.*needs an `init`"):
        conefit.fit_masks(masks, cams, fixed=("height",))
    tiny = np.zeros_like(masks[0])
    tiny[100:102, 100:102] = True
    with pytest.raises(ValueError, match=r"`masks\[0\]` has 4 pixels inside: too small"):
        conefit.fit_masks([tiny] + masks[1:], cams)


# ----------------------------------------------------------------------------- the pieces


def test_clean_mask_drops_specks_fills_holes_keeps_thin_tip():
    m = np.zeros((60, 80), bool)
    m[20:40, 10:40] = True
    m[30, 40:70] = True  # a one-pixel-wide spike, like a needle's tip
    m[25, 20] = False  # a hole
    m[5, 5] = m[50, 75] = True  # specks
    m[0:3, 60:63] = True  # a blob at the border: dropped (not the largest region)
    clean, dropped = clean_mask(m)
    assert clean[30, 40:70].all()
    assert clean[25, 20]
    assert not clean[5, 5] and not clean[50, 75] and not clean[0:3, 60:63].any()
    assert dropped == 2 + 9
    # A background region reaching the border is not a hole.
    ring = np.zeros((40, 40), bool)
    ring[5:35, 5:35] = True
    ring[15:25, 0:25] = False
    assert not clean_mask(ring)[0][20, 10]


def test_regression_flipped_edge_pixels_do_not_grow_the_mask():
    """Edge pixels (inside or outside, with a 3x3 neighbour of the other value) flipped at
    random, 10% of them, on 200 random ellipses: the cleaned mask's area changes by 0.03 +-
    0.011 pixels per flipped pixel on average (measured). With 4-connected holes the pixels
    flipped off just inside at a corner were filled back and those flipped on just outside
    kept: +0.165, a bias outward that no error bar covers. Tolerance 0.06, three of the mean's
    standard errors above the measured value."""
    yy, xx = np.mgrid[0:120, 0:160]
    rng = np.random.default_rng(0)
    kernel = np.ones((3, 3), np.uint8)
    change = flipped = 0
    for _ in range(200):
        cx, cy = 80 + rng.uniform(-1, 1), 60 + rng.uniform(-1, 1)
        a, b, t = rng.uniform(25, 45), rng.uniform(15, 35), rng.uniform(0, np.pi)
        x = (xx - cx) * np.cos(t) + (yy - cy) * np.sin(t)
        y = -(xx - cx) * np.sin(t) + (yy - cy) * np.cos(t)
        m = (x / a) ** 2 + (y / b) ** 2 < 1
        u8 = m.astype(np.uint8)
        flips = (cv2.dilate(u8, kernel) != cv2.erode(u8, kernel)) & (rng.random(m.shape) < 0.1)
        change += int(clean_mask(m ^ flips)[0].sum()) - int(m.sum())
        flipped += int(flips.sum())
    assert abs(change / flipped) <= 0.06, change / flipped


def test_edge_points_are_within_half_a_pixel_of_the_true_edge():
    """For a half-plane mask (pixel centres with a.p < b inside), each edge point lies on a
    segment between two pixel centres that the line crosses: within 1/2 px along it."""
    h, w = 50, 70
    v, u = np.mgrid[0:h, 0:w]
    a = np.array([math.cos(0.3), math.sin(0.3)])
    b = 31.37
    mask = (a[0] * u + a[1] * v) < b
    eu, ev = edge_points(mask)
    dist = np.abs(a[0] * eu + a[1] * ev - b)
    assert len(eu) > 50
    assert np.all(dist <= 0.5 + 1e-12)
    # Quantisation is zero-mean over an edge at a generic angle: the mean offset is small.
    signed = a[0] * eu + a[1] * ev - b
    assert abs(signed.mean()) < 0.05


def test_regression_apex_hidden_in_every_view_is_not_a_confident_mirror_image():
    """Masks that hide the apex in every view give axis and height unidentified, not converged.

    A flat cone seen from below its base by every camera: its apex's image lies inside the
    rim's, so each mask is an ellipse, and the apex could be on either side of the base at any
    height that keeps it hidden (mirrored through the base, the height is 100% off). What the
    ellipses do fix, the rim's centre and radius, is held to 1 mm, the issue's mask target."""
    flat = conefit.Cone(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.1, 0.17)
    cams = []
    for az in (0, 120, 240):
        a = math.radians(az)
        el = math.radians(-55)
        eye = 1.2 * np.array([math.cos(el) * math.cos(a), math.cos(el) * math.sin(a), math.sin(el)])
        cams.append(
            conefit.Camera.look_at(
                eye=eye,
                target=np.zeros(3),
                up=[0, 0, 1],
                fx=500,
                fy=500,
                cx=319.5,
                cy=239.5,
                width=640,
                height=480,
            )
        )
    masks = [np.asarray(render_mask(flat, c)) for c in cams]
    r = conefit.fit_masks(masks, cams, dtype=jnp.float32)
    assert not r.converged
    assert {"axis", "height"} <= set(r.unidentified_names), r.message
    assert "ellipses" in r.message
    # What the ellipses do fix: the rim (base centre and radius), to the edge quantisation.
    assert np.linalg.norm(np.asarray(r.cone.base)) < 1e-3
    assert abs(float(r.cone.radius) - 0.17) < 1e-3


def test_views_of_different_sizes_intrinsics_and_distortion():
    """Views need not share a camera model: 640x480, a distorted 320x240 and 800x600, each
    with its own focal lengths (fx != fy) and principal point. Exercises the per-image-size
    grouping of the edge residuals and the undistortion of edge points (masks are rendered
    through the distortion model by ray casting). Tolerances: the issue's 1 mm / 0.2 degrees."""
    specs = [
        (0, (640, 480), 500.0, None),
        (120, (320, 240), 260.0, [-0.2, 0.05, 0.001, -0.001, 0.0]),
        (240, (800, 600), 620.0, None),
    ]
    cams = []
    for az, (w, h), f, dist in specs:
        a = math.radians(az)
        eye = TARGET + 1.2 * np.array([0.9 * math.cos(a), 0.9 * math.sin(a), 0.45])
        cams.append(
            conefit.Camera.look_at(
                eye=eye,
                target=TARGET,
                up=[0, 0, 1],
                fx=f,
                fy=1.01 * f,
                cx=(w - 1) / 2 + 3,
                cy=(h - 1) / 2 - 2,
                width=w,
                height=h,
                dist=dist,
            )
        )
    masks = [np.asarray(conefit.render_mask(TRUTH, c)) for c in cams]
    r = conefit.fit_masks(masks, cams, dtype=jnp.float32)
    assert r.converged, r.message
    assert_within(r.cone, 1e-3)
