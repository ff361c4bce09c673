"""Depth maps, masks and soft silhouettes of a cone seen by a pinhole camera.

Rays are generated inside the trace from pixel indices and intersected in the camera frame,
where every ray starts at the origin with direction (x, y, 1): the ray parameter is then the
camera-frame depth z, the convention of depth sensors and of OpenCV/Open3D depth images.

The soft silhouette uses a fact about convex sets: a cone wholly in front of the camera is the
convex hull of its base disc and its apex, perspective projection maps convex hulls to convex
hulls, so the silhouette is the convex hull K of the rim's image (an ellipse E) and the apex's
image a. Its support function is h_K(n) = max(h_E(n), n.a), and the signed distance from a
pixel x to K is max over unit n of (n.x - h_K(n)), outside and inside alike.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._camera import Camera, map_pixel_rays
from ._cone import Cone, float_dtype, is_concrete
from ._intersect import CAP, check_capped, cone_frame, dot, intersect_soa

# Sampled support directions (the two exact tangent lines from the apex are added to these),
# then Newton steps from the best of them (`signed_distance`).
_N_DIRECTIONS = 32
_N_ELLIPSE_NORMALS = 32
_NEWTON_STEPS = 3


def _common_dtype(cone: Cone, camera: Camera):
    return float_dtype(cone.base, camera.fx)


def camera_frame(cone: Cone, camera: Camera, dtype):
    """The cone's frame quantities in the camera frame (x right, y down, z forward)."""
    cone = jax.tree.map(lambda a: jnp.asarray(a, dtype), cone)
    camera = jax.tree.map(lambda a: jnp.asarray(a, dtype), camera)
    base = camera.world_to_camera(cone.base)
    axis = camera.rotate_to_camera(cone.axis)
    return cone_frame(base, axis, cone.height, cone.radius)


def _hits_along(frame, x, y, capped, extended=False):
    """Intersect camera rays (x, y, 1) with the cone: (depth z, normal, part)."""
    zero = jnp.zeros((), x.dtype)
    one = jnp.ones((), x.dtype)
    return intersect_soa(frame, (zero, zero, zero), (x, y, one), capped, extended)


def render_depth(
    cone: Cone, camera: Camera, *, capped: bool = True
) -> Float[Array, "height width"]:
    """Render the camera-frame depth z of a cone.

    **Arguments:**

    - `cone`: a single `Cone` (no batch axes; `jax.vmap` over cones for a batch of images).
    - `camera`: the `Camera`; with distortion, each pixel's ray is the undistorted ray.
    - `capped`: whether the base disc is part of the surface.

    **Returns:** `(camera.height, camera.width)` array of depths in metres (z along the optical
    axis, not distance along the ray), 0 where the ray misses. Differentiable with respect to
    the cone and camera where the pixel stays on the same surface part.

    Compiled: the first call for an image size, dtype and `capped` compiles a program (1-2 s
    on 2 cores), later calls with other cone or camera values reuse it.
    """
    return _render_depth(cone, camera, check_capped(capped))


@functools.partial(jax.jit, static_argnames="capped")
def _render_depth(cone, camera, capped):
    dtype = _common_dtype(cone, camera)
    frame = camera_frame(cone, camera, dtype)

    def depth(x, y):
        t, _, part = _hits_along(frame, x, y, capped)
        return jnp.where(part > 0, t, 0)

    return map_pixel_rays(camera, dtype, depth, image_rows(cone, camera, dtype))


def render_mask(cone: Cone, camera: Camera, *, capped: bool = True) -> Bool[Array, "height width"]:
    """Render the silhouette: a `(camera.height, camera.width)` bool array, True where a
    pixel centre's ray hits the cone. Its derivative is zero almost everywhere: for fitting,
    use `render_soft_mask`. Compiled like `render_depth`."""
    return _render_mask(cone, camera, check_capped(capped))


