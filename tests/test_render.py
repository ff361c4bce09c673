"""`render_depth`, `render_mask` and `render_soft_mask` against independent references.

The references share no algebra with `conefit._render`:

- depth and mask: world-frame rays built here in numpy (centre -R^T t, direction
  R^T K^-1 (u, v, 1), or with a lens R^T (x, y, 1) from `cv2.undistortPoints` with tight
  termination criteria, which runs OpenCV's iterative undistortPointsIter), intersected
  with the 50-digit world-frame `tests.helpers.reference_intersect`, the hit taken back to the
  camera frame for its z;
- the silhouette: `cv2.projectPoints` of the apex and of a dense ring of rim points, their
  convex hull by `cv2.convexHull`, and point-to-polygon distances computed here.

A float32 case is compared with the float64 problem's reference: rounding the cone and the
camera to float32 moves the surface by about eps32 * |x|, at most eps32 * (distance + size),
which the depth tolerances below already count, and moves a silhouette edge by ~1e-5 px, far
below the 1e-3 px within which a hit/miss disagreement is accepted.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import conefit
from conefit._render import signed_distance as _signed_distance
from conefit._render import silhouette as _silhouette

from .helpers import DTYPES, EPS, central_jvp, reference_intersect

W, H = 64, 48
FX, FY, CX, CY = 80.0, 82.0, 31.7, 23.4
DIST = np.array([-0.2, 0.05, 1e-3, -1e-3])
# cv2.undistortPoints (undistortPointsIter) run to float64 rounding (tests/test_camera.py says
# why 1e-15 px).
TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
# The bounds below hold for a support search over 256 evenly spaced directions. conefit's
# search also takes the ellipse's own normals and refines its best direction by Newton steps
# (conefit._render.signed_distance), so its error lies well inside them; the direct check of
# that error is test_signed_distance_of_a_nearly_flat_rim (1e-3 px against OpenCV).
N_DIRECTIONS = 256
# A hit/miss disagreement with the reference is accepted only for a pixel whose reference
# changes within DELTA px of its centre: 100x the ~1e-5 px by which float32 rounding of the
# inputs moves an edge (eps32 * 4 m of camera-frame coordinates * fx / z).
DELTA = 1e-3

render_depth = conefit.render_depth
render_mask = conefit.render_mask
render_soft_mask = conefit.render_soft_mask
silhouette = jax.jit(_silhouette, static_argnums=2)
signed_distance = jax.jit(
    lambda cone, camera, px, py: _signed_distance(_silhouette(cone, camera, px.dtype), px, py)
)


project = jax.jit(lambda camera, points: camera.project(points))


# ---------------------------------------------------------------------- scenes


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A cone and a camera pose in float64 (the reference's problem), built in any dtype."""

    base: np.ndarray
    axis: np.ndarray
    height: float
    radius: float
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray | None = None
    width: int = W  # the image's size in pixels (`height` is the cone's)
    height_px: int = H
    fx: float = FX
    fy: float = FY
    cx: float = CX
    cy: float = CY

    def cone(self, dtype) -> conefit.Cone:
        return conefit.Cone(
            np.asarray(self.base, dtype),
            np.asarray(self.axis, dtype),
            np.asarray(self.height, dtype),
            np.asarray(self.radius, dtype),
        )

    def camera(self, dtype) -> conefit.Camera:
        dist = None if self.dist is None else np.asarray(self.dist, dtype)
        return conefit.Camera(
            *(np.asarray(v, dtype) for v in (self.fx, self.fy, self.cx, self.cy)),
            self.width,
            self.height_px,
            R=np.asarray(self.R, dtype),
            t=np.asarray(self.t, dtype),
            dist=dist,
        )

    @property
    def K(self):
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def unit_axis(self):
        return self.axis / np.linalg.norm(self.axis)

    @property
    def apex(self):
        return self.base + self.height * self.unit_axis

    @property
    def centre(self):
        return -self.R.T @ self.t

    def with_dist(self, dist) -> Scene:
        return dataclasses.replace(self, dist=dist)

    def in_camera(self, p):
        return np.asarray(p, np.float64) @ self.R.T + self.t


def look_at(eye, target, up):
    """(R, t) of a camera at `eye` looking at `target`, from conefit's float64 look_at."""
    camera = conefit.Camera.look_at(
        np.asarray(eye, np.float64),
        np.asarray(target, np.float64),
        np.asarray(up, np.float64),
        FX,
        FY,
        CX,
        CY,
        W,
        H,
    )
    return np.asarray(camera.R), np.asarray(camera.t)


def rodrigues(rvec, eye):
    """(R, t) of a camera at `eye` with rotation cv2.Rodrigues(rvec)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    return R, -R @ np.asarray(eye, np.float64)


def scene_in_camera_frame(base_cam, axis_cam, height, radius, R, t, **kw):
    """A scene given by the cone's pose in the camera frame, for a rotated, translated camera."""
    base = R.T @ (np.asarray(base_cam, np.float64) - t)
    axis = R.T @ np.asarray(axis_cam, np.float64)
    return Scene(base, axis, height, radius, R, t, **kw)


_CONE = dict(
    base=np.array([0.1, -0.2, 0.05]), axis=np.array([0.2, 0.1, 1.0]), height=1.0, radius=0.45
)


