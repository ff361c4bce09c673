"""Starting cones from a depth image (`initial_candidates`): tangent planes through the apex,
axes from the normals and the points' principal directions, each completed from the normals
and from the silhouette's width, and the largest round plane taken as the cap, in stages
(`staged_candidates`); `_ranking` ranks them."""

from __future__ import annotations

import math

import cv2
import numpy as np

from ._observation import Observation, valid_box
from ._result import AdvisedError
from ._robust import irls_weights, irls_weights_rows

# What `initial_candidates` can return: the two tangent-plane cones, 5 axes with both signs and two
# methods each, and the cap's cone with its width-read twin (`fit_depth_batch` pads to it).
MAX_CANDIDATES = 2 + 5 * 2 * 2 + 2


# `surface_samples`' smoothing (a Gaussian's sigma), pixels, for an object some 100 pixels
# wide; a smaller one takes less (and a shorter baseline).
_INIT_SMOOTH_PX = 2.0


# The starts need only land in the right basin: the robust fits read a uniform subsample of
# this many points, and of this many normals.
_INIT_SAMPLES = 3000


# The fits repeated for every candidate axis (`_cones_given_axes`, `cones_from_widths`: each
# (axes, points) in size) read a uniform subsample of this many of those points, and of the
# normals. The cap's plane and disc moments and the apex's fits, once each, keep all
# _INIT_SAMPLES: a cap's centre from a third of a thousand points is off by some 4% of its radius
# (tests/test_init.py::test_cone_from_cap_on_a_visible_cap).
_AXIS_SAMPLES = 1000


# The baseline of `surface_samples`' finite differences, pixels, at _INIT_SMOOTH_PX.
_INIT_BASELINE_PX = 4


# Reach of `surface_samples` past a valid pixel: GaussianBlur's kernel radius 4 sigma = 8 px at
# _INIT_SMOOTH_PX, the erosion's 8 px, the medianBlur's 2 px; with room to spare.
_INIT_CROP_MARGIN = 24


# Surface normals needed to derive starting cones (the candidates fit planes and lines to them).
_MIN_NORMALS = 10


def surface_samples(obs: Observation, rng):
    """Points and outward unit normals (camera frame) from a smoothed point map, plus every
    valid point and the scene's extent."""
    # A median against outliers, then a mask-normalised Gaussian against noise (noisy normals
    # bias every fit below). Smoothing and baseline scale with the object's size in pixels: a
    # 100-pixel-wide cone takes the full 2 px / 4 px, a small one keeps its few pixels.
    # Everything below looks at most _INIT_CROP_MARGIN pixels past a valid pixel (the blurs'
    # kernels, the erosion, the finite differences), so it runs on the valid pixels' bounding
    # box grown by that margin: the same numbers as on the whole image, at a fraction of it.
    crop = valid_box(obs.valid, _INIT_CROP_MARGIN)
    valid, depth, ray_x, ray_y = obs.valid[crop], obs.depth[crop], obs.ray_x[crop], obs.ray_y[crop]
    z = depth.astype(np.float32)
    zm = cv2.medianBlur(z, 5).astype(np.float64)
    valid_f = valid.astype(np.float64)
    smooth = float(np.clip(0.02 * math.sqrt(valid.sum()), 0.7, _INIT_SMOOTH_PX))
    blur = lambda a: cv2.GaussianBlur(a, (0, 0), smooth)
    zm = blur(zm * valid_f) / np.maximum(blur(valid_f), 1e-12)
    k = max(1, round(_INIT_BASELINE_PX * smooth / _INIT_SMOOTH_PX))
    erode = 2 * (k + int(2 * smooth)) + 1
    inner = cv2.erode(valid.astype(np.uint8), np.ones((erode, erode), np.uint8)).astype(bool)
    P = np.stack([zm * ray_x, zm * ray_y, zm], axis=-1)
    Pu = np.zeros_like(P)
    Pv = np.zeros_like(P)
    Pu[:, k:-k] = P[:, 2 * k :] - P[:, : -2 * k]
    Pv[k:-k, :] = P[2 * k :, :] - P[: -2 * k, :]
    inner[:k] = inner[-k:] = False
    inner[:, :k] = inner[:, -k:] = False
    points_all = np.stack([depth * ray_x, depth * ray_y, depth], -1)[valid]
    # The starts need only be rough (they are ranked, then refined on every pixel): a
    # uniform subsample bounds the cost of the robust line and plane fits below.
    if len(points_all) > _INIT_SAMPLES:
        points_all = points_all[rng.choice(len(points_all), _INIT_SAMPLES, replace=False)]
    vi, ui = np.nonzero(inner)
    if len(vi) < 30:
        vi, ui = np.nonzero(valid)
    if len(vi) > _INIT_SAMPLES:
        pick = rng.choice(len(vi), _INIT_SAMPLES, replace=False)
        vi, ui = vi[pick], ui[pick]
    p = P[vi, ui]
    n = np.cross(Pu[vi, ui], Pv[vi, ui])
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    ok = nn[:, 0] > 0
    p, n = p[ok], n[ok] / nn[ok]
    n = np.where(np.sum(n * p, 1, keepdims=True) > 0, -n, n)  # face the camera
    size = float(np.linalg.norm(points_all.max(0) - points_all.min(0))) or 1.0
    return p, n, points_all, size


