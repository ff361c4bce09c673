"""Fitting a cone to silhouettes: one or more calibrated views, masks, and depth where there is some.

The residual for a mask is geometric: for every observed edge point (the midpoint between a
pixel inside the mask and its 4-neighbour outside it) the signed distance, in ideal pixels, to
the model's silhouette. The silhouette of a cone wholly in front of the camera is the convex
hull of its rim's image and its apex's image (`_render._silhouette`), the same shape for open
and capped cones, and its signed distance is exact and differentiable (`_render._signed_distance`).
Unlike a soft-mask residual it is linear in how far the model's edge is from the observed one,
so its basin is as wide as the image: a rough start from the visual hull converges.

Edge points of a binary mask are quantised: the true edge crosses the segment between the two
pixel centres somewhere within half a pixel of the midpoint, an error uniform on [-1/2, 1/2]
along the segment, of standard deviation 1/sqrt(12) = 0.29 px (less along the edge normal).
That is the residuals' nominal scale; the covariance rescales each block by its own residual
variance, as for depth.

What one view cannot give (measured in issue 5): scaling the cone about the camera centre
changes no pixel of its mask, so one mask leaves the scale along the camera ray free. A single
view needs a known height or radius (`fixed=`) or depth; otherwise the scale direction is
reported in `.unidentified` (base, height, radius), or, without an `init`, refused.

Depth images given for some views (`depths=`) add `fit_depth`'s residuals for those views (the
surface continued past its edges, `_render._extended_depth`), in units of each image's own
noise level, in the same least-squares problem.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

from . import _jit_cache, _solvers
from ._camera import Camera
from ._cone import Cone
from ._fit import (
    _APEX_SEEN_PX,
    FIELDS,
    FitResult,
    _apex_outside_rim,
    _bucket,
    _check_fixed,
    _check_noise,
    _cone_jacobian,
    _field_covariance,
    _fit_result,
    _inf_fields,
    _initial_at,
    _jacfwd_in,
    _make_cone,
    _make_solver,
    _Model,
    _observe,
    _pad,
    _result_message,
    _solve_scaled,
    _tangent_basis,
)
from ._fit import _disagreement as _fit_disagreement
from ._render import _camera_frame, _extended_depth, _signed_distance, _silhouette

# Nominal standard deviation of a binary mask's edge point along the edge normal: the
# uniform [-1/2, 1/2] pixel quantisation of the midpoint between two pixel centres.
_EDGE_SIGMA = 1 / math.sqrt(12)
# Residual, in nominal units, of an edge point of a view that the model reaches behind: a
# constant (no gradient) that makes such a step costly, so the solver steps back.
_BEHIND = 1e3
# Starts tried, best first, until one explains the edges (robust edge rms below the limit).
_MAX_STARTS = 8
_MISFIT_LIMIT_PX = 1.0
# A fit whose rendered silhouette disagrees with the masks, more than 1.5 px from their edges,
# on more than this many pixels (or this fraction of the masks' area) is not taken.
_MAX_WRONG_PIXELS = 10
_MAX_WRONG_FRACTION = 0.002
# Tukey biweight constant (95% efficiency), in units of the robust residual scale; the scale
# is floored at the quantisation level, so clean masks keep every point at full weight.
_TUKEY = 4.685
# Visual-hull grid for the initialisation, points a side.
_HULL_GRID = 40
# Axis directions tried from the visual hull, spread over the sphere.
_N_AXES = 96


class _EdgeView(eqx.Module):
    """The edge points of one or more views of one image size, stacked on a leading view
    axis (one vmapped trace for all of them, whatever their number)."""

    camera: Camera  # fields with a leading view axis
    px: Array  # (V, n) ideal pixel coordinates of the observed edge points
    py: Array
    w: Array  # 1 / _EDGE_SIGMA times the robust weight; 0 for padding


class _DepthView(eqx.Module):
    camera: Camera
    x: Array  # ideal normalised ray coordinates of the valid pixels
    y: Array
    obs: Array  # observed z, metres
    w: Array  # 1 / the image's noise level; 0 for padding


class _Views(eqx.Module):
    edges: tuple[_EdgeView, ...]
    depths: tuple[_DepthView, ...]
    capped: bool = eqx.field(static=True)


def _edge_residuals(cone, v: _EdgeView, dtype):
    sil = _silhouette(cone, v.camera, dtype)
    sd = _signed_distance(sil, v.px, v.py)
    return jnp.where(sil["in_front"], sd, _BEHIND) * v.w


def _residuals(theta, args):
    model, views = args
    dtype = views.edges[0].px.dtype
    cone = model.cone(theta, dtype)
    out = []
    for v in views.edges:
        out.append(jax.vmap(_edge_residuals, in_axes=(None, 0, None))(cone, v, dtype).reshape(-1))
    for d in views.depths:
        frame = _camera_frame(cone, d.camera, dtype)
        depth, gap = _extended_depth(frame, d.x, d.y, views.capped)
        out += [(depth - d.obs) * d.w, gap * d.w]
    return jnp.concatenate(out).astype(theta.dtype)


def _n_real(views, xp=jnp):
    """The non-padding residuals: `xp=jnp` inside a jit, `np` from the host (where eager jnp
    operations would compile a kernel each)."""
    return sum(xp.sum(xp.asarray(v.w) > 0) for v in views.edges) + sum(
        2 * xp.sum(xp.asarray(d.w) > 0) for d in views.depths
    )


@eqx.filter_jit
def _solve(solver, model, views, theta0, max_steps):
    return _solve_scaled(
        _residuals,
        solver,
        model,
        views,
        theta0,
        max_steps,
        _n_real(views),
        eval_dtype=views.edges[0].px.dtype,
    )


def _round(solver, model, views, theta0, max_steps):
    """(theta, result, steps, cost0, cost1) of one round. Levenberg-Marquardt (the default)
    runs from the host around `_jacobian`, which the covariance compiles anyway
    (`_solvers.levenberg_marquardt_on_host`: the same iterates as `_solve`, without a solve
    program of its own to compile); other solvers run in `_solve`."""
    if isinstance(solver, _solvers.LevenbergMarquardt):
        linearise = lambda theta: _jacobian(model, views, theta)
        out = _solvers.levenberg_marquardt_on_host(
            linearise, theta0, linearise(theta0), int(_n_real(views, np)), solver, max_steps
        )
        return out[:5]
    return _solve(solver, model, views, theta0, max_steps)


@jax.jit
def _cost(model, views, theta):
    r = _residuals(theta, (model, views))
    return jnp.sum(r * r)


@jax.jit
def _residuals_at(model, views, theta):
    # Compiled: evaluated eagerly, the residuals dispatch hundreds of small operations.
    return _residuals(theta, (model, views))


@jax.jit
def _jacobian(model, views, theta):
    # One forward pass, in the residuals' dtype (see `_fit._jacfwd_in`).
    return _jacfwd_in(lambda t: _residuals(t, (model, views)), theta, views.edges[0].px.dtype)


def _disagreement(cone, cameras, obs) -> int:
    """Pixels, over all views, where the fitted cone's rendered mask and the observed one
    disagree more than 1.5 px away from the observed edge (`_fit._disagreement`, summed). The
    edge residuals are one-sided (observed edge points to the model's silhouette) and
    re-weighted, so a model whose silhouette sprouts a narrow spike (a flat cone's apex flipped
    to the wrong side, poking out of the rim's ellipse) can fit them all but a few; the
    rendered mask shows the spike."""
    return sum(_fit_disagreement(cone, cam, o.mask, True) for cam, o in zip(cameras, obs))


@eqx.filter_jit
def _ideal_pixels(camera, u, v):
    x, y = camera.undistort(u, v)
    return camera.fx * x + camera.cx, camera.fy * y + camera.cy


# ----------------------------------------------------------------------------- observations


def _clean_mask(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The largest 8-connected region of the mask with its holes filled (background regions
    that do not reach the image border): isolated flipped pixels and specks of segmentation
    noise go, thin parts of the silhouette (a needle's tip) stay. Returns the mask and the
    number of pixels of other regions dropped."""
    m = mask.astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return mask.astype(bool), 0
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = 1 + int(np.argmax(areas))
    out = labels == keep
    dropped = int(areas.sum() - areas[keep - 1])
    nb, blabels, bstats, _ = cv2.connectedComponentsWithStats(
        (~out).astype(np.uint8), connectivity=4
    )
    h, w = out.shape
    for k in range(1, nb):
        x, y, bw, bh = bstats[k, :4]
        if x > 0 and y > 0 and x + bw < w and y + bh < h:
            out |= blabels == k
    return out, dropped


def _edge_points(mask: np.ndarray):
    """Midpoints (u, v) between each pixel inside and its 4-neighbour outside."""
    hv, hu = np.nonzero(mask[:, :-1] != mask[:, 1:])
    vv, vu = np.nonzero(mask[:-1, :] != mask[1:, :])
    u = np.concatenate([hu + 0.5, vu.astype(np.float64)])
    v = np.concatenate([hv.astype(np.float64), vv + 0.5])
    return u, v


def _touches_borders(mask: np.ndarray) -> int:
    return int(mask[0].any()) + int(mask[-1].any()) + int(mask[:, 0].any()) + int(mask[:, -1].any())


@dataclasses.dataclass
class _MaskObs:
    mask: np.ndarray  # cleaned
    u: np.ndarray  # observed edge points, image pixels
    v: np.ndarray
    px: np.ndarray  # the same, ideal (undistorted) pixels
    py: np.ndarray
    dropped: int


def _observe_mask(mask, camera: Camera, name: str) -> _MaskObs:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"`{name}` must be a 2-D (height, width) mask, got shape {mask.shape}.")
    if mask.shape != (camera.height, camera.width):
        raise ValueError(
            f"`{name}` is {mask.shape[1]}x{mask.shape[0]} but its camera is "
            f"{camera.width}x{camera.height} (width x height)."
        )
    if not (mask.dtype == np.bool_ or np.issubdtype(mask.dtype, np.integer)):
        raise ValueError(
            f"`{name}` must be a bool (or integer, non-zero inside) mask, got dtype {mask.dtype}."
        )
    mask = mask != 0
    if not mask.any():
        raise ValueError(f"`{name}` is empty: no pixel is inside the silhouette.")
    clean, dropped = _clean_mask(mask)
    if _touches_borders(clean) == 4:
        raise ValueError(
            f"`{name}` touches all four image borders: the cone's silhouette is not in view."
        )
    u, v = _edge_points(clean)
    if len(u) < 12:
        raise ValueError(
            f"`{name}` has {int(clean.sum())} pixels inside: too small a silhouette to fit."
        )
    n = _bucket(len(u))
    pu, pv = _ideal_pixels(camera, jnp.asarray(_pad(u, n)), jnp.asarray(_pad(v, n)))
    return _MaskObs(
        clean,
        u,
        v,
        np.asarray(pu, np.float64)[: len(u)],
        np.asarray(pv, np.float64)[: len(u)],
        dropped,
    )


def _edge_views(obs: list[_MaskObs], cameras, dtype, weights=None) -> tuple[_EdgeView, ...]:
    """Edge residual inputs, one `_EdgeView` for each image size, views padded to a common
    bucket. Returns the views and, for each view in order, (group, slot, padded length)."""
    groups: dict[tuple[int, int], list[int]] = {}
    for k, cam in enumerate(cameras):
        groups.setdefault((cam.width, cam.height), []).append(k)
    arr = lambda a: jnp.asarray(a, dtype)
    out = []
    for members in groups.values():
        n = _bucket(max(len(obs[k].px) for k in members))
        w = [np.ones(len(obs[k].px)) if weights is None else weights[k] for k in members]
        cams = [jax.tree.map(arr, cameras[k]) for k in members]
        out.append(
            _EdgeView(
                camera=jax.tree.map(lambda *xs: jnp.stack(xs), *cams),
                px=arr(np.stack([_pad(obs[k].px, n) for k in members])),
                py=arr(np.stack([_pad(obs[k].py, n) for k in members])),
                w=arr(np.stack([_pad(wk / _EDGE_SIGMA, n) for wk in w])),
            )
        )
    return tuple(out), [m for members in groups.values() for m in members]


def _depth_view(obs, camera, dtype) -> _DepthView:
    vi, ui = np.nonzero(obs.valid)
    n = _bucket(len(vi))
    # Noise-free images have a noise level of 0: floor it at a relative 1e-6 of the depth.
    noise = max(obs.noise, 1e-6 * float(np.median(obs.depth[vi, ui])))
    arr = lambda a: jnp.asarray(a, dtype)
    return _DepthView(
        camera=jax.tree.map(arr, camera),
        x=arr(_pad(obs.ray_x[vi, ui], n)),
        y=arr(_pad(obs.ray_y[vi, ui], n)),
        obs=arr(_pad(obs.depth[vi, ui], n)),
        w=arr(_pad(np.full(len(vi), 1 / noise), n)),
    )


# ----------------------------------------------------------------------------- initialisation


def _rays_world(camera: Camera, px, py):
    """World directions of the rays through ideal pixels."""
    fx, fy, cx, cy = (float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy"))
    d = np.stack([(px - cx) / fx, (py - cy) / fy, np.ones_like(px)], -1)
    R = np.asarray(camera.R, np.float64)
    d = d @ R  # R^T d
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _centre(camera: Camera):
    R = np.asarray(camera.R, np.float64)
    return -R.T @ np.asarray(camera.t, np.float64)


def _triangulate(cameras, points):
    """Least-squares point nearest the rays through each view's ideal pixel `points[i]`."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam, (px, py) in zip(cameras, points):
        d = _rays_world(cam, np.array([px]), np.array([py]))[0]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ _centre(cam)
    if np.linalg.cond(A) > 1e8:
        return None
    return np.linalg.solve(A, b)


def _project(camera: Camera, X):
    """Pixel coordinates (with distortion, as OpenCV projects) and depth of world points."""
    R = np.asarray(camera.R, np.float64)
    t = np.asarray(camera.t, np.float64)
    Xc = X @ R.T + t
    K = np.asarray(camera.K, np.float64)
    dist = np.asarray(camera.dist, np.float64)
    z = Xc[:, 2]
    front = z > 1e-9
    uv = np.full((len(X), 2), -1.0)
    if front.any():
        img, _ = cv2.projectPoints(Xc[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
        uv[front] = img.reshape(-1, 2)
    return uv, z


def _carve(cameras, masks, lo, hi, n):
    """Grid points of the box [lo, hi] that project inside every mask. A point outside a
    view's image is carved by it only if that mask touches no image border (otherwise the
    cone may continue out of the image there)."""
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(X), bool)
    for cam, m in zip(cameras, masks):
        uv, z = _project(cam, X)
        iu = np.rint(uv[:, 0]).astype(np.int64)
        iv = np.rint(uv[:, 1]).astype(np.int64)
        inside_img = (iu >= 0) & (iu < cam.width) & (iv >= 0) & (iv < cam.height)
        outside = _touches_borders(m) > 0
        ok = np.where(
            inside_img, m[np.clip(iv, 0, cam.height - 1), np.clip(iu, 0, cam.width - 1)], outside
        )
        keep &= ok & (z > 0)
    return X[keep], (hi - lo) / (n - 1)


def _visual_hull(cameras, obs):
    """Points of the visual hull of the (cleaned) masks: a grid box around the point nearest
    the views' centroid rays, carved twice (the second time inside the first's bounds)."""
    cents = []
    for cam, o in zip(cameras, obs):
        vi, ui = np.nonzero(o.mask)
        pu, pv = _ideal_pixels(cam, jnp.asarray([ui.mean()]), jnp.asarray([vi.mean()]))
        cents.append((float(pu[0]), float(pv[0])))
    X0 = _triangulate(cameras, cents)
    if X0 is None:
        return None
    half = 0.0
    for cam, o in zip(cameras, obs):
        z = float((np.asarray(cam.R) @ X0 + np.asarray(cam.t))[2])
        extent = math.hypot(o.u.max() - o.u.min(), o.v.max() - o.v.min())
        half = max(half, 0.75 * extent * abs(z) / float(min(cam.fx, cam.fy)))
    lo, hi = X0 - half, X0 + half
    masks = [o.mask for o in obs]
    P, step = _carve(cameras, masks, lo, hi, _HULL_GRID)
    if len(P) < 20:
        return None
    lo, hi = P.min(0) - 2 * step, P.max(0) + 2 * step
    P, _ = _carve(cameras, masks, lo, hi, _HULL_GRID)
    return P if len(P) >= 20 else None


def _fibonacci_sphere(n):
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + math.sqrt(5)) * k
    rho = np.sqrt(1 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)


def _hull_candidates(P):
    """Cones about many axis directions through the hull's centroid: the hull's principal
    directions and _N_AXES directions spread over the sphere (nearest one within about 10
    degrees of any axis), each with the apex at the hull's far end along it, the base at the
    near end, and the radius of the hull's slab next to the base. The visual hull of a few
    views is a loose fit around the cone, and its principal directions need not be the
    cone's axis; the fitter's cost picks among these."""
    m = P.mean(0)
    evecs = np.linalg.eigh(np.cov(P.T))[1]
    axes = np.concatenate([evecs.T, -evecs.T, _fibonacci_sphere(_N_AXES)])
    Q = P - m
    zeta = Q @ axes.T  # (points, axes)
    z0, z1 = zeta.min(0), zeta.max(0)
    h = z1 - z0
    rho2 = np.maximum(np.sum(Q * Q, 1)[:, None] - zeta**2, 0)
    near_base = zeta <= (z0 + 0.2 * h)[None, :]
    out = []
    for k, u in enumerate(axes):
        if not h[k] > 0:
            continue
        rho = np.sqrt(rho2[near_base[:, k], k])
        r = float(np.percentile(rho, 90)) if len(rho) else 0.0
        if r > 0:
            out.append((m + z0[k] * u, u, float(h[k]), r))
    return out


def _view_features(obs: _MaskObs):
    """The apex's image (or None) and the rim ellipse's centre and semi-major axis (ideal
    pixels) from one silhouette: the hull of an ellipse and a point. The apex is the hull
    vertex where the boundary turns most (accepted above 20 degrees; a silhouette seen along
    the axis has none); the ellipse is fitted (`cv2.fitEllipse`) to the hull points seen from
    the apex strictly between its two tangent lines, i.e. off the straight sides."""
    pts = np.stack([obs.px, obs.py], 1).astype(np.float32)
    hull = cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)
    if len(hull) < 5:
        return None, None, None
    prev, nxt = np.roll(hull, 1, 0), np.roll(hull, -1, 0)
    a, b = hull - prev, nxt - hull
    turn = np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, 1)))
    k = int(np.argmax(turn))
    apex = hull[k] if turn[k] > math.radians(20) else None
    arc = pts.astype(np.float64)
    if apex is not None:
        d = arc - apex
        ang = np.arctan2(d[:, 1], d[:, 0])
        t1 = math.atan2(*(prev[k] - apex)[::-1])
        t2 = math.atan2(*(nxt[k] - apex)[::-1])
        # Angles measured from the bisector of the two sides, wrapped to (-pi, pi].
        mid = math.atan2(math.sin(t1) + math.sin(t2), math.cos(t1) + math.cos(t2))
        half = abs(math.atan2(math.sin(t1 - mid), math.cos(t1 - mid)))
        rel = np.abs(np.arctan2(np.sin(ang - mid), np.cos(ang - mid)))
        inner = (rel < half - math.radians(2)) & (np.linalg.norm(d, axis=1) > 1)
        arc = arc[inner]
    if len(arc) < 5:
        return apex, None, None
    (cx, cy), (w, h), _ = cv2.fitEllipse(arc.astype(np.float32))
    if not (w > 0 and h > 0 and np.isfinite(cx) and np.isfinite(cy)):
        return apex, None, None
    return apex, np.array([cx, cy]), 0.5 * max(w, h)


def _feature_candidate(cameras, obs):
    """A cone from triangulating the apex's and the rim centre's images over the views that
    show them (two at least each); None where they do not."""
    feats = [_view_features(o) for o in obs]
    apex_views = [(c, f[0]) for c, f in zip(cameras, feats) if f[0] is not None]
    centre_views = [(c, f[1], f[2]) for c, f in zip(cameras, feats) if f[1] is not None]
    if len(apex_views) < 2 or len(centre_views) < 2:
        return None
    V = _triangulate([c for c, _ in apex_views], [tuple(a) for _, a in apex_views])
    B = _triangulate([c for c, _, _ in centre_views], [tuple(m) for _, m, _ in centre_views])
    if V is None or B is None:
        return None
    h = float(np.linalg.norm(V - B))
    if not h > 0:
        return None
    radii = []
    for c, _, semi in centre_views:
        z = float((np.asarray(c.R, np.float64) @ B + np.asarray(c.t, np.float64))[2])
        if z > 0:
            radii.append(semi * z / float(c.fx))
    if not radii:
        return None
    return B, (V - B) / h, h, float(np.median(radii))


# ----------------------------------------------------------------------------- the driver


def _tukey(res, floor):
    scale = max(1.4826 * float(np.median(np.abs(res))), floor)
    x = np.abs(res) / (_TUKEY * scale)
    return np.where(x < 1, (1 - x**2) ** 2, 0.0)


def fit_masks(
    masks: Sequence,
    cameras: Sequence[Camera],
    *,
    init: Cone | None = None,
    fixed: Sequence[str] = (),
    capped: bool = True,
    depths: Sequence | None = None,
    noise: float | None = None,
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    max_rounds: int = 6,
    dtype=None,
    verbose: bool = False,
) -> FitResult:
    """Fit a cone to silhouettes from one or more calibrated views, with depth for some.

    **Arguments:**

    - `masks`: a sequence of V `(camera.height, camera.width)` bool masks (integer: non-zero
      inside), one a view; an entry may be `None` for a view that has a depth image, whose
      valid pixels are then its mask. The largest connected region of each mask, holes filled,
      is taken as the cone (specks of segmentation noise are dropped).
    - `cameras`: a sequence of V `Camera`s, one a view (poses and intrinsics may differ).
    - `init`: a starting `Cone`; `None` derives one from the visual hull of the masks (two or
      more views), then tries up to four starts until one explains the edges.
    - `fixed`: fields held at `init`'s values (`"base"`, `"axis"`, `"height"`, `"radius"`).
      One view determines everything except the scale along the camera ray: fix `"height"`
      or `"radius"` there, or give a depth image.
    - `capped`: whether the base disc is part of the surface (matters for depth views only:
      open and capped cones have the same silhouette).
    - `depths`: `None`, or V entries each a depth image in metres for that view (0, NaN, inf
      invalid) or `None`; every valid depth pixel is taken to be on the cone.
    - `noise`: the depth images' noise level (standard deviation, metres), which weighs their
      residuals against the edges' (at least 1e-6 of the median depth, as a noise-free
      image's estimate is floored); `None` (the default) takes each image's own estimate, as
      `fit_depth` does (which misses errors that do not change from pixel to pixel: a
      triangle mesh's flat facets, smoothed depth; see `fit_depth`'s `noise`).
    - `solver`, `rtol`, `atol`, `max_steps`, `max_rounds`, `dtype`, `verbose`: as for
      `fit_depth` (the residuals are in units of their nominal noise, so the tolerances read
      as fractions of a standard deviation).

    **Returns:** a `FitResult`. `rms` is the root-mean-square distance from the observed edge
    points to the fitted silhouette, in pixels (about 0.3 for a right fit to a clean binary
    mask, the quantisation). `std` comes from the Gauss-Newton covariance with each view
    block scaled by its own residual variance; edge points of neighbouring pixels are not
    independent, so treat it as a guide rather than a calibrated error bar.

    Raises `ValueError` naming the argument for masks and cameras in different numbers, a
    mask of the wrong size, an empty mask or one that touches all four borders, and for one
    view with nothing fixed and no `init` (say what to fix).
    """
    masks = list(masks) if not isinstance(masks, np.ndarray) or masks.ndim == 3 else [masks]
    if isinstance(cameras, Camera):
        cameras = [cameras]
    cameras = list(cameras)
    if len(masks) != len(cameras):
        raise ValueError(
            f"`masks` has {len(masks)} views but `cameras` has {len(cameras)}; give one camera a view."
        )
    if not masks:
        raise ValueError("`masks` is empty: give at least one view.")
    for i, cam in enumerate(cameras):
        if not isinstance(cam, Camera):
            raise ValueError(f"`cameras[{i}]` must be a conefit.Camera, got {type(cam).__name__}.")
    if depths is None:
        depths = [None] * len(masks)
    depths = list(depths)
    if len(depths) != len(masks):
        raise ValueError(
            f"`depths` has {len(depths)} entries but there are {len(masks)} views; use None for a view without depth."
        )
    fixed = _check_fixed(fixed, init)
    noise = _check_noise(noise)
    if dtype is None:
        dtype = jnp.result_type(float)
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        dtype = jnp.dtype(jnp.float32)
    param_dtype = jnp.result_type(float)
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    solver_ = _make_solver(
        solver, tol if rtol is None else rtol, tol if atol is None else atol, verbose
    )

    depth_obs = []
    mask_obs = []
    for i, (m, d, cam) in enumerate(zip(masks, depths, cameras)):
        if d is not None:
            do = _observe(d, cam, 1.0, noise=noise)
            if do.valid.sum() < 20:
                raise ValueError(
                    f"`depths[{i}]` has {int(do.valid.sum())} valid pixels; a depth view needs at least 20."
                )
            depth_obs.append((cam, do))
            if m is None:
                m = do.valid
                name = f"depths[{i}] (its valid pixels)"
            else:
                name = f"masks[{i}]"
        elif m is None:
            raise ValueError(f"`masks[{i}]` is None but the view has no depth image either.")
        else:
            name = f"masks[{i}]"
        mask_obs.append(_observe_mask(m, cam, name))

    free = (
        ("base" not in fixed),
        ("axis" not in fixed),
        ("radius" not in fixed),
        ("height" not in fixed),
    )
    n_views = len(mask_obs)
    single_scale_free = (
        n_views == 1 and not depth_obs and not (set(fixed) & {"base", "height", "radius"})
    )

    def views_for(weights):
        edges, _ = _edge_views(mask_obs, cameras, dtype, weights)
        dv = tuple(_depth_view(do, cam, dtype) for cam, do in depth_obs)
        return _Views(edges, dv, capped)

    views = views_for(None)
    _jit_cache.before_compiling(views)
    _, view_order = _edge_views(mask_obs, cameras, dtype)
    n_edges = [len(o.px) for o in mask_obs]

    if init is None:
        if n_views == 1 and not depth_obs:
            raise ValueError(
                "`masks`: one view does not determine the cone's scale along the camera ray; "
                "pass `init` with `fixed=('height',)` (or 'radius'), a depth image, or a second view."
            )
        if depth_obs:
            # A depth view gives a start as fit_depth makes one; the hull is the fallback.
            from ._fit import _initial_candidates, _to_world

            cam, do = depth_obs[0]
            cands = []
            for base_c, u_c, h, r in _initial_candidates(do, np.random.default_rng(0)):
                base_w, u_w = _to_world(cam, base_c, u_c)
                cands.append((base_w, u_w, h, r))
        else:
            cands = []
        if n_views >= 2:
            feature = _feature_candidate(cameras, mask_obs)
            if feature is not None:
                cands.append(feature)
            P = _visual_hull(cameras, mask_obs)
            if P is not None:
                cands += _hull_candidates(P)
        ranked = []
        for base_w, u_w, h, r in cands:
            if not all(np.all(np.isfinite(x)) for x in (base_w, u_w, h, r)) or not (
                h > 0 and r > 0
            ):
                continue
            cand = _make_cone(
                *(jnp.asarray(x, param_dtype) for x in (base_w, u_w / np.linalg.norm(u_w), h, r))
            )
            model = _Model(cand, _tangent_basis(cand.direction), free)
            cost = float(_cost(model, views, _initial_at(model, param_dtype)))
            if math.isfinite(cost):
                ranked.append((cost, len(ranked), cand))
        if not ranked:
            raise ValueError(
                "`masks`: no starting cone could be derived from the views; pass `init`."
            )
        starts = [c for _, _, c in sorted(ranked, key=lambda x: x[:2])][:_MAX_STARTS]
    else:
        starts = [jax.tree.map(lambda x: jnp.asarray(x, param_dtype), init)]

    unweighted = views

    def edge_residuals(cone):
        """Signed distances (pixels) of each view's edge points to the silhouette of `cone`."""
        at = _Model(cone, _tangent_basis(cone.direction), free)
        res = np.asarray(_residuals_at(at, unweighted, _initial_at(at, param_dtype)), np.float64)
        out, i = {}, 0
        for v in unweighted.edges:
            for slot in range(v.px.shape[0]):
                out[view_order[len(out)]] = res[i : i + v.px.shape[1]] * _EDGE_SIGMA
                i += v.px.shape[1]
        return [out[k][: n_edges[k]] for k in range(n_views)]

    def refine(start):
        weights, steps, result = None, 0, optx.RESULTS.successful
        progress = 1e-10 if dtype == jnp.float64 else 1e-5
        current, vws = start, views
        for k in range(max_rounds):
            model = _Model(current, _tangent_basis(current.direction), free)
            theta, result, n, cost0, cost1 = _round(
                solver_, model, vws, _initial_at(model, param_dtype), max_steps
            )
            steps += int(n)
            cost0, cost1 = float(cost0), float(cost1)
            if np.all(np.isfinite(np.asarray(theta))) and cost1 <= cost0:
                c = model.cone(theta, param_dtype)
                current = _make_cone(c.base, c.axis, c.height, c.radius)
            # Re-weight the edge points (Tukey, scale floored at the quantisation level):
            # segmentation errors and flipped pixels next to the edge lose their pull.
            per_view = edge_residuals(current)
            new_w = [_tukey(r, _EDGE_SIGMA) for r in per_view]
            changed = weights is None or any(
                np.max(np.abs(a - b)) > 1e-3 for a, b in zip(new_w, weights)
            )
            weights = new_w
            vws = views_for(weights)
            if k >= 1 and not changed and not (cost0 - cost1 > progress * cost0):
                break
        return current, weights, steps, result

    def assess(current, weights):
        """Covariance at the solution, each block (all edges; each depth view) scaled by its
        own residual variance: (std, unidentified, finite)."""
        model = _Model(current, _tangent_basis(current.direction), free)
        vws = views_for(weights)
        theta = _initial_at(model, param_dtype)
        J, res = _jacobian(model, vws, theta)
        J, res = np.asarray(J, np.float64), np.asarray(res, np.float64)
        p = model.size
        ne = sum(v.px.size for v in vws.edges)
        blocks = [
            (slice(0, ne), np.concatenate([np.asarray(v.w).reshape(-1) > 0 for v in vws.edges]))
        ]
        i = ne
        for d in vws.depths:
            nd = len(d.x)
            live = np.asarray(d.w) > 0
            blocks.append((slice(i, i + 2 * nd), np.concatenate([live, live])))
            i += 2 * nd
        scale = np.zeros(len(res))
        for sl, live in blocks:
            r = res[sl][live]
            var = max(float(np.sum(r**2)) / max(len(r) - p, 1), 1e-30)
            scale[sl] = np.where(live, 1 / math.sqrt(var), 0)
        Jw = J * scale[:, None]
        fisher = Jw.T @ Jw
        Jc, cone_out = _cone_jacobian(model, theta)
        finite = bool(np.all(np.isfinite(fisher))) and all(
            np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves((Jc, cone_out))
        )
        if finite:
            std_cone, unidentified = _field_covariance(fisher, Jc, cone_out, free)
        else:
            unidentified = tuple(
                f for f, is_free in zip(("base", "axis", "radius", "height"), free) if is_free
            )
            std_cone = jax.tree.map(lambda x: jnp.full_like(jnp.asarray(x), jnp.inf), cone_out)
        return cone_out, std_cone, tuple(sorted(unidentified, key=FIELDS.index)), finite

    # Multi-start: the next start gets its chance while a fit leaves the edges far off (a
    # wrong minimum) or ends where the views do not determine it (e.g. a flat cone's mirror
    # image, apex on the wrong side of the base); the best is kept.
    tried = []
    for start in starts:
        apex_hidden = False
        current, weights, n, result = refine(start)
        res = np.concatenate(edge_residuals(current))
        misfit = 1.4826 * float(np.median(np.abs(res)))
        cone_out, std_cone, unidentified, finite = assess(current, weights)
        if (
            finite
            and not depth_obs
            and free[3]
            and max(float(_apex_outside_rim(current, cam)) for cam in cameras) <= _APEX_SEEN_PX
        ):
            # The apex hides in the rim's image in every view: the masks are ellipses, which
            # fix the rim (base, radius, the axis up to its sign) and say nothing of the apex.
            # The local covariance cannot see this (a region of apexes fits, not a line).
            apex_hidden = True
            hidden = {"height"} | ({"axis"} if free[1] else set())
            unidentified = tuple(sorted(set(unidentified) | hidden, key=FIELDS.index))
            std_cone = _inf_fields(std_cone, unidentified)
        wrong_px = _disagreement(current, cameras, mask_obs) if finite else 0
        area = sum(int(o.mask.sum()) for o in mask_obs)
        if wrong_px > max(_MAX_WRONG_PIXELS, _MAX_WRONG_FRACTION * area):
            misfit = max(misfit, math.inf)
        bad = misfit > _MISFIT_LIMIT_PX or not finite
        cost = float(np.sum(res**2))
        tried.append(
            (
                (bad, bool(unidentified) and not single_scale_free, cost),
                current,
                weights,
                result,
                n,
                misfit,
                cone_out,
                std_cone,
                unidentified,
                finite,
                apex_hidden,
                res,
            )
        )
        if not bad and (not unidentified or single_scale_free):
            break
    best = min(tried, key=lambda x: x[0])
    (
        _,
        current,
        weights,
        result,
        _,
        misfit,
        cone_out,
        std_cone,
        unidentified,
        finite,
        apex_hidden,
        res,
    ) = best
    steps = sum(t[4] for t in tried)
    edge_rms = float(np.sqrt(np.mean(res**2)))

    ok = bool(result == optx.RESULTS.successful)
    if not finite:
        ok = False
        message = "the fit diverged to a degenerate cone; try an `init`"
    elif not ok:
        message = "solver stopped: " + _result_message(result)
    elif misfit == math.inf:
        ok = False
        message = (
            "the fitted silhouette disagrees with the masks away from their edges: a wrong "
            "local minimum, or masks that are not of one cone"
        )
    elif misfit > _MISFIT_LIMIT_PX:
        ok = False
        message = (
            f"the observed edges lie {misfit:.2f} px (robust rms) from the fitted silhouette: "
            "a wrong local minimum, or masks that are not of one cone"
        )
    elif unidentified:
        message = "the views do not determine " + ", ".join(unidentified)
        if apex_hidden:
            message += " (the apex's image lies inside the rim's in every view: the silhouettes are ellipses)"
        if single_scale_free:
            message += " (one mask leaves the scale along the camera ray free: fix 'height' or 'radius', or add a view)"
    else:
        message = "converged"
    dropped = sum(o.dropped for o in mask_obs)
    if dropped and message == "converged":
        message += f" ({dropped} mask pixels outside the largest region were ignored)"
    converged = ok and not unidentified
    return _fit_result(cone_out, std_cone, converged, message, steps, edge_rms, unidentified)
