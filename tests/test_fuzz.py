"""Property tests of `conefit.intersect` over random scenes (hypothesis), in float32 and float64.

Each hypothesis example is one cone (height 1e-4..1e3 m, radius / height 1e-4..1e4, base up to
100 m from the origin) and a batch of `N_RAYS` rays built with NumPy from a drawn seed: origins
1e-4..1e4 m from the cone's middle, directions of any length (1e-3..1e3), aimed at points inside
the solid cone, at points near its surface (grazing rays, rays past the rim and the apex), or
random. One jitted function of a fixed batch shape serves every example, so each dtype
compiles `intersect` and its gradient once. Seeded (`derandomize=True` and the drawn NumPy
seeds): every CI run checks the same `(2 * EXAMPLES + 15) * N_RAYS` (> 1e5) rays.

Properties, for every ray:

1. `t` is never NaN: it is > 0 and finite with `part` 1 or 2, or `+inf` with `part` 0.
2. **Backward error.** The hit point `P = o + t d`, evaluated from the dtype's own input values
   (taken as exact) in a wider precision (float64 for float32 rays; `np.longdouble`, 64-bit
   mantissa on x86-64, for float64 rays, cross-checked against 50-digit mpmath), lies within
   `BOUND * eps * L` of the surface `part` names, with `L = |o| + |base| + height + radius` the
   scene's size in the coordinates conefit computes in. The distance is measured in the
   meridian half-plane (radial rho, axial zeta from the base centre), to the generatrix segment
   (r, 0)-(0, h) for the lateral surface and to the segment (0, 0)-(r, 0) for the cap: world-frame
   algebra from the base, none of `_intersect`'s apex frame, recentred rays or root formulas.

   The bound, counted along conefit's path to the hit point (each rounding is at most eps/2
   relative, eps = `finfo(dtype).eps`, of a quantity of size <= L; vector norms add sqrt(3)):
   unit direction 2 eps x |t d| <= 2 eps L; two recentrings of the origin along the ray, each
   a rounded `o + shift d` with |shift| <= L: 2 x 2 eps L; the apex `base + h u` and
   `p = o - apex`: 3 eps L; the root of the quadratic, backward stable from the cancellation-
   free pair on coefficients formed from |p| <= L: about 8 eps L; `t = (shift + s) / |d|`:
   2 eps L. Total about 19 eps L; BOUND = 32 rounds that up to a power of two (the count's
   sqrt(3) factors and the few roundings of the direction's normalisation it folds together).
3. **Normal.** `|n| = 1` within 4 eps (1 + L / rho): the unit radial is formed from points
   rounded at eps L, so it keeps a component of up to about 2 eps L / rho along the axis, which
   `cos e + sin u` turns into a length error of that size, plus the roundings of the
   normalisation and of the sum (2 eps); outward: within `BOUND * eps * L / rho + 8 eps`
   radians of the surface's outward normal at the meridian through the point,
   (h e_rho + r u) / slant, for lateral hits, of -u for cap hits: the point's own error
   BOUND * eps * L turns the radial direction by at most that over rho.
4. **No false misses.** A ray from outside the solid cone aimed at a point inside it, both
   farther than 4 BOUND eps L from the surface, hits it, with `t |d|` at most the distance to
   that point (plus the bound).
5. **Gradients.** `jax.grad` with respect to the cone of the sum of the finite `t` is finite
   in every field.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import conefit

N_RAYS = 1024
EXAMPLES = 45  # per dtype, plus the corner examples: 2 x 45 x 1024 + 15 x 1024 = 107520 rays
BOUND = 32.0
LONG = np.longdouble
# float64 rays need a reference with a much smaller eps than their own; x86-64's 80-bit long
# double has 2^-63 (2048 times below float64's), aarch64's is quad precision.
LONG_IS_WIDER = np.finfo(LONG).eps < 1e-3 * np.finfo(np.float64).eps

RAYS_CHECKED = {"float32": 0, "float64": 0}


@jax.jit
def _intersect(cone, origins, directions):
    return conefit.intersect(cone, origins, directions)


@jax.jit
def _grad(cone, origins, directions):
    def total(c):
        t = conefit.intersect(c, origins, directions).t
        return jnp.sum(jnp.where(jnp.isfinite(t), t, 0))

    return jax.grad(total)(cone)


def _unit_rows(rng, n):
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _scene(seed, log_h, log_ratio, log_base, dtype):
    """A cone and N_RAYS rays, rounded to `dtype`; returned as dtype arrays, with the indices
    of the rays aimed at interior points and those points (float64)."""
    rng = np.random.default_rng(seed)
    h = 10.0**log_h
    r = h * 10.0**log_ratio
    base = _unit_rows(rng, 1)[0] * 10.0**log_base
    axis = _unit_rows(rng, 1)[0] * 10.0 ** rng.uniform(-2, 2)  # any length
    u = axis / np.linalg.norm(axis)
    e1 = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)

    def around(zeta, rho):
        phi = rng.uniform(0, 2 * np.pi, len(zeta))
        radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
        return base + zeta[:, None] * u + rho[:, None] * radial

    n = N_RAYS
    middle = base + 0.5 * h * u
    origins = middle + _unit_rows(rng, n) * 10.0 ** rng.uniform(-4, 4, (n, 1))
    kind = rng.choice(3, n, p=[0.4, 0.4, 0.2])  # interior aim, surface-near aim, random
    # Interior points: zeta in [0.05 h, 0.95 h], rho up to 0.9 of the local radius.
    zi = h * rng.uniform(0.05, 0.95, n)
    inner = around(zi, 0.9 * r * (1 - zi / h) * np.sqrt(rng.uniform(0, 1, n)))
    # Near the surface, and past the rim and the apex: grazing and near-miss rays.
    zs = h * rng.uniform(-0.2, 1.2, n)
    rho_s = (
        r
        * np.clip(1 - zs / h, 0, None)
        * (1 + rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-8, 0, n))
    )
    outer = around(zs, np.abs(rho_s))
    aims = np.where((kind == 0)[:, None], inner, outer)
    directions = np.where((kind == 2)[:, None], _unit_rows(rng, n), aims - origins)
    directions *= 10.0 ** rng.uniform(-3, 3, (n, 1))
    cast = lambda a: np.asarray(a, dtype)
    cone = conefit.Cone(cast(base), cast(axis), cast(h), cast(r))
    return cone, cast(origins), cast(directions), np.flatnonzero(kind == 0), inner


def _meridian(points, base, u):
    """(rho, zeta, unit radial) of `points` about the axis through `base` along unit `u`."""
    w = points - base
    zeta = w @ u
    radial = w - zeta[:, None] * u
    rho = np.sqrt(np.sum(radial * radial, axis=1))
    return rho, zeta, radial / np.where(rho > 0, rho, 1)[:, None]


def _segment_distance(px, py, ax, ay, bx, by):
    """Distance of the points (px, py) from the segment (ax, ay)-(bx, by), elementwise."""
    dx, dy = bx - ax, by - ay
    s = np.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0, 1)
    return np.hypot(px - ax - s * dx, py - ay - s * dy)


def _reference(cone, origins, directions, t, part, wide):
    """Distance of each hit point from the surface `part` names, and that surface's outward
    unit normal, in the precision `wide`; the inputs' own values are taken as exact."""
    base, axis, h, r = (
        np.asarray(x).astype(wide) for x in (cone.base, cone.axis, cone.height, cone.radius)
    )
    u = axis / np.sqrt(axis @ axis)
    points = origins.astype(wide) + t.astype(wide)[:, None] * directions.astype(wide)
    rho, zeta, e_rho = _meridian(points, base, u)
    zero = wide(0)
    lateral = _segment_distance(rho, zeta, r, zero, zero, h)
    cap = _segment_distance(rho, zeta, zero, zero, r, zero)
    distance = np.where(part == 2, cap, lateral)
    # The lateral surface's normal is constant along each generatrix: that of the meridian
    # through the point, h e_rho + r u over the slant (the implicit surface's gradient there).
    n_lat = (h * e_rho + r * u) / np.sqrt(h * h + r * r)
    normal = np.where((part == 2)[:, None], -u, n_lat)
    return distance, normal, rho


