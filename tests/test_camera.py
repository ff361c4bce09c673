"""Camera: projection, undistortion and pixel rays against OpenCV, autodiff, validation, pytrees.

OpenCV is the reference throughout: `cv2.projectPoints` for projection, `cv2.Rodrigues` for
rotations and `cv2.undistortPoints` for the inverse. Its float64 arithmetic is the truth for
both dtypes: a float32 case gives OpenCV the float32-rounded inputs, so the comparison measures
conefit's float32 arithmetic (and the float32 rounding of R), not the rounding of the inputs.
"""

from __future__ import annotations

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import conefit
from conefit import Camera
from conefit._camera import map_pixel_rays

# Kept local so that this file depends on nothing but conefit and OpenCV.
EPS = {np.dtype(d): float(np.finfo(d).eps) for d in (np.float32, np.float64)}


def central_jvp(f, x, v, step):
    """float64 central difference (f(x + step v) - f(x - step v)) / (2 step)."""
    return (f(x + step * v) - f(x - step * v)) / (2 * step)


W, H = 64, 48
# fx = 60 on a 64 x 48 image puts the corners at a distorted normalised radius of 0.65 (a ~75
# degree diagonal field of view with these lenses). Both lenses below stay monotone up to a
# distorted radius of 0.83 or more, so every pixel has one preimage, as for a real calibration.
INTRINSICS = dict(fx=60.0, fy=61.5, cx=31.7, cy=23.4)
DISTORTIONS = {
    "none": None,
    "brown5": np.array([-0.28, 0.07, 1e-3, -5e-4, -0.01]),
    "brown4": np.array([-0.28, 0.07, 1e-3, -5e-4]),
    # A rational model of the kind CALIB_RATIONAL_MODEL returns: numerator and denominator
    # nearly cancel, leaving a barrel distortion close to the one above.
    "rational8": np.array([0.5, -0.1, 1e-3, -5e-4, 0.01, 0.78, 0.02, 0.03]),
}
# cv2.undistortPoints stops after 5 iterations by default and is then not converged at the
# corners of these lenses. With EPS in the criteria it iterates until the reprojection error in
# pixels is below epsilon or the count runs out: 1e-12 px stops it ~2e-14 (100 eps) short of the
# root in normalised coordinates (checked against 40-digit arithmetic), so ask for 1e-15 px,
# which takes it to float64 rounding.
TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)


# Jitted once here so that the suite compiles each computation once per shape and dtype, rather
# than dispatching (and compiling) every primitive eagerly: the suite has to be quick on 2 cores.
project = jax.jit(lambda camera, points: camera.project(points))
undistort = jax.jit(lambda camera, u, v: camera.undistort(u, v))
pixel_rays = jax.jit(lambda camera: camera.pixel_rays())


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """The dtype under test; float64 runs inside `jax.enable_x64`, restored afterwards."""
    if request.param == "float64":
        with jax.enable_x64(True):
            yield np.dtype(np.float64)
    else:
        yield np.dtype(np.float32)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _pose(seed):
    rng = np.random.default_rng(seed)
    rvec = rng.normal(size=3) * 0.8
    tvec = rng.uniform(-0.5, 0.5, size=3) + np.array([0.0, 0.0, 3.0])
    return rvec, tvec


def _camera(dist_name, dtype, seed=0):
    """A rotated, translated camera from inputs rounded to `dtype`, and those inputs in float64."""
    rvec, tvec = _pose(seed)
    rvec, tvec = rvec.astype(dtype), tvec.astype(dtype)
    f = INTRINSICS
    K = np.array([[f["fx"], 0, f["cx"]], [0, f["fy"], f["cy"]], [0, 0, 1]], dtype=dtype)
    dist = DISTORTIONS[dist_name]
    dist = None if dist is None else dist.astype(dtype)
    camera = Camera.from_opencv(K, dist, width=W, height=H, rvec=rvec, tvec=tvec)
    ref = dict(
        K=K.astype(np.float64),
        dist=np.zeros(5) if dist is None else dist.astype(np.float64),
        rvec=rvec.astype(np.float64),
        tvec=tvec.astype(np.float64),
        R=np.asarray(camera.R, dtype=np.float64),
    )
    return camera, ref