@functools.partial(jax.jit, static_argnames="capped")
def _render_mask(cone, camera, capped):
    dtype = _common_dtype(cone, camera)
    frame = camera_frame(cone, camera, dtype)
    hit = lambda x, y: _hits_along(frame, x, y, capped)[2] > 0
    return map_pixel_rays(camera, dtype, hit, image_rows(cone, camera, dtype))


# How far past the rows of the cone's image (pixels) `image_rows` reaches: the bounds' own
# rounding is some eps |c| pixels, the rays' hit tests near the rim a few eps of the depth.
_ROWS_SLACK_PX = 2.0


def image_rows(cone, camera, dtype):
    """(lo, hi): ideal pixel rows that hold every pixel whose ray can meet the cone, from the
    exact bounds of its silhouette (`silhouette`: the rim's ellipse, its centre c and shape S,
    reaches rows c_y +- sqrt(S_yy), and the apex's image a_y), widened by _ROWS_SLACK_PX; the
    whole line (-inf, inf) unless the cone lies wholly in front of the camera. The renders
    skip the rows outside (`map_pixel_rays`)."""
    sil = silhouette(cone, camera, dtype)
    c, a = sil["c"], sil["a"]
    half = jnp.sqrt(jnp.maximum(sil["S"][1, 1], 0))
    lo = jnp.minimum(c[1] - half, a[1]) - _ROWS_SLACK_PX
    hi = jnp.maximum(c[1] + half, a[1]) + _ROWS_SLACK_PX
    inf = jnp.asarray(jnp.inf, dtype)
    return jnp.where(sil["in_front"], lo, -inf), jnp.where(sil["in_front"], hi, inf)


