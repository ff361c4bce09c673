"""`conefit.fit_depth_batch`: output shapes, agreement with `fit_depth` image by image, one
camera for all against one per image, per-image starts, bad input, and the same batch spread
over two host devices in a subprocess (`XLA_FLAGS=--xla_force_host_platform_device_count=2`).

Compilation dominates this file's runtime, so it fits only test_fit.py's two 320x240 scenes
(f = 250; the cap hidden, the cap visible: 2837 and 2953 cone pixels, 2109 and 2280 band
pixels, all in the 3072 bucket), in float64 with 1 mm noise: `fit_depth` on them shares the
compilations of test_fit.py, and every batch here has two images, so all the batch calls
share one compilation of each batched stage.

Tolerances, and where they come from:

- batch against `fit_depth`: both run the same rounds on the same residuals (except a last
  round that `fit_depth` skips where a Gauss-Newton step promises less than 1e-4 std, and
  the batch runs: it moves the fit by less than its own stopping test), so they differ by
  floating-point rounding only (padding to another length, a batched program), which the
  solver's stopping test (a step below rtol = 1e-6 of the noise-scaled parameters, in which a
  unit is about one standard deviation at the start of a round) turns into a difference of a
  few 1e-6 standard deviations (measured: 7e-6). The bound is 1e-3 of each field's own
  standard deviation, and the reported standard deviations themselves within 1e-4 relative
  (they come from the Jacobian at two points that close: measured 2e-8).
- from an `init` 1-2 cm and 3 degrees off, the cap-hidden image ends 0.017 standard deviations
  (base; axis 0.013) from `fit_depth`'s answer, the same at rtol = atol = 1e-9 as at 1e-6, so
  not the stopping test: about 100 Levenberg-Marquardt steps from a distant start let the two
  programs' rounding send the iteration to a neighbouring stopping point of a cost that is
  only piecewise smooth (the model's rim crossing pixel centres). The bound there is 0.1
  standard deviation, a tenth of what the issue asks ("within the fits' own std"), and the
  standard deviations within 1e-3 relative; the same for one device against two (from the
  same starts; a partitioned program rounds differently again).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import conefit

W, H, F = 320, 240, 250.0
TARGET = np.array([0.0, 0.0, 0.15])
TRUTH = conefit.Cone(np.zeros(3), np.array([0.1, 0.0, 1.0]), 0.4, 0.15)
FIELDS = ("base", "axis", "height", "radius")
NOISE = 1e-3

render = jax.jit(conefit.render_depth)


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def camera(view, distance):
    eye = TARGET + distance * unit(view)
    return conefit.Camera.look_at(
        eye, TARGET, np.array([0.0, 0.0, 1.0]), F, F, (W - 1) / 2, (H - 1) / 2, W, H
    )


HIDDEN = camera((1.0, 0.3, 0.8), 1.25)  # test_fit.py's cap-hidden scene
VISIBLE = camera((1.0, 0.3, -0.5), 1.2)  # and its cap-visible one


def noisy(cam, seed):
    clean = np.asarray(render(TRUTH, cam))
    rng = np.random.default_rng(seed)
    return np.where(clean > 0, clean + rng.normal(0, NOISE, clean.shape), 0.0)


def pick(fit, i):
    """Image i's (cone fields, std fields) of a batch result, as numpy."""
    return (
        {f: np.asarray(getattr(fit.cone, f))[i] for f in FIELDS},
        {f: np.asarray(getattr(fit.std, f))[i] for f in FIELDS},
    )


def check_close(cone, std, ref, *, std_frac=1e-3, std_rel=1e-4):
    """`cone` and `std` (dicts of numpy fields) against the single-image FitResult `ref`."""
    for f in FIELDS:
        s = np.asarray(getattr(ref.std, f))
        assert np.all(np.isfinite(s) & (s > 0)), (f, s)
        gap = np.abs(cone[f] - np.asarray(getattr(ref.cone, f))) / s
        assert np.max(gap) <= std_frac, (f, gap)
        np.testing.assert_allclose(std[f], s, rtol=std_rel, atol=0, err_msg=f)


@pytest.fixture(scope="module")
def scenes():
    """Three noisy images: cap hidden (two draws) and cap visible (one), with their cameras
    and the single-image fits to compare against."""
    depths = [noisy(HIDDEN, 1), noisy(VISIBLE, 2), noisy(HIDDEN, 3)]
    cams = [HIDDEN, VISIBLE, HIDDEN]
    singles = [conefit.fit_depth(d, c) for d, c in zip(depths, cams)]
    return depths, cams, singles


