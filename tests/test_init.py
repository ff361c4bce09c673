"""`fit_depth`'s starting cones from the image alone (`conefit._starts.initial_candidates`): the
methods for scenes the surface normals alone mislead (a needle, from the silhouette's width; a
visible cap, from its plane) and for an open cone seen into its open end (the RANSAC apex, the
occluding rim's pixels), each against the true cone, and two such hard scenes end to end.

The candidates are starts, not fits: they need only land in the basin from which the
refinement reaches the truth. Their tolerances are about twice what each method gives on the
scenes below (measured figures in each test), tight enough that simpler methods fail them:
`_starts._cones_given_axes` on the needle's principal axis puts its apex 1.2 m off (the tilt of
a needle's normals against its axis, its half-angle, drowns in their noise), and the cap's
moments with z^2 weights or from the whole 3-sigma band put the height 12% and 7.5% short.
"""

from __future__ import annotations

import math

import jax
import numpy as np

import conefit
from conefit import _observation, _ranking, _robust, _starts

from .test_adversarial import _needle_scene, assert_bench_init_success
from .test_fit import HIDDEN, TRUTH, VISIBLE, depth_of, unit


def in_camera(cone, cam):
    R, t = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
    return R @ np.asarray(cone.base, np.float64) + t, R @ np.asarray(cone.direction, np.float64)


def start_errors(candidate, cone, cam):
    """Errors of a camera-frame candidate (base, axis, height, radius): axis (degrees), base and
    apex (metres), height and radius (relative, signed)."""
    b, u, h, r = candidate
    b_true, u_true = in_camera(cone, cam)
    h_true, r_true = float(cone.height), float(cone.radius)
    return dict(
        axis=math.degrees(math.acos(min(1.0, float(u @ u_true)))),
        base=float(np.linalg.norm(b - b_true)),
        apex=float(np.linalg.norm(b + h * u - b_true - h_true * u_true)),
        height=h / h_true - 1,
        radius=r / r_true - 1,
    )


def samples(depth, cam):
    obs = _observation.observe_depth(depth, cam, 1.0)
    _, _, points, size = _starts.surface_samples(obs, np.random.default_rng(0))
    return obs, points, size


def noisy(depth, seed, sigma=1e-3):
    rng = np.random.default_rng(seed)
    return np.where(depth > 0, depth + rng.normal(0, sigma, depth.shape), 0.0)


# ----------------------------------------------------------------------------- the width


def test_cone_from_widths_reads_a_needle_seen_from_the_side():
    """The needle of `_needle_scene` (r/h 0.098, 685 pixels, 2 m away, seen nearly side on): from
    the points' principal axis (4.4 degrees off), the silhouette's width gives the cone to
    0.4 degrees, apex 12 mm (3.7% of h), height +3%, radius -4% (measured). The axis pointing
    the wrong way (the width grows towards the apex) gives no cone."""
    cone, cam, depth = _needle_scene()
    _, points, size = samples(depth, cam)
    u = np.linalg.eigh(np.cov(points.T))[1][:, 2]
    _, u_true = in_camera(cone, cam)
    u = u if u @ u_true > 0 else -u
    assert math.degrees(math.acos(float(u @ u_true))) > 3  # the start it corrects
    err = start_errors(_starts.cone_from_widths(points, u, size), cone, cam)
    h = float(cone.height)
    assert err["axis"] < 1.0 and err["apex"] < 0.08 * h, err
    assert abs(err["height"]) < 0.08 and abs(err["radius"]) < 0.08, err
    assert _starts.cone_from_widths(points, -u, size) is None


def test_cone_from_widths_none_looking_along_the_axis():
    """Seen within asin(0.3) of the axis there is no width across it to read."""
    _, points, size = samples(depth_of(TRUTH, HIDDEN), HIDDEN)
    view = points.mean(0) / np.linalg.norm(points.mean(0))
    assert _starts.cone_from_widths(points, view, size) is None


# ----------------------------------------------------------------------------- the cap