def silhouette(cone: Cone, camera: Camera, dtype):
    """The silhouette's pieces in ideal (undistorted) pixel coordinates.

    Returns a dict with the rim ellipse's centre `c` (2,), shape `S` (2, 2) (support
    h_E(n) = n.c + sqrt(n^T S n)), the apex image `a` (2,), the two tangent-line normals
    `tangents` (2, 2) with a flag `has_tangents`, and `in_front`, whether the cone lies wholly
    in front of the camera (where the construction holds).
    """
    cone = jax.tree.map(lambda v: jnp.asarray(v, dtype), cone)
    camera = jax.tree.map(lambda v: jnp.asarray(v, dtype), camera)
    u = camera.rotate_to_camera(cone.axis)
    u = u / jnp.linalg.norm(u)
    centre = camera.world_to_camera(cone.base)
    apex = centre + cone.height * u
    r = cone.radius
    # An orthonormal pair spanning the base plane (any choice: E does not depend on it).
    helper = jnp.where(
        jnp.abs(u[0]) < 0.9, jnp.array([1, 0, 0], dtype), jnp.array([0, 1, 0], dtype)
    )
    e1 = jnp.cross(u, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(u, e1)
    K = camera.K
    # Homography of the unit circle (cos, sin, 1) to ideal homogeneous pixels; the rim's dual
    # conic is H diag(1, 1, -1) H^T.
    H = K @ jnp.stack([r * e1, r * e2, centre], axis=1)
    D = H @ jnp.diag(jnp.array([1, 1, -1], dtype)) @ H.T
    d33 = D[2, 2]
    d = D[:2, 2]
    # In front: every rim point and the apex at z > 0, with a margin of rounding; then
    # D33 = r^2 (1 - u_z^2) - C_z^2 < 0 and E is a bounded ellipse.
    eps = jnp.finfo(dtype).eps
    size = cone.height + r
    margin = 16 * eps * (jnp.linalg.norm(centre) + size)
    rim_zmin = centre[2] - r * jnp.sqrt(jnp.maximum(1 - u[2] ** 2, 0))
    in_front = (rim_zmin > margin) & (apex[2] > margin)
    d33 = jnp.where(in_front, d33, -1)
    c = d / d33
    S = (jnp.outer(d, d) - d33 * D[:2, :2]) / d33**2
    a = (K @ apex)[:2] / jnp.where(in_front, apex[2], 1)
    # Tangent lines from a: unit n with n.(a - c) = sqrt(n^T S n) > 0, i.e. n^T A n = 0 with
    # A = m m^T - S; real when a lies outside E (det A < 0).
    m = a - c
    A = jnp.outer(m, m) - S
    disc = A[0, 1] ** 2 - A[0, 0] * A[1, 1]
    has = in_front & (disc > 0)
    root = jnp.sqrt(jnp.where(has, disc, 1))
    big0 = jnp.abs(A[0, 0]) >= jnp.abs(A[1, 1])
    safe = lambda x: jnp.where(x == 0, 1, x)

    def normal(sign):
        # Solve the homogeneous quadratic for the ratio of the smaller-coefficient component.
        n_a = jnp.stack([(-A[0, 1] + sign * root) / safe(A[0, 0]), jnp.ones((), dtype)])
        n_b = jnp.stack([jnp.ones((), dtype), (-A[0, 1] + sign * root) / safe(A[1, 1])])
        n = jnp.where(big0, n_a, n_b)
        n = n / jnp.linalg.norm(n)
        return jnp.where(jnp.dot(n, m) >= 0, n, -n)

    tangents = jnp.stack([normal(1.0), normal(-1.0)])
    return dict(c=c, S=S, a=a, tangents=tangents, has_tangents=has, in_front=in_front)


def _support(sil, n):
    """h_K(n) for unit normals `n` (..., 2)."""
    # Written out per component: an einsum with a 2x2 matrix over an image's worth of normals
    # lowers to a batched dot that XLA CPU runs several times slower than these fused products.
    return _support_xy(sil, n[..., 0], n[..., 1])


def _support_xy(sil, nx, ny):
    """`_support` for normals given as separate x and y arrays."""
    S, c, a = sil["S"], sil["c"], sil["a"]
    nSn = S[0, 0] * nx * nx + (S[0, 1] + S[1, 0]) * nx * ny + S[1, 1] * ny * ny
    # Double where: sqrt'(0) = inf would turn a degenerate (flat) ellipse's gradient into NaN.
    pos = nSn > 0
    h_e = nx * c[0] + ny * c[1] + jnp.where(pos, jnp.sqrt(jnp.where(pos, nSn, 1)), 0)
    return jnp.maximum(h_e, nx * a[0] + ny * a[1])


def signed_distance_and_normal(sil, px, py):
    """Signed distance (pixels, negative inside) from ideal pixel coordinates to the
    silhouette, for pixel arrays of any shape, and the maximising normal (n_x, n_y): the unit
    normal of the nearest edge point, the distance's gradient in the pixel's coordinates.

    The maximising normal n* of max_n (n.x - h_K(n)) is found without derivatives with
    respect to the cone: a sampled search (`_N_DIRECTIONS` directions plus the two exact
    tangent normals, so the straight sides are exact) picks the basin, `_NEWTON_STEPS` Newton
    steps on the ellipse's part n.(x - c) - sqrt(n^T S n) refine it (rotating n, no
    trigonometry), and the apex direction (x - a) / |x - a| is a candidate of its own (exact
    where the apex is the nearest point). Every candidate is scored with the true h_K and the
    best kept: any unit n gives a lower bound of the distance, so a step that lands badly
    costs nothing but its own candidate. By the envelope theorem the derivative of the max is
    that of the selected term, which is then evaluated exactly.
    """
    dtype = px.dtype
    fixed = jax.lax.stop_gradient(sil)
    theta = jnp.arange(_N_DIRECTIONS, dtype=dtype) * (2 * jnp.pi / _N_DIRECTIONS)
    circle = jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)
    # The ellipse's own normals at evenly spaced parametric angles: n ~ S^(-1/2) v for the
    # boundary point c + S^(1/2) v, v on the unit circle. Where the ellipse is nearly flat
    # its normals crowd into a narrow fan about the minor axis that evenly spaced angles miss
    # (an ellipse of semi-axes 10 px and 0.09 px: 0.2 px errors from 64 of them); these
    # follow it, down to a segment (adj(S^(1/2)) v then spans +-its normal).
    phi = (jnp.arange(_N_ELLIPSE_NORMALS, dtype=dtype) + 0.5) * (2 * jnp.pi / _N_ELLIPSE_NORMALS)
    S = fixed["S"]
    root_det = jnp.sqrt(jnp.maximum(S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0], 0))
    sqrt_s = S + root_det * jnp.eye(2, dtype=dtype)  # S^(1/2) up to a positive factor
    adj = jnp.stack(
        [jnp.stack([sqrt_s[1, 1], -sqrt_s[0, 1]]), jnp.stack([-sqrt_s[1, 0], sqrt_s[0, 0]])]
    )
    v = jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    en = v @ adj.T
    en_len = jnp.linalg.norm(en, axis=-1, keepdims=True)
    ellipse_normals = jnp.where(en_len > 0, en / jnp.where(en_len > 0, en_len, 1), v)
    sampled = jnp.concatenate([circle, ellipse_normals])
    # Without tangents (apex image inside E), repeat a sample rather than add a wrong line.
    tangents = jnp.where(fixed["has_tangents"], fixed["tangents"], circle[:2])
    normals = jnp.concatenate([sampled, tangents])
    support = _support(fixed, normals)
    nx, ny = normals[:, 0], normals[:, 1]

    qx, qy = jax.lax.stop_gradient(px), jax.lax.stop_gradient(py)

    # A loop over directions, the running max and its index carried per pixel: memory stays
    # at a few arrays of the pixels' size, and XLA CPU runs it about 6x faster than one
    # (directions, pixels) argmax, a variadic reduction it does not vectorise (the fitter's
    # 8192 band pixels in float32: 0.4 ms against 2.3 ms).
    def body(k, carry):
        best, arg = carry
        f = nx[k] * qx + ny[k] * qy - support[k]
        better = f > best  # the first maximum, as an argmax would take
        return jnp.where(better, f, best), jnp.where(better, k, arg)

    init = (jnp.full(px.shape, -jnp.inf, dtype), jnp.zeros(px.shape, jnp.int32))
    # Unrolled: the loop body is a few flops a pixel, and XLA CPU runs a rolled loop of
    # them several times slower (benchmarks/profile_render.py).
    best, arg = jax.lax.fori_loop(0, normals.shape[0], body, init, unroll=8)
    n_x, n_y = nx[arg], ny[arg]

    score = lambda ax, ay: ax * qx + ay * qy - _support_xy(fixed, ax, ay)
    # Newton on g(n) = n.m - sqrt(n^T S n), n rotated by g' / -g'' along its tangent t.
    c = fixed["c"]
    mx, my = qx - c[0], qy - c[1]
    ex, ey = n_x, n_y
    for _ in range(_NEWTON_STEPS):
        tx, ty = -ey, ex
        snx, sny = S[0, 0] * ex + S[0, 1] * ey, S[1, 0] * ex + S[1, 1] * ey
        q = ex * snx + ey * sny
        ok = q > jnp.finfo(dtype).tiny
        s = jnp.sqrt(jnp.where(ok, q, 1))
        tsn = tx * snx + ty * sny
        tst = tx * (S[0, 0] * tx + S[0, 1] * ty) + ty * (S[1, 0] * tx + S[1, 1] * ty)
        ds = tsn / s
        g1 = tx * mx + ty * my - ds
        g2 = -(ex * mx + ey * my) - (tst - q - ds * ds) / s
        ok &= g2 < 0
        # At most half a sample spacing a step: stay in the basin the search picked.
        step = jnp.clip(
            -g1 / jnp.where(ok, g2, -1), -jnp.pi / _N_DIRECTIONS, jnp.pi / _N_DIRECTIONS
        )
        step = jnp.where(ok, step, 0)
        ex, ey = ex + step * tx, ey + step * ty
        norm = jnp.sqrt(ex * ex + ey * ey)
        ex, ey = ex / norm, ey / norm
    refined = score(ex, ey)
    # Only a gain above rounding: next to an exact tangent normal (a kink of h_K, where the
    # max is) a rotated normal can tie with it to rounding, and its derivative, that of one
    # side of the kink, is wrong (it misses the apex's).
    tie = (
        32 * jnp.finfo(dtype).eps * (jnp.abs(qx) + jnp.abs(qy) + jnp.abs(c[0]) + jnp.abs(c[1]) + 1)
    )
    take = refined > best + tie
    from_search = ~take
    n_x, n_y, best = (
        jnp.where(take, ex, n_x),
        jnp.where(take, ey, n_y),
        jnp.where(take, refined, best),
    )
    # The apex direction (where the apex image is the nearest point of the silhouette).
    ax, ay = qx - fixed["a"][0], qy - fixed["a"][1]
    alen = jnp.sqrt(ax * ax + ay * ay)
    has = alen > 0
    ax, ay = (
        jnp.where(has, ax / jnp.where(has, alen, 1), 1),
        jnp.where(has, ay / jnp.where(has, alen, 1), 0),
    )
    take = score(ax, ay) > best + tie
    from_search &= ~take
    n_x, n_y = jnp.where(take, ax, n_x), jnp.where(take, ay, n_y)
    # Differentiable evaluation at the selected normal. By the envelope theorem its own
    # dependence on the cone does not matter where the max is smooth; at a tangent normal it is
    # a kink of h_K (h_E(n) = n.a there), where the distance to the tangent line moves with the
    # apex through the normal itself: that one is taken with its dependence on the cone.
    live = jnp.where(sil["has_tangents"], sil["tangents"], circle[:2])
    second = arg > sampled.shape[0]
    is_tangent = from_search & (arg >= sampled.shape[0])
    n_x = jnp.where(is_tangent, jnp.where(second, live[1, 0], live[0, 0]), n_x)
    n_y = jnp.where(is_tangent, jnp.where(second, live[1, 1], live[0, 1]), n_y)
    return n_x * px + n_y * py - _support_xy(sil, n_x, n_y), n_x, n_y