@pytest.fixture(scope="module")
def per_camera(scenes):
    """The cap-hidden and cap-visible images as one batch, one camera each."""
    depths, cams, _ = scenes
    return conefit.fit_depth_batch(np.stack(depths[:2]), cams[:2])


@pytest.fixture(scope="module")
def one_camera(scenes):
    """The two cap-hidden draws as one batch with one camera for both."""
    depths, _, _ = scenes
    return conefit.fit_depth_batch(np.stack([depths[0], depths[2]]), HIDDEN)


def test_output_shapes(per_camera):
    fit = per_camera
    for tree in (fit.cone, fit.std):
        assert np.shape(tree.base) == (2, 3) and np.shape(tree.axis) == (2, 3)
        assert np.shape(tree.height) == (2,) and np.shape(tree.radius) == (2,)
    for name, shape in (
        ("converged", (2,)),
        ("steps", (2,)),
        ("rms", (2,)),
        ("unidentified", (2, 4)),
    ):
        assert np.shape(getattr(fit, name)) == shape, name
    assert isinstance(fit.message, tuple) and len(fit.message) == 2
    assert np.asarray(fit.converged).tolist() == [True, True], fit.message
    assert fit.unidentified_names == ((), ())


def test_batch_result_indexes_as_image_results(per_camera):
    """`results[k]` is image k's FitResult: every leaf sliced at k, its message the batch's
    k-th, and the batch goes through jax.tree operations."""
    fit = per_camera
    assert len(fit) == 2
    for k in range(2):
        one = fit[k]
        assert one.batch_shape == ()
        assert one.message == fit.message[k]
        assert bool(one.converged) == bool(fit.converged[k])
        np.testing.assert_array_equal(np.asarray(one.cone.base), np.asarray(fit.cone.base)[k])
        assert one.result == conefit.RESULTS.converged
    doubled = jax.tree.map(lambda x: x, fit)
    assert doubled.message == fit.message
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(fit.cone.axis), axis=1), 1.0, rtol=0, atol=1e-12
    )
    # The fitted cone is within a few standard deviations of the truth (sanity, not the test).
    for i in range(2):
        cone, std = pick(fit, i)
        for f in FIELDS:
            assert np.all(
                np.abs(cone[f] - np.asarray(getattr(TRUTH, f) if f != "axis" else TRUTH.direction))
                <= 6 * std[f]
            ), f


def test_matches_fit_depth(scenes, per_camera):
    _, _, singles = scenes
    for i in range(2):
        check_close(*pick(per_camera, i), singles[i])
        assert per_camera.message[i] == singles[i].message
        assert per_camera.converged[i] == singles[i].converged
        assert per_camera.unidentified_names[i] == singles[i].unidentified_names
        assert math.isclose(
            per_camera.rms[i], singles[i].rms, rel_tol=1e-6
        )  # rms: a 1e-6-std move changes it ~1e-12


def test_one_camera_for_all_equals_one_per_image(scenes, one_camera):
    depths, _, singles = scenes
    both = conefit.fit_depth_batch(np.stack([depths[0], depths[2]]), [HIDDEN, HIDDEN])
    # The same computation on the same numbers: identical.
    for f in FIELDS:
        np.testing.assert_array_equal(
            np.asarray(getattr(both.cone, f)), np.asarray(getattr(one_camera.cone, f))
        )
    assert both.message == one_camera.message
    np.testing.assert_array_equal(np.asarray(both.steps), np.asarray(one_camera.steps))
    check_close(*pick(one_camera, 0), singles[0])
    check_close(*pick(one_camera, 1), singles[2])


def starts():
    """Per-image starting cones, 1-2 cm and 3 degrees off the truth."""
    u = np.asarray(TRUTH.direction)
    inits = [
        conefit.Cone(np.asarray(TRUTH.base) + d, unit(u + a), 0.42, 0.14)
        for d, a in (([0.01, -0.01, 0.0], [0.05, 0.0, 0.0]), ([-0.01, 0.0, 0.01], [0.0, 0.05, 0.0]))
    ]
    return inits, conefit.Cone(
        *(np.stack([np.asarray(getattr(c, f)) for c in inits]) for f in FIELDS)
    )