def _random_scene(seed):
    """The cone seen from a random direction at 2.6 to 3.2 m, aimed near its middle."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=3)
    v /= np.linalg.norm(v)
    middle = _CONE["base"] + 0.4 * _CONE["axis"] / np.linalg.norm(_CONE["axis"])
    eye = middle + rng.uniform(2.6, 3.2) * v
    up = rng.normal(size=3)
    R, t = look_at(eye, middle, up)
    return Scene(**_CONE, R=R, t=t)


def _apex_on():
    # The camera on the far side of the apex, 0.15 rad off the axis: the apex's image lies
    # inside the rim's ellipse, so the silhouette is the ellipse alone (no tangent lines).
    u = _CONE["axis"] / np.linalg.norm(_CONE["axis"])
    apex = _CONE["base"] + _CONE["height"] * u
    side = np.cross(u, [1.0, 0, 0])
    side /= np.linalg.norm(side)
    eye = apex + 2.0 * (np.cos(0.15) * u + np.sin(0.15) * side)
    R, t = look_at(eye, _CONE["base"], [1.0, 0.3, 0])
    return Scene(**_CONE, R=R, t=t)


_ABOVE = Scene(
    **_CONE, **dict(zip("Rt", look_at([2.2, -1.7, 1.4], [0.15, -0.15, 0.45], [0, 0, 1])))
)
# Below the base plane, looking up: the cap is visible. Rotation from cv2.Rodrigues (a vector
# that points the camera at the cone, rounded to 4 digits).
_BELOW = Scene(**_CONE, **dict(zip("Rt", rodrigues([0.428, 1.1355, -2.1909], [1.6, 1.5, -1.2]))))

SCENES = {
    "above": _ABOVE,  # cap hidden, apex image outside the ellipse (two tangent lines)
    "below": _BELOW,  # cap visible
    "apex-on": _apex_on(),  # apex pointing at the camera: no tangent lines
    "random-0": _random_scene(10),
    "random-1": _random_scene(11),
    "random-2": _random_scene(12),
    "above-lens": _ABOVE.with_dist(DIST),
    "below-lens": _BELOW.with_dist(DIST),
    # Cones reaching behind the camera plane z = 0 (the R, t of "above").
    "crossing": scene_in_camera_frame(
        [0.45, -0.1, -0.5], [-0.15, 0.05, 1.0], 2.0, 0.4, _ABOVE.R, _ABOVE.t
    ),
    "camera-inside": scene_in_camera_frame(
        [0.05, 0.0, -0.5], [0, 0.1, 1.0], 2.0, 0.6, _ABOVE.R, _ABOVE.t
    ),
    "apex-behind": scene_in_camera_frame(
        [0.4, 0.1, 2.0], [0.05, 0.1, -1.0], 3.0, 0.8, _ABOVE.R, _ABOVE.t
    ),
}
IN_FRONT = ("above", "below", "apex-on", "random-0", "random-1", "random-2")
BEHIND = ("crossing", "camera-inside", "apex-behind")


# ---------------------------------------------------------------------- geometry references


def rim_points(scene, n, phase=0.0):
    """`n` world points evenly around the rim."""
    u = scene.unit_axis
    e1 = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    phi = phase + 2 * np.pi * np.arange(n) / n
    return scene.base + scene.radius * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def cv_project(scene, points, distorted=True):
    rvec, _ = cv2.Rodrigues(scene.R)
    dist = scene.dist if (distorted and scene.dist is not None) else np.zeros(5)
    uv, _ = cv2.projectPoints(
        np.asarray(points, np.float64).reshape(-1, 3), rvec, scene.t, scene.K, dist
    )
    return uv.reshape(-1, 2)


@functools.cache
def hull(name, n=1024):
    """The silhouette in ideal (undistorted) pixels: the convex hull of the projected rim
    (`n` points: the chords stray r_px (1 - cos(pi / n)) < 1e-4 px inside the ellipse) and apex.

    Returns (vertices (m, 2) in order, whether each vertex is the apex)."""
    scene = SCENES[name]
    pts = cv_project(
        scene, np.concatenate([rim_points(scene, n), scene.apex[None]]), distorted=False
    )
    idx = cv2.convexHull(pts.astype(np.float32), returnPoints=False).ravel()
    return pts[idx], idx == n


def edge_distances(vertices, points):
    """Distances (N, M) from `points` (N, 2) to the edges of a polygon; edge k runs from
    vertex k to vertex k + 1."""
    a = vertices
    ab = np.roll(vertices, -1, axis=0) - a
    ap = points[:, None, :] - a[None]
    s = np.clip(np.sum(ap * ab, -1) / np.sum(ab * ab, -1), 0, 1)
    return np.linalg.norm(ap - s[..., None] * ab, axis=-1)


def polygon_distance(vertices, points):
    """Signed distance (negative inside) from `points` (N, 2) to a convex polygon."""
    ab = np.roll(vertices, -1, axis=0) - vertices
    ap = points[:, None, :] - vertices[None]
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    # Inside a convex polygon every edge sees the point on the same side.
    inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
    return np.where(inside, -1, 1) * edge_distances(vertices, points).min(axis=1)


@functools.cache
def pixel_distance(name):
    """Signed distance of every pixel centre (H * W,), in ideal pixels, to the silhouette."""
    scene = SCENES[name]
    verts, _ = hull(name.removesuffix("-lens"))
    return polygon_distance(verts, ideal_pixels(scene, pixel_grid(scene)))


def ideal_pixels(scene, uv):
    """Pixel centres `uv` (N, 2) mapped to ideal (undistorted) pixel coordinates."""
    if scene.dist is None:
        return np.asarray(uv, np.float64)
    out = cv2.undistortPoints(
        np.asarray(uv, np.float64).reshape(-1, 1, 2), scene.K, scene.dist, P=scene.K, criteria=TIGHT
    )
    return out.reshape(-1, 2)


def pixel_grid(scene):
    u, v = np.meshgrid(np.arange(scene.width), np.arange(scene.height_px))
    return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)


def world_rays(scene, uv):
    """World ray origins and directions of pixel centres, built here: -R^T t and R^T (x, y, 1)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if scene.dist is None:
        xy1 = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(scene.K).T
    else:
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), scene.K, scene.dist, criteria=TIGHT)
        xy1 = np.concatenate([xy.reshape(-1, 2), np.ones((len(uv), 1))], axis=1)
    return np.broadcast_to(scene.centre, xy1.shape), xy1 @ scene.R


def reference_rays(scene, uv, capped):
    """50-digit hits of the pixel rays: camera-frame z (0 on a miss), part, incidence cosine
    |d.n| / |d| and distance from the camera to the hit."""
    origins, directions = world_rays(scene, uv)
    z, part, cos, dist = (np.zeros(len(uv)) for _ in range(4))
    part = part.astype(int)
    for i, (o, d) in enumerate(zip(origins, directions)):
        t, n, p = reference_intersect(
            scene.base, scene.axis, scene.height, scene.radius, o, d, capped
        )
        if p:
            hit = o + t * d
            z[i] = scene.in_camera(hit)[2]
            part[i] = p
            cos[i] = abs(d @ n) / np.linalg.norm(d)
            dist[i] = np.linalg.norm(hit - o)
    return z, part, cos, dist