def signed_distance(sil, px, py):
    """Signed distance (pixels, negative inside) from ideal pixel coordinates to the
    silhouette, for pixel arrays of any shape (`signed_distance_and_normal`)."""
    return signed_distance_and_normal(sil, px, py)[0]


def render_soft_mask(
    cone: Cone, camera: Camera, *, sigma: float = 1.0
) -> Float[Array, "height width"]:
    """Render a differentiable silhouette: `sigmoid(-signed_distance / sigma)`.

    **Arguments:**

    - `cone`: a single `Cone`.
    - `camera`: the `Camera`.
    - `sigma`: the width of the edge in pixels: a pixel whose centre lies `sigma` pixels
      outside the silhouette gets 0.27, `3 sigma` outside 0.047, inside symmetrically.

    **Returns:** `(camera.height, camera.width)` floats in [0, 1], > 0.5 exactly where the
    pixel centre is inside the silhouette (so thresholding at 0.5 gives `render_mask`, up to
    pixels within rounding of the edge), with a non-zero derivative with respect to every
    field of the cone for pixels within a few sigma of the edge, inside and outside.

    The silhouette is the convex hull of the rim's image and the apex's image, measured in
    ideal (undistorted) pixel coordinates: with lens distortion each pixel is first mapped to
    its undistorted position, so distances, and `sigma`, are in undistorted pixels (close to
    image pixels where the distortion is mild). A cone that reaches behind the camera plane
    (z <= 0) has no such silhouette; there the result is the hard mask as 0/1 floats, with a
    zero derivative.

    Compiled like `render_depth`; `sigma` is a value of the program, not part of it, so a new
    `sigma` does not compile again.
    """
    if is_concrete(sigma) and not np.all(np.asarray(sigma) > 0):
        raise ValueError(f"`sigma` must be a positive number of pixels, got {sigma!r}.")
    return _render_soft_mask(cone, camera, sigma)