def _visible_points(ref, n, rng, dtype):
    """World points whose ideal projections lie inside the image, depths 1 to 4 m."""
    xy = rng.uniform([-0.5, -0.37], [0.5, 0.37], size=(n, 2))
    z = rng.uniform(1.0, 4.0, size=(n, 1))
    p_cam = np.concatenate([xy * z, z], axis=1)
    R, _ = cv2.Rodrigues(ref["rvec"])
    return ((p_cam - ref["tvec"]) @ R).astype(dtype)


def _cv_project(points, ref):
    points = np.asarray(points, np.float64)
    uv, _ = cv2.projectPoints(points, ref["rvec"], ref["tvec"], ref["K"], ref["dist"])
    return uv.reshape(-1, 2)


def _cv_undistort(uv, ref):
    uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, ref["K"], ref["dist"], criteria=TIGHT)
    return xy.reshape(-1, 2)


def _pixel_grid():
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)


# ---------------------------------------------------------------------- projection


@pytest.mark.parametrize("dist_name", ["none", "brown4", "brown5", "rational8"])
def test_project_matches_opencv(dtype, dist_name):
    camera, ref = _camera(dist_name, dtype)
    points = _visible_points(ref, 200, np.random.default_rng(1), dtype)
    got = np.asarray(camera.project(jnp.asarray(points)), np.float64)
    assert got.dtype == np.float64 and camera.dtype == dtype
    want = _cv_project(points, ref)
    # Rounding: world_to_camera, the division by z and the distortion polynomial are each a
    # few operations with relative error eps on values of size (|p| + |t|) / z (camera-frame
    # coordinates relative to depth), and the result is scaled by fx, so the error in pixels
    # is eps * fx * (|p| + |t|) / z times a small count. The largest observed count is 0.93
    # (5 poses x 200 points, both dtypes, every lens); 4 leaves a margin of 4. That is about
    # 1e-4 px in float32 and 2e-13 px in float64.
    p_cam = points.astype(np.float64) @ ref["R"].T + ref["tvec"]
    size = np.linalg.norm(points, axis=1) + np.linalg.norm(ref["tvec"])
    scale = INTRINSICS["fx"] * size / p_cam[:, 2]
    err = np.abs(got - want).max(axis=1)
    assert np.all(err <= 4 * EPS[dtype] * scale), (err / (EPS[dtype] * scale)).max()


def test_project_batch_shapes():
    camera, ref = _camera("brown5", np.float32)
    points = _visible_points(ref, 6, np.random.default_rng(2), np.float32)
    flat = project(camera, points)
    assert flat.shape == (6, 2)
    assert project(camera, points[0]).shape == (2,)
    batched = project(camera, points.reshape(3, 1, 2, 3))
    np.testing.assert_array_equal(batched, np.asarray(flat).reshape(3, 1, 2, 2))


def test_project_on_camera_plane_is_finite():
    """z = 0 is divided by 1, as OpenCV does, so neither the value nor the gradient is NaN."""
    camera = Camera(**INTRINSICS, width=W, height=H, dist=DISTORTIONS["brown5"])
    point = jnp.array([0.3, -0.2, 0.0])
    assert np.all(np.isfinite(project(camera, point)))
    grad = jax.jit(jax.grad(lambda p: camera.project(p).sum()))(point)
    assert np.all(np.isfinite(grad))