def sample_pixels(name):
    """The pixels the reference is run on, and the box outside which a miss is certain.

    For a cone in front of the camera: every pixel within 1.5 px of the silhouette (where the
    hard cases are: grazing rays, the rim, hit/miss), every other pixel of every other row
    elsewhere in the silhouette's bounding box grown by 2 px, and 100 seeded others. For a cone
    reaching behind the camera: every third pixel of every third row, and 100 seeded others.
    """
    scene = SCENES[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    grid = pixel_grid(scene)
    if name.startswith(IN_FRONT):
        # The silhouette in image pixels: with a lens, distort its vertices for the box.
        img = cv_project(scene, np.concatenate([rim_points(scene, 256), scene.apex[None]]))
        lo, hi = img.min(0) - 2, img.max(0) + 2
        box = np.all((grid >= lo) & (grid <= hi), axis=1)
        coarse = (grid[:, 0] % 2 == 0) & (grid[:, 1] % 2 == 0)
        chosen = box & ((np.abs(pixel_distance(name)) <= 1.5) | coarse)
    else:
        box = np.zeros(len(grid), bool)
        chosen = (grid[:, 0] % 3 == 0) & (grid[:, 1] % 3 == 0)
    others = rng.choice(np.flatnonzero(~chosen & ~box), size=100, replace=False)
    return grid[np.sort(np.concatenate([np.flatnonzero(chosen), others]))].astype(int), box


@functools.cache
def reference(name, capped=True):
    uv, box = sample_pixels(name)
    return uv, box, reference_rays(SCENES[name], uv, capped)


def unstable(name, uv, capped=True):
    """Whether the reference's answer changes within DELTA px of each pixel centre: the part
    differs, or the depth jumps by more than 1 cm (the open cone's rim, where the ray goes from
    the outside of the surface to the inside)."""
    scene = SCENES[name]
    z0, p0, _, _ = reference_rays(scene, uv, capped)
    out = np.zeros(len(uv), bool)
    for du, dv in ((DELTA, 0), (-DELTA, 0), (0, DELTA), (0, -DELTA)):
        z, p, _, _ = reference_rays(scene, uv + np.array([du, dv]), capped)
        out |= (p != p0) | (np.abs(z - z0) > 0.01)
    return out


def depth_tolerance(dtype, ref, size):
    """Camera-frame z error allowed at each hit.

    Rounding the cone into the camera frame and the pixel's ray direction each displace the
    surface relative to the ray by ~eps * (distance + size) (a position of that size, a
    direction times that distance); along a ray meeting the surface at incidence cosine c that
    moves the hit by that over c. The quadratic's own rounding is eps * size / c (as in
    test_intersect). Grazing rays (c -> 0) are the ill-conditioned ones, and their tolerance
    grows accordingly. Observed: at most 2.1 eps * (distance + size) / c over every scene here
    (incidence cosines down to 0.014, both dtypes); 16 leaves a margin of 7.
    """
    _, part, cos, dist = ref
    hit = part > 0
    eps = EPS[np.dtype(dtype)]
    return np.where(hit, 16 * eps * (dist + size) / np.where(hit, cos, 1), 0)


def check_against_reference(name, dtype, capped=True):
    """render_depth and render_mask at the sampled pixels against the 50-digit reference."""
    scene = SCENES[name]
    uv, box, ref = reference(name, capped)
    z_ref, part_ref, _, _ = ref
    cone, camera = scene.cone(dtype), scene.camera(dtype)
    depth = render_depth(cone, camera, capped=capped)
    mask = render_mask(cone, camera, capped=capped)
    assert depth.dtype == dtype and depth.shape == (H, W) and mask.dtype == bool
    depth, mask = np.asarray(depth, np.float64), np.asarray(mask)
    assert np.all(np.isfinite(depth)) and np.all(depth >= 0)
    np.testing.assert_array_equal(mask, depth > 0)
    d = depth[uv[:, 1], uv[:, 0]]
    hit_ref = part_ref > 0
    tol = depth_tolerance(dtype, ref, scene.height + scene.radius)
    bad = ((d > 0) != hit_ref) | (hit_ref & (d > 0) & (np.abs(d - z_ref) > tol))
    # Disagreements only where the reference itself changes within DELTA px: at most a
    # couple (a pixel lies within 1e-3 px of an edge ~100 px long with probability ~0.2).
    assert bad.sum() <= 2, (name, uv[bad], d[bad], z_ref[bad])
    if bad.any():
        assert np.all(unstable(name, uv[bad], capped)), (uv[bad], d[bad], z_ref[bad])
    if box.any():
        # Outside the silhouette's box nothing is hit (convexity of the silhouette).
        grid = pixel_grid(scene).astype(int)
        assert not np.any(depth[grid[~box, 1], grid[~box, 0]])
    return depth, uv, ref


# ---------------------------------------------------------------------- 1. depth and mask


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", ["above", "below", "apex-on"])
def test_depth_and_mask_against_reference(name, dtype):
    _, _, (_, part, _, _) = check_against_reference(name, dtype)
    # The scenes show what they are meant to show.
    assert (part == 2).any() == (name == "below") and (part == 1).sum() > 100


# ---------------------------------------------------------------------- 2. projections


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", ["above", "below", "apex-on", "random-0"])
def test_apex_and_rim_land_where_opencv_projects_them(name, dtype):
    scene = SCENES[name]
    cone, camera = scene.cone(dtype), scene.camera(dtype)
    n = 64
    rim_w = rim_points(scene, n, phase=0.1)
    rim = cv_project(scene, rim_w)
    apex = cv_project(scene, scene.apex)[0]
    centre = cv_project(scene, scene.base)[0]
    eps = EPS[np.dtype(dtype)]

    # Camera.project agrees with cv2.projectPoints: eps * fx * (|p| + |t|) / z pixels per
    # rounding (tests/test_camera.py), 2 m / 2.5 m here; 16 roundings.
    points = np.concatenate([rim_w, scene.apex[None], scene.base[None]])
    got = np.asarray(project(camera, jnp.asarray(points, dtype)), np.float64)
    np.testing.assert_allclose(
        got, np.concatenate([rim, [apex], [centre]]), rtol=0, atol=16 * eps * FX * 2
    )

    # The rim's image is an ellipse; its largest radius of curvature A^2 / B bounds the error of
    # the sampled support: a boundary point whose normal is at most pi / 256 from a sampled one
    # is measured (rho / 2) (pi / 256)^2 inside (< 0.01 px here).
    (_, (w, h), _) = cv2.fitEllipse(rim.astype(np.float32))
    rho = (max(w, h) / 2) ** 2 / (min(w, h) / 2)
    sample_tol = rho / 2 * (np.pi / N_DIRECTIONS) ** 2
    # Rounding: c, S and a are computed from pixel-scale numbers and h_K from them in a few
    # dozen operations: observed at most 1.8 eps * max|x| (6 poses, float32); 16 leaves 9.
    round_tol = 16 * eps * (np.abs(rim).max() + 1) + 16 * eps * FX * 2  # + the projection's
    # Rim points on the silhouette: the ellipse's outward normal at p also supports the apex,
    # n.(a - p) < 0 (by a margin of 0.5 px, off the tangent points). Normal from a central
    # difference of the projected rim.
    dphi = 1e-6
    tangent = cv_project(scene, rim_points(scene, n, 0.1 + dphi)) - cv_project(
        scene, rim_points(scene, n, 0.1 - dphi)
    )
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal *= np.sign(np.sum(normal * (rim - centre), axis=1))[:, None]
    on_silhouette = np.sum(normal * (apex - rim), axis=1) < -0.5
    # Apex: a vertex of the silhouette exactly when its image lies outside the rim's ellipse.
    ellipse = cv_project(scene, rim_points(scene, 1024), distorted=False).astype(np.float32)
    apex_vertex = cv2.pointPolygonTest(ellipse, tuple(map(float, apex)), True) < -0.5
    assert apex_vertex == (name != "apex-on")
    assert on_silhouette.sum() >= (n // 3 if apex_vertex else n)

    pts = np.concatenate([rim, [apex], [centre]])
    px, py = jnp.asarray(pts[:, 0], dtype), jnp.asarray(pts[:, 1], dtype)
    sd = np.asarray(signed_distance(cone, camera, px, py), np.float64)
    sd_rim, sd_apex, sd_centre = sd[:n], sd[n], sd[n + 1]
    # The sampled maximum can only fall short: a boundary point is measured inside, by at most
    # the sampling bound (observed: up to 0.9 of it).
    sd_on = sd_rim[on_silhouette]
    assert np.all((sd_on >= -sample_tol - round_tol) & (sd_on <= round_tol)), (
        sd_on.min(),
        sd_on.max(),
    )
    assert np.all(sd_rim <= round_tol)  # every rim point is in the silhouette
    if apex_vertex:  # a vertex, where the exact tangent normals make the distance exact
        assert abs(sd_apex) <= round_tol
    else:
        assert sd_apex < -0.5
    assert sd_centre < -1.0

    # The hard mask changes there: for a boundary point p and the interior point q (the base
    # centre's image), p + s (p - q) / |p - q| is outside the convex silhouette and p - s (...)
    # inside, for any s > 0. s = 0.1 px (the offset point is then >= ~0.01 px from the edge,
    # the radial direction making an angle of at least ~B/A with it, far above rounding).
    # Each point is brought onto a pixel centre by moving the principal point.
    s = 0.1
    away = lambda p: (p - centre) / np.linalg.norm(p - centre, axis=1, keepdims=True)
    inner = np.concatenate([rim, [apex]])  # every rim point and the apex are in the hull
    inner = inner - s * away(inner)
    outer = rim[on_silhouette] if not apex_vertex else np.concatenate([rim[on_silhouette], [apex]])
    outer = outer + s * away(outer)
    for points, want in ((inner, True), (outer, False)):
        shift = np.round(points) - points
        pix = np.round(points).astype(int)
        assert np.all((pix >= 0) & (pix < [W, H]))
        # Padded to a fixed count of cameras: one compilation per dtype.
        padded = np.zeros((N_SHIFTS, 2))
        padded[: len(shift)] = shift
        masks = np.asarray(masks_shifted(cone, camera, jnp.asarray(padded, dtype)))
        got = masks[np.arange(len(points)), pix[:, 1], pix[:, 0]]
        assert np.all(got == want), (want, points[got != want])


N_SHIFTS = 72


@jax.jit
def masks_shifted(cone, camera, shifts):
    """render_mask with the principal point moved by each row of `shifts` (N, 2)."""

    def one(shift):
        moved = eqx.tree_at(
            lambda c: (c.cx, c.cy), camera, (camera.cx + shift[0], camera.cy + shift[1])
        )
        return conefit.render_mask(cone, moved)

    return jax.vmap(one)(shifts)


# ---------------------------------------------------------------------- 3. soft mask


def silhouette_bound(name, dtype):
    """How far the soft silhouette's signed distance may be from the polygon's, for pixels up
    to d = 3 px from the edge: the sampled support's error (rho / 2 + d) (pi / 256)^2 (rho the
    ellipse's largest radius of curvature, from its fitted axes), the polygon's chords
    (< 1e-4 px) and rounding (16 eps * 100 px, see test_apex_and_rim_land_where...)."""
    scene = SCENES[name]
    rim = cv_project(scene, rim_points(scene, 64), distorted=False)
    (_, (w, h), _) = cv2.fitEllipse(rim.astype(np.float32))
    rho = (max(w, h) / 2) ** 2 / (min(w, h) / 2)
    return (rho / 2 + 3) * (np.pi / N_DIRECTIONS) ** 2 + 1e-4 + 16 * EPS[np.dtype(dtype)] * 100


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", IN_FRONT + ("above-lens", "below-lens"))
def test_soft_mask_thresholds_to_mask(name, dtype):
    """Thresholding at 0.5 gives render_mask except for pixels whose centre lies within the
    sampled support's error (< 0.02 px here) or rounding of the edge: expected ~0.1 such pixels
    per image (a band of that width along ~100 px of edge), at most 2 allowed. With a lens the
    soft mask works in undistorted pixels, where the silhouette is still exactly the hull, and
    the pixel centres are mapped there, so the same holds."""
    scene = SCENES[name]
    cone, camera = scene.cone(dtype), scene.camera(dtype)
    soft = render_soft_mask(cone, camera)
    mask = np.asarray(render_mask(cone, camera))
    assert soft.dtype == dtype
    soft = np.asarray(soft, np.float64)
    assert np.all((soft >= 0) & (soft <= 1))
    sil = silhouette(cone, camera, dtype)
    assert bool(sil["in_front"])
    assert bool(sil["has_tangents"]) == (not name.startswith("apex-on"))
    bound = silhouette_bound(name.removesuffix("-lens"), dtype)
    dist = pixel_distance(name).reshape(H, W)
    wrong = (soft > 0.5) != mask
    assert wrong.sum() <= 2 and np.all(np.abs(dist[wrong]) <= bound), (wrong.sum(), dist[wrong])
    # The soft mask is sigmoid(-distance / sigma) of the true distance to the hull, to within
    # sigmoid's slope (<= 1/4) times the bound, near the edge.
    near = np.abs(dist) < 3
    expect = 1 / (1 + np.exp(dist[near]))
    assert np.all(np.abs(soft[near] - expect) <= bound / 4 + 8 * EPS[np.dtype(dtype)])


def _cone_leaves(cone):
    return dict(base=cone.base, axis=cone.axis, height=cone.height, radius=cone.radius)


soft_jacfwd = jax.jit(jax.jacfwd(conefit.render_soft_mask))


@pytest.mark.parametrize("name", ["above", "below", "apex-on"])
def test_soft_mask_gradient_near_silhouette(name):
    """Every field moves the edge. Within 2 px of the silhouette, inside and outside, the
    derivative with respect to base and axis is non-zero at every pixel. The radius and the
    height each move only part of it, and the derivative follows the nearest feature of the
    hull (classed by the polygon, with margins): near the rim's ellipse the height's derivative
    is exactly zero (the rim does not depend on it) and the radius's non-zero; in the apex's
    normal cone outside the hull the radius's is exactly zero (nor does the apex depend on the
    radius) and the height's non-zero; near the tangent lines both are non-zero."""
    scene = SCENES[name]
    cone, camera = scene.cone(jnp.float64), scene.camera(jnp.float64)
    jac = _cone_leaves(soft_jacfwd(cone, camera))
    size = {k: np.abs(np.asarray(g)).reshape(H * W, -1).max(axis=1) for k, g in jac.items()}
    verts, is_apex = hull(name)
    grid = pixel_grid(scene)
    dist = pixel_distance(name)
    band = np.abs(dist) <= 2
    assert (band & (dist < 0)).sum() > 20 and (band & (dist > 0)).sum() > 20
    for field in ("base", "axis"):
        assert np.all(size[field][band] > 0), (field, grid[band & (size[field] == 0)])
    if not is_apex.any():  # the ellipse alone
        assert np.all(size["radius"][band] > 0) and np.all(size["height"] == 0)
        return
    # Edge k joins vertices k and k + 1; the two tangent lines are the edges at the apex.
    (k_apex,) = np.flatnonzero(is_apex)
    m = len(verts)
    tangent_edges = [(k_apex - 1) % m, k_apex]
    d = edge_distances(verts, grid)
    d_tan = d[:, tangent_edges].min(axis=1)
    d_ell = np.delete(d, tangent_edges, axis=1).min(axis=1)
    # The apex's normal cone: between the two tangent lines' outward normals, with a margin of
    # two sampled directions so that the selected normal lies inside it.
    a = verts[k_apex]
    normals = []
    for k in tangent_edges:
        e = verts[(k + 1) % m] - verts[k]
        normals.append(np.array([e[1], -e[0]]) / np.linalg.norm(e))
    normals = [n if n @ (a - verts.mean(0)) > 0 else -n for n in normals]
    bisector = (normals[0] + normals[1]) / np.linalg.norm(normals[0] + normals[1])
    half = np.arccos(np.clip(normals[0] @ normals[1], -1, 1)) / 2
    ray = grid - a
    angle = np.arccos(
        np.clip(ray @ bisector / np.maximum(np.linalg.norm(ray, axis=1), 1e-300), -1, 1)
    )
    margin = 2 * 2 * np.pi / N_DIRECTIONS
    apex_cone = band & (dist > 0) & (angle < half - margin)
    tangent = band & (d_tan < d_ell - 0.1) & ((dist < 0) | (angle > half + margin))
    ellipse = band & (d_ell < d_tan - 0.1)
    for region in (apex_cone, tangent, ellipse):
        assert region.sum() >= 3
    assert (tangent & (dist < 0)).any() and (tangent & (dist > 0)).any()
    assert np.all(size["height"][apex_cone | tangent] > 0)
    assert np.all(size["radius"][tangent | ellipse] > 0)
    assert np.all(size["height"][ellipse] == 0)
    assert np.all(size["radius"][apex_cone] == 0)


@pytest.mark.parametrize("name", ["above", "below", "apex-on"])
def test_soft_mask_jvp_matches_central_differences(name):
    """Forward-mode derivative of the soft mask along a random cone direction (the jacfwd, a
    vmapped jvp, contracted with the direction) against a float64 central difference.

    Step 1e-6 (fields of size ~1). The soft mask's rounding is not eps |f| but eps times the
    pixel coordinates it is computed from (sd = n.x - h_K(n), |x| <= 100 px), times sigmoid's
    slope 1/4: ~5e-15, so the difference's rounding is ~5e-9 (sqrt(eps) would make it 3e-7);
    truncation step^2 |f'''| / 6, with f''' ~ (14 px per unit)^3 / 10, is ~5e-11. The sampled
    maximum has kinks where the selected normal switches, lines ~0.5 px apart that the step
    moves by ~1.4e-5 px: a pixel straddles one with probability ~5e-5 (none does for these
    seeds; one that did would be off by ~2%, the slope change between neighbouring normals).
    Tolerance relative 1e-5 (far below the O(1) error of a wrong derivative) plus absolute 1e-7
    (20x the rounding) where the derivative is ~0; observed at most 0.003 of it.
    """
    scene = SCENES[name]
    cone, camera = scene.cone(jnp.float64), scene.camera(jnp.float64)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    v = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=np.shape(x))), cone)
    jac = soft_jacfwd(cone, camera)
    jvp = sum(
        np.tensordot(np.asarray(j), np.asarray(t), axes=np.ndim(t))
        for j, t in zip(jax.tree.leaves(jac), jax.tree.leaves(v))
    )
    step = 1e-6
    f = lambda s: np.asarray(
        render_soft_mask(jax.tree.map(lambda a, b: a + s * b, cone, v), camera)
    )
    fd = central_jvp(f, 0.0, 1.0, step)
    assert np.abs(fd).max() > 1  # the edge moves by pixels per metre
    err = np.abs(jvp - fd)
    assert np.all(err <= 1e-5 * np.abs(fd) + 1e-7), (err.max(), np.abs(fd).max())