@jax.jit
def _render_soft_mask(cone, camera, sigma):
    dtype = _common_dtype(cone, camera)
    sil = silhouette(cone, camera, dtype)

    def soft():
        x, y = camera.pixel_rays(dtype)
        cam = jax.tree.map(lambda v: jnp.asarray(v, dtype), camera)
        px, py = cam.fx * x + cam.cx, cam.fy * y + cam.cy
        return jax.nn.sigmoid(-signed_distance(sil, px, py) / jnp.asarray(sigma, dtype))

    def hard():
        return _render_mask(cone, camera, True).astype(dtype)

    # A branch, not a select: only one of the two images is computed.
    return jax.lax.cond(sil["in_front"], soft, hard)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def extended_depth(frame, x, y, capped: bool):
    """Depth of camera rays (x, y, 1) on the cone's surfaces continued past their edges.

    The fitter's depth residual needs a prediction for every observed pixel, also those the
    current model just misses, and one that is continuous as the model moves. Where the model
    is hit, the prediction is the real depth (`render_depth`'s). Where it is missed:

    - a ray that crosses the base plane outside the rim on the cap's side (it meets the lower
      nappe below the base, the cap facing the camera) takes the base plane's depth, the
      cap continued past the rim. The same for an open cone whose open end faces the camera:
      the plane meets the rim where the inner wall does, and the lower nappe's hit there
      can be the far side's, 0.3 m off the rim's depth one pixel away in tests/test_fit.py's
      view into an open end (taking it, the fits' depth residuals would jump as the rim moves
      across a pixel, and right fits would be refused as many times the noise level);
    - a ray that meets the lower nappe otherwise takes that hit: the lateral surface continued
      below the base;
    - a ray that misses the nappe takes the depth of its point nearest it (the vertex -B/A of
      the lateral quadratic, where the two roots meet as the ray becomes tangent) and a `gap`:
      how far that point lies outside the nappe in the meridian half-plane
      (rho cos(alpha) + zeta sin(alpha), metres).

    All three agree with the real surface on the silhouette, and the gap is 0 at tangency and
    for every other ray.

    Returns `(depth, gap)`, metres. Their derivatives, by the frame and by the rays, are
    implicit differentiation on the equation each depth satisfies (`_implicit_depth`), at a
    few operations per ray and derivative. `frame` must come from `cone_frame` (a unit axis
    whose tangent is orthogonal to it, cos and sin of one angle): the derivative uses both.
    First derivatives only: the second ones (a Hessian, a jvp of the jvp) are not those of the
    depth.
    """
    depth, gap, _ = _extended_depth_values(frame, x, y, capped)
    return depth, gap


