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