def test_cone_from_cap_on_a_visible_cap():
    """tests/test_fit.py's cap-visible view (a third of the 2953 pixels on the cap). Noise-free
    (measured): axis 0.03 degrees, base 0.12% of r, height -0.4%, radius +0.5%. With 1 mm
    noise, five draws: axis <= 0.05 degrees, base <= 1.2% of r, height -2.9 to -3.3%, radius
    +1.1 to +1.3%."""
    clean = depth_of(TRUTH, VISIBLE)
    r = float(TRUTH.radius)
    cases = [(clean, dict(axis=0.1, base=0.005 * r, height=0.01, radius=0.01))]
    cases += [
        (noisy(clean, seed), dict(axis=0.2, base=0.03 * r, height=0.06, radius=0.03))
        for seed in range(1, 6)
    ]
    for depth, tol in cases:
        obs, points, size = samples(depth, VISIBLE)
        err = start_errors(
            _starts.cone_from_cap(points, obs.noise, size, np.random.default_rng(0)), TRUTH, VISIBLE
        )
        assert err["axis"] < tol["axis"] and err["base"] < tol["base"], (err, tol)
        assert abs(err["height"]) < tol["height"] and abs(err["radius"]) < tol["radius"], (err, tol)


def test_regression_cone_from_cap_none_without_a_cap():
    """`cone_from_cap` takes no tangent strip of the lateral surface for a cap, nor a disc alone.

    With the cap hidden, RANSAC's largest plane is a tangent plane of the lateral surface, the
    strip along a generatrix where it touches (noise draw 1: a 'cap' 110 degrees off). Such a
    strip is not round: no cap, noise-free or for any of five draws. A disc seen alone has a
    cap but nothing off it to give a height: no cone either."""
    clean = depth_of(TRUTH, HIDDEN)
    for depth in [clean] + [noisy(clean, seed) for seed in range(1, 6)]:
        obs, points, size = samples(depth, HIDDEN)
        assert _starts.cone_from_cap(points, obs.noise, size, np.random.default_rng(0)) is None
    disc = conefit.Cone(np.zeros(3), np.array([0.1, 0.0, 1.0]), 1e-3, 0.15)
    obs, points, size = samples(depth_of(disc, VISIBLE), VISIBLE)
    assert _starts.cone_from_cap(points, obs.noise, size, np.random.default_rng(0)) is None


# ----------------------------------------------------------------------------- the apex


def test_apex_by_ransac_looking_into_an_open_end():
    """tests/test_fit.py's open cone seen into its open end, noise-free: only 62% of the
    smoothed normals' tangent planes pass within 1 mm of the apex (the rest are spoilt where
    the rim hides the inner wall), and the least-squares tangent-plane apex lands 0.37 m off.
    The best-supported point of three-plane trials, refined, lands within 1 mm (measured);
    the cone built on it has its axis within 0.1 degree."""
    clean = depth_of(TRUTH, VISIBLE, capped=False)
    obs = _observation.observe_depth(clean, VISIBLE, 1.0)
    p, n, points, size = _starts.surface_samples(obs, np.random.default_rng(0))
    V = _starts.apex_by_ransac(p, n, size, np.random.default_rng(0))
    b_true, u_true = in_camera(TRUTH, VISIBLE)
    apex_true = b_true + float(TRUTH.height) * u_true
    assert np.linalg.norm(V - apex_true) < 2e-3
    err = start_errors(_starts.cone_from_apex(V, points, size), TRUTH, VISIBLE)
    assert err["axis"] < 0.1, err


# ----------------------------------------------------------------------------- occlusion