@extended_depth.defjvp
def _extended_depth_jvp(capped, primals, tangents):
    frame, x, y = primals
    key = frame["h"]
    depth, gap, equation = _materialised(
        functools.partial(_extended_depth_values, capped=capped), key, frame, x, y
    )

    def moved(frame, x, y):
        moved_depth = _materialised(_implicit_depth, key, frame, x, y, depth, equation)
        return moved_depth, _materialised(_gap_moved, key, frame, x, y, moved_depth, gap, equation)

    return jax.jvp(moved, primals, tangents)


def _materialised(f, key, *args):
    """`f(*args)`, its outputs (and their tangents) written to memory before anything reads
    them, when tracing for the CPU backend.

    XLA CPU fuses an elementwise producer into each of its consumers and computes it again
    there: the intersections behind `extended_depth`'s depths once for each array and
    derivative that reads them (a 640x480 fit's depth Jacobian takes 1.7-1.9x as long
    without the barrier). `jax.lax.optimization_barrier` does not survive its pipeline; the
    branches of a conditional are computations of their own, so a `cond` whose two branches
    are `f` is the barrier. `key` is any traced scalar, a predicate XLA cannot fold.

    Under `vmap` with a batched `key` (`_batch_programs`' vmapped calls) the cond becomes a
    select of its two equal branches, which XLA merges: the values are the same and the
    barrier is gone. Other backends do not fuse this way and get `f` directly.
    """
    if jax.default_backend() != "cpu":
        return f(*args)
    return jax.lax.cond(jnp.isnan(key), f, f, *args)


