"""Ray-cone intersection: the seed's quadratic and cap tests, made exact enough and NaN-free.

Derivation (symbols of the seed, `shared/seed/NOTES.md`). With the unit axis u, the apex
V = C_b + h u, the half-angle alpha (cos^2 = h^2 / (h^2 + r^2), sin^2 = r^2 / (h^2 + r^2)) and a
point p = P - V written as p_par = p.u and p_perp = p - p_par u, the infinite double cone is

    cos^2 |p_perp|^2 - sin^2 p_par^2 = 0,

which is the seed's h^2 |M w|^2 = r^2 |h d_c - Q w|^2 divided by h^2 + r^2 (the division keeps
the coefficients O(1) for needles and for discs alike). Along the ray p = p0 + s d it is the
quadratic A s^2 + 2 B s + C = 0. The cone proper is the nappe -h <= p_par <= 0; both roots are
tested (NOTES 1), A -> 0 is a generatrix-parallel ray with the single root -C / 2B (NOTES 2), the
roots come from the cancellation-free pair q = -(B + sign(B) sqrt(B^2 - AC)), C / q and q / A
(NOTES 3), and every ray is first moved to the point nearest the cone's middle so that the
coefficients are O(size) instead of O(distance) (NOTES 3: far cameras in float32).

Everything here broadcasts over `*batch` and is written structure-of-arrays: a vector is a
tuple of three arrays (x, y, z), which XLA fuses into one elementwise loop instead of reducing
over a trailing axis of length 3.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._cone import Cone, float_dtype

MISS, LATERAL, CAP = 0, 1, 2


class Hit(eqx.Module):
    """Where rays meet a cone.

    **Fields:**

    - `t`: ray parameter of the nearest hit with t > 0, shape `*batch`; the hit point is
      `origins + t * directions` (so `t` is in units of `|directions|`). `+inf` on a miss.
    - `normal`: outward unit normal at the hit, shape `(*batch, 3)`; zeros on a miss. At the
      apex itself (where the surface has no normal) it is the unit axis.
    - `part`: int32, shape `*batch`: 0 miss, 1 lateral surface, 2 base cap.
    """

    t: Float[Array, " *batch"]
    normal: Float[Array, "*batch 3"]
    part: Int[Array, " *batch"]


# --- structure-of-arrays vector helpers -------------------------------------------------------


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


def _split(x):
    return (x[..., 0], x[..., 1], x[..., 2])


def _safe_div(num, den, ok):
    # Double where: the unselected branch must not produce inf/NaN, whose gradient would
    # poison the selected one.
    return jnp.where(ok, num / jnp.where(ok, den, 1), 0)


def _safe_sqrt(x, ok):
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1)), 0)


def _normalise(v, fallback):
    n2 = dot(v, v)
    ok = n2 > 0
    inv = _safe_div(1, _safe_sqrt(n2, ok), ok)
    return tuple(jnp.where(ok, vi * inv, fi) for vi, fi in zip(v, fallback))


# --- the core, on structure-of-arrays inputs --------------------------------------------------


def cone_frame(base, axis, height, radius):
    """Per-cone quantities shared by all rays: unit axis, base, apex, cos and sin of alpha.

    `base` and `axis` are `(*batch, 3)` arrays, `height` and `radius` `*batch`.
    """
    u = _split(axis)
    u = _scale(1 / jnp.sqrt(dot(u, u)), u)
    h, r = height, radius
    base = _split(base)
    apex = _add(base, _scale(h, u))
    slant = jnp.hypot(h, r)
    return dict(u=u, h=h, r=r, base=base, apex=apex, cos=h / slant, sin=r / slant)


def intersect_soa(frame, origin, direction, capped: bool, extended: bool = False):
    """The nearest hit of rays `origin + t direction` (SoA tuples) with the cone of `frame`.

    Returns `(t, normal, part)` with `normal` an SoA tuple. With `extended=True` the lateral
    surface is the whole lower nappe (p_par <= 0, any distance below the base) and there is no
    cap: the smooth continuation used by the fitter's depth residual.
    """
    u, h, r = frame["u"], frame["h"], frame["r"]
    cos, sin = frame["cos"], frame["sin"]
    dtype = h.dtype
    eps = jnp.finfo(dtype).eps

    # Unit directions: t is then a length, and the thresholds below have a scale.
    dlen2 = dot(direction, direction)
    dlen_ok = dlen2 > 0
    dlen = _safe_sqrt(dlen2, dlen_ok)
    d = _scale(_safe_div(1, dlen, dlen_ok), direction)

    # Recentre: solve from the point of each ray nearest the cone's axis segment (base to
    # apex), add the offset back. Near the segment |p_perp| is about the ray's distance from
    # the axis, so for a needle the discriminant keeps its digits (from the segment's middle
    # it would be O(h) and cancel down to rounding noise).
    w0 = _sub(origin, frame["base"])
    d_par = dot(d, u)
    w_u, w_d = dot(w0, u), dot(w0, d)
    den = 1 - d_par * d_par
    par = den <= eps  # a ray along the axis: any point of the segment will do
    tau = jnp.where(par, h / 2, _safe_div(w_u - d_par * w_d, den, ~par))
    tau = jnp.clip(tau, 0, h)
    shift = tau * d_par - w_d
    o = _add(origin, _scale(shift, d))
    size = h + r

    # Lateral surface, apex frame.
    d_perp = _sub(d, _scale(d_par, u))
    cos2, sin2 = cos * cos, sin * sin
    qa = cos2 * dot(d_perp, d_perp) - sin2 * d_par * d_par

    def coefficients(o):
        p = _sub(o, frame["apex"])
        p_par = dot(p, u)
        p_perp = _sub(p, _scale(p_par, u))
        qb = cos2 * dot(d_perp, p_perp) - sin2 * d_par * p_par  # half the seed's b
        qc = cos2 * dot(p_perp, p_perp) - sin2 * p_par * p_par
        return p_par, p_perp, qb, qc

    p_par, p_perp, qb, qc = coefficients(o)
    # Second recentring, to the vertex -B/A of the quadratic when it lies within the cone's
    # size: B^2 - AC then has no cancellation (B ~ 0). Without it a flat cone's two nearby
    # roots (h/r = 1e-4), seen from a few sizes off the base plane, vanish into float32's
    # rounding of B^2 and AC.
    a_ok = jnp.abs(qa) > eps * eps * (jnp.abs(qb) + jnp.abs(qc) + 1)
    vertex = _safe_div(-qb, qa, a_ok)
    vertex = jnp.where(jnp.abs(vertex) <= size, vertex, 0)
    shift = shift + vertex
    o = _add(o, _scale(vertex, d))
    p_par, p_perp, qb, qc = coefficients(o)
    # Accept hits a little beyond t = 0 only: the rounding of `shift + s` is about
    # eps * (|shift| + size), so a ray leaving the surface does not hit it again at t ~ 0.
    t_min = 64 * eps * (jnp.abs(shift) + size)
    disc = qb * qb - qa * qc
    # A tangent ray (disc = 0) has an unbounded derivative; flooring disc at rounding level
    # moves a root by at most eps * (|B / A| + size) and keeps the gradient finite.
    disc_floor = (eps * (jnp.abs(qb) + jnp.abs(qa) * size)) ** 2 + jnp.finfo(dtype).tiny
    real = disc >= 0
    sq = jnp.sqrt(jnp.where(real & (disc > disc_floor), disc, disc_floor))
    sign_b = jnp.where(qb >= 0, 1, -1).astype(dtype)
    q = -(qb + sign_b * sq)
    # C / q and q / A; q = 0 only if B = 0 and disc = 0 (degenerate: ray through the apex along
    # the surface), A = 0 for a generatrix-parallel ray whose second root is at infinity.
    q_ok = q != 0
    s1 = _safe_div(qc, q, q_ok)
    s2 = _safe_div(q, qa, a_ok)

    # On the nappe, -h <= p_par <= 0 is the same as rho <= r; a root whose point passes the
    # first test but lies well outside the rim radially is rounding, not a hit (a flat disc's
    # grazing rays in float32, where the quadratic's roots carry errors far above h: pinned by
    # tests/test_fuzz.py). The slack covers the rounding of a true hit's point.
    rim_slack = r + 64 * eps * (jnp.abs(shift) + size)

    def lateral_ok(s, ok):
        along = p_par + s * d_par
        inside = (along <= 0) if extended else ((along <= 0) & (along >= -h))
        if not extended:
            radial = _add(p_perp, _scale(s, d_perp))
            inside = inside & (dot(radial, radial) <= rim_slack * rim_slack)
        return ok & real & inside & (shift + s > t_min)

    ok1 = lateral_ok(s1, q_ok)
    ok2 = lateral_ok(s2, a_ok & q_ok)
    inf = jnp.asarray(jnp.inf, dtype)
    s1 = jnp.where(ok1, s1, inf)
    s2 = jnp.where(ok2, s2, inf)
    s_lat = jnp.minimum(s1, s2)
    lat_hit = ok1 | ok2

    s_best, part = s_lat, jnp.where(lat_hit, LATERAL, MISS)
    if capped and not extended:
        w = _sub(o, frame["base"])
        w_par = dot(w, u)
        cap_ok = d_par != 0
        s_cap = _safe_div(-w_par, d_par, cap_ok)
        on_disc = dot(_add(w, _scale(s_cap, d)), _add(w, _scale(s_cap, d))) <= r * r
        cap_hit = cap_ok & on_disc & (shift + s_cap > t_min)
        s_cap = jnp.where(cap_hit, s_cap, inf)
        use_cap = cap_hit & (s_cap < s_lat)
        s_best = jnp.where(use_cap, s_cap, s_best)
        part = jnp.where(use_cap, CAP, part)

    hit = part != MISS
    s_safe = jnp.where(hit, s_best, 0)
    t = jnp.where(hit, _safe_div(shift + s_safe, dlen, dlen_ok), inf)

    # Outward normal on the lateral surface: (h e_perp + r u) / slant with e_perp the unit
    # radial direction, exactly unit length; at the apex (no radial direction) the axis.
    radial = _add(p_perp, _scale(s_safe, d_perp))
    e_perp = _normalise(radial, (0.0, 0.0, 0.0))
    n_lat = _add(_scale(cos, e_perp), _scale(sin, u))
    at_apex = dot(radial, radial) == 0
    n_lat = tuple(jnp.where(at_apex, ui, ni) for ui, ni in zip(u, n_lat))
    zero = jnp.zeros_like(t)
    normal = tuple(
        jnp.where(part == LATERAL, ni, jnp.where(part == CAP, -ui, zero))
        for ni, ui in zip(n_lat, u)
    )
    return t, normal, part.astype(jnp.int32)


def intersect(
    cone: Cone,
    origins: Float[ArrayLike, "*batch 3"],
    directions: Float[ArrayLike, "*batch 3"],
    *,
    capped: bool = True,
) -> Hit:
    """Intersect rays with a cone.

    **Arguments:**

    - `cone`: the `Cone`; its batch shape broadcasts with the rays' (use `jax.vmap` over cones
      to get a cones x rays table).
    - `origins`: ray origins, shape `(*batch, 3)`, metres.
    - `directions`: ray directions, shape `(*batch, 3)`, broadcasting against `origins`; any
      non-zero length (a zero direction misses).
    - `capped`: whether the base disc is part of the surface. `False` is the open cone.

    **Returns:**

    A `Hit` with the nearest intersection with `t > 0` over both roots of the lateral quadratic
    and the cap: `t` (`+inf` on a miss, the hit is `origins + t * directions`), the outward unit
    normal (zeros on a miss) and the part (0 miss, 1 lateral, 2 cap).

    Works under `jit`, `vmap`, `grad`, `jvp`, `jacfwd` and `jacrev` with respect to the cone's
    fields, the origins and the directions; values and derivatives are never NaN. At a
    tangent (grazing) ray `dt/d(angle)` is unbounded; it is returned finite. The computation
    runs in the promoted dtype of the cone and the rays (float32 stays float32).

    Compiled: the first call for given shapes, dtypes and `capped` compiles a program, later
    calls with other values reuse it.
    """
    for name, x in (("origins", origins), ("directions", directions)):
        shape = np.shape(x)
        if len(shape) == 0 or shape[-1] != 3:
            raise ValueError(f"`{name}` must have shape (*batch, 3), got {shape}.")
    return _intersect(cone, origins, directions, check_capped(capped))


def check_capped(capped) -> bool:
    """`capped` as the Python bool that selects a compiled program."""
    if not isinstance(capped, (bool, np.bool_)):
        raise ValueError(f"`capped` must be True or False, got {capped!r}.")
    return bool(capped)


@functools.partial(jax.jit, static_argnames="capped")
def _intersect(cone, origins, directions, capped):
    dtype = float_dtype(cone.base, origins, directions)
    origins = jnp.asarray(origins, dtype)
    directions = jnp.asarray(directions, dtype)
    # A tree map, not Cone(...): the fields may be tracers or cotangent-like values.
    cone = jax.tree.map(lambda x: jnp.asarray(x, dtype), cone)
    frame = cone_frame(cone.base, cone.axis, cone.height, cone.radius)
    t, normal, part = intersect_soa(frame, _split(origins), _split(directions), capped)
    # Assemble (..., 3) as a sum of the components times unit vectors, not jnp.stack: XLA's
    # CPU backend fuses a stack (a concatenate) with the whole intersection and recomputes it
    # per component in an unvectorised loop, several times slower.
    unit = jnp.eye(3, dtype=dtype)
    normal = sum(n[..., None] * e for n, e in zip(normal, unit))
    return Hit(t=t, normal=normal, part=part)