@pytest.fixture(scope="module")
def init_fit(scenes):
    depths, cams, _ = scenes
    return conefit.fit_depth_batch(np.stack(depths[:2]), cams[:2], init=starts()[1])


def test_init_per_image(scenes, init_fit):
    """A Cone with a leading batch axis as `init`: each image starts from its own cone, like
    `fit_depth(init=...)` (no candidate ranking)."""
    depths, cams, _ = scenes
    inits, _ = starts()
    for i in range(2):
        ref = conefit.fit_depth(depths[i], cams[i], init=inits[i])
        check_close(*pick(init_fit, i), ref, std_frac=0.1, std_rel=1e-3)  # see the module docstring


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda d: (d[0], HIDDEN), r"`depths` must be a 3-D"),
        (lambda d: (d.astype(np.int32), HIDDEN), r"`depths` must hold floats"),
        (
            lambda d: (d, [HIDDEN, VISIBLE, HIDDEN]),
            r"`camera_or_cameras` holds 3 cameras but `depths` holds 2",
        ),
        (lambda d: (d, "camera"), r"`camera_or_cameras` must be a Camera"),
        (
            lambda d: (d[:, :, :-1], HIDDEN),
            r"`camera_or_cameras\[0\]` is 320x240 but the images in `depths` are 319x240",
        ),
        (
            lambda d: (d, [HIDDEN, conefit.Camera(F, F, 79.5, 59.5, 160, 120)]),
            r"`camera_or_cameras\[1\]` is 160x120",
        ),
    ],
)
def test_bad_input(scenes, make, match):
    depths, _, _ = scenes
    d = np.stack(depths[:2])
    with pytest.raises(ValueError, match=match):
        conefit.fit_depth_batch(*make(d))


@pytest.mark.parametrize(
    "noise, match",
    [
        ([1e-3], r"`noise` has 1 entries for 2 images"),
        ([1e-3, 0.0], r"`noise\[1\]` must be None or the depth noise level"),
        (-1.0, r"`noise` must be None or the depth noise level"),
        ("1mm", r"`noise` must be None, a positive number of metres or a sequence of 2"),
    ],
)
def test_bad_noise(scenes, noise, match):
    depths, _, _ = scenes
    with pytest.raises(ValueError, match=match):
        conefit.fit_depth_batch(np.stack(depths[:2]), HIDDEN, noise=noise)


def test_noise_per_image(scenes):
    """`noise` per image: the first image judged against 0.01 mm, a hundredth of its 1 mm
    noise, is refused and says so; the second, estimated, converges on `fit_depth`'s answer
    (within the batch's own rounding: see the module docstring)."""
    depths, cams, singles = scenes
    fit = conefit.fit_depth_batch(np.stack(depths[:2]), cams[:2], noise=[1e-5, None])
    assert np.asarray(fit.converged).tolist() == [False, True], fit.message
    assert "x the given noise level (0.01 mm)" in fit.message[0], fit.message[0]
    check_close(*pick(fit, 1), singles[1])


def test_bad_init_and_empty_image(scenes):
    depths, _, _ = scenes
    d = np.stack(depths[:2])
    bad = conefit.Cone(
        np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1)), np.full(3, 0.4), np.full(3, 0.15)
    )
    with pytest.raises(
        ValueError, match=r"`init` must be one Cone .* or one per image \(base \(2, 3\)\)"
    ):
        conefit.fit_depth_batch(d, HIDDEN, init=bad)
    with pytest.raises(ValueError, match=r"`init` must have finite fields"):
        conefit.fit_depth_batch(
            d, HIDDEN, init=jax.tree.map(lambda x: np.full_like(np.asarray(x), np.nan), TRUTH)
        )
    d[1, 0, 0] = -1.0
    with pytest.raises(ValueError, match=r"`depths\[1\]` has 1 negative values"):
        conefit.fit_depth_batch(d, HIDDEN)
    d[1] = 0.0
    with pytest.raises(ValueError, match=r"`depths\[1\]` has 0 valid pixels"):
        conefit.fit_depth_batch(d, HIDDEN)


