"""Where `fit_masks` starts from: cones from the views' visual hull, from features the masks
share, and from a depth view (`mask_starts`)."""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera
from ._mask_observation import MaskObservation, touches_borders
from ._model import make_cone
from ._programs import ideal_pixels_at, initial_at, mask_cost
from ._ranking import rank_starts, to_world
from ._result import AdvisedError
from ._starts import initial_candidates

# Visual-hull grid for the initialisation, points a side.
_HULL_GRID = 40

# Axis directions tried from the visual hull, spread over the sphere.
_N_AXES = 96


def _rays_world(camera: Camera, px, py):
    """World directions of the rays through ideal pixels."""
    fx, fy, cx, cy = (float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy"))
    d = np.stack([(px - cx) / fx, (py - cy) / fy, np.ones_like(px)], -1)
    R = np.asarray(camera.R, np.float64)
    d = d @ R  # R^T d
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _centre(camera: Camera):
    """The camera's centre in the world frame."""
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
        outside = touches_borders(m) > 0
        ok = np.where(
            inside_img, m[np.clip(iv, 0, cam.height - 1), np.clip(iu, 0, cam.width - 1)], outside
        )
        keep &= ok & (z > 0)
    return X[keep], (hi - lo) / (n - 1)


def visual_hull(cameras, obs):
    """Points of the visual hull of the (cleaned) masks: a grid box around the point nearest
    the views' centroid rays, carved twice (the second time inside the first's bounds)."""
    cents = []
    for cam, o in zip(cameras, obs):
        vi, ui = np.nonzero(o.mask)
        pu, pv = ideal_pixels_at(cam, jnp.asarray([ui.mean()]), jnp.asarray([vi.mean()]))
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
    """`n` unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + math.sqrt(5)) * k
    rho = np.sqrt(1 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)


def hull_candidates(P):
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


def _view_features(obs: MaskObservation):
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


def feature_candidate(cameras, obs):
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


# Starts tried, best first, until one explains the edges: the visual hull's candidates are
# rougher than a depth image's, and more of them end in the same wrong minimum.
MAX_MASK_STARTS = 8


def mask_starts(problem, init) -> list:
    """`init`, or the candidates from the views ranked by the fit's cost at their start, less
    near repeats (`rank_starts`): from a depth view as `fit_depth` derives them, from the
    masks' shared features and from their visual hull (two or more views)."""
    o = problem.options
    if init is not None:
        return [jax.tree.map(lambda x: jnp.asarray(x, o.param_dtype), init)]
    n_views = len(problem.masks)
    if n_views == 1 and not problem.depths:
        raise AdvisedError(
            "`masks`: one view does not determine the cone's scale along the camera ray; "
            "{advice}, a depth image, or a second view.",
            "init_fix_scale",
        )
    cands = []
    if problem.depths:
        cam, do = problem.depths[0]
        for base_c, u_c, h, r in initial_candidates(do, np.random.default_rng(0), o.capped):
            cands.append((*to_world(cam, base_c, u_c), h, r))
    if n_views >= 2:
        feature = feature_candidate(problem.cameras, problem.masks)
        if feature is not None:
            cands.append(feature)
        P = visual_hull(problem.cameras, problem.masks)
        if P is not None:
            cands += hull_candidates(P)
    cones, costs = [], []
    for base_w, u_w, h, r in cands:
        if not all(np.all(np.isfinite(x)) for x in (base_w, u_w, h, r)) or not (h > 0 and r > 0):
            continue
        fields = (base_w, u_w / np.linalg.norm(u_w), h, r)
        cone = make_cone(*(jnp.asarray(x, o.param_dtype) for x in fields))
        model = problem.model(cone)
        costs.append(float(mask_cost(model, problem.views, initial_at(model, o.param_dtype))))
        cones.append(cone)
    fields = lambda c: (c.base, c.direction, c.height, c.radius)
    starts = rank_starts(cones, costs, MAX_MASK_STARTS, fields)
    if not starts:
        raise AdvisedError(
            "`masks`: no starting cone could be derived from the views; {advice}.", "init"
        )
    return starts