# The equation a continued depth satisfies (`extended_depth`): on the lateral quadric, on the
# base plane, at the nearest point of the lateral quadratic (its derivative along the ray is 0),
# at the apex's depth, or none (a depth clamped at 0, which does not move); the last three are
# the rays that miss the nappe, the ones with a gap.
_ON_LATERAL, _ON_PLANE, _NEAREST, _APEX_DEPTH, _FIXED = 1, 2, 3, 4, 5


def _extended_depth_values(frame, x, y, capped):
    """`extended_depth`'s depths and gaps, and the equation each depth satisfies."""
    t_real, _, part_real = _hits_along(frame, x, y, capped)
    t, _, part = _hits_along(frame, x, y, False, extended=True)
    u, h, base, apex = frame["u"], frame["h"], frame["base"], frame["apex"]
    cos, sin = frame["cos"], frame["sin"]
    lat = part > 0
    t_lat = jnp.where(lat, t, 0)
    along = dot((t_lat * x - apex[0], t_lat * y - apex[1], t_lat - apex[2]), u)
    # The base plane: (t (x, y, 1) - base) . u = 0.
    d_u, d_perp, v_par, v_perp = _meridian_terms(frame, x, y)
    facing = d_u > 0  # the cap's outward normal -u faces the camera
    t_plane = dot(base, u) / jnp.where(facing, d_u, 1)
    use_plane = facing & (t_plane > 0) & lat & (along < -h)
    # The vertex of the lateral quadratic, for rays that miss (origin 0, apex frame).
    qa = cos * cos * dot(d_perp, d_perp) - sin * sin * d_u * d_u
    qb = -(cos * cos * dot(d_perp, v_perp) - sin * sin * d_u * v_par)
    bowl = qa > 0  # otherwise the quadratic has no minimum: take the ray's point at the apex depth
    s_vertex = jnp.where(bowl, -qb / jnp.where(bowl, qa, 1), apex[2])
    clamped = s_vertex < 0
    s_vertex = jnp.maximum(s_vertex, 0)
    gap = _gap_at(frame, x, y, s_vertex)
    real = part_real > 0
    depth = jnp.where(use_plane, t_plane, jnp.where(lat, t_lat, s_vertex))
    depth = jnp.where(real, jnp.where(real, t_real, 0), depth)
    missed = jnp.where(clamped, _FIXED, jnp.where(bowl, _NEAREST, _APEX_DEPTH))
    equation = jnp.where(use_plane, _ON_PLANE, jnp.where(lat, _ON_LATERAL, missed))
    equation = jnp.where(real, jnp.where(part_real == CAP, _ON_PLANE, _ON_LATERAL), equation)
    return depth, jnp.where(real | lat, 0, gap), equation


def _meridian_terms(frame, x, y):
    """The ray direction d = (x, y, 1) and the apex v split along the axis u and across it:
    (d.u, d_perp, v.u, v_perp)."""
    u, apex = frame["u"], frame["apex"]
    d_u = dot((x, y, jnp.ones_like(x)), u)
    d_perp = (x - d_u * u[0], y - d_u * u[1], 1 - d_u * u[2])
    v_par = dot(apex, u)
    v_perp = (apex[0] - v_par * u[0], apex[1] - v_par * u[1], apex[2] - v_par * u[2])
    return d_u, d_perp, v_par, v_perp


def _gap_at(frame, x, y, s):
    """How far the point at depth `s` of ray (x, y, 1) lies outside the lower nappe, in the
    meridian half-plane: rho cos(alpha) + zeta sin(alpha), floored at 0 (metres)."""
    cos, sin = frame["cos"], frame["sin"]
    d_u, d_perp, v_par, v_perp = _meridian_terms(frame, x, y)
    zeta = s * d_u - v_par
    perp = tuple(s * di - vi for di, vi in zip(d_perp, v_perp))
    rho2 = dot(perp, perp)
    rho = jnp.where(rho2 > 0, jnp.sqrt(jnp.where(rho2 > 0, rho2, 1)), 0)
    return jnp.maximum(rho * cos + zeta * sin, 0)