def test_frames_round_trip(x64):
    camera, ref = _camera("none", np.float64)
    points = np.random.default_rng(3).normal(size=(10, 3))
    p_cam = camera.world_to_camera(points)
    # |p| ~ 3 m and a handful of operations: 1e-14 m is ~15 eps of that.
    np.testing.assert_allclose(p_cam, points @ ref["R"].T + ref["tvec"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(camera.camera_to_world(p_cam), points, rtol=0, atol=1e-14)
    rotated = camera.rotate_to_camera(points)
    np.testing.assert_allclose(rotated, points @ ref["R"].T, rtol=0, atol=1e-14)
    np.testing.assert_allclose(camera.rotate_to_world(rotated), points, rtol=0, atol=1e-14)
    # The centre maps to the camera-frame origin; K is OpenCV's matrix.
    np.testing.assert_allclose(camera.world_to_camera(camera.center), 0, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(camera.K, ref["K"])


# ---------------------------------------------------------------------- undistortion


@pytest.mark.parametrize("dist_name", ["brown5", "rational8"])
def test_pixel_rays_match_opencv_and_round_trip(dtype, dist_name):
    camera, ref = _camera(dist_name, dtype)
    x, y = pixel_rays(camera)
    assert x.shape == y.shape == (H, W) and x.dtype == y.dtype == dtype
    got = np.stack([np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()], axis=1)
    uv = _pixel_grid()
    # Every pixel, corners included. The inverse's condition number is about 1 (the lens is
    # monotone out here) and |x|, |y| < 0.7, so the search converges to the rounding of its
    # inputs and residual: observed at most 2 eps (5 poses, both dtypes); 8 eps leaves 4.
    np.testing.assert_allclose(got, _cv_undistort(uv, ref), rtol=0, atol=8 * EPS[dtype])
    # Independently of cv2.undistortPoints: the ray (x, y, 1), taken to the world at a depth of
    # 2 m, projects back onto its pixel. The pixel error is fy times the error in y (plus the
    # rounding of the trip to the world and back): observed at most 2.6 eps * fy; 8 leaves 3.
    p_cam = np.concatenate([got, np.ones((len(got), 1))], axis=1) * 2.0
    p_world = (p_cam - ref["tvec"]) @ ref["R"]
    tol = 8 * EPS[dtype] * INTRINSICS["fy"]
    np.testing.assert_allclose(_cv_project(p_world, ref), uv, rtol=0, atol=tol)


def test_undistort_without_distortion_is_closed_form(dtype):
    camera, _ = _camera("none", dtype)
    u, v = _pixel_grid().T.astype(dtype)
    x, y = undistort(camera, u, v)
    f = {k: dtype.type(v) for k, v in INTRINSICS.items()}
    # The one extra derivative-only Newton step adds exactly zero to the value.
    np.testing.assert_array_equal(x, (u - camera.cx) / camera.fx)
    np.testing.assert_array_equal(y, (v - camera.cy) / camera.fy)
    xs, ys = pixel_rays(camera)
    np.testing.assert_array_equal(xs[7, 5], (dtype.type(5) - f["cx"]) / f["fx"])
    np.testing.assert_array_equal(ys[7, 5], (dtype.type(7) - f["cy"]) / f["fy"])


def test_undistort_inverts_project_on_points(x64):
    camera, ref = _camera("rational8", np.float64, seed=4)
    points = _visible_points(ref, 50, np.random.default_rng(5), np.float64)
    uv = project(camera, points)
    x, y = undistort(camera, uv[:, 0], uv[:, 1])
    p_cam = camera.world_to_camera(points)
    # Condition ~1 and |x| < 1: a few eps each for the projection and the search.
    tol = 16 * EPS[np.dtype("float64")]
    np.testing.assert_allclose(x, p_cam[:, 0] / p_cam[:, 2], rtol=0, atol=tol)
    np.testing.assert_allclose(y, p_cam[:, 1] / p_cam[:, 2], rtol=0, atol=tol)


def test_pixel_rays_dtype_and_no_baked_constants(x64):
    camera, _ = _camera("brown5", np.float64)
    x32, y32 = camera.pixel_rays(dtype=jnp.float32)
    assert x32.dtype == y32.dtype == jnp.float32 and x32.shape == (H, W)
    x64_, _ = pixel_rays(camera)
    # float32 rounding of the camera's values and of the search, at |x| < 0.7: a few eps32.
    np.testing.assert_allclose(x32, x64_, rtol=0, atol=16 * EPS[np.dtype("float32")])
    # The grid comes from arange inside the trace: no image-sized constant is captured.
    closed = jax.make_jaxpr(lambda c: c.pixel_rays())(camera)
    assert all(np.size(c) < W * H for c in closed.consts)


def test_undistort_beyond_the_fold_is_finite():
    """Undistortion stays finite for pixels with no preimage under the lens.

    With k1 = -0.45, k2 = 0.2, k3 = -0.05 the distorted radius peaks at 0.74 (r = 1.25) while
    the corners of this fx = 50 image are at 0.78. There is no answer there, and plain Newton
    diverges (to 1e13); the damped search returns the best point it finds, finite, near the
    fold, with finite gradients.
    """
    camera = Camera(50.0, 51.0, 31.5, 23.7, W, H, dist=[-0.45, 0.2, 1e-3, -5e-4, -0.05])
    x, y = pixel_rays(camera)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
    assert np.max(np.hypot(x, y)) < 1.5
    grad = jax.jit(jax.grad(lambda c: jnp.sum(c.pixel_rays()[0])))(camera)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(grad))


# ---------------------------------------------------------------------- autodiff


# Central differences in float64 along directions of size ~1, on functions whose values are
# about 10 times their derivatives: the step eps^(1/3) balances truncation (step^2 |f'''| / 6)
# against rounding (eps |f| / step), both ~1e-10 relative to the derivative. Observed: 3e-11 to
# 1e-9; 1e-7 leaves room for third derivatives 100 times larger than these lenses have.
FD_STEP = 6e-6
FD_RTOL = 1e-7


def _perturb(camera, direction, s):
    return jax.tree.map(lambda a, d: a + s * d, camera, direction)


def _random_direction(camera, seed):
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree.flatten(camera)
    leaves = [jnp.asarray(rng.normal(size=np.shape(a)), a.dtype) for a in leaves]
    return jax.tree.unflatten(treedef, leaves)


def test_project_jvp_matches_central_differences(x64):
    camera, ref = _camera("rational8", np.float64)
    points = jnp.asarray(_visible_points(ref, 20, np.random.default_rng(6), np.float64))
    direction = _random_direction(camera, 7)
    # A pose perturbation along a generic direction leaves R non-orthonormal; project does not
    # care (validation is in __init__ only), which is what jax.jvp sees too.
    dv = jnp.asarray(np.random.default_rng(8).normal(size=points.shape))

    @jax.jit
    def f(s):
        return _perturb(camera, direction, s).project(points + s * dv)

    _, jvp = jax.jit(lambda: jax.jvp(f, (0.0,), (1.0,)))()
    fd = central_jvp(f, 0.0, 1.0, FD_STEP)
    np.testing.assert_allclose(jvp, fd, rtol=0, atol=FD_RTOL * float(jnp.abs(jvp).max()))
    grad = jax.jit(jax.grad(lambda c: jnp.sum(c.project(points))))(camera)
    assert isinstance(grad, Camera)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(grad))


@pytest.mark.parametrize("dist_name", ["none", "brown5"])
def test_undistort_jvp_matches_central_differences(x64, dist_name):
    """The implicit-function derivative, also at a zero lens model (derivative wrt `dist`)."""
    camera, _ = _camera(dist_name, np.float64)
    direction = _random_direction(camera, 9)
    direction = eqx.tree_at(lambda c: c.dist, direction, direction.dist * 0.05)
    uv = jnp.asarray(np.random.default_rng(10).uniform([0, 0], [W - 1, H - 1], size=(30, 2)))

    @jax.jit
    def f(s):
        x, y = _perturb(camera, direction, s).undistort(uv[:, 0] + 3 * s, uv[:, 1] - 2 * s)
        return jnp.stack([x, y])

    _, jvp = jax.jit(lambda: jax.jvp(f, (0.0,), (1.0,)))()
    fd = central_jvp(f, 0.0, 1.0, FD_STEP)
    np.testing.assert_allclose(jvp, fd, rtol=0, atol=FD_RTOL * float(jnp.abs(jvp).max()))
    grad = jax.jit(jax.grad(lambda c: jnp.sum(jnp.stack(undistort(c, *uv.T)) ** 2)))(camera)
    assert float(jnp.abs(grad.dist).max()) > 0


def test_pixel_rays_grad_is_finite_under_jit(dtype):
    camera, _ = _camera("brown5", dtype)
    weights = jnp.asarray(np.random.default_rng(11).normal(size=(2, H, W)), dtype)

    @jax.jit
    def loss(c):
        x, y = c.pixel_rays()
        return jnp.sum(weights[0] * x + weights[1] * y)

    grad = jax.jit(jax.grad(loss))(camera)
    assert isinstance(grad, Camera) and grad.width == W
    for leaf in jax.tree.leaves(grad):
        assert leaf.dtype == dtype and np.all(np.isfinite(leaf))
    if dtype == np.float64:
        # <grad, direction> is the directional derivative of the loss (|loss| / |d loss| ~ 10).
        direction = _random_direction(camera, 12)
        want = central_jvp(lambda s: loss(_perturb(camera, direction, s)), 0.0, 1.0, FD_STEP)
        got = sum(jnp.vdot(g, d) for g, d in zip(jax.tree.leaves(grad), jax.tree.leaves(direction)))
        np.testing.assert_allclose(got, want, rtol=FD_RTOL)


def test_fused_pixel_rays_jvp_at_zero_distortion_matches_central_differences(x64):
    """`map_pixel_rays`' branch for a camera without distortion has the derivative of the
    undistortion, `dist` included: a central difference steps into the lens branch."""
    camera, _ = _camera("none", np.float64)
    direction = _random_direction(camera, 13)
    direction = eqx.tree_at(lambda c: c.dist, direction, jnp.full(8, 0.05))

    @jax.jit
    def f(s):
        cam = _perturb(camera, direction, s)
        return map_pixel_rays(cam, jnp.float64, lambda x, y: jnp.stack([x, y]))

    value, jvp = jax.jit(lambda: jax.jvp(f, (0.0,), (1.0,)))()
    np.testing.assert_array_equal(value, jnp.stack(pixel_rays(camera)))
    fd = central_jvp(f, 0.0, 1.0, FD_STEP)
    np.testing.assert_allclose(jvp, fd, rtol=0, atol=FD_RTOL * float(jnp.abs(jvp).max()))


# ---------------------------------------------------------------------- constructors


def test_from_opencv_rodrigues_and_R(x64):
    rvec, tvec = _pose(12)
    R_cv, _ = cv2.Rodrigues(rvec)
    K = np.array([[70.0, 0, 30.0], [0, 71.0, 25.0], [0, 0, 1]])
    a = Camera.from_opencv(
        K, [0.1, 0.01, 0, 0], width=W, height=H, rvec=rvec.reshape(3, 1), tvec=tvec.reshape(3, 1)
    )
    np.testing.assert_array_equal(a.R, R_cv)
    np.testing.assert_array_equal(a.t, tvec)
    np.testing.assert_array_equal(a.dist, [0.1, 0.01, 0, 0, 0, 0, 0, 0])
    assert (float(a.fx), float(a.fy), float(a.cx), float(a.cy)) == (70.0, 71.0, 30.0, 25.0)
    b = Camera.from_opencv(K, width=W, height=H, R=R_cv, tvec=tvec)
    np.testing.assert_array_equal(b.R, a.R)
    c = Camera.from_opencv(K, width=W, height=H)
    np.testing.assert_array_equal(c.R, np.eye(3))
    # Traced rvec: the JAX Rodrigues agrees with OpenCV's to float64 rounding.
    traced = jax.jit(lambda r: Camera.from_opencv(K, width=W, height=H, rvec=r).R)(rvec)
    tol = 8 * EPS[np.dtype("float64")]
    np.testing.assert_allclose(traced, R_cv, rtol=0, atol=tol)
    small = jax.jit(lambda r: Camera.from_opencv(K, width=W, height=H, rvec=r).R)(rvec * 1e-10)
    np.testing.assert_allclose(small, cv2.Rodrigues(rvec * 1e-10)[0], rtol=0, atol=tol)


def test_float32_rodrigues_rotation_passes_validation():
    rng = np.random.default_rng(13)
    for rvec in rng.normal(size=(50, 3)).astype(np.float32) * 2:
        camera = Camera.from_opencv(np.eye(3, dtype=np.float32), width=W, height=H, rvec=rvec)
        assert camera.R.dtype == jnp.float32


def test_look_at(x64):
    eye = np.array([2.0, -1.0, 0.5])
    target = np.array([0.1, 0.2, 0.3])
    up = np.array([0.0, 0.0, 1.0])
    camera = Camera.look_at(eye, target, up, **INTRINSICS, width=W, height=H)
    # float64, |eye| ~ 2 m: 1e-14 is ~20 eps; pixels of ~50 to 1e-12.
    np.testing.assert_allclose(camera.center, eye, rtol=0, atol=1e-14)
    principal = [INTRINSICS["cx"], INTRINSICS["cy"]]
    np.testing.assert_allclose(camera.project(target), principal, rtol=0, atol=1e-12)
    R = np.asarray(camera.R)
    np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=1e-15)
    assert np.linalg.det(R) > 0
    # `up` appears up the image (smaller v), and forward x up to the right (larger u).
    forward = (target - eye) / np.linalg.norm(target - eye)
    u0, v0 = np.asarray(camera.project(target + 0.1 * up))
    assert v0 < INTRINSICS["cy"] and abs(u0 - INTRINSICS["cx"]) < 1e-9
    u1, v1 = np.asarray(camera.project(target + 0.1 * np.cross(forward, up)))
    assert u1 > INTRINSICS["cx"] and abs(v1 - INTRINSICS["cy"]) < 1e-9