soft_jacrev = jax.jit(jax.jacrev(conefit.render_soft_mask))


@pytest.mark.parametrize("name", ["above", "apex-on"])
def test_soft_mask_jacfwd_equals_jacrev(name):
    """The same derivative by both modes: to rounding, 1e-12 of the largest entry (the two
    modes order the same few dozen products differently, each good to eps)."""
    scene = SCENES[name]
    cone, camera = scene.cone(jnp.float64), scene.camera(jnp.float64)
    fwd, rev = soft_jacfwd(cone, camera), soft_jacrev(cone, camera)
    scale = max(float(jnp.abs(x).max()) for x in jax.tree.leaves(fwd))
    assert scale > 1
    for a, b in zip(jax.tree.leaves(fwd), jax.tree.leaves(rev)):
        assert np.all(np.isfinite(np.asarray(b)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * scale)


# ---------------------------------------------------------------------- 4. distortion


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", ["above-lens", "below-lens"])
def test_depth_with_distortion_against_reference(name, dtype):
    """Rays from cv2.undistortPoints run to float64 rounding (the iterative solver with tight
    criteria). The lens moves the image (depths differ from the lens-free ones by millimetres)
    and the depth still matches the reference."""
    depth, _, _ = check_against_reference(name, dtype)
    plain = SCENES[name.removesuffix("-lens")]
    plain = np.asarray(render_depth(plain.cone(dtype), plain.camera(dtype)), np.float64)
    both = (depth > 0) & (plain > 0)
    assert np.abs(depth - plain)[both].max() > 1e-3


# ---------------------------------------------------------------------- 5. behind the camera


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", BEHIND)
def test_cone_reaching_behind_the_camera(name, dtype):
    """The ray-cone intersection does not care where the camera is: depth and mask still match
    the reference. The soft silhouette's construction needs the cone in front of the camera;
    here it falls back to the hard mask as 0/1 floats, with a zero (finite) gradient."""
    depth, _, _ = check_against_reference(name, dtype)
    scene = SCENES[name]
    cone, camera = scene.cone(dtype), scene.camera(dtype)
    # The scene does reach behind: some of the cone is at z < 0 in the camera frame.
    pts = scene.in_camera(np.concatenate([rim_points(scene, 64), scene.apex[None]]))
    assert pts[:, 2].min() < 0 < pts[:, 2].max()
    if name == "camera-inside":
        assert np.all(depth > 0)
    else:
        assert 0 < np.mean(depth > 0) < 1
    sil = silhouette(cone, camera, dtype)
    assert not bool(sil["in_front"])
    soft = render_soft_mask(cone, camera)
    assert soft.dtype == dtype
    np.testing.assert_array_equal(
        np.asarray(soft), np.asarray(render_mask(cone, camera)).astype(dtype)
    )
    # Zero derivative of the fallback (float64: the reverse-mode Jacobian compiled for
    # test_soft_mask_jacfwd_equals_jacrev; finiteness in both dtypes: test_no_nan_...).
    if dtype == jnp.float64:
        jac = soft_jacrev(cone, camera)
        assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(jac))


