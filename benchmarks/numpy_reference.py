"""The seed's textbook ray-cone intersection, vectorised in plain numpy: the benchmarks' baseline.

This is what a careful reader of the seed writes first (`shared/seed/NOTES.md`): the
world-frame quadratic a t^2 + b t + c = 0 built from the projectors Q = u u^T and M = I - Q,
the textbook root formula (-b -+ sqrt(b^2 - 4ac)) / 2a, both roots kept (NOTES 1), the height
check 0 <= (P - C_b).u <= h, the linear root -c/b when a = 0 (NOTES 2), and the base cap. It
does *not* recentre the rays nor use the cancellation-free root pair (NOTES 3), which is why it
loses float32's digits for a far camera.

Rays are an array-of-structures `(N, 3)` pair, the way numpy code is usually written; every
operation is a whole-array numpy call, in the dtype of the inputs (float32 stays float32). It
is not used by the library or the tests.
"""

from __future__ import annotations

import numpy as np


def textbook_intersect(base, axis, height, radius, origins, directions, capped=True):
    """Nearest hit parameter t > 0 of rays `origins + t directions` with one cone.

    **Arguments:**

    - `base`, `axis`: shape `(3,)`; `axis` any non-zero length (normalised here).
    - `height`, `radius`: scalars.
    - `origins`, `directions`: shape `(N, 3)` (or broadcastable), in the working dtype.
    - `capped`: whether the base disc counts.

    **Returns:** `t`, shape `(N,)`, in units of `|directions|`; `inf` on a miss.
    """
    dtype = np.result_type(origins, directions)
    base = np.asarray(base, dtype)
    u = np.asarray(axis, dtype)
    u = u / np.sqrt(u @ u)
    h = dtype.type(height)
    r = dtype.type(radius)
    d = np.asarray(directions, dtype)
    w = np.asarray(origins, dtype) - base
    h2, r2 = h * h, r * r

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d_par = d @ u  # (N,): Q d = d_par u
        w_par = w @ u
        Md = d - d_par[:, None] * u
        Mw = w - w_par[:, None] * u
        a = h2 * np.sum(Md * Md, axis=1) - r2 * d_par * d_par
        b = 2 * (h2 * np.sum(Md * Mw, axis=1) + r2 * d_par * (h - w_par))
        c = h2 * np.sum(Mw * Mw, axis=1) - r2 * (w_par - h) * (w_par - h)

        disc = b * b - 4 * a * c
        sq = np.sqrt(disc)  # NaN where disc < 0: every test below is then False
        linear = a == 0
        t1 = np.where(linear, -c / b, (-b - sq) / (2 * a))
        t2 = np.where(linear, np.inf, (-b + sq) / (2 * a))

        best = np.full(d.shape[0], np.inf, dtype)
        for t in (t1, t2):
            along = w_par + t * d_par  # (P - C_b).u
            ok = (t > 0) & (along >= 0) & (along <= h)
            best = np.where(ok & (t < best), t, best)

        if capped:
            t_cap = -w_par / d_par
            P = w + t_cap[:, None] * d  # P - C_b
            ok = (t_cap > 0) & (np.sum(P * P, axis=1) <= r2)
            best = np.where(ok & (t_cap < best), t_cap, best)
    return best


def local_frame_intersect(base, axis, height, radius, origins, directions, capped=True):
    """`textbook_intersect` done the way a careful numpy author would for speed and accuracy.

    The rays are moved into the cone's own frame (apex at the origin, axis along -z, so the
    nappe is x^2 + y^2 = k^2 z^2 with k = r / h and -h <= z <= 0), each coordinate is its own
    contiguous array (structure of arrays, no (N, 3) reductions), and the roots come from the
    cancellation-free pair q = -(b' + sign(b') sqrt(b'^2 - a c)), c / q and q / a. One thread,
    whole-array numpy calls in the inputs' dtype. Same arguments and return as
    `textbook_intersect`.
    """
    dtype = np.result_type(origins, directions)
    u = np.asarray(axis, np.float64)
    u = u / np.linalg.norm(u)
    # An orthonormal frame (e1, e2, -u): local z runs from the apex (z = 0) down to the base.
    e1 = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    frame = np.stack([e1, e2, -u]).astype(dtype)
    apex = (np.asarray(base, np.float64) + height * u).astype(dtype)
    o = np.asarray(origins, dtype).reshape(-1, 3) - apex
    d = np.asarray(directions, dtype).reshape(-1, 3)
    ox, oy, oz = (o @ frame.T).T.copy()
    dx, dy, dz = (d @ frame.T).T.copy()
    h, k2 = dtype.type(height), dtype.type((radius / height) ** 2)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a = dx * dx + dy * dy - k2 * dz * dz
        b = ox * dx + oy * dy - k2 * oz * dz
        c = ox * ox + oy * oy - k2 * oz * oz
        sq = np.sqrt(b * b - a * c)
        q = -(b + np.copysign(sq, b))
        best = np.full(dx.shape, np.inf, dtype)
        for t in (c / q, q / a):
            z = oz + t * dz
            ok = (t > 0) & (z >= 0) & (z <= h)
            best = np.where(ok & (t < best), t, best)
        if capped:
            t_cap = (h - oz) / dz
            x, y = ox + t_cap * dx, oy + t_cap * dy
            ok = (t_cap > 0) & (x * x + y * y <= k2 * h * h)
            best = np.where(ok & (t_cap < best), t_cap, best)
    return best
