"""`conefit.intersect` against the 50-digit world-frame reference, at the extremes, and its
derivatives against float64 central differences."""

import re
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import conefit
from conefit._intersect import CAP, LATERAL, MISS

from .helpers import (
    DTYPES,
    EPS,
    central_jvp,
    random_cones,
    random_unit,
    reference_batch,
    surface_points,
)

intersect = jax.jit(conefit.intersect, static_argnames="capped")


def make_cone(c, dtype):
    return conefit.Cone(
        jnp.asarray(c["base"], dtype),
        jnp.asarray(c["axis"], dtype),
        jnp.asarray(c["height"], dtype),
        jnp.asarray(c["radius"], dtype),
    )


def as_dtype(c, dtype):
    """The cone and rays rounded to `dtype`, back in float64: the exact problem that the
    implementation is given, for the reference to solve."""
    return {k: np.asarray(np.asarray(v, dtype), np.float64) for k, v in c.items()}


def aimed_rays(rng, cones, distance, min_cos=0.2):
    """Rays from `distance` away aimed at a random surface point, arriving from outside with
    incidence cosine >= min_cos (so the aimed point is the first hit of the convex solid)."""
    target, normal, part = surface_points(rng, cones)
    n = len(target)
    v = random_unit(rng, n)
    v = v - np.minimum(np.sum(v * normal, 1, keepdims=True), 0) * 2 * normal  # outward half
    cosv = np.sum(v * normal, 1, keepdims=True)
    v = np.where(cosv < min_cos, normal, v)
    origin = target + distance * v
    direction = (target - origin) * rng.uniform(0.3, 3.0, size=(n, 1))  # not unit on purpose
    return origin, direction, part


def check_against_reference(cones, origins, directions, dtype, *, capped=True, t_tol, n_tol):
    c = as_dtype(cones, dtype)
    o = np.asarray(np.asarray(origins, dtype), np.float64)
    d = np.asarray(np.asarray(directions, dtype), np.float64)
    hit = intersect(
        make_cone(c, dtype), jnp.asarray(o, dtype), jnp.asarray(d, dtype), capped=capped
    )
    assert hit.t.dtype == dtype and hit.normal.dtype == dtype
    t_ref, n_ref, p_ref = reference_batch(c, o, d, capped)
    t, normal, part = (
        np.asarray(hit.t, np.float64),
        np.asarray(hit.normal, np.float64),
        np.asarray(hit.part),
    )
    np.testing.assert_array_equal(part, p_ref)
    hits = p_ref != MISS
    dlen = np.linalg.norm(d, axis=1)
    # Errors in length units (t is in units of |d|).
    err = np.abs(t[hits] - t_ref[hits]) * dlen[hits]
    assert np.all(err <= np.broadcast_to(t_tol, t.shape)[hits]), err.max()
    assert np.all(np.isinf(t[~hits]))
    assert np.all(np.abs(normal[hits] - n_ref[hits]) <= np.broadcast_to(n_tol, t.shape)[hits, None])
    assert np.all(normal[~hits] == 0)
    return err


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "scenario, ratio, distance",
    [
        ("generic", None, 3.0),
        ("needle", 1e-4, 3.0),  # r / h = 1e-4
        ("disc", 1e4, 3.0),  # h / r = 1e-4
        ("far-1e3", None, 1e3),
        ("far-1e4", None, 1e4),
    ],
)
def test_against_reference(dtype, scenario, ratio, distance):
    rng = np.random.default_rng(zlib.crc32(scenario.encode()))
    n = 200
    cones = random_cones(rng, n, ratio=ratio)
    o, d, _ = aimed_rays(rng, cones, distance)
    eps = EPS[np.dtype(dtype)]
    size = cones["height"] + cones["radius"]
    # t: the shift to the ray's point nearest the cone is rounded to ~eps * distance; the
    # quadratic's root to ~eps * size / (incidence cosine >= 0.2); 16x headroom for the chain
    # of a dozen roundings in each.
    t_tol = 16 * eps * (distance + size / 0.2)
    # normal: the radial direction is found to ~eps * (h + r) absolute on a circle of radius
    # ~ f r (f >= 0.1 off the apex), a unit vector to ~eps; so eps * size / r, 16x headroom,
    # plus the direction error of a hit point displaced by t_tol along a curved surface.
    n_tol = 16 * eps * size / (0.1 * cones["radius"]) + t_tol / (0.1 * cones["radius"])
    check_against_reference(cones, o, d, dtype, t_tol=t_tol, n_tol=np.minimum(n_tol, 2.0))