# ---------------------------------------------------------------------- 6. open cone


@pytest.mark.parametrize("dtype", DTYPES)
def test_open_cone(dtype):
    """capped=False: rays through the open base hit the inside of the lateral surface, so the
    mask is the capped one, and the depth differs exactly where the cap is seen, deeper."""
    name = "below"
    depth_open, uv, (_, part_open, _, _) = check_against_reference(name, dtype, capped=False)
    scene = SCENES[name]
    cone, camera = scene.cone(dtype), scene.camera(dtype)
    depth = np.asarray(render_depth(cone, camera), np.float64)
    mask = np.asarray(render_mask(cone, camera))
    mask_open = np.asarray(render_mask(cone, camera, capped=False))
    # Equal masks: only a pixel within rounding (~1e-5 px in float32) of the rim could differ,
    # and with ~60 px of rim that has a chance of ~1e-3.
    np.testing.assert_array_equal(mask_open, mask)
    _, _, (_, part_cap, _, _) = reference(name, True)
    cap = part_cap == 2
    assert cap.sum() > 50 and np.all(part_open[cap] == 1)
    d_cap, d_open = depth[uv[:, 1], uv[:, 0]], depth_open[uv[:, 1], uv[:, 0]]
    assert np.all(d_open[cap] > d_cap[cap])
    # Elsewhere the same lateral hit, computed the same way in another compilation: equal to a
    # few roundings (relative 64 eps).
    same = ~cap
    np.testing.assert_allclose(d_open[same], d_cap[same], rtol=64 * EPS[np.dtype(dtype)], atol=0)


# ---------------------------------------------------------------------- 7. transforms, dtypes, NaN


def test_vmap_over_cones_equals_loop():
    scene = SCENES["above"]
    camera = scene.camera(jnp.float64)
    base = scene.cone(jnp.float64)
    scales = jnp.array([1.0, 0.8, 1.2])
    cones = conefit.Cone(
        base.base[None] + jnp.array([[0.0, 0, 0], [0.1, 0, 0], [0, -0.1, 0.05]]),
        base.axis[None] + jnp.array([[0.0, 0, 0], [0.1, 0.2, 0], [-0.2, 0, 0.1]]),
        base.height * scales,
        base.radius / scales,
    )
    batched = jax.jit(jax.vmap(conefit.render_depth, in_axes=(0, None)))(cones, camera)
    assert batched.shape == (3, H, W)
    for i in range(3):
        one = render_depth(jax.tree.map(lambda x, i=i: x[i], cones), camera)
        assert np.asarray(one).any()
        # Same rays, another compilation: equal to a few roundings.
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(one), rtol=8 * EPS[np.dtype("float64")], atol=0
        )