# ---------------------------------------------------------------------- dtype and pytree


def test_dtype_promotion():
    with jax.enable_x64(True):
        f32 = Camera(np.float32(60), np.float32(60), np.float32(30), np.float32(20), W, H)
        assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(f32))
        # Python floats are weakly typed and do not promote float32 arrays.
        mixed = Camera(np.float32(60), 60.0, 30.0, 20.0, W, H, dist=np.float32([0.1, 0, 0, 0]))
        assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(mixed))
        f64 = Camera(60.0, 60.0, 30.0, 20.0, W, H)
        assert all(leaf.dtype == jnp.float64 for leaf in jax.tree.leaves(f64))
    with jax.enable_x64(False):
        default = Camera(60, 60, 30, 20, W, H)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(default))


def test_pytree_behaviour():
    camera, ref = _camera("brown5", np.float32)
    # tree.map rebuilds without validation: negative focal lengths are fine in a cotangent.
    negated = jax.tree.map(lambda a: -a, camera)
    assert isinstance(negated, Camera) and float(negated.fx) < 0 and negated.height == H
    assert len(jax.tree.leaves(camera)) == 7  # fx, fy, cx, cy, R, t, dist; sizes are static
    points = jnp.asarray(_visible_points(ref, 5, np.random.default_rng(14), np.float32))
    jitted = jax.jit(lambda c, p: c.project(p))(camera, points)
    # float32 pixels of ~50: jit may fuse (FMA) differently from eager, a few eps * 50 ~ 1e-5.
    np.testing.assert_allclose(jitted, camera.project(points), rtol=0, atol=1e-4)
    # A stack of cameras vmaps.
    other = Camera.look_at([0, 0, -3.0], [0, 0, 0], [0, -1.0, 0], 60.0, 60.0, 31.5, 23.5, W, H)
    other = jax.tree.map(lambda a: a.astype(camera.dtype), other)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), camera, other)
    uv = jax.jit(jax.vmap(project, in_axes=(0, None)))(stacked, points)
    np.testing.assert_allclose(uv[1], project(other, points), rtol=0, atol=1e-4)
    x, _ = jax.jit(jax.vmap(pixel_rays))(stacked)
    assert x.shape == (2, H, W)
    # vmap turns the search's skip-branch into a select; same float32 arithmetic, ~eps * |x|.
    np.testing.assert_allclose(x[0], pixel_rays(camera)[0], rtol=0, atol=1e-6)