def test_regression_occluding_pixels_only_inside_an_open_cone():
    """Occluding pixels are marked inside an open cone's rim and nowhere on a capped cone.

    `_observation.occluding_pixels` marks the pixels by the depth jump where an open cone's rim
    hides its inner wall, and nothing on a capped cone (convex: no jump inside its silhouette;
    its limb steepens gradually), noise-free or with 1 mm noise; on the open cone, 2-25% of the
    object (a band along the rim's near edge). (`fit_depth` computes it for open cones only; it
    is called here on every view.)"""
    for cone_depth, cam, expect in [
        (depth_of(TRUTH, VISIBLE, capped=False), VISIBLE, True),
        (depth_of(TRUTH, VISIBLE), VISIBLE, False),
        (depth_of(TRUTH, HIDDEN), HIDDEN, False),
    ]:
        for depth in (cone_depth, noisy(cone_depth, 7)):
            obs = _observation.observe_depth(depth, cam, 1.0)
            occluding = _observation.occluding_pixels(obs.depth, obs.valid, obs.noise)
            assert occluding.any() == expect, (cam is VISIBLE, expect, int(occluding.sum()))
            if expect:  # a band along the rim's near edge, a small share of the object
                assert 0.02 < occluding.sum() / np.count_nonzero(depth) < 0.25


# ----------------------------------------------------------------------------- the starts


def test_distinct_starts_skips_twins_and_keeps_the_order():
    u = np.array([0.0, 0.0, 1.0])
    tilt = lambda deg: np.array([math.sin(math.radians(deg)), 0.0, math.cos(math.radians(deg))])
    a = (np.zeros(3), u, 0.4, 0.1)
    twin = (np.zeros(3), tilt(0.5), 0.405, 0.102)  # apex 6 mm (< 2% of h) off, h +1.25%, r +2%
    tilted = (np.zeros(3), tilt(3.0), 0.4, 0.1)
    longer = (np.zeros(3), u, 0.44, 0.1)
    flipped = (np.zeros(3), -u, 0.4, 0.1)
    picked = list(_ranking.distinct_starts([a, twin, tilted, longer, flipped], 3))
    assert [p is q for p, q in zip(picked, [a, tilted, longer])] == [True] * 3
    assert len(list(_ranking.distinct_starts([a, twin, tilted, longer, flipped], 9))) == 4


# ----------------------------------------------------------------------------- end to end


def _cap_scene():
    """A scene of benchmarks/bench_init.py's generator (seed 0; its index, 34, seeds the noise
    here), its numbers rounded to 6 digits: r/h 0.23, 1189 pixels, 2.8 m from a 640x480
    f = 500 camera that sees the cap 61 degrees below the base plane."""
    axis = np.array([0.756271, 0.35149, -0.551823])
    cone = conefit.Cone(
        np.array([-0.161031, -0.074842, 0.117499]), axis / np.linalg.norm(axis), 0.425856, 0.096016
    )
    f32 = lambda x: np.asarray(x, np.float32)
    cam = conefit.Camera.look_at(
        f32([-1.380257, -2.00707, 1.297661]),
        f32([0.0, 0.0, 0.0]),
        f32([-0.97746, -0.124506, 0.170498]),
        f32(500),
        f32(500),
        f32(319.5),
        f32(239.5),
        640,
        480,
    )
    clean = np.asarray(jax.jit(conefit.render_depth)(cone, cam))
    return cone, cam, noisy(clean, 34).astype(np.float32)


def test_regression_cap_visible_fitted_from_no_guess():
    """A cone seen with its cap in view is fitted from no guess: the cap's plane gives the start.

    In `_cap_scene` every start from the normals alone is 120-170 degrees off (the cap's
    normals read as lateral ones). Tolerance: bench_init's success test (apex 5 mm, axis 1
    degree, height and radius 5%), and converged."""
    cone, cam, depth = _cap_scene()
    assert_bench_init_success(conefit.fit_depth(depth, cam), cone)


# ----------------------------------------------------------------------------- helpers' speedups