def _mp_distance(cone, origin, direction, t, part):
    """`_reference`'s distance for one hit, in 50-digit mpmath."""
    mp.mp.dps = 50
    f = lambda a: [mp.mpf(float(x)) for x in np.asarray(a, np.float64).reshape(-1)]
    base, axis, o, d = f(cone.base), f(cone.axis), f(origin), f(direction)
    h, r, t = mp.mpf(float(cone.height)), mp.mpf(float(cone.radius)), mp.mpf(float(t))
    norm = mp.sqrt(sum(a * a for a in axis))
    u = [a / norm for a in axis]
    w = [o[i] + t * d[i] - base[i] for i in range(3)]
    zeta = sum(w[i] * u[i] for i in range(3))
    rho = mp.sqrt(sum((w[i] - zeta * u[i]) ** 2 for i in range(3)))

    def segment(ax, ay, bx, by):
        dx, dy = bx - ax, by - ay
        s = min(max(((rho - ax) * dx + (zeta - ay) * dy) / (dx * dx + dy * dy), 0), 1)
        return mp.sqrt((rho - ax - s * dx) ** 2 + (zeta - ay - s * dy) ** 2)

    return segment(0, 0, r, 0) if part == 2 else segment(r, 0, 0, h)


def _check(seed, log_h, log_ratio, log_base, dtype):
    eps = float(np.finfo(dtype).eps)
    cone, origins, directions, aimed, inner = _scene(seed, log_h, log_ratio, log_base, dtype)
    hit = _intersect(cone, origins, directions)
    t, normal, part = (np.asarray(x) for x in (hit.t, hit.normal, hit.part))
    assert t.dtype == dtype and normal.dtype == dtype

    # 1. Never NaN; positive and finite exactly on a hit.
    assert not np.any(np.isnan(t)) and not np.any(np.isnan(normal))
    on = part != 0
    assert np.all(np.isin(part, (0, 1, 2)))
    assert np.all(np.isfinite(t) == on) and np.all(t[on] > 0)
    assert np.all(np.isposinf(t[~on])) and np.all(normal[~on] == 0)

    base = np.asarray(cone.base, np.float64)
    size = float(cone.height) + float(cone.radius)
    L = np.linalg.norm(origins.astype(np.float64), axis=1) + np.linalg.norm(base) + size
    wide = np.float64 if dtype == np.float32 else (LONG if LONG_IS_WIDER else None)
    idx = np.flatnonzero(on)
    if wide is not None and len(idx):
        # 2. Backward error.
        distance, n_ref, rho = _reference(
            cone, origins[idx], directions[idx], t[idx], part[idx], wide
        )
        ratio = np.asarray(distance, np.float64) / (eps * L[idx])
        assert np.max(ratio) <= BOUND, (np.max(ratio), idx[np.argmax(ratio)])
        # 3. Unit, outward normals.
        n = normal[idx].astype(np.float64)
        rho = np.asarray(rho, np.float64)
        unit_limit = 4 * eps * (1 + L[idx] / np.maximum(rho, 1e-300))
        assert np.all(np.abs(np.linalg.norm(n, axis=1) - 1) <= unit_limit)
        cos = np.clip(np.sum(n * np.asarray(n_ref, np.float64), axis=1), -1, 1)
        angle = np.arccos(cos)
        limit = np.where(
            part[idx] == 2, 8 * eps, BOUND * eps * L[idx] / np.maximum(rho, 1e-300) + 8 * eps
        )
        # arccos near 1 loses half the digits: compare through the chord as well.
        chord = np.linalg.norm(n - np.asarray(n_ref, np.float64), axis=1)
        assert np.all((angle <= limit) | (chord <= limit)), np.max(angle / limit)
    if dtype == np.float64:
        # The wide reference itself against 50 digits, on a few hits.
        for i in idx[:: max(1, len(idx) // 8)]:
            exact = float(_mp_distance(cone, origins[i], directions[i], t[i], part[i]))
            assert exact <= BOUND * eps * L[i], (exact, eps * L[i])
            if wide is not None:
                got = float(
                    _reference(
                        cone,
                        origins[i : i + 1],
                        directions[i : i + 1],
                        t[i : i + 1],
                        part[i : i + 1],
                        wide,
                    )[0][0]
                )
                # The long-double evaluation's own rounding: a few of its eps times L.
                assert abs(got - exact) <= 16 * float(np.finfo(wide).eps) * L[i] + 1e-300

    # 4. No false misses: from outside the solid towards a point deep inside it.
    o = origins[aimed].astype(np.float64)
    rho_o, zeta_o, _ = _meridian(o, base, np.asarray(cone.direction, np.float64))
    h, r = float(cone.height), float(cone.radius)
    clear = np.minimum(
        _segment_distance(rho_o, zeta_o, r, 0, 0, h), _segment_distance(rho_o, zeta_o, 0, 0, r, 0)
    )
    outside = ((zeta_o < 0) | (zeta_o > h) | (rho_o > r * (1 - zeta_o / h))) & (
        clear > 4 * BOUND * eps * L[aimed]
    )
    rho_m, zeta_m, _ = _meridian(inner[aimed], base, np.asarray(cone.direction, np.float64))
    depth_in = np.minimum.reduce([zeta_m, (r * (1 - zeta_m / h) - rho_m) * h / np.hypot(h, r)])
    deep = depth_in > 4 * BOUND * eps * L[aimed]
    check = aimed[outside & deep]
    assert np.all(part[check] != 0), check[part[check] == 0]
    reach = np.linalg.norm(inner[check] - origins[check], axis=1)
    travelled = t[check] * np.linalg.norm(directions[check].astype(np.float64), axis=1)
    assert np.all(travelled <= reach + BOUND * eps * L[check])

    # 5. Finite gradients.
    grad = _grad(cone, origins, directions)
    for name in ("base", "axis", "height", "radius"):
        g = np.asarray(getattr(grad, name))
        assert np.all(np.isfinite(g)), (name, g)
    RAYS_CHECKED[np.dtype(dtype).name] += N_RAYS


SCENES = dict(
    seed=st.integers(0, 2**32 - 1),
    log_h=st.floats(-4, 3),
    log_ratio=st.floats(-4, 4),
    log_base=st.floats(-3, 2),
)
SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


# The corners of the domain, which hypothesis's own search rarely reaches: needles and discs,
# tiny and huge, near the origin and 100 m from it.
CORNERS = [
    (11, -4, -4, -3),
    (12, -4, 4, -3),
    (13, 3, -4, 2),
    (14, 3, 4, 2),
    (15, -4, -4, 2),
    (16, 3, -4, -3),
    (17, -4, 0, 2),
    (18, 0, 4, 0),
]
# Corner 12, a flat disc, is where float32 lateral roots need `_intersect`'s rim check (a root
# of the ill-conditioned quadratic can pass the axial test outside the rim); its regression
# tests are below.
FLAT_DISC = (12, -4, 4, -3)


def _corners(test, skip=()):
    for seed, log_h, log_ratio, log_base in CORNERS:
        if (seed, log_h, log_ratio, log_base) in skip:
            continue
        test = example(seed=seed, log_h=log_h, log_ratio=log_ratio, log_base=log_base)(test)
    return test


@SETTINGS
@_corners
@given(**SCENES)
def test_intersect_properties_float32(seed, log_h, log_ratio, log_base):
    _check(seed, log_h, log_ratio, log_base, np.float32)


@SETTINGS
@_corners
@given(**SCENES)
def test_intersect_properties_float64(seed, log_h, log_ratio, log_base):
    _check(seed, log_h, log_ratio, log_base, np.float64)


def test_regression_far_flat_disc_gets_no_false_hit_past_its_rim_float32():
    """Grazing rays at a flat disc 100 m out get no float32 hit off its surface past the rim.

    A disc (h = 1e-4, r = 1) 100 m from the origin (the fuzzing's scene seed 2, log_h -4,
    log_ratio 4, log_base 2), where the exact answer (50-digit mpmath, and float64) is a miss.
    Roots of the ill-conditioned quadratic whose points pass the axial test -h <= p_par <= 0
    but lie outside the rim, 1e3 eps L off the surface, are rejected by the rim check on
    lateral roots. Tolerance: a hit only within the backward-error bound, BOUND eps L."""
    f = lambda v: np.asarray(v, np.float32)
    cone = conefit.Cone(
        f([27.29806900024414, -75.4814453125, -59.6436653137207]),
        f([-0.04250872880220413, 0.03133495897054672, 0.019921232014894485]),
        f(9.999999747378752e-05),
        f(1.0),
    )
    origins = f(
        [
            [8.322392463684082, -257.8651123046875, 4.808262825012207],
            [27.040250778198242, -75.47113037109375, -59.773841857910156],
        ]
    )
    directions = f(
        [
            [13961.0673828125, 137655.703125, -48709.81640625],
            [0.0009471781086176634, 0.0004458448674995452, 0.0008575959363952279],
        ]
    )
    hit = _intersect(cone, origins, directions)
    t, part = np.asarray(hit.t), np.asarray(hit.part)
    eps = float(np.finfo(np.float32).eps)
    L = (
        np.linalg.norm(origins.astype(np.float64), axis=1)
        + np.linalg.norm(np.asarray(cone.base, np.float64))
        + 1.0001
    )
    for i in range(2):
        # The exact answer is a miss; a hit is acceptable only within the backward-error bound.
        if part[i] != 0:
            exact = float(_mp_distance(cone, origins[i], directions[i], t[i], part[i]))
            assert exact <= BOUND * eps * L[i], (i, exact / (eps * L[i]))


def test_regression_flat_disc_corner_keeps_every_property_float32():
    """The flat disc corner (h = 1e-4, r = 1 near the origin) keeps every property in float32.

    Without the rim check on lateral roots its grazing rays get hits up to 1.7e3 eps L off the
    surface (as above); the tolerances are those of the property tests."""
    _check(*FLAT_DISC, np.float32)


def test_rays_checked():
    """The property tests above checked at least 1e5 rays between them (when both ran)."""
    if 0 in RAYS_CHECKED.values():
        pytest.skip("run with both property tests")
    assert sum(RAYS_CHECKED.values()) >= 100_000, RAYS_CHECKED