def test_sizes_converted():
    camera = Camera(60.0, 60.0, 30.0, 20.0, np.int64(64), 48.0)
    assert type(camera.width) is int and type(camera.height) is int
    assert (camera.width, camera.height) == (64, 48)


# ---------------------------------------------------------------------- validation

GOOD = dict(fx=60.0, fy=60.0, cx=30.0, cy=20.0, width=W, height=H)


@pytest.mark.parametrize(
    "name, value",
    [
        ("fx", 0.0),
        ("fx", -5.0),
        ("fx", np.nan),
        ("fx", np.inf),
        ("fx", [60.0, 60.0]),
        ("fx", "60"),
        ("fy", 0.0),
        ("fy", np.inf),
        ("cx", np.nan),
        ("cy", np.inf),
        ("cy", np.zeros((1,))),
        ("width", True),
        ("width", 640.5),
        ("width", 0),
        ("width", -64),
        ("width", "64"),
        ("width", None),
        ("height", False),
        ("height", 0.0),
        ("height", -1),
        ("R", np.eye(2)),
        ("R", np.eye(3) * 1.01),
        ("R", np.array([[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]])),
        ("R", np.diag([1.0, 1.0, -1.0])),
        ("R", np.full((3, 3), np.nan)),
        ("t", np.zeros(2)),
        ("t", [0.0, np.nan, 1.0]),
        ("dist", np.zeros(3)),
        ("dist", np.zeros(6)),
        ("dist", np.zeros(12)),
        ("dist", np.zeros(14)),
        ("dist", np.zeros((2, 4))),
        ("dist", [0.1, np.inf, 0, 0]),
    ],
)
def test_invalid_arguments_raise(name, value):
    with pytest.raises(ValueError, match=f"`{name}`"):
        Camera(**{**GOOD, name: value})


