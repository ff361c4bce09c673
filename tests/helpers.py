"""Independent references and tolerances shared by the tests.

The reference intersection below follows the seed's world-frame algebra (projectors Q and M,
coefficients a, b, c, the seed's M_PV normal) in 50-digit mpmath arithmetic, so it shares no
algebra with `conefit._intersect` (apex frame, recentred rays, stable root pair, radial normal)
and has no rounding worth speaking of.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np

mp.mp.dps = 50

# Per-dtype machine epsilon; tolerances in the tests are multiples of it with the reason stated.
EPS = {
    np.dtype("float32"): float(np.finfo(np.float32).eps),
    np.dtype("float64"): float(np.finfo(np.float64).eps),
}
DTYPES = (jnp.float32, jnp.float64)


def _vec(x):
    return mp.matrix([mp.mpf(float(v)) for v in x])


def _dot(a, b):
    return sum(a[i] * b[i] for i in range(3))


def reference_intersect(base, axis, height, radius, origin, direction, capped=True):
    """Nearest hit with t > 0 in 50 digits: returns (t, normal (3,), part) as floats.

    Inputs are float64-representable numbers; they are taken as exact.
    """
    base, axis, origin, d = _vec(base), _vec(axis), _vec(origin), _vec(direction)
    h, r = mp.mpf(float(height)), mp.mpf(float(radius))
    dc = axis / mp.sqrt(_dot(axis, axis))
    Q = dc * dc.T
    M = mp.eye(3) - Q
    w = origin - base
    Md, Mw, Qd, Qw = M * d, M * w, Q * d, Q * w
    a = h**2 * _dot(Md, Md) - r**2 * _dot(Qd, Qd)
    b = 2 * (h**2 * _dot(Md, Mw) + r**2 * _dot(Qd, h * dc - Qw))
    c = h**2 * _dot(Mw, Mw) - r**2 * _dot(Qw - h * dc, Qw - h * dc)
    roots = []
    if a == 0:
        if b != 0:
            roots = [-c / b]
    else:
        disc = b * b - 4 * a * c
        if disc >= 0:
            s = mp.sqrt(disc)
            roots = [(-b - s) / (2 * a), (-b + s) / (2 * a)]
    candidates = []
    for t in roots:
        if t > 0:
            P = origin + t * d
            z = _dot(P - base, dc)
            if 0 <= z <= h:
                candidates.append((t, 1))
    if capped:
        den = _dot(d, dc)
        if den != 0:
            t = -_dot(w, dc) / den
            P = origin + t * d
            if t > 0 and _dot(P - base, P - base) <= r * r:
                candidates.append((t, 2))
    if not candidates:
        return np.inf, np.zeros(3), 0
    t, part = min(candidates, key=lambda x: x[0])
    P = origin + t * d
    if part == 2:
        n = -dc
    else:
        V = base + h * dc
        e = V - P
        e = e / mp.sqrt(_dot(e, e))
        n = dc - e * _dot(e, dc)  # M_PV d_c
        n = n / mp.sqrt(_dot(n, n))
    return float(t), np.array([float(n[i]) for i in range(3)]), part


def reference_batch(cones, origins, directions, capped=True):
    """`reference_intersect` over rows of numpy arrays (cones as dict of arrays)."""
    out_t, out_n, out_p = [], [], []
    for i in range(len(origins)):
        t, n, p = reference_intersect(
            cones["base"][i],
            cones["axis"][i],
            cones["height"][i],
            cones["radius"][i],
            origins[i],
            directions[i],
            capped,
        )
        out_t.append(t)
        out_n.append(n)
        out_p.append(p)
    return np.array(out_t), np.array(out_n), np.array(out_p)


def central_jvp(f, x, v, step):
    """float64 central difference (f(x + step v) - f(x - step v)) / (2 step)."""
    return (f(x + step * v) - f(x - step * v)) / (2 * step)


def tree_allclose(a, b, rtol=0.0, atol=0.0):
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(leaves_a) == len(leaves_b) and all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
        for x, y in zip(leaves_a, leaves_b)
    )


def random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_cones(rng, n, *, ratio=None):
    """`n` cones of size ~1 at random poses; `ratio` fixes r/h, else it is log-uniform in
    [0.1, 10]."""
    base = rng.uniform(-1, 1, size=(n, 3))
    axis = random_unit(rng, n) * rng.uniform(0.5, 2.0, size=(n, 1))  # unnormalised on purpose
    if ratio is None:
        ratio = np.exp(rng.uniform(np.log(0.1), np.log(10.0), size=n))
    else:
        ratio = np.full(n, ratio)
    # Size h + r of about 1.
    height = rng.uniform(0.5, 1.5, size=n) / (1 + ratio)
    radius = height * ratio
    return dict(base=base, axis=axis, height=height, radius=radius)


def surface_points(rng, cones, part=None):
    """A random point on each cone (lateral or cap), with the outward unit normal, float64."""
    n = len(cones["height"])
    u = cones["axis"] / np.linalg.norm(cones["axis"], axis=1, keepdims=True)
    # An orthonormal frame around u.
    helper = np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    phi = rng.uniform(0, 2 * np.pi, size=(n, 1))
    radial = np.cos(phi) * e1 + np.sin(phi) * e2
    h, r = cones["height"][:, None], cones["radius"][:, None]
    if part is None:
        part = rng.integers(1, 3, size=n)
    part = np.broadcast_to(part, (n,))
    # Lateral: fraction f of the way from the apex to the rim, kept off the apex and rim.
    f = rng.uniform(0.1, 0.9, size=(n, 1))
    lat = cones["base"] + (1 - f) * h * u + f * r * radial
    slant = np.hypot(h, r)
    n_lat = (h * radial + r * u) / slant
    rho = np.sqrt(rng.uniform(0.0, 0.8, size=(n, 1))) * r
    cap = cones["base"] + rho * radial
    is_cap = (part == 2)[:, None]
    return np.where(is_cap, cap, lat), np.where(is_cap, -u, n_lat), part


def mesh_depth(
    base, axis, height, radius, fx, fy, cx, cy, width, height_px, R, t, facets, capped=True
):
    """z-depth of a cone as a triangle mesh (what a mesh renderer, Open3D's RaycastingScene,
    Blender, draws): `facets` triangles from the apex to a regular polygon inscribed in the
    rim (vertices on the true cone), and, capped, `facets` triangles closing the base.
    Möller-Trumbore ray-triangle tests in float64 numpy for the rays K^-1 (u, v, 1) through
    pixel centres (OpenCV's convention, no distortion), shared with none of conefit's
    quadric algebra. Returns (height_px, width) with 0 where no triangle is hit."""
    base, axis = np.asarray(base, np.float64), np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = 2 * np.pi * np.arange(facets) / facets
    rim = base + radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    nxt = np.roll(rim, -1, axis=0)
    apex = base + height * axis
    tris = [np.stack([np.broadcast_to(apex, rim.shape), rim, nxt], 1)]
    if capped:
        tris.append(np.stack([np.broadcast_to(base, rim.shape), nxt, rim], 1))
    tris = np.concatenate(tris)  # (T, 3 vertices, 3)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    # Only the pixels in the box around the vertices' images can see the (convex) mesh.
    cam = tris.reshape(-1, 3) @ R.T + t
    u0, u1, v0_, v1 = 0, width, 0, height_px
    if np.all(cam[:, 2] > 0):
        pu, pv = fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy
        u0, u1 = max(0, int(np.floor(pu.min())) - 1), min(width, int(np.ceil(pu.max())) + 2)
        v0_, v1 = max(0, int(np.floor(pv.min())) - 1), min(height_px, int(np.ceil(pv.max())) + 2)
    out = np.zeros((height_px, width))
    if u0 >= u1 or v0_ >= v1:
        return out
    u, v = np.meshgrid(np.arange(u0, u1, dtype=np.float64), np.arange(v0_, v1, dtype=np.float64))
    d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    d = d_cam @ R  # world directions R^T d_cam; camera z = 1 along each, so t is z-depth
    o = -R.T @ t
    v0, a, b = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    best = np.full(len(d), np.inf)
    for s in range(0, len(d), 4096):
        dd = d[s : s + 4096, None, :]
        p = np.cross(dd, b[None])
        det = np.einsum("tk,rtk->rt", a, p)
        ok = np.abs(det) > 1e-15
        inv = 1 / np.where(ok, det, 1)
        sv = (o - v0)[None]
        uu = np.einsum("rtk,rtk->rt", np.broadcast_to(sv, p.shape), p) * inv
        q = np.cross(np.broadcast_to(sv, p.shape), a[None])
        vv = np.einsum("rtk,rtk->rt", dd, q) * inv
        tt = np.einsum("tk,rtk->rt", b, q) * inv
        hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (tt > 0)
        best[s : s + 4096] = np.where(hit, tt, np.inf).min(axis=1)
    out[v0_:v1, u0:u1] = np.where(np.isfinite(best), best, 0.0).reshape(v1 - v0_, u1 - u0)
    return out