def test_far_camera_float32_rms():
    """NOTES 3: the textbook form loses most of float32's digits 300 sizes away. Target: RMS
    depth error <= 1e-4 of the cone's size (recentring gives ~eps * 300 = 4e-5)."""
    rng = np.random.default_rng(300)
    cones = random_cones(rng, 400)
    size = cones["height"] + cones["radius"]
    o, d, _ = aimed_rays(rng, cones, 300.0 * size[:, None])
    err = check_against_reference(cones, o, d, jnp.float32, t_tol=np.inf, n_tol=np.inf)
    assert np.sqrt(np.mean((err / size) ** 2)) <= 1e-4


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("capped", [True, False])
def test_special_rays(dtype, capped):
    """Through the apex, along the axis from above and below, parallel to a generatrix,
    parallel to the cap's plane, from inside the solid: all against the reference."""
    rng = np.random.default_rng(7)
    base, axis, h, r = np.array([0.1, -0.2, 0.3]), np.array([0.3, -1.2, 0.5]), 0.8, 0.35
    u = axis / np.linalg.norm(axis)
    e1 = np.cross(u, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    apex = base + h * u
    rim = lambda phi: base + r * (np.cos(phi) * e1 + np.sin(phi) * e2)
    gen = lambda phi: (apex - rim(phi)) / np.linalg.norm(apex - rim(phi))
    lateral = lambda phi, f: apex + f * (rim(phi) - apex)
    # Rays through the apex from outside: the exact ray touches the surface at the apex only,
    # so the rounded ray may hit there or miss. Checked apart: if it hits, it is there.
    apex_rays = [
        (apex + 2 * (0.8 * u + 0.6 * e1), -(0.8 * u + 0.6 * e1)),
        (apex + 2 * (0.6 * u - 0.8 * e2), -(0.6 * u - 0.8 * e2)),
    ]
    for o_, d_ in apex_rays:
        hit = intersect(
            make_cone(dict(base=base, axis=axis, height=h, radius=r), dtype),
            jnp.asarray(o_, dtype),
            jnp.asarray(d_, dtype),
            capped=capped,
        )
        assert np.isinf(hit.t) or abs(float(hit.t) - 2) <= 64 * EPS[np.dtype(dtype)]
    rays = [
        (apex + 3 * u, -u),  # along the axis from above: hits the apex
        (base - 2 * u, u),  # along the axis from below
        (lateral(1.0, 0.5) - 2 * gen(2.5), gen(2.5)),  # parallel to another generatrix
        (lateral(1.0, 0.5) + 2 * gen(2.5), -gen(2.5)),
        (base + 0.4 * h * u + 3 * e1, -e1),  # parallel to the cap's plane
        (base + 0.4 * h * u + 3 * e1, e1),  # ... pointing away: miss
        (base - 1e-3 * u + 3 * e2, -e2),  # parallel to the cap's plane, just below it: miss
    ]
    inside = base + 0.3 * h * u + 0.2 * r * e1  # from inside, in every direction
    rays += [(inside, v) for v in random_unit(rng, 24)]
    o = np.array([x for x, _ in rays])
    d = np.array([y for _, y in rays])
    n = len(rays)
    cones = dict(
        base=np.tile(base, (n, 1)),
        axis=np.tile(axis, (n, 1)),
        height=np.full(n, h),
        radius=np.full(n, r),
    )
    eps = EPS[np.dtype(dtype)]
    # Generic conditioning (incidence cosines here are >= 0.15) and distances <= 3: as in
    # test_against_reference. Normals: rays along the axis meet the surface at the apex, where
    # it has no normal, so only unit length is checked there (row 0, and row 1 when open).
    t_tol = 16 * eps * (3 + 1.2 / 0.15)
    n_tol = np.full(n, 1e3 * eps / r)
    n_tol[: 1 if capped else 2] = 2.0
    check_against_reference(cones, o, d, dtype, capped=capped, t_tol=t_tol, n_tol=n_tol)
    hit = intersect(
        make_cone(cones, dtype), jnp.asarray(o, dtype), jnp.asarray(d, dtype), capped=capped
    )
    lengths = np.linalg.norm(np.asarray(hit.normal, np.float64), axis=1)
    np.testing.assert_allclose(lengths[np.asarray(hit.part) > 0], 1, atol=8 * eps)
    if capped:  # every ray from inside the closed solid leaves it somewhere
        assert np.all(np.asarray(hit.part)[7:] > 0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rays_starting_on_the_surface(dtype):
    """A ray leaving the surface does not hit it again at t ~ 0 (NOTES 4); a ray entering the
    solid from the surface hits the far side."""
    rng = np.random.default_rng(11)
    n = 150
    cones = as_dtype(random_cones(rng, n), dtype)
    p, normal, _ = surface_points(rng, cones)
    p = np.asarray(np.asarray(p, dtype), np.float64)
    v = random_unit(rng, n)
    cosv = np.sum(v * normal, 1, keepdims=True)
    v = np.where(np.abs(cosv) < 0.2, normal * np.sign(cosv + 1e-300), v)
    outward = np.sum(v * normal, 1) > 0
    cone = make_cone(cones, dtype)
    hit = intersect(cone, jnp.asarray(p, dtype), jnp.asarray(v, dtype))
    t = np.asarray(hit.t, np.float64)
    assert np.all(np.isinf(t[outward])), "a ray leaving a convex solid hit it again"
    # Reference for the inward ones: start a hair inside along the ray, add the hair back.
    hair = 1e-6
    t_ref, _, p_ref = reference_batch(cones, p + hair * v, v)
    t_ref = t_ref + hair
    inward = ~outward
    assert np.all(p_ref[inward] > 0)
    eps = EPS[np.dtype(dtype)]
    # The far-side root: the start point itself is rounded to eps * |p| ~ 2 eps; the exit
    # point is conditioned like an aimed ray with incidence cosine down to ~0.05 for chords
    # that cross the solid near its boundary; 16x headroom.
    tol = 16 * eps * (2 + 1.5 / 0.05) + hair * 1e-6
    np.testing.assert_allclose(t[inward], t_ref[inward], atol=tol, rtol=0)


def tangent_rays(rng, n):
    """Rays tangent to the lateral surface at a random point (discriminant ~ 0)."""
    cones = random_cones(rng, n)
    p, normal, _ = surface_points(rng, cones, part=1)
    u = cones["axis"] / np.linalg.norm(cones["axis"], axis=1, keepdims=True)
    apex = cones["base"] + cones["height"][:, None] * u
    g = apex - p
    tau = np.cross(normal, g)
    tau /= np.linalg.norm(tau, axis=1, keepdims=True)
    return cones, p - 2 * tau, tau


@pytest.mark.parametrize("dtype", DTYPES)
def test_grazing_rays_finite(dtype):
    """At a tangent ray dt/d(angle) is unbounded: values and gradients must stay finite, and a
    reported hit is within the double root's conditioning, sqrt(eps) * size, of the tangent
    point."""
    rng = np.random.default_rng(5)
    cones, o, d = tangent_rays(rng, 64)
    cone = make_cone(cones, dtype)
    o, d = jnp.asarray(o, dtype), jnp.asarray(d, dtype)
    hit = intersect(cone, o, d)
    assert np.all(np.isfinite(np.asarray(hit.normal)))
    t = np.asarray(hit.t)
    hits = np.isfinite(t)
    eps = EPS[np.dtype(dtype)]
    assert np.all(np.abs(t[hits] - 2) <= 64 * np.sqrt(eps))
    # Derivatives: the sum over rays mixes hits and misses.
    loss = lambda c, o, d: jnp.sum(
        jnp.where(jnp.isfinite(intersect(c, o, d).t), intersect(c, o, d).t, 0)
    )
    grads = jax.grad(loss, argnums=(0, 1, 2))(cone, o, d)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
    jac = jax.jacfwd(lambda d: intersect(cone, o, d).normal)(d)
    assert np.all(np.isfinite(np.asarray(jac)))


def test_no_nan_gradients_anywhere():
    """Gradients have no NaN for misses, generatrix-parallel rays, rays along the axis, the
    apex and zero directions.

    sqrt of a negative discriminant and 1/0 in untaken branches poison gradients through
    jnp.where unless the unsafe input is replaced first."""
    base, axis, h, r = jnp.array([0.0, 0, 0]), jnp.array([0.0, 0, 1]), 1.0, 0.5
    cone = conefit.Cone(base, axis, h, r)
    g = jnp.array([0.5, 0, -1.0]) / jnp.sqrt(1.25)  # a generatrix direction
    o = jnp.array(
        [
            [5.0, 5, 5],
            [0, 0, 3],
            [0, 0, -3],
            [0, 0, 1],
            [1, 0, 0.5],
            [-2.0, 0.3, 0.5],
            [0, 0, 0.5],
            [0.3, 0, 2],
            [0, 0, 3],
            [0.5, 0, 0],
        ]
    )
    d = jnp.stack(
        [
            jnp.array([1.0, 0, 0]),
            jnp.array([0, 0, -1.0]),
            jnp.array([0, 0, 1.0]),
            jnp.array([0, 0, -1.0]),
            jnp.array([0, 0, 0.0]),
            g,
            jnp.array([1.0, 0, 0]),
            -g,
            jnp.array([0.0, 0, 1]),
            jnp.array([1.0, 0, 0]),
        ]
    )
    for fn in (lambda c, o, d: intersect(c, o, d).t, lambda c, o, d: intersect(c, o, d).normal):
        for jac in (jax.jacfwd, jax.jacrev):
            finite = lambda c, o, d, fn=fn: jnp.where(jnp.isinf(fn(c, o, d)), 0, fn(c, o, d))
            out = jac(finite, argnums=(0, 1, 2))(cone, o, d)
            assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(out))
    hit = intersect(cone, o, d)
    assert np.all(np.isfinite(np.asarray(hit.normal)))
    assert not np.any(np.isnan(np.asarray(hit.t)))
    assert int(hit.part[4]) == MISS  # zero direction


def _random_tangent(rng, tree):
    return jax.tree.map(lambda x: jnp.asarray(rng.normal(size=np.shape(x)), x.dtype), tree)


@pytest.mark.parametrize("part", [LATERAL, CAP])
def test_derivatives_match_central_differences(part):
    """jvp (jacfwd) and vjp (jacrev) of t and of the normal with respect to the cone, origins
    and directions, against float64 central differences, over 200 seeded configurations."""
    rng = np.random.default_rng(100 + part)
    n = 200
    cones = random_cones(rng, n)
    target, normal, _ = surface_points(rng, cones, part=part)
    v = random_unit(rng, n)
    v = np.where(np.sum(v * normal, 1, keepdims=True) < 0.3, normal, v)
    o = target + 2 * v
    d = target - o
    cone = make_cone(cones, jnp.float64)
    o, d = jnp.asarray(o), jnp.asarray(d)
    hit = intersect(cone, o, d)
    np.testing.assert_array_equal(np.asarray(hit.part), part)

    def f(x):
        c, o_, d_ = x
        h = intersect(c, o_, d_)
        return jnp.concatenate([h.t[:, None], h.normal], axis=1)

    x = (cone, o, d)
    v = _random_tangent(rng, x)
    _, jvp = jax.jvp(f, (x,), (v,))
    # Central difference in float64 with step 1e-6 (size ~1): truncation ~ step^2 |f'''|
    # (curvature up to ~1/(0.1 r) ~ 1e2 at incidence cosines >= 0.3, so <= 1e-8) and
    # rounding ~ eps |f| / step ~ 1e-10. Tolerance 1e-6 absolute on derivatives of O(1-100).
    step = 1e-6
    fd = central_jvp(lambda s: f(jax.tree.map(lambda a, b: a + s * b, x, v)), 0.0, 1.0, step)
    jvp, fd = np.asarray(jvp), np.asarray(fd)
    err = np.abs(jvp - fd) / (1 + np.abs(fd))
    assert np.all(err <= 1e-6), err.max()
    # Reverse mode agrees with forward mode to rounding: <w, J v> both ways.
    w = jnp.asarray(rng.normal(size=jvp.shape))
    _, vjp_fn = jax.vjp(f, x)
    (ct,) = vjp_fn(w)
    lhs = float(jnp.sum(w * jvp))
    rhs = sum(float(jnp.sum(a * b)) for a, b in zip(jax.tree.leaves(ct), jax.tree.leaves(v)))
    assert abs(lhs - rhs) <= 1e-9 * (1 + abs(lhs))


def test_gradient_is_cone_shaped_and_axis_length_free():
    cone = conefit.Cone(jnp.array([0.0, 0, 0]), jnp.array([0.0, 0, 2.0]), 1.0, 0.5)
    o, d = jnp.array([2.0, 0.1, 0.4]), jnp.array([-1.0, 0, 0])
    g = jax.grad(lambda c: conefit.intersect(c, o, d).t)(cone)
    assert isinstance(g, conefit.Cone)
    # t depends on axis / |axis| only: no component of the gradient along the axis.
    assert abs(float(jnp.dot(g.axis, cone.axis))) <= 1e-12


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_broadcasting_and_vmap(shape):
    rng = np.random.default_rng(3)
    cone = conefit.Cone(jnp.array([0.0, 0, 0]), jnp.array([0.1, 0.2, 1.0]), 1.0, 0.5)
    o = jnp.asarray(rng.normal(size=shape + (3,)) * 0.2 + np.array([0, 0, 3.0]))
    d = jnp.array([0.0, 0, -1.0])
    hit = intersect(cone, o, d)
    assert hit.t.shape == shape and hit.normal.shape == shape + (3,) and hit.part.shape == shape
    flat = intersect(cone, o.reshape(-1, 3), jnp.broadcast_to(d, o.reshape(-1, 3).shape))
    # Same rays, another compilation: equal to a few roundings.
    np.testing.assert_allclose(
        np.asarray(hit.t).ravel(), np.asarray(flat.t), rtol=8 * EPS[np.dtype("float64")]
    )
    # vmap over a batch of cones against the same rays, and a broadcast cone batch.
    cones = jax.tree.map(lambda x: jnp.stack([x, x * 1.1]), cone)
    vm = jax.vmap(conefit.intersect, in_axes=(0, None, None))(cones, o, d)
    assert vm.t.shape == (2,) + shape
    np.testing.assert_allclose(
        np.asarray(vm.t[0]), np.asarray(hit.t), rtol=8 * EPS[np.dtype("float64")]
    )


def test_float32_stays_float32_under_x64():
    assert jax.config.jax_enable_x64
    cone = conefit.Cone(
        np.zeros(3, np.float32), np.array([0, 0, 1], np.float32), np.float32(1), np.float32(0.5)
    )
    o, d = jnp.array([0.1, 0, 3], jnp.float32), jnp.array([0, 0, -1], jnp.float32)
    hit = conefit.intersect(cone, o, d)
    assert hit.t.dtype == jnp.float32 and hit.normal.dtype == jnp.float32
    g = jax.grad(lambda c: conefit.intersect(c, o, d).t)(cone)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g))
    # No float64 arrays anywhere in the computation (weak Python-float scalars like 0.0 may
    # appear as f64[] literals and are converted before use).
    o, d = jnp.zeros((4, 3), jnp.float32), jnp.ones((4, 3), jnp.float32)
    jaxpr = str(jax.make_jaxpr(lambda c: conefit.intersect(c, o, d).t)(cone))
    assert re.search(r"f64\[\d", jaxpr) is None


def test_bad_shapes():
    cone = conefit.Cone([0.0, 0, 0], [0.0, 0, 1], 1.0, 0.5)
    with pytest.raises(ValueError, match="origins"):
        conefit.intersect(cone, jnp.zeros(2), jnp.zeros(3))
    with pytest.raises(ValueError, match="directions"):
        conefit.intersect(cone, jnp.zeros(3), jnp.zeros((4, 2)))