def test_renders_skip_only_rows_the_cone_cannot_reach(monkeypatch):
    """Without distortion `render_depth` and `render_mask` trace only the blocks of rows within
    the rows of the cone's image (`_render.image_rows`, `_camera.map_pixel_rays`). On 40 random
    cones about a camera at the origin (10 blocks of rows; cones in view, across the image's
    border, partly behind the camera, seen along the axis, capped and open) they hit exactly
    the pixels where `conefit.intersect` on every pixel's ray hits, no pixel of a skipped
    block is one, and the depths are those of the same render with nothing skipped to float32
    rounding (the same arithmetic fused into other loops: measured up to 12 eps of the depth,
    where the quadratic's discriminant cancels; 32 eps allowed). Every cone skips some block or
    reaches behind the camera (the test is not moot)."""
    from conefit import _camera, _render

    w, h = 64, 10 * _camera.BLOCK_ROWS
    cam = conefit.Camera(60.0, 60.0, (w - 1) / 2, (h - 1) / 2, w, h)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    rays = jnp.asarray(rays, jnp.float32)
    rng = np.random.default_rng(7)
    cones = []
    for k in range(40):
        base = rng.normal([0.0, 0.0, 2.0], [0.6, 1.2, 1.0])
        axis = -base if k % 8 == 0 else rng.normal(size=3)  # k % 8 == 0: seen along the axis
        height, radius = rng.uniform(0.1, 1.5), rng.uniform(0.05, 0.8)
        fields = (base, axis, height, radius)
        cones.append(conefit.Cone(*(jnp.asarray(x, jnp.float32) for x in fields)))
    caps = [k % 3 != 0 for k in range(len(cones))]
    rendered = [render_depth(c, cam, capped=k) for c, k in zip(cones, caps)]
    bounds = [[float(b) for b in _render.image_rows(c, cam, jnp.float32)] for c in cones]
    inf = jnp.asarray(jnp.inf, jnp.float32)
    monkeypatch.setattr(_render, "image_rows", lambda cone, camera, dtype: (-inf, inf))
    whole = jax.jit(_render._render_depth.__wrapped__, static_argnames="capped")
    skipped = 0
    for cone, depth, capped, (lo, hi) in zip(cones, rendered, caps, bounds):
        depth = np.asarray(depth)
        want = np.asarray(conefit.intersect(cone, jnp.zeros(3), rays, capped=capped).part) > 0
        np.testing.assert_array_equal(depth > 0, want)
        mask = np.asarray(conefit.render_mask(cone, cam, capped=capped))
        np.testing.assert_array_equal(mask, want)
        full = np.asarray(whole(cone, cam, capped))
        np.testing.assert_allclose(depth, full, rtol=32 * EPS[np.dtype("float32")], atol=0)
        first = np.arange(0, h, _camera.BLOCK_ROWS)
        outside = (first + _camera.BLOCK_ROWS - 1 < lo) | (first > hi)
        assert not want[np.repeat(outside, _camera.BLOCK_ROWS)[:h]].any()
        skipped += bool(outside.any()) or not np.isfinite(lo)
    assert skipped == len(cones)


@pytest.mark.parametrize("name", ["above", "below-lens"])
def test_float32_stays_float32_under_x64(name):
    assert jax.config.jax_enable_x64
    scene = SCENES[name]
    cone, camera = scene.cone(np.float32), scene.camera(np.float32)
    assert render_depth(cone, camera).dtype == jnp.float32
    assert render_depth(cone, camera, capped=False).dtype == jnp.float32
    assert render_soft_mask(cone, camera).dtype == jnp.float32
    assert render_mask(cone, camera).dtype == jnp.bool_
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(grad_sum(cone, camera)))


@jax.jit
def grad_sum(cone, camera):
    """The gradient, with respect to the cone, of the summed depth plus the summed soft mask
    (one backward pass: a NaN or inf in either shows in the sum, and the gradient of render_depth
    compiles in seconds on a CPU, so one function rather than two). With respect to the camera
    too would triple the compile time: tests/test_camera.py differentiates the camera's pieces."""

    def loss(c):
        return jnp.sum(conefit.render_depth(c, camera)) + jnp.sum(
            conefit.render_soft_mask(c, camera)
        )

    return jax.grad(loss)(cone)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", ["above", "below", "apex-on", "above-lens", *BEHIND])
def test_no_nan_in_values_or_gradients(name, dtype):
    """Misses, grazing rays, the rim, rays behind the camera: no NaN or inf anywhere."""
    scene = SCENES[name]
    cone, camera = scene.cone(dtype), scene.camera(dtype)
    for image in (render_depth(cone, camera), render_soft_mask(cone, camera)):
        assert np.all(np.isfinite(np.asarray(image)))
    g = grad_sum(cone, camera)
    assert isinstance(g, conefit.Cone)
    for leaf in jax.tree.leaves(g):
        assert leaf.dtype == dtype and np.all(np.isfinite(np.asarray(leaf)))
    # Something is differentiated: the depth and the edge move with the cone's base.
    assert np.abs(np.asarray(g.base)).max() > 0


def test_support_gradients_finite_at_degenerate_ellipse():
    """The support function has finite gradients for a rim seen edge-on.

    Its shape matrix S is then singular (in float32 even slightly indefinite), and
    sqrt(n^T S n) at n^T S n <= 0 has an infinite derivative that would turn forward-mode
    gradients into NaN: the support function takes a double-where sqrt."""
    from conefit._render import _support

    n = jnp.array([[0.0, 1.0], [1.0, 0.0], [0.6, 0.8]])

    def support(S):
        sil = dict(S=S, c=jnp.array([1.0, 2.0]), a=jnp.array([-5.0, 0.0]))
        return _support(sil, n)

    for S in (jnp.diag(jnp.array([4.0, 0.0])), jnp.diag(jnp.array([4.0, -2e-5]))):
        jac = jax.jacfwd(support)(S)
        assert np.all(np.isfinite(np.asarray(jac)))
        g = jax.grad(lambda S: support(S).sum())(S)
        assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("elevation_deg", [0.5, 3.0, 30.0])
def test_signed_distance_of_a_nearly_flat_rim(elevation_deg):
    """The signed distance is right to 1e-3 px beside a nearly flat rim ellipse.

    A sampled support search misses the narrow fan of normals along a nearly flat rim ellipse
    (camera near the base plane): 256 evenly spaced directions leave up to 0.06 px, 64 of them
    0.2 px, beside the long sides of an ellipse of semi-axes 10 px and 0.09 px. The search
    adds the ellipse's own normals at evenly spaced parametric angles, then Newton steps.
    Reference: OpenCV's distance to the convex hull of 4096 projected rim
    points and the apex (chords of < 1e-4 px), sharing nothing with the support function.
    Tolerance 1e-3 px, pixels within 3 px of the edge (the fitter's band)."""
    h, r = 0.3, 0.1
    cone = conefit.Cone(
        jnp.asarray([0.0, 0.0, 0.0]), jnp.asarray([0.0, 0.0, 1.0]), jnp.asarray(h), jnp.asarray(r)
    )
    el = np.radians(elevation_deg)
    eye = 1.2 * np.array([np.cos(el), 0.3, np.sin(el)])
    camera = conefit.Camera.look_at(
        eye,
        np.array([0.0, 0.0, 0.12]),
        np.array([0.0, 0.0, 1.0]),
        fx=FX,
        fy=FX,
        cx=(W - 1) / 2,
        cy=(H - 1) / 2,
        width=W,
        height=H,
    )
    phi = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
    pts = np.concatenate(
        [np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros_like(phi)], 1), [[0.0, 0.0, h]]]
    )
    R, t = np.asarray(camera.R), np.asarray(camera.t)
    pc = pts @ R.T + t
    img = np.asarray(camera.K)[:2, :2] @ (pc[:, :2] / pc[:, 2:]).T + np.array(
        [[camera.cx], [camera.cy]]
    )
    hull_pts = cv2.convexHull(img.T.astype(np.float32))
    ys, xs = np.mgrid[0:H, 0:W]
    px, py = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    ref = np.array(
        [-cv2.pointPolygonTest(hull_pts, (float(x), float(y)), True) for x, y in zip(px, py)]
    )
    got = np.asarray(signed_distance(cone, camera, jnp.asarray(px), jnp.asarray(py)), np.float64)
    near = np.abs(ref) <= 3
    assert near.sum() > 50
    # float32 pixel coordinates of the hull points used by OpenCV: 100 px * eps32 = 1e-5 px.
    assert np.max(np.abs(got - ref)[near]) < 1e-3, np.max(np.abs(got - ref)[near])