def test_median_is_numpys():
    """`_robust.median` (the robust weights' scale, 3x faster than `np.median`) returns the same
    number as `np.median` bit for bit: odd and even lengths, ties, a single entry; NaN
    wherever numpy's is NaN (any NaN entry, or an empty array)."""
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 7, 10, 999, 1000):
        for _ in range(20):
            a = np.abs(rng.standard_normal(n))
            a[rng.integers(0, n, n // 3)] = a[0]  # ties
            assert _robust.median(a) == float(np.median(a)), n
    assert math.isnan(_robust.median(np.array([1.0, np.nan, 2.0])))
    assert math.isnan(_robust.median(np.array([])))


def test_weighted_lstsq_against_lapack():
    """`_starts.weighted_lstsq` (2x2 normal equations, column by column) against LAPACK's lstsq
    on the weighted system: 1e-9 relative (the columns' condition number here is about 10,
    squared by the normal equations: some 100 eps); NaN for a singular system."""
    rng = np.random.default_rng(6)
    for _ in range(20):
        n = int(rng.integers(10, 6000))
        A = np.stack([np.ones(n), rng.normal(0.3, 0.1, n)], 1)
        b = A @ rng.standard_normal(2) + 0.01 * rng.standard_normal(n)
        w = rng.uniform(0, 1, n)
        ref = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)[0]
        np.testing.assert_allclose(_starts.weighted_lstsq(A, b, w), ref, rtol=1e-9, atol=1e-12)
    A = np.stack([np.ones(50), np.ones(50)], 1)
    assert np.all(np.isnan(_starts.weighted_lstsq(A, np.ones(50), np.ones(50))))


def test_median_rows_is_numpy_median_row_by_row():
    """`_robust.median_rows` (a batch of masked rows: one sort of the batch for short rows, a
    partition per row for long ones) gives `np.median` of each row's masked entries exactly:
    odd and even counts, a single entry, NaN for a row with none or with a NaN among them."""
    rng = np.random.default_rng(7)
    for width in (60, _robust._SORT_MEDIAN_ROWS + 1, 3000):
        values = rng.standard_normal((6, width))
        mask = rng.random((6, width)) < np.array([0.9, 0.5, 0.1, 1.0, 0.0, 0.7])[:, None]
        mask[1, :] = False
        mask[1, 3] = True  # one entry
        values[5, np.flatnonzero(mask[5])[2]] = np.nan
        values[0, np.flatnonzero(~mask[0])[:3]] = np.nan  # outside the mask: ignored
        got = _robust.median_rows(values, mask)
        for k in range(6):
            kept = values[k, mask[k]]
            if len(kept) == 0 or np.isnan(kept).any():
                assert math.isnan(got[k]), (width, k)
            else:
                assert got[k] == float(np.median(kept)), (width, k)


def test_robust_lstsq_batch_against_a_system_by_system_irls():
    """`_starts._robust_lstsq` on a batch of masked systems against an IRLS written system by
    system with LAPACK's lstsq and `np.median` (Tukey weights at 3 scales, the scale from every
    max(1, rows // 1000)-th kept row): 1e-9 relative, as `test_weighted_lstsq_against_lapack`
    (six passes of it); a singular system gives NaN without touching the others."""
    rng = np.random.default_rng(8)
    K, M = 5, 2500
    A = np.stack([np.ones((K, M)), rng.normal(0.3, 0.1, (K, M))], 2)
    b = np.einsum("kmj,kj->km", A, rng.standard_normal((K, 2))) + 0.01 * rng.standard_normal((K, M))
    b[:, :100] += 5.0  # outliers for the weights to drop
    mask = rng.random((K, M)) < np.array([1.0, 0.6, 0.3, 0.9, 1.0])[:, None]
    A[4, :, 1] = 1.0  # singular: both columns constant
    got = _starts._robust_lstsq(A, b, mask, size=1.0)
    for k in range(4):
        a_k, b_k = A[k, mask[k]], b[k, mask[k]]
        w = np.ones(len(b_k))
        for _ in range(6):
            x = np.linalg.lstsq(a_k * w[:, None], b_k * w, rcond=None)[0]
            r = a_k @ x - b_k
            scale = max(1.4826 * float(np.median(np.abs(r)[:: max(1, len(r) // 1000)])), 1e-4)
            z = np.abs(r) / (3 * scale)
            w = np.where(z < 1, (1 - z**2) ** 2, 0.0)
        np.testing.assert_allclose(got[k], x, rtol=1e-9, atol=1e-12, err_msg=str(k))
    assert np.all(np.isnan(got[4]))


def test_batched_starts_are_each_axis_alone():
    """`_cones_given_axes` and `cones_from_widths` fit every axis of a batch at once; each row
    is what that axis gives alone (a batch of one), to rounding (1e-9 of the scene). Among
    them the needle's principal axis and its reverse (one of them no cone from the width),
    the view direction (no width) and a NaN axis (no cone): one row's failure does not reach
    another's."""
    _, cam, depth = _needle_scene()
    p, n, points, size = _starts.surface_samples(
        _observation.observe_depth(depth, cam, 1.0), np.random.default_rng(0)
    )
    u = np.linalg.eigh(np.cov(points.T))[1][:, 2]
    view = points.mean(0) / np.linalg.norm(points.mean(0))
    U = np.array([u, -u, view, [np.nan] * 3, unit([0.3, -0.2, 1.0])])
    for batched, one in (
        (_starts.cones_from_widths(points, U, size), _starts.cone_from_widths),
        (
            _starts._cones_given_axes(p, n, points, U, size),
            lambda pts, a, s: _starts._cones_given_axes(p, n, pts, a[None], s)[0],
        ),
    ):
        assert len(batched) == len(U)
        for k, a in enumerate(U):
            alone = one(points, a, size)
            if alone is None:
                assert batched[k] is None, k
                continue
            assert batched[k] is not None, k
            for x, y in zip(batched[k], alone):
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-9 * size, err_msg=str(k))
    widths = _starts.cones_from_widths(points, U, size)
    assert (widths[0] is None) != (widths[1] is None)  # the width grows away from the apex
    assert widths[2] is None and widths[3] is None


def test_ranked_starts_cost_what_device_array_starts_cost():
    """`fit_depth` ranks its candidates with numpy-field cones (the compiled calls take them as
    they are) and hands the starts it tries over as device arrays: the ranking's coarse
    linearisation at a start (`Start.coarse`, which the coarse round begins from) is bit for
    bit the one at its device-array cone, in float32 and float64."""
    from conefit import _depth_data, _depth_starts, _options, _programs

    depth = noisy(depth_of(TRUTH, HIDDEN), 4)
    for dtype in (np.float32, np.float64):
        options = _options.FitOptions.resolve(
            dtype=None, data_dtype=np.dtype(dtype), solver=None, rtol=None, atol=None,
            verbose=False, fixed=(), init=None, capped=True, max_steps=100, max_rounds=6,
        )  # fmt: skip
        problem = _depth_data.DepthProblem.build(
            depth.astype(dtype), HIDDEN, options, sigma=1.0, silhouette_weight=5e-5,
            robust=None, noise=None,
        )  # fmt: skip
        starts = list(_depth_starts.depth_starts(problem, None))
        assert starts and all(isinstance(s.cone.base, jax.Array) for s in starts)
        for start in starts[:2]:
            model = problem.model(start.cone, options.free)
            theta = _programs.initial_at(model, options.param_dtype)
            fresh = _programs.linearise_depth(model, problem.coarse, theta)
            for a, b in zip(start.coarse, fresh):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_regression_small_object_keeps_the_best_of_its_starts():
    """A small object's fit keeps its least-cost start: the minimum the fit from the truth finds.

    Under 300 pixels (the small-object rule) the misfit test cannot tell a wrong minimum from
    noise, so every start is refined and the least cost kept. A cone of bench_init's kind
    (122 pixels, 2.4 m away, the cap visible) with three noise draws: keeping the first start
    whose fit passes the misfit test would give a depth rms 1.067x, 1.020x and 1.128x that of
    the fit started at the true cone (draw 2: apex 8 mm off). Tolerance: the same minimum as
    the fit from the truth, to 0.1% of the rms (measured equal to 4 digits; distinct minima
    here differ by 2% or more)."""
    axis = unit((-0.64706, -0.760062, 0.060157))
    h, r = 0.10569568183723424, 0.02854923826900106
    f = lambda x: np.asarray(x, np.float32)
    cam = conefit.Camera.look_at(
        f((0.861109, 2.155566, 0.389053)),
        f((0, 0, 0)),
        f((-0.110729, 0.789211, 0.604057)),
        f(500.0),
        f(500.0),
        f(319.5),
        f(239.5),
        640,
        480,
    )
    cone = conefit.Cone(f(-0.5 * h * axis), f(axis), np.float32(h), np.float32(r))
    clean = np.asarray(conefit.render_depth(cone, cam))
    for seed in (0, 3, 5):
        rng = np.random.default_rng(seed)
        depth = np.where(clean > 0, clean + rng.normal(0, 1e-3, clean.shape), 0).astype(np.float32)
        assert int((depth > 0).sum()) == 122
        fit = conefit.fit_depth(depth, cam)
        ref = conefit.fit_depth(depth, cam, init=cone)
        assert not fit.converged  # the small-object rule
        assert fit.rms <= 1.001 * ref.rms, (seed, fit.rms, ref.rms)


# ----------------------------------------------------------------------------- the early start


def _spied_rest(monkeypatch):
    """`staged_candidates` as `_depth_starts` calls it, recording each stage it runs: "tangent",
    "cap", and "every" for the whole list."""
    from conefit import _depth_starts

    calls = []

    def staged(*args, **kwargs):
        stages, every = _starts.staged_candidates(*args, **kwargs)
        spy = lambda name, f: lambda: calls.append(name) or f()
        return (spy("tangent", stages[0]), spy("cap", stages[1])), spy("every", every)

    monkeypatch.setattr(_depth_starts, "staged_candidates", staged)
    return calls


def test_early_start_fits_without_deriving_the_other_candidates(monkeypatch):
    """With the cap hidden the tangent-plane cone explains the coarse pixels to within
    EARLY_COST of the noise (its cost 2.2-3.7x that of noise-level residuals over three noise
    draws of this scene), and its fit is refined before any other candidate is derived; with
    the cap in view its normals spoil the tangent planes and the cap's cone is the one refined,
    again before the per-axis candidates. Tolerance: bench_init's success test, and
    converged."""
    calls = _spied_rest(monkeypatch)
    depth = noisy(depth_of(TRUTH, HIDDEN), 4).astype(np.float32)
    assert_bench_init_success(conefit.fit_depth(depth, HIDDEN), TRUTH)
    assert calls == ["tangent"]
    calls.clear()
    cone, cam, depth = _cap_scene()
    assert_bench_init_success(conefit.fit_depth(depth, cam), cone)
    assert calls == ["tangent", "cap"]


def test_refused_early_start_falls_back_to_the_ranked_candidates(monkeypatch):
    """Where the early start's fit is refused the other candidates are derived, ranked and
    tried, the early one not again: the cap-in-view scene with EARLY_COST so large that its
    spoilt tangent-plane cone (120-170 degrees off, `test_regression_cap_visible_fitted_from_
    no_guess`) is tried first. Tolerance: bench_init's success test, and converged."""
    from conefit import _depth_starts, _fit

    calls = _spied_rest(monkeypatch)
    monkeypatch.setattr(_depth_starts, "EARLY_COST", 1e12)
    tried = []
    attempt = _fit._attempt
    monkeypatch.setattr(
        _fit,
        "_attempt",
        lambda problem, start, k: tried.append(start) or attempt(problem, start, k),
    )
    cone, cam, depth = _cap_scene()
    assert_bench_init_success(conefit.fit_depth(depth, cam), cone)
    assert calls == ["tangent", "every"] and len(tried) >= 2
    axes = [np.asarray(s.cone.direction, np.float64) for s in tried]
    assert all(axes[0] @ a < 1 - 1e-12 for a in axes[1:])  # the early start is not tried again