def test_reflection_and_unsupported_models_say_why():
    with pytest.raises(ValueError, match=r"det\(R\)"):
        Camera(**GOOD, R=np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="not supported"):
        Camera(**GOOD, dist=np.zeros(14))


def test_accepted_edge_values():
    # An empty distortion vector, OpenCV's (1, 5) row, an R of 9 printed digits in float64.
    assert Camera(**GOOD, dist=[]).dist.shape == (8,)
    assert Camera(**GOOD, dist=np.zeros((1, 5))).dist.shape == (8,)
    R, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))
    with jax.enable_x64(True):
        Camera(**GOOD, R=np.round(R, 9))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(K=np.eye(2)), "K"),
        (dict(K=np.array([[60.0, 0.5, 30], [0, 60, 20], [0, 0, 1]])), "K"),
        (dict(K=np.array([[60.0, 0, 30], [0, 60, 20], [0, 0, 2]])), "K"),
        (dict(rvec=np.zeros(3), R=np.eye(3)), "rvec"),
        (dict(rvec=np.zeros(4)), "rvec"),
        (dict(rvec=[0.0, np.nan, 0.0]), "rvec"),
        (dict(tvec=np.zeros(2)), "tvec"),
        (dict(dist=np.zeros(7)), "dist"),
    ],
)
def test_from_opencv_invalid(kwargs, name):
    kwargs = {"K": np.array([[60.0, 0, 30], [0, 60, 20], [0, 0, 1]]), **kwargs}
    with pytest.raises(ValueError, match=f"`{name}`"):
        Camera.from_opencv(width=W, height=H, **kwargs)


@pytest.mark.parametrize(
    "eye, target, up, name",
    [
        ([1.0, 2, 3], [1.0, 2, 3], [0, 0, 1.0], "target"),
        ([0.0, 0, 0], [0.0, 0, 1], [0, 0, 2.0], "up"),
        ([0.0, 0, 0], [0.0, 0, 1], [0, 0, 0.0], "up"),
        ([0.0, 0], [0.0, 0, 1], [0, 1.0, 0], "eye"),
    ],
)
def test_look_at_invalid(eye, target, up, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        Camera.look_at(eye, target, up, 60.0, 60.0, 30.0, 20.0, W, H)


def test_exported():
    assert conefit.Camera is Camera