# ---------------------------------------------------------------------- the fitter's depth


# A nearly flat cone seen from above its cap: rays within its half-angle of the axis miss the
# nappe without a nearest point (the lateral quadratic has no minimum), so their continued
# depth is the apex's (`_render.extended_depth`).
_FLAT = Scene(
    **dict(_CONE, height=0.05, radius=0.6),
    **dict(zip("Rt", look_at([0.6, -0.5, 2.4], [0.1, -0.2, 0.05], [0, 1, 0]))),
)
EXTENDED_SCENES = {
    **{k: SCENES[k] for k in ("above", "below", "apex-on", "random-0", "crossing")},
    "flat": _FLAT,
}
# Camera rays (x, y, 1) over the image (|x| <= 0.4), around it and far outside it (up to 88
# degrees off the optical axis), so that every way of continuing the surface occurs: hits of
# the lateral surface and the cap, the lateral surface and the base plane continued, the
# nearest point of the lateral quadratic, the apex's depth, and a nearest point behind the
# camera (clamped at depth 0).
_RAY_GRID = np.concatenate(
    [np.linspace(-0.4, 0.4, 40), np.linspace(-1.2, 1.2, 49), [-30, -8, -3, 3, 8, 30.0]]
)
EXTENDED_X, EXTENDED_Y = (a.ravel() for a in np.meshgrid(_RAY_GRID, _RAY_GRID))


def _extended(cone, camera, x, y):
    from conefit._render import camera_frame, extended_depth

    dtype = x.dtype
    return extended_depth(camera_frame(cone, camera, dtype), x, y, True)


@jax.jit
def _extended_equations(cone, camera, x, y):
    from conefit._render import _extended_depth_values, camera_frame

    return _extended_depth_values(camera_frame(cone, camera, x.dtype), x, y, True)[2]


_extended_values = jax.jit(_extended)
_extended_jvp = jax.jit(lambda primals, tangents: jax.jvp(_extended, primals, tangents))


def _extended_problem(name, dtype):
    """(cone, camera, x, y) of an extended-depth scene, and a seeded random tangent of the
    cone and the rays."""
    scene = EXTENDED_SCENES[name]
    primals = (
        scene.cone(dtype),
        scene.camera(dtype),
        jnp.asarray(EXTENDED_X, dtype),
        jnp.asarray(EXTENDED_Y, dtype),
    )
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    tangent = lambda a: jnp.asarray(rng.normal(size=np.shape(a)), dtype)
    camera_tangent = jax.tree.map(jnp.zeros_like, primals[1])
    tangents = (jax.tree.map(tangent, primals[0]), camera_tangent, *map(tangent, primals[2:]))
    return primals, tangents


@pytest.mark.parametrize("name", list(EXTENDED_SCENES))
def test_extended_depth_derivatives_match_central_differences(name):
    """The continued depth and gap move as float64 central differences of their values say,
    by the cone and by the rays, on every way of continuing the surface.

    The values come from the intersection's recentred quadratics; the derivatives from
    implicit differentiation of the equation each depth satisfies, which shares no algebra
    with them. Steps 1e-6 and 2e-6: where the two differences agree within 1e-7 of
    (|difference| + 1), the smaller step's own error (truncation ~ step^2, so a third of their
    disagreement, plus rounding eps |depth| / step ~ 1e-9) is below 4e-8, and the derivative
    must agree with it within 1e-7 (a wrong derivative is off by O(1)). The rays left out
    (at most 2%) lie within the step of grazing incidence, where the derivative diverges and
    the differences with it, or of a kink (the rim, where the surface's continuation begins),
    or change their way of continuing within the step.
    """
    primals, tangents = _extended_problem(name, jnp.float64)
    equations = np.asarray(_extended_equations(*primals))
    _, derivative = _extended_jvp(primals, tangents)

    def shifted(step):
        moved = jax.tree.map(lambda p, t: p + step * t, primals, tangents)
        return moved, np.asarray(_extended_equations(*moved))

    differences, same = [], equations == equations
    for step in (1e-6, 2e-6):
        plus, minus = shifted(step), shifted(-step)
        same &= (plus[1] == equations) & (minus[1] == equations)
        values = (
            [np.asarray(v) for v in _extended_values(*plus[0])],
            [np.asarray(v) for v in _extended_values(*minus[0])],
        )
        differences.append([(a - b) / (2 * step) for a, b in zip(*values)])
    for k in range(2):
        fd, fd2 = differences[0][k], differences[1][k]
        scale = np.abs(fd) + 1
        kept = same & (np.abs(fd - fd2) <= 1e-7 * scale)
        assert (~kept).sum() <= 0.02 * kept.size, (~kept).sum()
        err = np.abs(np.asarray(derivative[k]) - fd) / scale
        assert np.all(err[kept] <= 1e-7), (k, err[kept].max(), equations[kept][err[kept].argmax()])
        for code in np.unique(equations):
            # Most rays of each way of continuing the scene has 20 or more of are checked, not
            # only the easy ones.
            rays = equations == code
            if rays.sum() >= 20:
                assert (kept & rays).sum() >= 0.8 * rays.sum(), (k, code, (kept & rays).sum())
        assert np.abs(fd[kept]).max() > 0.5  # the values move


def test_extended_depth_scenes_cover_every_equation():
    """The scenes of the test above between them continue the surface in all five ways
    (`_render`: on the quadric, on the plane, nearest point, apex's depth, clamped)."""
    from conefit import _render

    seen = set()
    for name in EXTENDED_SCENES:
        primals, _ = _extended_problem(name, jnp.float64)
        seen |= set(np.unique(np.asarray(_extended_equations(*primals))).tolist())
    codes = (_render._ON_LATERAL, _render._ON_PLANE, _render._NEAREST, _render._APEX_DEPTH)
    assert seen == {*codes, _render._FIXED}


@pytest.mark.parametrize("name", list(EXTENDED_SCENES))
def test_extended_depth_derivatives_in_float32_near_the_intersections(name):
    """In float32 the implicit derivatives of the depths are about as accurate as the forward
    pass through the intersection itself (`_hits_along` under `jax.jvp`: the arithmetic the
    depths come from), both against the float64 derivative checked above, on the rays that hit
    the cone: the largest and the 99th-percentile error relative to (|derivative| + 1) within
    the larger of 3x the forward pass's and 5e-5.

    Where the 5e-5 comes from: the implicit form evaluates the derivative at the float32 hit,
    which lies eps32 |P| (3e-7 m at 2.4 m) along its ray from the float64 one, and p = P - apex
    carries the same rounding; relative to the smallest scale of the surface's gradient (the
    flat cone's height, 0.05 m) that is 6e-6, times the gradient's change across it (measured
    2.4e-5 there, 15x the forward pass's; 1-2.5x it on the other scenes). The gaps'
    derivatives within 1e-3 (the same rounding, amplified at grazing incidence: 6e-4 at most
    here)."""
    primals, tangents = _extended_problem(name, jnp.float64)
    _, (ref_depth, ref_gap) = (np.asarray(a) for a in _extended_jvp(primals, tangents))
    primals32, tangents32 = jax.tree.map(lambda a: a.astype(jnp.float32), (primals, tangents))
    _, (depth, gap) = (np.asarray(a, np.float64) for a in _extended_jvp(primals32, tangents32))
    hit, forward = (np.asarray(a) for a in _intersection_jvp(primals32, tangents32))
    assert hit.sum() > 100

    def errors(d, ref):
        e = np.abs(d - ref) / (np.abs(ref) + 1)
        return e.max(), np.quantile(e, 0.99)

    implicit = errors(depth[hit], ref_depth[hit])
    through_the_intersection = errors(forward.astype(np.float64)[hit], ref_depth[hit])
    for mine, theirs in zip(implicit, through_the_intersection):
        assert mine <= max(3 * theirs, 5e-5), (implicit, through_the_intersection)
    assert errors(gap, ref_gap)[0] <= 1e-3