def _apex_from_tangent_planes(p, n, size, start=None):
    """Every lateral point's tangent plane passes through the apex: n . V = n . p. Iteratively
    reweighted least squares, from equal weights or from those of the point `start`."""
    b = np.sum(n * p, 1)
    w = np.ones(len(p)) if start is None else irls_weights(n @ start - b, 1e-4 * size)
    for _ in range(8):
        A = n * w[:, None]
        V, *_ = np.linalg.lstsq(A.T @ n + 1e-9 * np.eye(3) * w.sum(), A.T @ b, rcond=None)
        w = irls_weights(n @ V - b, 1e-4 * size)
    return V


# `apex_by_ransac`'s three-plane trials.
_APEX_TRIALS = 256


def apex_by_ransac(p, n, size, rng):
    """The point most tangent planes pass through (three-plane trials, each scored by the
    planes within 2e-3 of the scene's size of it), refined like `_apex_from_tangent_planes`
    from there. Its least-squares start is pulled off by the normals that smoothing spoils
    across a depth edge: looking into an open cone's open end, where the inner wall meets the
    outer one, many of them pass far from the apex, and the least-squares apex lands far off
    (tests/test_init.py::test_apex_by_ransac_looking_into_an_open_end)."""
    if len(p) < 3:
        return None
    b = np.sum(n * p, 1)
    k = rng.integers(0, len(p), (_APEX_TRIALS, 3))
    A, rhs = n[k], b[k]
    det = np.linalg.det(A)
    ok = np.abs(det) > 1e-6
    if not ok.any():
        return None
    V = np.linalg.solve(A[ok], rhs[ok][..., None])[..., 0]
    score = (np.abs(V @ n.T - b) < 2e-3 * size).sum(1)
    return _apex_from_tangent_planes(p, n, size, start=V[int(np.argmax(score))])


def cone_from_apex(V, points_all, size):
    """The cone with apex V: its axis from the generatrices, its opening their median angle,
    its height the points' axial reach."""
    u = _axis_from_generatrices(points_all, V)
    g = points_all - V
    cos_a = float(
        np.clip(np.median(-(g @ u) / np.maximum(np.linalg.norm(g, axis=1), 1e-12)), 1e-3, 1 - 1e-6)
    )
    h = max(float(np.percentile(-(g @ u), 99.5)), 1e-3 * size)
    return V - h * u, u, h, h * math.tan(math.acos(cos_a))


def _axis_from_generatrices(points, V):
    """From the apex, the unit vectors g to the points make a constant angle with the axis:
    g . u = -cos(alpha), a plane fit on the unit sphere (the mean direction for a narrow
    cone, whose directions crowd together)."""
    g = points - V
    g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    wg = np.ones(len(g))
    u = -g.mean(0)
    for _ in range(8):
        mean = (wg[:, None] * g).sum(0) / wg.sum()
        cov = ((g - mean) * wg[:, None]).T @ (g - mean) / wg.sum()
        evals, evecs = np.linalg.eigh(cov)
        cand = evecs[:, 0] if evals[1] >= 4 * evals[0] else -mean
        u = cand if cand @ mean < 0 else -cand
        u = u / np.linalg.norm(u)
        cos_a = float(np.clip(-(g @ u) @ wg / wg.sum(), 1e-3, 1 - 1e-6))
        wg = irls_weights(g @ u + cos_a, 1e-4)
        if wg.sum() < 10:
            wg = np.ones(len(g))
    return u