def test_two_host_devices(scenes, init_fit, tmp_path):
    """`init_fit`'s batch over two host devices, in a fresh process (with `init`, so that the
    child compiles no candidate ranking): the results of one device, and the output sharded
    over both, one image each. Then the first image alone, padded to two with a copy of
    itself: the same answer."""
    depths, cams, _ = scenes
    _, batched = starts()
    np.savez(
        tmp_path / "in.npz",
        depths=np.stack(depths[:2]),
        **{f"init_{f}": np.asarray(getattr(batched, f)) for f in FIELDS},
        **{
            f"{name}_{k}": np.asarray(getattr(cams[k], name))
            for k in range(2)
            for name in ("fx", "fy", "cx", "cy", "R", "t")
        },
    )
    code = textwrap.dedent(
        f"""
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np, conefit
        assert len(jax.devices()) == 2, jax.devices()
        z = np.load({str(tmp_path / "in.npz")!r})
        cams = [conefit.Camera(z[f"fx_{{k}}"], z[f"fy_{{k}}"], z[f"cx_{{k}}"], z[f"cy_{{k}}"],
                               {W}, {H}, R=z[f"R_{{k}}"], t=z[f"t_{{k}}"]) for k in range(2)]
        init = jax.tree.map(np.asarray, conefit.Cone(*(z[f"init_{{f}}"] for f in {FIELDS})))
        fit = conefit.fit_depth_batch(z["depths"], cams, init=init)
        base = fit.cone.base
        assert base.sharding.device_set == set(jax.devices()), base.sharding
        shards = base.addressable_shards
        assert len({{s.device for s in shards}}) == 2, shards
        assert [s.data.shape for s in shards] == [(1, 3), (1, 3)], shards
        first = jax.tree.map(lambda x: x[:1], init)
        one = conefit.fit_depth_batch(z["depths"][:1], cams[:1], init=first)
        assert np.shape(one.cone.base) == (1, 3) and len(one.message) == 1
        out = {{}}
        for name, r in (("two", fit), ("one", one)):
            for f in {FIELDS}:
                out[f"{{name}}_{{f}}"] = np.asarray(getattr(r.cone, f))
                out[f"{{name}}_std_{{f}}"] = np.asarray(getattr(r.std, f))
            out[f"{{name}}_converged"] = np.asarray(r.converged)
        np.savez({str(tmp_path / "out.npz")!r}, **out)
        print("ok")
        """
    )
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=2"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")
    z = np.load(tmp_path / "out.npz")
    for name, count in (("two", 2), ("one", 1)):
        assert z[f"{name}_converged"].all()
        for j in range(count):
            ref_cone, ref_std = pick(init_fit, j)
            for f in FIELDS:
                # From `init`, as in test_init_per_image: 0.1 standard deviation (module docstring).
                gap = np.abs(z[f"{name}_{f}"][j] - ref_cone[f]) / ref_std[f]
                assert np.max(gap) <= 0.1, (name, j, f, gap)
                np.testing.assert_allclose(z[f"{name}_std_{f}"][j], ref_std[f], rtol=1e-3, atol=0)


def test_disc_seen_alone_in_a_batch(scenes, per_camera):
    """A disc seen alone (tests/test_adversarial.py's scene) in a batch with two cones:
    `fit_depth` fits it with its height held (see `_disc.disc_start`), so the batch hands it to
    `fit_depth` and its entry is that result exactly; the cones go through the batch as the
    batch of those two alone (`per_camera`, the same computation: the same numbers), and so
    against their single-image fits as in `test_matches_fit_depth`."""
    from .test_adversarial import _disc_scene

    depths, cams, singles = scenes
    _, disc_cam, _, disc_depth = _disc_scene()
    alone = conefit.fit_depth(disc_depth, disc_cam)
    fit = conefit.fit_depth_batch(np.stack([disc_depth, *depths[:2]]), [disc_cam, *cams[:2]])
    cone, std = pick(fit, 0)
    for f in FIELDS:
        np.testing.assert_array_equal(cone[f], np.asarray(getattr(alone.cone, f)), err_msg=f)
        np.testing.assert_array_equal(std[f], np.asarray(getattr(alone.std, f)), err_msg=f)
    assert (fit.message[0], fit.converged[0], fit.unidentified_names[0], fit.steps[0]) == (
        alone.message,
        alone.converged,
        alone.unidentified_names,
        alone.steps,
    )
    assert fit.unidentified_names[0] == ("height",)
    for i in range(2):
        for f in FIELDS:
            np.testing.assert_array_equal(
                np.asarray(getattr(fit.cone, f))[i + 1], np.asarray(getattr(per_camera.cone, f))[i]
            )
        check_close(*pick(fit, i + 1), singles[i])
        assert fit.message[i + 1] == singles[i].message
        assert fit.converged[i + 1] == singles[i].converged