@jax.jit
def _frame_jvp(frame, d_frame, x, y):
    from conefit._render import extended_depth

    return jax.jvp(lambda f: extended_depth(f, x, y, True), (frame,), (d_frame,))


@pytest.mark.parametrize("dtype", DTYPES)
def test_extended_depth_values_the_same_with_and_without_derivatives(dtype):
    """From one frame, the jvp's values are `extended_depth`'s own, bit for bit (a frame
    computed under `jax.jvp` may itself round differently), and a vmap over cones gives each
    cone's values and derivatives (to rounding, 1e-12 of the largest in float64 and 1e-5 in
    float32: XLA orders a batch's arithmetic differently, and grazing rays amplify it)."""
    from conefit._render import camera_frame, extended_depth

    names = ("below", "flat")
    problems = [_extended_problem(name, dtype) for name in names]
    for primals, _ in problems:
        cone, camera, x, y = primals
        frame = jax.jit(camera_frame, static_argnums=2)(cone, camera, dtype)
        d_frame = jax.tree.map(jnp.ones_like, frame)
        plain = jax.jit(extended_depth, static_argnums=3)(frame, x, y, True)
        with_jvp, _ = _frame_jvp(frame, d_frame, x, y)
        for a, b in zip(plain, with_jvp):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *[(p[0], t[0]) for p, t in problems])
    camera, x, y = problems[0][0][1:]
    dx, dy = problems[0][1][2:]
    camera_tangent = problems[0][1][1]
    cones, d_cones = stacked
    # One camera and one set of rays for both cones: the second problem's differ only in the
    # cone and its tangent.
    one = jax.jit(
        jax.vmap(
            lambda c, dc: jax.jvp(_extended, (c, camera, x, y), (dc, camera_tangent, dx, dy)),
        )
    )
    (values, derivatives) = one(cones, d_cones)
    tol = 1e-12 if dtype == jnp.float64 else 1e-5
    for i, (primals, tangents) in enumerate(problems):
        primals = (primals[0], camera, x, y)
        tangents = (tangents[0], camera_tangent, dx, dy)
        ref_values, ref_derivatives = _extended_jvp(primals, tangents)
        for got, ref in zip((*values, *derivatives), (*ref_values, *ref_derivatives)):
            got, ref = np.asarray(got[i], np.float64), np.asarray(ref, np.float64)
            scale = max(np.abs(ref).max(), 1.0)
            np.testing.assert_allclose(got, ref, rtol=0, atol=tol * scale)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", ["below", "crossing", "flat"])
def test_extended_depth_reverse_mode_transposes_the_forward(name, dtype):
    """Reverse mode through the implicit derivatives (the fitter's solvers only go forward;
    a user's `jax.grad` of a loss on the residuals goes back): <w, J v> from `jax.jvp` equals
    <J^T w, v> from `jax.vjp` for random v and w, to rounding (1e-12 of the sum of the
    products' magnitudes in float64, 1e-4 in float32: the two orders of summation over 9025
    rays), and the cotangents are finite on every ray, misses included."""
    primals, tangents = _extended_problem(name, dtype)
    rng = np.random.default_rng(1)
    (depth, gap), (d_depth, d_gap) = _extended_jvp(primals, tangents)
    w = [jnp.asarray(rng.normal(size=np.shape(a)), dtype) for a in (depth, gap)]
    cotangents = _extended_vjp(primals, w)
    forward = sum(
        np.vdot(np.asarray(a, np.float64), np.asarray(b)) for a, b in zip(w, (d_depth, d_gap))
    )
    back, size = 0.0, 0.0
    for c, t in zip(jax.tree.leaves(cotangents), jax.tree.leaves(tangents)):
        c, t = np.asarray(c, np.float64), np.asarray(t, np.float64)
        assert np.all(np.isfinite(c))
        back += np.vdot(c, t)
        size += np.abs(c * t).sum()
    scale = size + sum(
        np.abs(np.asarray(a, np.float64) * np.asarray(b)).sum() for a, b in zip(w, (d_depth, d_gap))
    )
    tol = 1e-12 if dtype == jnp.float64 else 1e-4
    assert abs(forward - back) <= tol * scale, (forward, back, scale)


@jax.jit
def _extended_vjp(primals, cotangents):
    return jax.vjp(_extended, *primals)[1](tuple(cotangents))


@jax.jit
def _intersection_jvp(primals, tangents):
    """Which camera rays hit the cone, and the forward-mode derivative of their depth through
    the intersection's own arithmetic (the recentred quadratic and the cap)."""
    from conefit._render import _hits_along, camera_frame

    def t(cone, x, y):
        return _hits_along(camera_frame(cone, primals[1], x.dtype), x, y, True)[0]

    cone, _, x, y = primals
    dcone, _, dx, dy = tangents
    depth, derivative = jax.jvp(t, (cone, x, y), (dcone, dx, dy))
    hit = jnp.isfinite(depth)
    return hit, jnp.where(hit, derivative, 0)


# ---------------------------------------------------------------------- compiled public calls


def _program_count(fn):
    return fn._cache_size()


def test_public_renders_compile_once_per_size_and_capped():
    """Called directly, each render runs one compiled program per image size, dtype and
    `capped`: new cone and camera values (and a new `sigma`) reuse it."""
    from conefit import _render

    scene = SCENES["above"]
    programs = (_render._render_depth, _render._render_mask, _render._render_soft_mask)
    calls = (
        lambda cone, cam, k: conefit.render_depth(cone, cam, capped=True),
        lambda cone, cam, k: conefit.render_mask(cone, cam, capped=False),
        lambda cone, cam, k: conefit.render_soft_mask(cone, cam, sigma=0.5 + k),
    )
    for program, call in zip(programs, calls):
        call(scene.cone(np.float32), scene.camera(np.float32), 0)
        before = _program_count(program)
        for k in range(1, 3):
            moved = dataclasses.replace(scene, height=scene.height * (1 + 0.1 * k), cx=CX + k)
            out = call(moved.cone(np.float32), moved.camera(np.float32), k)
            assert out.shape == (H, W)
        assert _program_count(program) == before


def test_public_intersect_compiles_once_per_shape():
    from conefit import _intersect

    cone = SCENES["above"].cone(np.float32)
    rays = np.ones((4, 3), np.float32)
    conefit.intersect(cone, np.zeros_like(rays), rays)
    before = _program_count(_intersect._intersect)
    conefit.intersect(cone, np.zeros_like(rays), 2 * rays)
    assert _program_count(_intersect._intersect) == before


def test_render_arguments_checked_by_name():
    cone, camera = SCENES["above"].cone(np.float32), SCENES["above"].camera(np.float32)
    with pytest.raises(ValueError, match="`capped`"):
        conefit.render_depth(cone, camera, capped="yes")
    with pytest.raises(ValueError, match="`sigma`"):
        conefit.render_soft_mask(cone, camera, sigma=0.0)
    with pytest.raises(ValueError, match="`directions`"):
        conefit.intersect(cone, np.zeros((4, 3)), np.ones((4, 2)))