def weighted_lstsq(A, b, w):
    """argmin_x sum (w (A x - b))^2 for tall systems of two columns, A (..., M, 2) with b and
    w (..., M): any leading axes are a batch of systems. From the 2x2 normal equations
    (LAPACK's SVD-based lstsq costs far more and adds nothing at this conditioning: the columns
    are a constant and an axial coordinate, or two unit-vector components); a singular system
    gives NaN, which the callers' finiteness checks drop
    (tests/test_init.py::test_weighted_lstsq_against_lapack)."""
    return _lstsq_columns(*_columns(A), b, w)


def _columns(A):
    """A's two columns as contiguous arrays (the dot products below run along them)."""
    return np.ascontiguousarray(A[..., 0]), np.ascontiguousarray(A[..., 1])


def _lstsq_columns(a0, a1, b, w):
    w2 = w * w
    wa0, wa1 = w2 * a0, w2 * a1
    m00, m01, m11 = np.vecdot(wa0, a0), np.vecdot(wa0, a1), np.vecdot(wa1, a1)
    v0, v1 = np.vecdot(wa0, b), np.vecdot(wa1, b)
    det = m00 * m11 - m01 * m01
    ok = (det > 1e-12 * np.abs(m00 * m11)) & (det > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.stack([m11 * v0 - m01 * v1, m00 * v1 - m01 * v0], -1) / det[..., None]
    return np.where(ok[..., None], x, np.nan)


def _robust_lstsq(A, b, mask, size, iterations=6):
    """`weighted_lstsq` of the rows where `mask`, for a (K, M, 2) batch of systems, reweighted
    `iterations` times by `irls_weights_rows` of its residuals A x - b (`irls_weights` system
    by system, the scale floored at 1e-4 of the scene's size); a system's answer is NaN from
    the pass at which it turns singular."""
    a0, a1 = _columns(A)
    w = mask.astype(np.float64)
    x = np.full(b.shape[:-1] + (2,), np.nan)
    live = np.ones(b.shape[:-1], bool)
    for _ in range(iterations):
        step_x = _lstsq_columns(a0, a1, b, w)
        x = np.where(live[..., None], step_x, x)
        live &= np.isfinite(step_x).all(-1)
        if not live.any():
            break
        w = irls_weights_rows(a0 * x[..., :1] + a1 * x[..., 1:] - b, mask, 1e-4 * size)
    return x


def _cones_given_axes(p, n, points_all, U, size):
    """For each axis direction U[k], the cone about it that best explains the points and
    normals, or None (a list, one per row of U).

    Seen along u, every normal line p + s n meets the axis (normals lie in meridian planes):
    a 2-D least-squares point. Then the radius about that axis falls linearly with the axial
    coordinate, rho = tan(alpha) (zeta_apex - zeta): a robust line fit gives alpha and the
    apex. The height is the points' axial extent below the apex. Every axis's fits run as one
    batch of systems.
    """
    # An orthonormal pair across each u (`tangent_basis` in numpy: no dispatches).
    ref = np.where((np.abs(U[:, 0]) < 0.9)[:, None], (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    e1 = np.cross(U, ref)
    e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    E = np.stack([e1, np.cross(U, e1)], axis=2)  # (K, 3, 2)
    P2, N2 = _project(p, E), _project(n, E)
    nlen = np.linalg.norm(N2, axis=2)
    keep = nlen > 0.1  # cap normals are along u: no meridian information
    with np.errstate(divide="ignore", invalid="ignore"):
        perp = np.stack([-N2[..., 1], N2[..., 0]], 2) / nlen[..., None]
    perp = np.where(keep[..., None], perp, 0.0)
    c = _robust_lstsq(perp, np.sum(perp * P2, 2), keep, size)
    rho = np.linalg.norm(_project(points_all, E) - c[:, None, :], axis=2)
    zeta = U @ points_all.T
    line = np.stack([np.ones_like(zeta), -zeta], 2)
    a0, slope = _robust_lstsq(line, rho, np.ones(zeta.shape, bool), size).T
    ok = (keep.sum(1) >= 10) & (slope > 1e-3) & np.isfinite(slope)
    with np.errstate(divide="ignore", invalid="ignore"):
        zeta_apex = a0 / slope
    apex = np.einsum("kdj,kj->kd", E, c) + zeta_apex[:, None] * U
    return _cones_below(apex, U, zeta_apex, zeta, slope, size, ok)


def _project(x, E):
    """The points x (N, 3) in each of the K planes E (K, 3, 2): (K, N, 2), one matrix product."""
    K = len(E)
    return (x @ E.transpose(1, 0, 2).reshape(3, 2 * K)).reshape(-1, K, 2).transpose(1, 0, 2)


def _cones_below(apex, U, zeta_apex, zeta, slope, size, ok):
    """Row k's cone from apex[k] down the axis U[k] to its points' lowest axial coordinate
    (their 0.5th percentile of zeta[k]), opening rho = slope[k] (zeta_apex[k] - zeta); None
    where not `ok` or that height is negligible against the scene's size."""
    h = zeta_apex - np.percentile(zeta, 0.5, axis=-1)
    ok = ok & (h > 1e-3 * size)
    return [
        (apex[k] - h[k] * U[k], U[k], float(h[k]), float(h[k]) * slope[k]) if ok[k] else None
        for k in range(len(U))
    ]


# `cone_from_widths`: about this many points a slice along the axis, the passes that correct
# the axis, and the least sine of the angle between the axis and the view.
_WIDTH_BIN_POINTS = 40
_WIDTH_ITERATIONS = 3
_WIDTH_MIN_SINE = 0.3


def cone_from_widths(points, u, size):
    """`cones_from_widths` for one axis near u: its cone, or None."""
    return cones_from_widths(points, np.asarray(u, np.float64)[None], size)[0]


def cones_from_widths(points, U, size):
    """For each axis near U[k], the cone about it read from the object's width, or None (a
    list, one per row of U; every axis's passes run as one batch).

    Across the axis and the line of sight (e_w = u x view), the visible points of a
    cross-section span its whole diameter, whichever side of the cone is seen: in slices
    along the axis, half the span is rho(zeta) = tan(alpha) (zeta_apex - zeta), a line fit
    that gives the apex and the opening. The span's midpoint, and the depth of the points
    near it put back on the section's circle, trace the axis: a line through them corrects
    u and places the apex off the axis line. Unlike `_cones_given_axes` this needs no surface
    normals, whose tilt against a needle's axis (its half-angle) drowns in their noise, and it
    is not misled by a visible cap (the disc spans the base's diameter too). Views within
    asin(_WIDTH_MIN_SINE) of the axis (widths undefined) give None.
    """
    U = np.array(U, np.float64)
    view = points.mean(0)
    view = view / np.linalg.norm(view)
    # Slices of equal counts along the axis (a remainder of < nb points left out), each
    # sorted across it: its span from the 1st to the 99th percentile (by rank).
    nb = int(np.clip(len(points) // _WIDTH_BIN_POINTS, 6, 60))
    m = len(points) // nb
    lo_rank, hi_rank = int(0.01 * (m - 1)), int(math.ceil(0.99 * (m - 1)))
    rows = np.arange(len(U))  # the axes still being corrected
    ends = {}  # row -> its last pass's (u, e_w, e_d, zeta, a0, slope, c0, c1)
    for it in range(_WIDTH_ITERATIONS):
        u = U[rows]
        e_w = np.cross(u, view)
        norm_w = np.linalg.norm(e_w, axis=1)
        seen = norm_w > _WIDTH_MIN_SINE
        for k in rows[~seen]:
            ends.pop(k, None)
        rows, u, e_w = rows[seen], u[seen], e_w[seen] / norm_w[seen, None]
        if not len(rows):
            break
        e_d = np.cross(e_w, u)
        e_d = np.where((e_d @ view > 0)[:, None], e_d, -e_d)  # away from the camera
        zeta, w, d = u @ points.T, e_w @ points.T, e_d @ points.T
        order = np.argsort(zeta, axis=1)[:, : nb * m].reshape(len(rows), nb, m)
        order = np.take_along_axis(order, np.argsort(_gather(w, order), axis=2), axis=2)
        ws = _gather(w, order)
        lo, hi = ws[..., lo_rank], ws[..., hi_rank]
        rho_b, mid_b = 0.5 * (hi - lo), 0.5 * (hi + lo)
        s = (ws - mid_b[..., None]) / np.maximum(rho_b, 1e-300)[..., None]
        # The axis's depth behind each point seen near the middle (|s| < 0.8), put back on
        # the section's circle; NaN slices (no such point) are left out of the line fit below.
        near = np.abs(s) < 0.8
        behind = np.where(
            near, _gather(d, order) + rho_b[..., None] * np.sqrt(np.maximum(1 - s**2, 0)), np.inf
        )
        behind.sort(axis=2)
        count = near.sum(2)
        mid_rank = _pick(behind, np.maximum(count - 1, 0) // 2) + _pick(behind, count // 2)
        d_b = np.where(count > 0, 0.5 * mid_rank, np.nan)  # the median of each slice's finite ones
        zb = np.median(_gather(zeta, order), axis=2)
        line = np.stack([np.ones_like(zb), -zb], 2)
        a0, slope = _robust_lstsq(line, rho_b, np.ones(zb.shape, bool), size).T
        ok = np.isfinite(d_b)
        going = []
        for j, k in enumerate(rows):
            if not (slope[j] > 1e-3) or ok[j].sum() < 3:
                ends.pop(k, None)
                continue
            # The axis line: (mid, axis_d) = c0 + c1 zeta in the (e_w, e_d) plane.
            c0, c1 = np.linalg.lstsq(
                np.stack([np.ones(ok[j].sum()), zb[j, ok[j]]], 1),
                np.stack([mid_b[j], d_b[j]], 1)[ok[j]],
                rcond=None,
            )[0]
            ends[k] = (u[j], e_w[j], e_d[j], zeta[j], a0[j], slope[j], c0, c1)
            if it == _WIDTH_ITERATIONS - 1:
                continue
            u_new = u[j] + c1[0] * e_w[j] + c1[1] * e_d[j]
            u_new = u_new / np.linalg.norm(u_new)
            if u_new @ u[j] >= math.cos(math.radians(20)):  # a larger correction is not one
                U[k] = u_new
                going.append(k)
            # else: keep the last axis
        rows = np.array(going, int)
    out = [None] * len(U)
    if ends:
        u, e_w, e_d, zeta, a0, slope, c0, c1 = (np.array(v) for v in zip(*ends.values()))
        zeta_apex = a0 / slope
        at = lambda i: (c0[:, i] + c1[:, i] * zeta_apex)[:, None]
        apex = at(0) * e_w + at(1) * e_d + zeta_apex[:, None] * u
        cones = _cones_below(apex, u, zeta_apex, zeta, slope, size, np.ones(len(ends), bool))
        for k, cone in zip(ends, cones):
            out[k] = cone
    return out


def _gather(values, order):
    """values (R, M) at the indices order (R, nb, m): row r's values[r, order[r]]."""
    R = len(values)
    return np.take_along_axis(values, order.reshape(R, -1), 1).reshape(order.shape)


def _pick(a, index):
    """a (R, nb, m) at a per-slice index (R, nb)."""
    return np.take_along_axis(a, index[..., None], 2)[..., 0]


# `cone_from_cap`: the RANSAC trials and the subsample that scores them, the least share of
# the points a cap holds, the best-scored planes tried, and the least ratio of the two
# in-plane moments (a round patch, not a strip along a generatrix).
_CAP_TRIALS = 300
_CAP_TRIAL_POINTS = 1500
_CAP_MIN_FRACTION = 0.1
_CAP_PLANES = 8
_CAP_ROUNDNESS = 0.5


def cone_from_cap(points, noise, size, rng):
    """The cone whose visible base disc is the image's largest round plane, or None.

    RANSAC for planes: three-point trials scored on a subsample; the best few, each refined
    by a fit to its inliers, are taken in turn until one holds _CAP_MIN_FRACTION of the
    points in a round patch (the two in-plane moments within _CAP_ROUNDNESS of each other:
    a disc, not the strip along a generatrix where a tangent plane of the lateral surface
    meets it). A cap seen faces the camera, so the axis points away from it; the disc's
    centre and radius come from the inliers' area-weighted moments (`disc_moments`), and the
    height from the other points, whose distance from the axis falls linearly from r at the
    base plane to 0 at the apex.
    """
    if len(points) < 30:
        return None
    thr = max(3 * noise, 1e-4 * size)
    sub = points[rng.choice(len(points), min(len(points), _CAP_TRIAL_POINTS), replace=False)]
    a, b, c = (sub[rng.integers(0, len(sub), _CAP_TRIALS)] for _ in range(3))
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    a, nrm = a[ln > 0], nrm[ln > 0] / ln[ln > 0, None]
    counts = (np.abs(sub @ nrm.T - np.sum(a * nrm, 1)) < thr).sum(0)
    for k in np.argsort(-counts)[:_CAP_PLANES]:
        centre, normal = a[k], nrm[k]
        for _ in range(3):
            inl = np.abs((points - centre) @ normal) < thr
            if inl.sum() < max(_CAP_MIN_FRACTION * len(points), 20):
                break
            centre, normal, moments = plane_fit(points[inl])
        else:
            if moments[1] >= _CAP_ROUNDNESS * moments[2]:
                return _cone_on_cap(points, inl, normal, thr, size)
    return None


def plane_fit(points):
    """Centroid, unit normal and the three second moments (ascending) of `points`."""
    centre = points.mean(0)
    q = points - centre
    moments, vecs = np.linalg.eigh(q.T @ q)
    return centre, vecs[:, 0], moments


def disc_moments(disc, u):
    """Centre and radius of a uniform disc with unit normal `u` from its points (camera
    frame), by area-weighted moments: E[rho^2] = r^2 / 2. A pixel's solid angle is cos^3 of
    its ray's angle off the optical axis (over f^2); on a plane at distance d along its normal
    n it covers |p|^2 / |n . p / |p|| of that, and with cos = z / |p| and n . p = d the area
    is proportional to z^3."""
    wts = disc[:, 2] ** 3
    base = (wts[:, None] * disc).sum(0) / wts.sum()
    q = disc - base
    rho = np.linalg.norm(q - np.outer(q @ u, u), axis=1)
    return base, float(np.sqrt(2 * np.sum(wts * rho**2) / wts.sum()))


def _cone_on_cap(points, inl, normal, thr, size):
    """`cone_from_cap`'s cone, given the cap's inliers and the plane's normal."""
    # The lateral surface next to the rim lies within 3 noise levels of the plane too, all on
    # one side, and moves the centroid; the moments take the points within half that band,
    # which loses cap points on every side alike
    # (tests/test_init.py::test_cone_from_cap_on_a_visible_cap).
    centre = points[inl].mean(0)
    inl = np.abs((points - centre) @ normal) < 0.5 * thr
    if inl.sum() < 20:
        return None
    centre, normal, _ = plane_fit(points[inl])
    u = normal if normal @ centre > 0 else -normal
    base, r = disc_moments(points[inl], u)
    q = points - base
    z = q @ u
    rho = np.linalg.norm(q - np.outer(z, u), axis=1)
    keep = z > thr  # off the cap
    if keep.sum() < 10 or not r > 0:
        return None
    z, rho = z[keep], rho[keep]
    w = np.ones(len(z))
    for _ in range(6):  # rho = r - (r / h) z through (0, r)
        slope = np.sum(w * z * (r - rho)) / np.sum(w * z * z)
        w = irls_weights(r - slope * z - rho, 1e-4 * size)
    if not (slope > 0 and np.isfinite(slope)):
        return None
    h = r / float(slope)
    return (base, u, h, r) if h > 1e-3 * size else None


def initial_candidates(obs: Observation, rng, capped: bool = True):
    """Starting cones (camera frame) from the depth image alone, to be ranked by cost.

    Axis candidates, each with both signs: the plane fit of the directions from the
    tangent-plane apex; the normal of the plane the normals lie on (n . u = sin(alpha));
    the points' principal directions. For each, `_cones_given_axes` (from the normals) and
    `cones_from_widths` (from the silhouette's width) fill in the rest; the tangent-plane
    apex with its axis is a candidate of its own, and so is the cone on the image's largest
    plane taken as a visible cap (`cone_from_cap`). `staged_candidates`' whole list.
    """
    return staged_candidates(obs, rng, capped)[1]()


def staged_candidates(obs: Observation, rng, capped: bool = True):
    """`initial_candidates` in stages: (stages, every). `stages` are functions, to be called in
    order, each returning its stage's cones: the tangent-plane cones (the samples and two
    small fits, some third of the work), then the cap's (its plane search); `every()` returns
    the whole list, calling the stages not called yet and holding their cones (the same
    objects), in `initial_candidates`' order. Where a stage's cone already explains the image,
    a fitter may try it before deriving the rest (`_depth_starts`): the per-axis fits, some
    half of the work, follow only in `every`. Each stage continues from the one before's
    samples and random state, so the list is the same however far the stages were taken."""
    p, n, points_all, size = surface_samples(obs, rng)
    if len(p) < _MIN_NORMALS:
        # A needle or a speck a pixel or two wide: no surface normals to start from (every
        # candidate below needs them), rather than a LinAlgError from an empty covariance.
        raise AdvisedError(
            f"`depth`: only {len(p)} of its {int(obs.valid.sum())} valid pixels have a "
            "measurable surface normal (the object is too thin or too small in the image) "
            "to derive a starting cone from; {advice}.",
            "init",
        )
    tangent = [cone_from_apex(_apex_from_tangent_planes(p, n, size), points_all, size)]
    u_g = tangent[0][1]
    # An open cone seen into its open end spoils the least-squares apex (`apex_by_ransac`).
    # Only there: on capped cones the extra start can change which of two equally good ends a
    # solve reaches, and at one of them a single rim pixel's depth, on the cap, dominates the
    # covariance (tests/test_fit_noise.py::test_regression_no_draw_reports_an_outlier_std).
    V = None if capped else apex_by_ransac(p, n, size, rng)
    if V is not None:
        tangent.append(cone_from_apex(V, points_all, size))
    found = []  # the cap's cone (or None), once its stage has run

    def cap_stage():
        if not found:
            found.append(cone_from_cap(points_all, obs.noise, size, rng))
        return _finite(found)

    def every():
        cap_stage()
        cap = found[0]
        axes = [u_g]
        cov_n = np.cov(n.T)
        axes.append(np.linalg.eigh(cov_n)[1][:, 0])
        axes.append(n.mean(0) / max(np.linalg.norm(n.mean(0)), 1e-12))
        evecs = np.linalg.eigh(np.cov(points_all.T))[1]
        axes += [evecs[:, 2], evecs[:, 0]]
        with np.errstate(divide="ignore", invalid="ignore"):
            U = np.array([u / np.linalg.norm(u) for a in axes for u in (a, -a)])
        # Each axis read from the normals, and from the silhouette's width instead: the start
        # that finds needles seen from the side and cones seen past their cap (and the cap's
        # axis too).
        p_axis, n_axis = _subsample(rng, _AXIS_SAMPLES, p, n)
        (points,) = _subsample(rng, _AXIS_SAMPLES, points_all)
        given = _cones_given_axes(p_axis, n_axis, points, U, size)
        widths = cones_from_widths(points, U if cap is None else np.vstack([U, cap[1]]), size)
        candidates = tangent + [c for pair in zip(given, widths) for c in pair]
        if cap is not None:
            candidates += [cap, widths[-1]]
        return _finite(candidates)

    tangent_stage = _finite(tangent)
    return (lambda: tangent_stage, cap_stage), every


def _finite(candidates):
    """The candidates that are not None and whose fields are all finite."""
    return [c for c in candidates if c is not None and all(np.all(np.isfinite(x)) for x in c)]


def _subsample(rng, k, *arrays):
    """The same uniform choice of k rows of each of `arrays` (all of them where there are no
    more than k), in their order."""
    if len(arrays[0]) <= k:
        return arrays
    pick = np.sort(rng.choice(len(arrays[0]), k, replace=False))
    return tuple(a[pick] for a in arrays)