def _implicit_depth(frame, x, y, depth, equation):
    """`depth`, found without derivatives, given its derivative by `frame` and the rays:
    implicit differentiation on the equation the depth satisfies (`equation`, see
    `extended_depth`), d depth = -dG / (dG / d depth) at fixed depth with P = depth (x, y, 1),
    p = P - apex and G(P; frame) = 0. The value is `depth`'s own, bit for bit.

    This is the derivative of the exact solution, which the forward pass through the
    solution's own arithmetic (the recentred quadratic, the vertex) approximates to rounding,
    at a few operations per ray and parameter instead of that pass once per parameter. The
    equations, with cos^2 + sin^2 = 1:

    - lateral quadric: cos^2 |p|^2 - (p.u)^2 = 0, the `_intersect` module's
      cos^2 |p_perp|^2 - sin^2 p_par^2;
    - base plane: (P - base).u = 0;
    - nearest point of the lateral quadratic along the ray: cos^2 p.d - (p.u)(u.d) = 0, half
      the quadric's derivative along d;
    - the apex's depth: P_z - apex_z = 0.

    On the quadric a ray within rounding of grazing has dG / d depth near 0: it is floored at
    eps |grad G| |d|, as `intersect_soa` floors the discriminant, so the derivative is large
    but finite. A depth clamped at 0 does not move.
    """
    dtype = depth.dtype
    eps, tiny = jnp.finfo(dtype).eps, jnp.finfo(dtype).tiny
    moves = equation != _FIXED
    s = depth  # a fixed depth is 0
    d = (x, y, jnp.ones_like(x))
    u, apex, base = frame["u"], frame["apex"], frame["base"]
    cos2 = frame["cos"] * frame["cos"]
    p = (s * x - apex[0], s * y - apex[1], s - apex[2])
    p_par, d_u, d2 = dot(p, u), dot(d, u), dot(d, d)
    on_lateral, on_plane = equation == _ON_LATERAL, equation == _ON_PLANE
    nearest = equation == _NEAREST

    def pick(lateral, plane, near, apex_depth):
        out = jnp.where(on_lateral, lateral, jnp.where(on_plane, plane, near))
        return jnp.where(on_lateral | on_plane | nearest, out, apex_depth)

    half_slope = cos2 * dot(p, d) - p_par * d_u  # the quadric's derivative along d, halved
    G = pick(cos2 * dot(p, p) - p_par * p_par, s * d_u - dot(base, u), half_slope, p[2])
    # dG / d depth and, for the floor, a bound on |grad G| |d|: grad G is
    # 2 (cos^2 p - p_par u) on the quadric, u on the plane, cos^2 d - d_u u for the nearest
    # point, (0, 0, 1) at the apex's depth.
    grad = tuple(cos2 * pi - p_par * ui for pi, ui in zip(p, u))
    slope = pick(2 * half_slope, d_u, cos2 * d2 - d_u * d_u, 1)
    scale = pick(2 * jnp.sqrt(dot(grad, grad) * d2), jnp.sqrt(d2), d2, 1)
    slope, scale = jax.lax.stop_gradient((slope, scale))
    floor = eps * scale + tiny
    slope = jnp.where(slope >= 0, jnp.maximum(slope, floor), jnp.minimum(slope, -floor))
    step = -G / slope
    moves = moves & jnp.isfinite(step)  # so that the value stays `depth` (inf - inf is NaN)
    return depth + jnp.where(moves, step - jax.lax.stop_gradient(step), 0)


def _gap_moved(frame, x, y, depth, gap, equation):
    """`gap`, found without derivatives, given its derivative by `frame`, the rays and the
    ray's `depth` (which carries its own, `_implicit_depth`) where the ray misses the nappe."""
    moved = _gap_at(frame, x, y, depth)
    missed = (equation >= _NEAREST) & jnp.isfinite(moved)
    return gap + jnp.where(missed, moved - jax.lax.stop_gradient(moved), 0)
