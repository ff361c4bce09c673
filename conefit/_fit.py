"""Fitting a cone to a depth image: render-and-compare least squares with optimistix.

Two choices carry the accuracy (measured in the prototype recorded in issue 4):

- **Parameters.** apex V, unit axis u (a tangent-plane update u = normalise(u0 + B delta)),
  log tan(alpha) = log(r / h) and log h. Depth determines the first three; where the cap is
  hidden, sliding the base along the infinite cone changes no interior depth, so only the
  silhouette fixes h. In base/axis/height/radius coordinates that slide is a curved valley that
  mixes four parameters; here it is one coordinate. No gauge freedom is left (the axis has two
  degrees of freedom, h and r are positive by construction).
- **Residuals.** For every valid pixel, the depth of the model's surfaces continued past their
  edges (`_render._extended_depth`) minus the observed depth: continuous where the model's rim
  crosses a pixel, so no pixel flips between "hit" and "miss" and stalls the solver. For the
  pixels in a band around the observed silhouette, a small weight times (soft mask - observed
  mask): the only information along the slide, weighted low so that it hardly biases what
  depth determines.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import threading
from collections.abc import Sequence

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from . import _jit_cache, _solvers
from ._camera import Camera
from ._cone import Cone
from ._render import _camera_frame, _extended_depth, _signed_distance, _silhouette, render_mask

FIELDS = ("base", "axis", "height", "radius")


class FitResult(eqx.Module):
    """The outcome of a fit.

    **Fields:**

    - `cone`: the fitted `Cone` (world frame, metres; `axis` of unit length).
    - `std`: a Cone-shaped pytree of standard deviations of each field (metres; for `axis`,
      of each component of the unit axis), from the linearisation at the solution, 0 for
      fixed fields, `inf` for fields the data do not determine. `fit_depth`: the spread that
      the depth noise (estimated from the depth residuals) leaves each field, a sandwich
      covariance in which the silhouette steers but adds no noise; it does not cover where
      the pixel grid cuts the rim (a bias of up to ~0.1 of a pixel's footprint in height and
      radius when only the silhouette sets them). `fit_masks`: each view's edge residuals
      scaled by their own variance.
    - `converged`: the solver met its tolerances and every free field is determined by the
      data. Never true for an answer the data do not support.
    - `message`: why it stopped, in words.
    - `steps`: solver steps taken (all rounds together).
    - `rms`: root-mean-square depth residual at the solution, metres.
    - `unidentified`: names of the fields the data do not determine.
    """

    cone: Cone
    std: Cone
    converged: bool = eqx.field(static=True)
    message: str = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    rms: float = eqx.field(static=True)
    unidentified: tuple[str, ...] = eqx.field(static=True)


# ----------------------------------------------------------------------------- parameters


@jax.jit
def _tangent_basis(u):
    """Two unit vectors orthogonal to the unit vector `u` and to each other."""
    helper = jnp.where(
        jnp.abs(u[0]) < 0.9, jnp.array([1.0, 0, 0], u.dtype), jnp.array([0, 1.0, 0], u.dtype)
    )
    e1 = jnp.cross(u, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    return jnp.stack([e1, jnp.cross(u, e1)], axis=1)  # (3, 2)


class _Model(eqx.Module):
    """The map from the solver's parameter vector to a Cone, with fixed fields held.

    Parameter vector (free entries only, in this order): apex (3) unless `base` is fixed,
    delta (2) unless `axis` is fixed, log(r / h) unless `radius` is fixed, log h unless
    `height` is fixed. With `base` fixed the apex follows as base + h u.
    """

    init: Cone
    basis: Float[Array, "3 2"]
    free: tuple[bool, bool, bool, bool] = eqx.field(static=True)  # base, axis, radius, height

    @property
    def size(self) -> int:
        return 3 * self.free[0] + 2 * self.free[1] + self.free[2] + self.free[3]

    def initial(self, dtype) -> Array:
        c = self.init
        parts = []
        if self.free[0]:
            parts.append(c.apex)
        if self.free[1]:
            parts.append(jnp.zeros(2))
        if self.free[2]:
            parts.append(jnp.log(c.radius / c.height)[None])
        if self.free[3]:
            parts.append(jnp.log(c.height)[None])
        return jnp.concatenate([jnp.asarray(p, dtype).reshape(-1) for p in parts])

    def cone(self, theta, dtype) -> Cone:
        c = jax.tree.map(lambda x: jnp.asarray(x, dtype), self.init)
        theta = theta.astype(dtype)
        i = 0
        if self.free[0]:
            apex = theta[0:3]
            i = 3
        if self.free[1]:
            u = c.direction + self.basis.astype(dtype) @ theta[i : i + 2]
            u = u / jnp.linalg.norm(u)
            i += 2
        else:
            u = c.direction
        if self.free[2]:
            log_ratio = theta[i]
            i += 1
        if self.free[3]:
            h = jnp.exp(theta[i])
        else:
            h = c.height
        r = h * jnp.exp(log_ratio) if self.free[2] else c.radius
        base = apex - h * u if self.free[0] else c.base
        # Build without __init__: inside the solver these are tracers.
        return _make_cone(base, u, h, r)


@functools.partial(jax.jit, static_argnums=1)
def _initial_at(model, dtype):
    """`model.initial(dtype)` from the host: one dispatch instead of a dozen eager operations
    (0.3-0.5 ms against 4-5 ms a call, and a fit makes 10-20 calls). Equal to the eager value
    to rounding (XLA may fuse the apex's base + h u into one multiply-add).

    This and the other small programs `fit_depth` calls from the host are `jax.jit`, not
    `eqx.filter_jit` (each leaf of a `_Model`, a `_Data` or a `Cone` is an array or a static
    field): 0.02 against 0.08 ms of dispatch a call, alone. Some 24 such calls make a 640x480
    fit: about 1.5 ms, which an A/B of whole fits (bench_fit's scene, 5 draws, alternated
    processes) does not resolve from the machine's noise. (A profile had suggested 1 ms a
    call; that was waiting on the Jacobian dispatched before.)"""
    return model.initial(dtype)


def _make_cone(base, axis, height, radius) -> Cone:
    cone = object.__new__(Cone)
    object.__setattr__(cone, "base", base)
    object.__setattr__(cone, "axis", axis)
    object.__setattr__(cone, "height", height)
    object.__setattr__(cone, "radius", radius)
    return cone


# ----------------------------------------------------------------------------- residuals


class _Data(eqx.Module):
    """What the residual needs, at padded static sizes (padding has zero weight)."""

    camera: Camera
    depth_x: Array  # ideal normalised ray coordinates of the valid pixels
    depth_y: Array
    depth_obs: Array  # observed z, metres
    depth_w: Array  # 1 for real pixels (times robust weights), 0 for padding
    band_px: Array  # ideal pixel coordinates of the band around the silhouette
    band_py: Array
    band_obs: Array  # observed mask, 0/1
    band_w: Array
    silhouette_weight: Array  # metres of depth that a fully wrong pixel counts as
    sigma: Array  # soft-mask edge width, pixels
    hull_n: Array  # (_HULL_EDGES, 2) outward unit normals of the observed silhouette's hull
    hull_d: Array  # (_HULL_EDGES,) their offsets, ideal pixels (padding: -inf half-planes)
    z_floor: Array  # camera-frame z below which no point of the cone lies (`_front_hinge`)
    touches: Array  # 1.0 where the object touches the image border, else 0.0 (`_hull_hinge`)
    capped: bool = eqx.field(static=True)


# The containment hinge (`_hull_hinge`): the apex's image and _HINGE_RIM_POINTS points of the
# rim's lie in the cone's silhouette, so in the observed one up to its pixel quantisation
# (< ~1 px: the hull of pixel centres, chords of a curved edge). Beyond _HINGE_MARGIN_PX
# each pixel counts as _HINGE_WEIGHT metres of depth.
_HULL_EDGES = 128
_HINGE_RIM_POINTS = 8
_HINGE_MARGIN_PX = 3.0
_HINGE_WEIGHT = 1e-3


# `_front_hinge`: the floor is this fraction of the least observed depth.
_FRONT_FLOOR = 0.5


def _front_hinge(frame, data):
    """How far (metres) the apex and the rim's nearest point lie in front of `data.z_floor`.

    The point of a convex object with the least z is seen (anything hiding it would be nearer
    still), so when the object lies wholly inside the image no point of the cone is nearer
    than the least observed depth, up to where the pixels sample it: _FRONT_FLOOR of it
    leaves room for a needle pointing at the camera, whose tip no pixel ray meets. A model
    reaching behind the camera has no silhouette (`_render._silhouette`), so neither the band
    nor `_hull_hinge` could pull it back (benchmarks/bench_init.py, scenes 11 and 37)."""
    u, base, r = frame["u"], frame["base"], frame["r"]
    across = 1 - u[2] * u[2]
    pos = across > 0
    rim_z = base[2] - r * jnp.where(pos, jnp.sqrt(jnp.where(pos, across, 1)), 0)
    z = jnp.stack([frame["apex"][2], rim_z])
    return jnp.maximum(data.z_floor - z, 0)


def _hull_hinge(sil, data, dtype):
    """How far (pixels, beyond the margin) the apex's image and points of the rim's lie
    outside the observed silhouette's convex hull: 0 for the right cone.

    The band residuals see only pixels near the observed silhouette, so a model reaching far
    past it (a thin needle fitted several times too long: its depth is almost the same along
    that slide) met no residual at all (benchmarks/bench_init.py, scenes 11, 13 and 37:
    converged=True, apex a metre off). A hinge is 0 near the truth, so it biases nothing."""
    S = sil["S"]
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    pos = det > 0
    root = jnp.where(pos, jnp.sqrt(jnp.where(pos, det, 1)), 0)
    tr = S[0, 0] + S[1, 1] + 2 * root
    ok = tr > 0
    sqrt_s = (S + root * jnp.eye(2, dtype=dtype)) / jnp.where(ok, jnp.sqrt(jnp.where(ok, tr, 1)), 1)
    phi = jnp.arange(_HINGE_RIM_POINTS, dtype=dtype) * (2 * jnp.pi / _HINGE_RIM_POINTS)
    v = jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    points = jnp.concatenate([sil["a"][None], sil["c"] + v @ sqrt_s.T])
    outside = jnp.max(points @ data.hull_n.T - data.hull_d[None], axis=1)
    # Where the object touches the image border, a point past it may lie anywhere: the hull's
    # half-planes, extended beyond the image, cut into the part the image does not show (a
    # rim point of a disc cut by the border 6 px "outside" at the truth shrank the fitted
    # disc by two pixel footprints, tests/test_adversarial.py).
    W, H = data.camera.width, data.camera.height
    beyond = (
        (points[:, 0] < -0.5)
        | (points[:, 0] > W - 0.5)
        | (points[:, 1] < -0.5)
        | (points[:, 1] > H - 0.5)
    )
    outside = jnp.where(beyond & (data.touches > 0), 0, outside)
    return jnp.where(sil["in_front"], jnp.maximum(outside - _HINGE_MARGIN_PX, 0), 0)


def _residual_parts(theta, args):
    """The residuals in the pieces of `_residuals`' layout, each in the parameters' dtype."""
    model, data = args
    dtype = data.depth_obs.dtype
    cone = model.cone(theta, dtype)
    frame = _camera_frame(cone, data.camera, dtype)
    depth, gap = _extended_depth(frame, data.depth_x, data.depth_y, data.capped)
    r_depth = (depth - data.depth_obs) * data.depth_w
    r_gap = gap * data.depth_w
    sil = _silhouette(cone, data.camera, dtype)
    sd = _signed_distance(sil, data.band_px, data.band_py)
    soft = jax.nn.sigmoid(-sd / data.sigma)
    # A cone reaching behind the camera has no closed-form silhouette: no silhouette residual
    # (and no gradient) until the depth residuals bring it back in front.
    r_sil = (
        jnp.where(sil["in_front"], soft - data.band_obs, 0) * data.band_w * data.silhouette_weight
    )
    r_hinge = _hull_hinge(sil, data, dtype) * _HINGE_WEIGHT
    r_front = _front_hinge(frame, data)
    # The solver works in the parameters' dtype (see `_solve`).
    return tuple(r.astype(theta.dtype) for r in (r_depth, r_gap, r_sil, r_hinge, r_front))


def _residuals(theta, args):
    """Layout: depth (nd), gap (nd), band (nb), hinges (1 + _HINGE_RIM_POINTS + 2)."""
    return jnp.concatenate(_residual_parts(theta, args))


# ----------------------------------------------------------------------------- the solve


def _make_solver(solver, rtol, atol, verbose, residual_dtype=jnp.float64):
    if solver is None or solver in ("lm", "levenberg-marquardt"):
        cls = _solvers.LevenbergMarquardt
    elif solver in ("gn", "gauss-newton"):
        cls = optx.GaussNewton
    elif solver == "dogleg":
        cls = _solvers.Dogleg
    elif isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        return solver
    else:
        raise ValueError(
            f"`solver` must be None, 'lm', 'gauss-newton', 'dogleg' or an optimistix "
            f"least-squares solver, got {solver!r}."
        )
    # Normal equations with Cholesky: the Jacobian has a handful of columns and is scaled to
    # unit column norms (see `_scaled_residuals`), so squaring its condition number costs
    # little, and it runs at twice the speed of QR on the tall matrix.
    kwargs = dict(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    if cls is not optx.GaussNewton:
        kwargs["min_reduction"] = _MIN_REDUCTION[jnp.dtype(residual_dtype) == jnp.float32]
    if verbose:
        kwargs["verbose"] = True
    return cls(**kwargs)


# A rejected step whose predicted reduction of the loss is below this ends a solve
# (`_solvers`). The fitters' losses are in units of the residuals' rms at the start of a round
# (the noise level, in a refinement round), where a step that would move the fit by s
# standard deviations predicts a reduction of s^2 / 2: 0.1 sigma for float32 residuals, whose
# rounding leaves the loss uncertain by about that much (1e-2 of 1.4e4 for 2.5e4 residuals,
# measured), 1e-4 sigma for float64.
_MIN_REDUCTION = {True: 0.5 * 0.1**2, False: 0.5 * 1e-4**2}


def _solve_scaled(
    residuals, solver, model, data, theta0, max_steps, n_real, linearised=None, eval_dtype=None
):
    """Least squares on `residuals(theta, (model, data))` from theta0, in scaled coordinates
    (to be called inside a jit; the fitters share it with their own residual functions).

    theta = theta0 + scale * phi and residuals divided by their rms at theta0: each column
    of the Jacobian in phi then has unit norm at the start, and both phi and the residuals
    are in units of the noise level, so one tolerance reads "a small fraction of a standard
    deviation" for both. Without the column scaling Levenberg-Marquardt's damping swamps
    the silhouette-only direction (whose column is ~1e-4 of the depth-determined ones) and
    stops "converged" far along the slide. `n_real`: the number of non-padding residuals.
    `linearised`: (J, residuals) at theta0 if the caller has them, from a separately compiled
    `jacfwd` of the same function (see `_solve`); else they are formed here. `eval_dtype`: the
    dtype the residuals are computed in, if narrower than theta0's (see `_jacfwd_in`).

    Returns (theta, result, steps, cost at theta0, cost at theta).
    """
    eval_dtype = theta0.dtype if eval_dtype is None else eval_dtype
    f = lambda t: residuals(t, (model, data))
    # (`_jacobian`'s J is in the residuals' dtype.)
    J, r0 = (
        _jacfwd_in(f, theta0, eval_dtype)
        if linearised is None
        else (linearised[0].astype(theta0.dtype), linearised[1])
    )
    tiny = jnp.finfo(r0.dtype).tiny
    rms0 = jnp.maximum(jnp.sqrt(jnp.sum(r0 * r0) / n_real), jnp.sqrt(tiny))
    norms = jnp.linalg.norm(J, axis=0)
    scale = rms0 / jnp.where(norms > 0, norms, 1)

    def scaled_value(phi, args):
        model, data, theta0, scale, rms0, _, _ = args
        return residuals(theta0 + scale * phi, (model, data)) / rms0

    # The solver linearises the residuals (`jax.linearize`) at every step, then materialises
    # that linear map (J^T J for the normal equations) and transposes it (J^T r): three
    # copies of the residual's tangent graph for XLA to compile. A custom JVP that forms J
    # once with `jacfwd` hands it a matrix product instead, J @ dphi, whose transpose is
    # J^T @ r.
    @jax.custom_jvp
    def scaled(phi, args):
        return scaled_value(phi, args)

    @scaled.defjvp
    def _(primals, tangents):
        phi, args = primals
        dphi, _ = tangents
        model, data, theta0, scale, rms0, J0, r0 = args
        # The solver's first step linearises at phi = 0, where (J, r) are known already: one
        # Jacobian fewer per solve (6.6 ms at 640x480 float32). A `cond` runs one branch
        # (under `vmap`, as in `fit_depth_batch`, both, with the same result).
        at = lambda p: _jacfwd_in(
            lambda t: residuals(t, (model, data)), theta0 + scale * p, eval_dtype
        )
        J, r = jax.lax.cond(jnp.all(phi == 0), lambda p: (J0, r0), at, phi)
        return r / rms0, (J * (scale / rms0)) @ dphi

    sol = optx.least_squares(
        scaled,
        solver,
        jnp.zeros_like(theta0),
        args=(model, data, theta0, scale, rms0, J, r0),
        max_steps=max_steps,
        throw=False,
    )
    theta = theta0 + scale * sol.value
    # A Gauss-Newton-type solver's state holds the (scaled) residuals at its last accepted
    # point, `sol.value`: no evaluation needed. Other solvers (a minimiser) recompute them.
    f_info = getattr(sol.state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac):
        cost1 = rms0 * rms0 * jnp.sum(f_info.residual * f_info.residual)
    else:
        r1 = residuals(theta, (model, data))
        cost1 = jnp.sum(r1 * r1)
    return theta, sol.result, sol.stats["num_steps"], jnp.sum(r0 * r0), cost1


def _jacfwd_in(residuals, theta, eval_dtype):
    """(J, residuals) of `residuals` at theta, both in theta's dtype, with the forward pass in
    `eval_dtype`. A float32 fit under `jax_enable_x64` keeps its parameters in float64 (see
    `fit_depth`'s `dtype`) but evaluates the residuals in float32, which `residuals` casts
    theta to first: the Jacobian's tangents are then float32 either way, and taking them from
    a float32 theta leaves XLA one cast of J instead of a float64 copy of every piece and
    their concatenation (640x480: 9.0 -> 6.6 ms a Jacobian, to rounding the same J)."""
    J, r = _jacfwd_eval(residuals, theta, eval_dtype)
    return J.astype(theta.dtype), r.astype(theta.dtype)


def _jacfwd_eval(residuals, theta, eval_dtype):
    """`_jacfwd_in`'s (J, residuals) before the cast to theta's dtype: both in `eval_dtype`."""

    def with_value(t):
        r = residuals(t)
        return r, r

    return jax.jacfwd(with_value, has_aux=True)(theta.astype(eval_dtype))


def _n_real(data):
    """The number of residuals that are not padding (depth and band entries of nonzero
    weight), as a JAX integer, inside a jit (`_n_real_host` from the host)."""
    return jnp.sum(data.depth_w > 0) + jnp.sum(data.band_w > 0)


def _n_real_host(data) -> int:
    """`_n_real` from the host, in numpy: eager jnp operations compile a kernel each on first
    use (`_n_real`'s three, 0.3-0.5 s of a first fit)."""
    return int(np.sum(np.asarray(data.depth_w) > 0) + np.sum(np.asarray(data.band_w) > 0))


@eqx.filter_jit
def _solve(solver, model, data, theta0, max_steps, linearised=None):
    """`_solve_scaled` on `_residuals`: `fit_depth_batch`'s solves (under `vmap`), and
    `fit_depth`'s with a solver other than its Levenberg-Marquardt (which runs from the host
    around `_jacobian`, `_solvers.levenberg_marquardt_on_host`). `fit_depth` passes
    `linearised` from `_jacobian`, the executable that also serves the polish and the
    covariance: each copy of the residual's tangent graph in an executable costs XLA about
    4 s to compile (2 cores), and the solve then holds one (its steps') instead of two."""
    n_real = _n_real(data)
    return _solve_scaled(
        _residuals, solver, model, data, theta0, max_steps, n_real, linearised, data.depth_obs.dtype
    )


@jax.jit
def _cost(model, data, theta):
    r = _residuals(theta, (model, data))
    return jnp.sum(r * r)


@jax.jit
def _cone_of(model, theta):
    return model.cone(theta, theta.dtype)


@jax.jit
def _residual_parts_at(model, data, theta):
    return _residual_parts(theta, (model, data))


def _residuals_at(model, data, theta) -> np.ndarray:
    """The residuals, compiled (evaluated eagerly they dispatch some hundreds of small
    operations one by one, each compiled on first use, slower than the fit's own steps) and
    joined on the host: XLA CPU runs a concatenation of the depth and gap residuals 3-4x
    slower than computing them (640x480: 10.3 ms against 2.9 ms; the coarse pixels that rank
    the starts: 1.5 ms against 0.7 ms). The values agree to float32 rounding (5e-7 m)."""
    return np.concatenate([np.asarray(r) for r in _residual_parts_at(model, data, theta)])


def _linearise(model, data, theta):
    """(J, residuals) at theta, from one forward pass: the residuals as `jacfwd`'s aux, not
    a second evaluation (whose concatenation of the depth and gap residuals XLA CPU runs
    3-4x slower than the pieces: 10 ms at 640x480), in the residuals' dtype (`_jacfwd_in`)."""
    return _jacfwd_in(lambda t: _residuals(t, (model, data)), theta, data.depth_obs.dtype)


def _linearise_normal(model, data, theta):
    """`_linearise` and its normal equations: (J, residuals, J^T J, J^T residuals), J in the
    residuals' dtype and the other three in theta's.

    The host-driven solver (`_solvers.levenberg_marquardt_on_host`) needs the products at
    every step. Formed by numpy they ran on OpenBLAS's threads, which spin for a while after
    each call and took the 2 cores from XLA's next Jacobian: 1280x960 float64, 62 against
    37 ms a Jacobian with OPENBLAS_NUM_THREADS=1 (a fit 2.6 -> 3.8 s). Here XLA forms them,
    on its own threads, for 0.4 ms (640x480) to 4 ms (1280x960 float64) a call.

    J itself is returned as the residuals computed it (float32 for a float32 fit under x64):
    the solver's steps read only the products, and writing out a float64 copy of J took
    0.9 ms of the 8.5 ms a 640x480 float32 call costs (the products are formed from J in
    theta's dtype, the same numbers either way). Whoever reads J casts it."""
    J_eval, r = _jacfwd_eval(lambda t: _residuals(t, (model, data)), theta, data.depth_obs.dtype)
    J, r = J_eval.astype(theta.dtype), r.astype(theta.dtype)
    return J_eval, r, J.T @ J, J.T @ r


# `jax.jit`, not `eqx.filter_jit` (every leaf of the model and the data is an array or a static
# field): `fit_depth` calls it at every solver step from the host, and filter_jit's dispatch
# took 0.7 ms more a call (640x480: 7.0 against 6.3 ms). Returns `_linearise_normal`'s four.
_jacobian = jax.jit(_linearise_normal)
# J A for `_rebased`, by XLA for the reason `_linearise_normal` gives (a tiny program), in A's
# dtype (J may be the residuals' float32).
_times = jax.jit(lambda J, A: J.astype(A.dtype) @ A)


# Newton steps along log h after a solve on float32 residuals (`_polished_linearisation`), and
# how far they may move log h in all: half the Gauss-Newton standard deviation of log h at the
# start, in the loss's own units (the float32 solve stops within about 0.1 of it). A polish that
# would go further is not next to the solve's minimum, and the solve is left as it is. The
# curvature's first secant is taken over _POLISH_PROBE of that std.
_POLISH_STEPS = 2
_POLISH_MAX_SIGMA = 0.5
_POLISH_PROBE = 0.05
# No polish where the depth carries at least this share of the information on log h (the cap
# in view: `_depth_sees_height`).
_POLISH_DEPTH_SHARE = 0.5


def _polished_linearisation(model, data, theta):
    """(theta, J, residuals) at the end of a solve, theta polished along log h (the last
    parameter) where `_polishes` (to be called inside a jit: `fit_depth_batch`; `fit_depth`
    runs the same passes from the host, `_polished_jacobian`).

    With the cap hidden only the silhouette band sees h, on a weight far below the depth's, so
    a move of h by its own standard deviation changes the loss by much less than its float32
    rounding (~1e-2 noise variances; see `_MIN_REDUCTION`): Levenberg-Marquardt cannot tell
    such a step from no progress and stops anywhere in a slab along h (0.1 of the solver's
    own std of h, which is set by that small weight). A Newton step needs no loss: it reads
    the gradient g = j.r (j: the residuals' derivative along log h, J's last column), whose
    rows are the band's and are computed to float32 precision relative to themselves.
    Newton, not Gauss-Newton: the band's residuals are not small (a soft mask against a
    binary one), r.k is about half of j.j (k: the second derivative), and Gauss-Newton steps
    along h overshoot by that much and oscillate (measured: each step -0.5 times the
    previous). On tests/test_fit_noise.py's scene float32 fits' height is within 0.04 of its
    std (about 1.3 um) rms of the float64 fit of the same image (11 draws; the spread over the
    draws is 3.5e-5 m, the float64 one, against 1.2e-4 m without the polish).

    The curvature j.j + r.k is g's secant (first over a probe step of _POLISH_PROBE std, then
    between Newton iterates while they are at least half a probe apart), not `jax.jvp` of
    `jax.jvp`, and every point, the probe's and the iterates', is evaluated by the one
    `jacfwd` in a loop whose last pass is also the linearisation returned. Each copy of the
    residual's tangent graph costs XLA seconds to compile: the second-order polish and a
    separate Jacobian took 14 s of a first fit's 33 s of XLA compiles, against about 5 s for
    this loop (seventh session) and none for `_polished_jacobian`, which reuses `_jacobian`.
    Where the steps stop depends on g alone; the curvature sets only how fast they get there.
    """
    lin = lambda t: _linearise(model, data, t)
    if not _polishes(data, model.free):
        return (theta,) + lin(theta)
    n_real = _n_real(data)

    # One `lin` call site: one compile of the Jacobian.
    def body(k, carry):
        state, _, _, J0, r0 = carry
        J, r = lin(state[0])
        J0, r0 = jnp.where(k == 0, J, J0), jnp.where(k == 0, r, r0)
        return _polish_update(k, state, J, r, n_real), J, r, J0, r0

    J_like, r_like = (jnp.zeros(a.shape, a.dtype) for a in jax.eval_shape(lin, theta))
    carry = (_polish_start(theta), J_like, r_like, J_like, r_like)
    state, J, r, J0, r0 = jax.lax.fori_loop(0, _POLISH_STEPS + 2, body, carry)
    keep = _polish_keeps(theta, state, r) & ~_depth_sees_height(J0, r0, data)
    return jnp.where(keep, state[1], theta), jnp.where(keep, J, J0), jnp.where(keep, r, r0)


def _depth_sees_height(J, r, data):
    """Whether the depth rows carry at least _POLISH_DEPTH_SHARE of the Fisher information on
    log h (J's last column; each block of rows in units of its own residuals' variance): the
    cap is in view, Levenberg-Marquardt's loss resolves moves of h by its std (a loss change
    of 1/4 and more against float32's rounding of about 1e-2), and the polish is left out
    (three Jacobians, 27 ms of a 640x480 fit). Measured on bench_fit's scenes: a share of
    0.997 with the cap visible, where the polish moved h by at most 0.01 of its std; 1e-14
    with it hidden, where it moved h by up to 1.3 std."""
    nd = data.depth_obs.shape[0]
    nb = data.band_w.shape[0]
    j = J[:, -1].astype(r.dtype)
    tiny = jnp.finfo(r.dtype).tiny
    d_real, b_real = data.depth_w > 0, data.band_w > 0
    var_d = jnp.sum(jnp.where(d_real, r[:nd] ** 2, 0)) / jnp.maximum(jnp.sum(d_real), 1)
    var_s = jnp.sum(jnp.where(b_real, r[2 * nd : 2 * nd + nb] ** 2, 0)) / jnp.maximum(
        jnp.sum(b_real), 1
    )
    depth = jnp.sum(j[: 2 * nd] ** 2) / jnp.maximum(var_d, tiny)
    rest = jnp.sum(j[2 * nd :] ** 2) / jnp.maximum(var_s, tiny)
    return depth >= _POLISH_DEPTH_SHARE * (depth + rest)


def _polish_start(theta):
    """The polish's state before pass 0: (point to evaluate next, last point evaluated, g
    there, curvature, the Gauss-Newton std of log h at theta)."""
    zero = jnp.zeros((), theta.dtype)
    return theta, theta, zero, zero, zero


def _polish_update(k, state, J, r, n_real):
    """The polish's state after pass k, given (J, r) at the point it evaluated, `state[0]`.
    Pass 0 evaluates theta, pass 1 the probe point theta + probe e (its secant against theta
    gives the first curvature), passes 2.. the Newton iterates."""
    x, x_prev, g_prev, curv, sigma_h = state
    e = jnp.zeros_like(x).at[-1].set(1)
    j = J[:, -1].astype(r.dtype)  # `_jacobian`'s J is in the residuals' dtype
    g, gn = j @ r, j @ j
    first = k == 0
    # The Gauss-Newton std of log h in the loss's own units, at theta.
    pos = gn > 0
    sigma_h = jnp.where(first, jnp.sqrt(r @ r / n_real / jnp.where(pos, gn, jnp.inf)), sigma_h)
    probe = _POLISH_PROBE * sigma_h
    dx = x[-1] - x_prev[-1]
    secant = (g - g_prev) / jnp.where(dx != 0, dx, 1)
    curv = jnp.where(~first & (jnp.abs(dx) >= 0.5 * probe), secant, curv)
    # Kept within [1/4, oo) of Gauss-Newton's (positive wherever h is seen at all): no step
    # beyond 4 Gauss-Newton steps, none uphill.
    curv = jnp.maximum(curv, 0.25 * gn)
    newton = jnp.where(pos, g / jnp.where(pos, curv, 1), 0)
    x_next = x - jnp.where(first, -probe, newton) * e
    return x_next, x, g, curv, sigma_h


def _polish_keeps(theta, state, r):
    """Whether the last point evaluated, `state[1]` (with residuals r), replaces theta: finite,
    and within _POLISH_MAX_SIGMA of the height's std of theta."""
    _, x_last, _, _, sigma_h = state
    keep = (sigma_h > 0) & jnp.all(jnp.isfinite(x_last)) & jnp.all(jnp.isfinite(r))
    return keep & (jnp.abs(x_last[-1] - theta[-1]) <= _POLISH_MAX_SIGMA * sigma_h)


def _polishes(data, free) -> bool:
    """Whether a solve ends with the height polish: float32 residuals, h free (static)."""
    return data.depth_obs.dtype == jnp.float32 and free[3]


_polish_update_at = jax.jit(_polish_update)
_polish_keeps_at = jax.jit(_polish_keeps)
_depth_sees_height_at = jax.jit(_depth_sees_height)


def _polished_jacobian(model, data, theta, lin=None):
    """`_polished_linearisation` on the host: its passes as calls of `_jacobian`, the
    executable the solves' starting linearisations use, instead of a compile of its own
    (about 6 s on 2 cores, for the same arithmetic). `lin`: `_jacobian` at theta, if the
    caller has it."""
    lin = _jacobian(model, data, theta) if lin is None else lin
    if not _polishes(data, model.free) or bool(_depth_sees_height_at(lin[0], lin[1], data)):
        return (theta,) + tuple(lin[:2])
    n_real = jnp.asarray(_n_real_host(data), jnp.int32)
    state = _polish_start(theta)
    for k in range(_POLISH_STEPS + 2):
        J, r = (lin if k == 0 else _jacobian(model, data, state[0]))[:2]
        if k == 0:
            J0, r0 = J, r
        state = _polish_update_at(jnp.asarray(k), state, J, r, n_real)
    if bool(_polish_keeps_at(theta, state, r)):
        return state[1], J, r
    return theta, J0, r0


@jax.jit
def _cone_jacobian(model, theta):
    dtype = theta.dtype
    f = lambda th: model.cone(th, dtype)
    return jax.jacfwd(f)(theta), f(theta)


def _flat_fields(Jc) -> np.ndarray:
    """A `_cone_jacobian` as one (8, parameters) matrix: base, axis, height, radius."""
    return np.concatenate(
        [
            np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
            for x in (Jc.base, Jc.axis, Jc.height, Jc.radius)
        ]
    )


def _rebased(lin, old, theta_old, new, theta_new):
    """`_jacobian(new, data, theta_new)` from `lin = _jacobian(old, data, theta_old)`, where
    both parameter vectors give the same cone (a round's end and the next round's start,
    re-based on the fitted axis): the residuals are the same, J_new = J_old A (and the
    normal equations A^T J^T J A, A^T J^T r) with
    A = d theta_old / d theta_new, from the two maps' Jacobians into the cone's fields (both
    of full column rank). The residuals' Jacobian costs 6-10 ms at 640x480; this, three small
    compiled calls (the two maps' Jacobians and J A). Equal to a fresh `_jacobian` to
    rounding: the apex, log(r / h) and log h columns are the same functions of the cone in
    both, and only the axis's two tangent coordinates turn."""
    J_old, r, G, g = lin
    A = np.linalg.lstsq(
        _flat_fields(_cone_jacobian(old, theta_old)[0]),
        _flat_fields(_cone_jacobian(new, theta_new)[0]),
        rcond=None,
    )[0]
    G, g = np.asarray(G, np.float64), np.asarray(g, np.float64)
    dtype = jnp.asarray(G).dtype
    return (
        _times(J_old, jnp.asarray(A, dtype)),
        r,
        jnp.asarray(A.T @ G @ A, dtype),
        jnp.asarray(A.T @ g, dtype),
    )


# ----------------------------------------------------------------------------- preparation


def _bucket(n: int) -> int:
    """Round up to a size from a sparse ladder (powers of 2 and 1.5 times them), so that
    images of different sizes share compilations."""
    size = 256
    while size < n:
        size = int(size * 1.5) if (size & (size - 1)) == 0 else size * 4 // 3
    return size


def _pad(a, n, value=0):
    a = np.asarray(a)
    out = np.full((n,) + a.shape[1:], value, dtype=a.dtype)
    out[: len(a)] = a
    return out


@dataclasses.dataclass
class _Observation:
    valid: np.ndarray  # (H, W) bool
    depth: np.ndarray  # (H, W) float64, 0 where invalid
    ray_x: np.ndarray  # (H, W) ideal normalised coordinates
    ray_y: np.ndarray
    band: np.ndarray  # (H, W) bool: pixels near the observed silhouette
    noise: float  # the depth noise level the fit is judged against, metres (`_observe`)
    hull_n: np.ndarray  # (_HULL_EDGES, 2), see `_observed_hull`
    hull_d: np.ndarray
    z_floor: float  # see `_front_hinge`; -inf where the object touches the image border
    touches: bool  # whether the object touches the image border
    occluding: (
        np.ndarray
    )  # (H, W) bool: within _OCCLUSION_PX of a depth jump inside the object (open cones)
    dist_out: (
        np.ndarray
    )  # (H, W) float32: L2 distance transforms of ~valid and of valid (`_disagreement`)
    dist_in: np.ndarray
    planar: tuple | None = None  # `_plane_tests`, once asked
    noise_given: bool = False  # whether `noise` is the caller's, not the image's estimate


@jax.jit
def _pixel_rays(camera):
    return camera.pixel_rays()


# The last few cameras' pixel rays on the host, by intrinsics: fits of a sequence of images from
# one camera (a sensor's stream, bench_init's and the tests' scenes) computed them, undistortion
# included, and converted them to float64 on every call (3.5 ms of a 640x480 fit). Two entries:
# 1280x960 rays take 20 MB.
_RAYS_CACHE: collections.OrderedDict = collections.OrderedDict()
_RAYS_CACHE_SIZE = 2
_RAYS_LOCK = threading.Lock()


def _pixel_rays_host(camera) -> tuple[np.ndarray, np.ndarray]:
    """`camera.pixel_rays()` as read-only float64 numpy arrays (x, y), cached by the camera's
    size, intrinsics, distortion and dtype (its pose does not enter: the rays are in the
    camera frame)."""
    fields = (camera.fx, camera.fy, camera.cx, camera.cy, camera.dist)
    key = (camera.width, camera.height, str(np.asarray(camera.fx).dtype)) + tuple(
        np.asarray(a).tobytes() for a in fields
    )
    with _RAYS_LOCK:
        rays = _RAYS_CACHE.get(key)
        if rays is not None:
            _RAYS_CACHE.move_to_end(key)
            return rays
    x, y = _pixel_rays(camera)
    rays = tuple(np.asarray(a, np.float64) for a in (x, y))
    for a in rays:
        a.setflags(write=False)
    with _RAYS_LOCK:
        _RAYS_CACHE[key] = rays
        while len(_RAYS_CACHE) > _RAYS_CACHE_SIZE:
            _RAYS_CACHE.popitem(last=False)
    return rays


def _observe(
    depth, camera: Camera, sigma: float, capped: bool = True, noise: float | None = None
) -> _Observation:
    """The image's valid pixels, rays, silhouette band, hull and noise level: `noise` if the
    caller gives one (checked by `_check_noise`), else the image's own (see below)."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"`depth` must be a 2-D (height, width) image, got shape {depth.shape}.")
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"`depth` is {depth.shape[1]}x{depth.shape[0]} but the camera is "
            f"{camera.width}x{camera.height} (width x height)."
        )
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"`depth` must hold floats in metres, got dtype {depth.dtype}.")
    depth = depth.astype(np.float64)
    # 0, NaN and inf (either sign) mark invalid pixels; a negative finite depth marks nothing
    # and means the image is something else (disparity, a signed offset, one coordinate of a
    # point cloud): dropping those pixels would fit a cone to whatever is left.
    negative = np.isfinite(depth) & (depth < 0)
    if np.any(negative):
        raise ValueError(
            f"`depth` has {int(negative.sum())} negative values (min {depth[negative].min():.6g} m);"
            " depths are camera-frame z > 0, with 0, NaN or inf marking invalid pixels."
        )
    valid = np.isfinite(depth) & (depth > 0)
    _check_background_value(depth, valid)
    depth = np.where(valid, depth, 0.0)
    x, y = _pixel_rays_host(camera)
    # Invalid pixels inside the hull of the valid ones see the cone (`_enclosed`): they are
    # neither background nor depth. The silhouette's pixels are those of `valid | enclosed`,
    # and the band leaves the enclosed ones out (a 32x32 dropout inside the object read as
    # background: a right fit refused for 900 pixels of disagreement, and its band pulled the
    # rim towards the hole).
    hull = _valid_hull(valid, x, y, camera)
    enclosed = _enclosed(valid, x, y, camera, hull)
    m = (valid | enclosed).astype(np.uint8)
    dist_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    dist_in = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    width = 3 * sigma + 2
    b = int(math.ceil(width))  # the band's reach, whole pixels
    band = np.where(valid, dist_in <= width, dist_out <= width) & ~enclosed
    # Nor the pixels within the band's width of where lost depth inside the hull meets invalid
    # pixels outside it: where lost depth (an occluder masked out) crosses the silhouette's
    # edge, the valid pixels' hull closes the gap with a chord, inside the cone's curved edge
    # by its sagitta, and the invalid pixels past the chord may be the cone's as well as
    # background. Read as background, they pulled the fitted rim in: bench_fit's 640x480
    # cap-hidden scene, noise-free, with a 10, 20 or 40 pixel wide bar across: height 0.05,
    # 0.19 and 0.78 mm short (the sagitta grows as the bar's width squared), 3.6 and 5.2x its
    # std at 20 px in two draws of 1 mm noise (one bench_unseen's), reported converged. The
    # valid pixels there go too, or the band's inner half alone would pull the rim out (0.13
    # pixel footprints on tests/test_fit.py's scene with a 5 px bar). Dropouts inside the
    # object do not meet the outside's invalid pixels, and leave the band as it was.
    if enclosed.any():
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        crossing = enclosed & cv2.dilate((~valid & ~enclosed).astype(np.uint8), cross).astype(bool)
        if crossing.any():
            disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * b + 1, 2 * b + 1))
            band &= ~cv2.dilate(crossing.astype(np.uint8), disc).astype(bool)
    # Where the object reaches the image border its silhouette is not seen: the pixels there
    # say nothing about where the cone ends, so they are left out of the band.
    border = np.zeros_like(valid)
    border[:b] = border[-b:] = True
    border[:, :b] = border[:, -b:] = True
    near_cut = cv2.dilate(
        (valid & border).astype(np.uint8), np.ones((2 * b + 1, 2 * b + 1), np.uint8)
    ).astype(bool)
    band &= ~near_cut
    # Floored at _NOISE_FLOOR of the depth: a plane rendered in float64 has second differences
    # of 1e-15 m, and the fit of a disc to it, pulled by its silhouette, depth residuals of
    # 1e-11 m, which `_misfit` would take for a wrong minimum; a wrong minimum leaves millimetres.
    # And at the rounding of depths stored on a grid of steps q (a 16-bit PNG: q = 1 / depth
    # scale; a stereo sensor's disparity, see `_depth_step`), whose error, uniform in
    # [-q/2, q/2], is q / sqrt(12) rms: on a smooth surface most second differences of such
    # depths are 0, and a millimetre-rounded render of a cone, fitted to 0.02 mm, had an
    # estimated noise of 4e-8 m and its residuals "7999x the noise level".
    given = noise is not None
    if not given:
        noise = max(
            _image_noise(depth, valid),
            _NOISE_FLOOR * (float(np.median(depth[valid])) if valid.any() else 0.0),
            _depth_step(depth[valid]) / math.sqrt(12),
        )
    hull_n, hull_d = _observed_hull(valid, x, y, camera, hull)
    touches = valid[0].any() or valid[-1].any() or valid[:, 0].any() or valid[:, -1].any()
    z_floor = -1e30 if touches or not valid.any() else _FRONT_FLOOR * float(depth[valid].min())
    # Only an open cone can hide part of itself inside its silhouette (see `_occluding`).
    occluding = np.zeros_like(valid) if capped else _occluding(depth, valid, noise)
    return _Observation(
        valid,
        depth,
        x,
        y,
        band,
        noise,
        hull_n,
        hull_d,
        z_floor,
        bool(touches),
        occluding,
        dist_out,
        dist_in,
        noise_given=given,
    )


# `_check_background_value`: one depth value on at least this share of the valid pixels, and
# this many times the median of the others, is a background or no-data value, not the cone.
_BACKGROUND_SHARE = 0.05
_BACKGROUND_RATIO = 10.0


def _check_background_value(depth, valid) -> None:
    """Raise where the valid depths' largest value fills a share of them and lies far beyond the
    rest: a renderer's or sensor's background or no-data value left in (Blender's Z pass puts
    1e10 m behind the object, a 16-bit sensor image 65535, 65.5 m at 1000 units per metre),
    which `fit_depth` would take as cone pixels, and its fit fail with a misleading message. A
    cone's depths are continuous: a value repeated that often (a disc facing the camera,
    rounded to a grid) is not 10x the median of the others."""
    z = depth[valid]
    if len(z) < 20:
        return
    top = z.max()
    at_top = z == top
    n = int(at_top.sum())
    if n < _BACKGROUND_SHARE * len(z) or n == len(z):
        return
    rest = float(np.median(z[~at_top]))
    if top > _BACKGROUND_RATIO * rest:
        raise ValueError(
            f"`depth` has {n} valid pixels ({100 * n / len(z):.0f}%) at the same depth {top:.6g} m, "
            f"{top / rest:.3g}x the median of the others: a background or no-data value? Set such "
            "pixels to 0, NaN or inf (invalid): every valid pixel is taken to be on the cone."
        )


def _check_noise(noise) -> float | None:
    """`noise` as fit_depth takes it: None, or a positive finite number of metres (a 0-d array
    too)."""
    if noise is None:
        return None
    if (
        isinstance(noise, (np.ndarray, jax.Array))
        and noise.ndim == 0
        and np.issubdtype(noise.dtype, np.floating)
    ):
        noise = float(noise)
    return _positive_number(
        "noise", noise, "None or the depth noise level, a positive number of metres"
    )


# The least depth noise level `_observe` assumes, relative to the depth (1 nm at 1 m): far
# below any sensor's, and float32's rounding (6e-8 relative).
_NOISE_FLOOR = 1e-9

# `_occluding`: a jump between neighbouring valid pixels of more than _JUMP_RELATIVE of their
# depth (and _JUMP_NOISE noise levels) and _JUMP_RATIO times the steps either side of it.
_JUMP_RELATIVE = 0.05
_JUMP_NOISE = 10.0
_JUMP_RATIO = 3.0
_OCCLUSION_PX = 2


def _occluding(depth, valid, noise):
    """Pixels within _OCCLUSION_PX of a depth discontinuity inside the valid region.

    Looking into an open cone's open end, the near rim hides part of the inner wall: a jump
    of 15-28% of the depth between neighbouring pixels (tests/test_fit.py's open-cone view).
    Which surface such a pixel sees flips as the model's rim moves by a fraction of a pixel,
    so its depth residual jumps by centimetres and has no useful derivative: the solve ended
    0.5 mm from the truth, residuals 45x the noise. `fit_depth(capped=False)` leaves these
    pixels to the silhouette. A capped cone is convex and has no such edge (and a limb, seen
    at grazing incidence, steepens gradually: the ratio test spares it; its steps reach 4% of
    the depth on tests/test_fit.py's cap-hidden view)."""
    jump = np.zeros_like(valid)
    for z, v, out in ((depth, valid, jump), (depth.T, valid.T, jump.T)):
        d = np.abs(np.diff(z, axis=1))
        ok = v[:, 1:] & v[:, :-1]
        d = np.where(ok, d, 0.0)
        left = np.pad(d, ((0, 0), (1, 0)))[:, :-1]
        right = np.pad(d, ((0, 0), (0, 1)))[:, 1:]
        big = d > np.maximum(_JUMP_RELATIVE * np.minimum(z[:, 1:], z[:, :-1]), _JUMP_NOISE * noise)
        big &= ok & (d > _JUMP_RATIO * np.maximum(left, right))
        out[:, 1:] |= big
        out[:, :-1] |= big
    if not jump.any():
        return jump
    k = 2 * _OCCLUSION_PX + 1
    return cv2.dilate(jump.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool) & valid


# `_enclosed`: how far inside the valid pixels' hull (ideal pixels) an invalid pixel's centre
# must lie to be taken as enclosed, against the rounding of the hull's float32 search.
_ENCLOSED_MARGIN_PX = 0.01


def _ideal_px(camera, ray_x, ray_y, rows, cols):
    """(N, 2) ideal (undistorted) pixel positions of the pixels (rows, cols)."""
    fx, fy, cx, cy = (float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy"))
    return np.stack([fx * ray_x[rows, cols] + cx, fy * ray_y[rows, cols] + cy], axis=-1)


def _valid_hull(valid, ray_x, ray_y, camera):
    """(rows, cols, ideal pixel positions) of the valid pixels on the edge of their set, and the
    indices of those on its convex hull (`cv2.convexHull` of the float32 positions), None where
    there are fewer than 3: what `_enclosed` and `_observed_hull` both start from."""
    edge = valid & ~cv2.erode(
        valid.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0
    ).astype(bool)
    vi, ui = np.nonzero(edge)
    pts = _ideal_px(camera, ray_x, ray_y, vi, ui)
    if len(pts) < 3:
        return vi, ui, pts, None
    return vi, ui, pts, cv2.convexHull(pts.astype(np.float32), returnPoints=False).reshape(-1)


def _enclosed(valid, ray_x, ray_y, camera, hull=None) -> np.ndarray:
    """The invalid pixels whose centres lie inside the convex hull of the valid pixels' centres,
    in ideal (undistorted) pixel coordinates: (H, W) bool.

    A cone is a convex solid, and a central projection maps segments in front of the camera to
    segments, so the image of the part of it in front of the camera is convex in ideal pixel
    coordinates, and so is every pixel inside the hull of pixels that see it: such an invalid
    pixel sees the cone too, and its depth was lost (a sensor's dropout, a specular spot, an
    occluder the caller masked out), not the background. (Open cones too: a ray into the open
    end meets the inner surface. The one exception, a camera inside an open cone looking out
    of its opening, loses the opening's pixels as background, not information.) A valid pixel
    off the cone (a flying pixel) widens the hull; the pixels it encloses are then taken as
    unknown, which drops silhouette information but biases nothing.

    Point in convex polygon by the wedge around the vertices' centroid that holds the pixel
    (binary search on the vertices' angles), then the side of that wedge's edge. `hull`:
    `_valid_hull`'s answer, if the caller has it."""
    out = np.zeros_like(valid)
    _, _, pts, idx = _valid_hull(valid, ray_x, ray_y, camera) if hull is None else hull
    if idx is None or len(idx) < 3:
        return out
    v = pts[idx]
    e = np.roll(v, -1, axis=0) - v
    area = 0.5 * np.sum(v[:, 0] * e[:, 1] - v[:, 1] * e[:, 0])
    if not abs(area) > 1.0:  # (ideal pixels^2) a line of pixels encloses nothing
        return out
    if area < 0:
        v = v[::-1]
    c = v.mean(axis=0)
    ang = np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0])
    first = int(np.argmin(ang))
    v, ang = np.roll(v, -first, axis=0), np.roll(ang, -first)
    e = np.roll(v, -1, axis=0) - v
    # Candidates: the invalid pixels of the valid ones' box, widened by 3 px. Where distortion
    # bends the ideal hull's edges further out than that (a long straight edge near the image's
    # border), some enclosed pixels are missed and stay background: information lost, as
    # before `_enclosed`, never a background pixel taken for the cone.
    rows, cols = np.nonzero(valid.any(1))[0], np.nonzero(valid.any(0))[0]
    H, W = valid.shape
    r0, r1 = max(rows[0] - 3, 0), min(rows[-1] + 4, H)
    c0, c1 = max(cols[0] - 3, 0), min(cols[-1] + 4, W)
    qi, qu = np.nonzero(~valid[r0:r1, c0:c1])
    if len(qi) == 0:
        return out
    qi, qu = qi + r0, qu + c0
    q = _ideal_px(camera, ray_x, ray_y, qi, qu)
    k = np.searchsorted(ang, np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0]), side="right") - 1
    k = np.where(k < 0, len(v) - 1, k)
    d = q - v[k]
    inside = (e[k, 0] * d[:, 1] - e[k, 1] * d[:, 0]) >= _ENCLOSED_MARGIN_PX * np.linalg.norm(
        e[k], axis=1
    )
    out[qi[inside], qu[inside]] = True
    return out


def _observed_hull(valid, ray_x, ray_y, camera, hull=None):
    """Half-planes (n, d: n.p <= d inside) of the convex hull of the valid pixels, in ideal
    pixel coordinates, `_HULL_EDGES` of them (a hull with more vertices keeps every k-th:
    an inscribed polygon, inside by a fraction of a pixel). Edges along the image border are
    left out (padding: n = 0, d = huge): past a border the cone may go on. `hull`:
    `_valid_hull`'s answer, if the caller has it."""
    H, W = valid.shape
    vi, ui, pts, idx = _valid_hull(valid, ray_x, ray_y, camera) if hull is None else hull
    hull_n = np.zeros((_HULL_EDGES, 2))
    hull_d = np.full(_HULL_EDGES, 1e30)
    if idx is None:
        return hull_n, hull_d
    if len(idx) > _HULL_EDGES:
        idx = idx[np.linspace(0, len(idx), _HULL_EDGES, endpoint=False).astype(int)]
    if len(idx) < 3:
        return hull_n, hull_d
    p, q = pts[idx], pts[np.roll(idx, -1)]
    pix_p = np.stack([ui[idx], vi[idx]], 1)
    pix_q = np.roll(pix_p, -1, axis=0)
    n = np.stack([q[:, 1] - p[:, 1], p[:, 0] - q[:, 0]], 1)
    length = np.linalg.norm(n, axis=1)
    keep = length > 0
    n = n / np.where(keep, length, 1)[:, None]
    centroid = pts[idx].mean(0)
    n = np.where((np.sum(n * (centroid - p), 1) > 0)[:, None], -n, n)
    on_border = np.zeros(len(idx), bool)
    for axis, last in ((0, W - 1), (1, H - 1)):
        for value in (0, last):
            on_border |= (pix_p[:, axis] == value) & (pix_q[:, axis] == value)
    keep &= ~on_border
    k = int(keep.sum())
    hull_n[:k] = n[keep]
    hull_d[:k] = np.sum(n[keep] * p[keep], 1)
    return hull_n, hull_d


def _make_data(obs, camera, dtype, weights, capped, silhouette_weight, sigma, stride=1) -> _Data:
    """Residual inputs for every valid pixel and band pixel, or every `stride`-th of them
    (the coarse stage: the same least-squares problem on a uniform subsample)."""
    vi, ui = np.nonzero(obs.valid)
    w = np.ones(len(vi)) if weights is None else weights
    w = w * ~obs.occluding[vi, ui]  # see `_occluding` (none where capped)
    vi, ui, w = vi[::stride], ui[::stride], w[::stride]
    n = _bucket(len(vi))
    bi, bu = np.nonzero(obs.band)
    bi, bu = bi[::stride], bu[::stride]
    nb = _bucket(len(bi))
    px, py = _ideal_px(camera, obs.ray_x, obs.ray_y, bi, bu).T
    # Cast by numpy (the same rounding), then handed over: `jnp.asarray` of an array of another
    # dtype dispatches a conversion for each (compiled on first use; 21 of them, 3 ms a call).
    np_dtype = np.dtype(dtype)
    arr = lambda a: jnp.asarray(np.asarray(a, np_dtype))
    return _Data(
        camera=jax.tree.map(arr, camera),
        depth_x=arr(_pad(obs.ray_x[vi, ui], n)),
        depth_y=arr(_pad(obs.ray_y[vi, ui], n)),
        depth_obs=arr(_pad(obs.depth[vi, ui], n)),
        depth_w=arr(_pad(w, n)),
        band_px=arr(_pad(px, nb)),
        band_py=arr(_pad(py, nb)),
        band_obs=arr(_pad(obs.valid[bi, bu].astype(np.float64), nb)),
        band_w=arr(_pad(np.ones(len(bi)), nb)),
        silhouette_weight=arr(silhouette_weight),
        sigma=arr(sigma),
        hull_n=arr(obs.hull_n),
        hull_d=arr(obs.hull_d),
        z_floor=arr(obs.z_floor),
        touches=arr(float(obs.touches)),
        capped=capped,
    )


# ----------------------------------------------------------------------------- initialisation


def _median(a) -> float:
    """`np.median` of a 1-D array, the same number (NaN if any is), without its generic
    machinery: 3x faster on the initialisation's thousand residuals (77 -> 25 us), where its
    ~1000 calls a fit cost 25 ms."""
    m = len(a)
    if m == 0 or np.isnan(a).any():
        return math.nan
    k = m // 2
    part = np.partition(a, k)  # one pivot: every entry before k is at most part[k]
    if m % 2:
        return float(part[k])
    return float((part[:k].max() + part[k]) / 2)


def _irls_weights(res, scale_floor):
    # The scale from every k-th residual, about a thousand of them (the median is the
    # initialisation's main cost otherwise): within a few per cent of the full median, which
    # is all a Tukey weight's cut-off at 3 scales needs.
    step = max(1, len(res) // 1000)
    scale = max(1.4826 * _median(np.abs(res[::step])), scale_floor)
    x = np.abs(res) / (3 * scale)
    return np.where(x < 1, (1 - x**2) ** 2, 0.0)  # Tukey's biweight


_COARSE_PIXELS = 2000
# Initial trust-region size of a refinement round (`_solvers.with_initial_step`): Levenberg-
# Marquardt damping 1e-6 on the unit-norm scaled Jacobian, i.e. Gauss-Newton's step first.
_WARM_STEP_SIZE = 1e6
# Starts tried, best first, until one ends with noise-like residuals: up to 6 of the ranked
# candidates, skipping any that nearly repeat one already taken (`_distinct_starts`). 6, up
# from 4, since `_cone_from_widths` and `_cone_from_cap` doubled the candidates: on
# bench_init's scene 3 the four best-ranked were all too short and ended in one wrong minimum.
_MAX_STARTS = 6
# What `_initial_candidates` can return: the two tangent-plane cones, 5 axes with both signs and two
# methods each, and the cap's cone with its width-read twin (`fit_depth_batch` pads to it).
_MAX_CANDIDATES = 2 + 5 * 2 * 2 + 2
# Depth rms over the image's own noise level above which a fit is not taken as explaining
# the data (1 for a right fit to Gaussian noise, well below 1 for noise-free images).
_MISFIT_LIMIT = 3.0
# Below this many valid pixels the noise estimate is not trusted (see the check in fit_depth):
# such a fit must explain the depth to a thousandth of the estimated noise level, as the right
# cone does on a noise-free image, to count as converged. 300 (a ~17x17-pixel object), up from
# 100 (fifth session): over bench_init's 200 random scenes with 1 mm noise, none of the 19
# below 315 pixels was fitted right, and the three of 116-158 pixels that passed the 100-pixel
# rule were false convergences (scenes 53, 137, 174: apex 7-34 mm off, height 7-14%).
_MIN_CONVERGED_PIXELS = 300
_SMALL_MISFIT_LIMIT = 1e-3
_INIT_SMOOTH_PX = 2.0
# The starts need only land in the right basin: 3000 samples, down from 6000 (fourteenth
# session: the candidates of bench_fit's 640x480 scene 61-63 -> 43-44 ms; bench_init's
# successes and failures unchanged by it).
_INIT_SAMPLES = 3000
_INIT_BASELINE_PX = 4
# Reach of `_surface_samples` past a valid pixel: GaussianBlur's kernel radius 4 sigma = 8 px at
# _INIT_SMOOTH_PX, the erosion's 8 px, the medianBlur's 2 px; with room to spare.
_INIT_CROP_MARGIN = 24
# Surface normals needed to derive starting cones (the candidates fit planes and lines to them).
_MIN_NORMALS = 10


def _surface_samples(obs: _Observation, rng):
    """Points and outward unit normals (camera frame) from a smoothed point map, plus every
    valid point and the scene's extent."""
    # A median against outliers, then a mask-normalised Gaussian against noise (noisy normals
    # bias every fit below). Smoothing and baseline scale with the object's size in pixels: a
    # 100-pixel-wide cone takes the full 2 px / 4 px, a small one keeps its few pixels.
    # Everything below looks at most _INIT_CROP_MARGIN pixels past a valid pixel (the blurs'
    # kernels, the erosion, the finite differences), so it runs on the valid pixels' bounding
    # box grown by that margin: the same numbers as on the whole image, at a fraction of it.
    rows, cols = np.nonzero(obs.valid.any(1))[0], np.nonzero(obs.valid.any(0))[0]
    H, W = obs.valid.shape
    m = _INIT_CROP_MARGIN
    crop = np.s_[
        max(rows[0] - m, 0) : min(rows[-1] + m + 1, H),
        max(cols[0] - m, 0) : min(cols[-1] + m + 1, W),
    ]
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
    # uniform subsample keeps the robust line and plane fits below at a few ms each.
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
    w = np.ones(len(p)) if start is None else _irls_weights(n @ start - b, 1e-4 * size)
    for _ in range(8):
        A = n * w[:, None]
        V, *_ = np.linalg.lstsq(A.T @ n + 1e-9 * np.eye(3) * w.sum(), A.T @ b, rcond=None)
        w = _irls_weights(n @ V - b, 1e-4 * size)
    return V


_APEX_TRIALS = 256


def _apex_by_ransac(p, n, size, rng):
    """The point most tangent planes pass through (three-plane trials, each scored by the
    planes within 2e-3 of the scene's size of it), refined like `_apex_from_tangent_planes`
    from there. Its least-squares start is pulled off by the normals that smoothing spoils
    across a depth edge: looking into an open cone's open end, where the inner wall meets the
    outer one, only 62% of them pass within a millimetre of the apex, and that fit ended
    0.37 m from it (tests/test_fit.py::test_open_cone_open_end_visible)."""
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


def _cone_from_apex(V, points_all, size):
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
        wg = _irls_weights(g @ u + cos_a, 1e-4)
        if wg.sum() < 10:
            wg = np.ones(len(g))
    return u


def _weighted_lstsq(A, b, w):
    """argmin_x sum (w (A x - b))^2 for a tall A of two columns, from the 2x2 normal equations
    (LAPACK's SVD-based lstsq on a 6000 x 2 matrix costs 30x more and adds nothing at this
    conditioning: the columns are a constant and an axial coordinate, or two unit-vector
    components), formed column by column (a third faster than `A.T @ A` on the strided
    matrix); a singular system gives NaN, which the callers' finiteness checks drop."""
    w2 = w * w
    a0, a1 = np.ascontiguousarray(A[:, 0]), np.ascontiguousarray(A[:, 1])
    wa0, wa1 = w2 * a0, w2 * a1
    m00, m01, m11 = wa0 @ a0, wa0 @ a1, wa1 @ a1
    v0, v1 = wa0 @ b, wa1 @ b
    det = m00 * m11 - m01 * m01
    if not det > 1e-12 * abs(m00 * m11) or not det > 0:
        return np.full(2, np.nan)
    return np.array([m11 * v0 - m01 * v1, m00 * v1 - m01 * v0]) / det


def _robust_lstsq(A, b, size, iterations=6):
    """`_weighted_lstsq` reweighted `iterations` times by Tukey weights of its residuals
    A x - b (scale floored at 1e-4 of the scene's size); NaN once a system is singular."""
    w = np.ones(len(b))
    for _ in range(iterations):
        x = _weighted_lstsq(A, b, w)
        if not np.all(np.isfinite(x)):
            break
        w = _irls_weights(A @ x - b, 1e-4 * size)
    return x


def _cone_given_axis(p, n, points_all, u, size):
    """The cone with axis direction u that best explains the points and normals, or None.

    Seen along u, every normal line p + s n meets the axis (normals lie in meridian planes):
    a 2-D least-squares point. Then the radius about that axis falls linearly with the axial
    coordinate, rho = tan(alpha) (zeta_apex - zeta): a robust line fit gives alpha and the
    apex. The height is the points' axial extent below the apex.
    """
    # An orthonormal pair across u (`_tangent_basis` in numpy: no dispatches).
    e1 = np.cross(u, (1.0, 0.0, 0.0) if abs(u[0]) < 0.9 else (0.0, 1.0, 0.0))
    e1 = e1 / np.linalg.norm(e1)
    e = np.stack([e1, np.cross(u, e1)], axis=1)
    P2, N2 = p @ e, n @ e
    nlen = np.linalg.norm(N2, axis=1)
    keep = nlen > 0.1  # cap normals are along u: no meridian information
    if keep.sum() < 10:
        return None
    perp = np.stack([-N2[keep, 1], N2[keep, 0]], 1) / nlen[keep, None]
    c = _robust_lstsq(perp, np.sum(perp * P2[keep], 1), size)
    q = points_all @ e - c
    rho = np.linalg.norm(q, axis=1)
    zeta = points_all @ u
    a0, slope = _robust_lstsq(np.stack([np.ones_like(zeta), -zeta], 1), rho, size)
    if not (slope > 1e-3 and np.isfinite(slope)):
        return None
    zeta_apex = a0 / slope
    return _cone_below(e @ c + zeta_apex * u, u, zeta_apex, zeta, slope, size)


def _cone_below(apex, u, zeta_apex, zeta, slope, size):
    """The cone from `apex` down the axis u to the points' lowest axial coordinate (their
    0.5th percentile of `zeta`), opening rho = slope * (zeta_apex - zeta); None if that height
    is negligible against the scene's size."""
    h = float(zeta_apex - np.percentile(zeta, 0.5))
    if not (h > 1e-3 * size):
        return None
    return apex - h * u, u, h, h * slope


_WIDTH_BIN_POINTS = 40
_WIDTH_ITERATIONS = 3
_WIDTH_MIN_SINE = 0.3


def _cone_from_widths(points, u, size):
    """The cone about an axis near u read from the object's width, or None.

    Across the axis and the line of sight (e_w = u x view), the visible points of a
    cross-section span its whole diameter, whichever side of the cone is seen: in slices
    along the axis, half the span is rho(zeta) = tan(alpha) (zeta_apex - zeta), a line fit
    that gives the apex and the opening. The span's midpoint, and the depth of the points
    near it put back on the section's circle, trace the axis: a line through them corrects
    u and places the apex off the axis line. Unlike `_cone_given_axis` this needs no surface
    normals, whose tilt against a needle's axis (its half-angle) drowns in their noise, and it
    is not misled by a visible cap (the disc spans the base's diameter too). Views within
    asin(_WIDTH_MIN_SINE) of the axis (widths undefined) give None.
    """
    view = points.mean(0)
    view = view / np.linalg.norm(view)
    for it in range(_WIDTH_ITERATIONS):
        e_w = np.cross(u, view)
        if not np.linalg.norm(e_w) > _WIDTH_MIN_SINE:
            return None
        e_w = e_w / np.linalg.norm(e_w)
        e_d = np.cross(e_w, u)
        e_d = e_d if e_d @ view > 0 else -e_d  # away from the camera
        zeta, w, d = points @ u, points @ e_w, points @ e_d
        # Slices of equal counts along the axis (a remainder of < nb points left out), each
        # sorted across it: its span from the 1st to the 99th percentile (by rank).
        nb = int(np.clip(len(points) // _WIDTH_BIN_POINTS, 6, 60))
        m = len(points) // nb
        order = np.argsort(zeta)[: nb * m].reshape(nb, m)
        order = np.take_along_axis(order, np.argsort(w[order], axis=1), axis=1)
        ws = w[order]
        lo, hi = ws[:, int(0.01 * (m - 1))], ws[:, int(math.ceil(0.99 * (m - 1)))]
        rho_b, mid_b = 0.5 * (hi - lo), 0.5 * (hi + lo)
        s = (ws - mid_b[:, None]) / np.maximum(rho_b, 1e-300)[:, None]
        # The axis's depth behind each point seen near the middle (|s| < 0.8), put back on
        # the section's circle; NaN rows (no such point) are left out of the line fit below.
        near = np.abs(s) < 0.8
        behind = np.where(
            near, d[order] + rho_b[:, None] * np.sqrt(np.maximum(1 - s**2, 0)), np.inf
        )
        behind.sort(axis=1)
        count, rows = near.sum(1), np.arange(nb)
        mid_rank = (
            behind[rows, np.maximum(count - 1, 0) // 2] + behind[rows, count // 2 - (count == 0)]
        )
        d_b = np.where(count > 0, 0.5 * mid_rank, np.nan)  # the median of each row's finite ones
        zb = np.median(zeta[order], axis=1)
        a0, slope = _robust_lstsq(np.stack([np.ones_like(zb), -zb], 1), rho_b, size)
        ok = np.isfinite(d_b)
        if not (slope > 1e-3) or ok.sum() < 3:
            return None
        # The axis line: (mid, axis_d) = c0 + c1 zeta in the (e_w, e_d) plane.
        c0, c1 = np.linalg.lstsq(
            np.stack([np.ones(ok.sum()), zb[ok]], 1), np.stack([mid_b, d_b], 1)[ok], rcond=None
        )[0]
        if it == _WIDTH_ITERATIONS - 1:
            break
        u_new = u + c1[0] * e_w + c1[1] * e_d
        u_new = u_new / np.linalg.norm(u_new)
        if u_new @ u < math.cos(math.radians(20)):
            break  # a correction this large is not one: keep the last axis
        u = u_new
    zeta_apex = a0 / slope
    apex = (c0[0] + c1[0] * zeta_apex) * e_w + (c0[1] + c1[1] * zeta_apex) * e_d + zeta_apex * u
    return _cone_below(apex, u, zeta_apex, zeta, slope, size)


_CAP_TRIALS = 300
_CAP_TRIAL_POINTS = 1500
_CAP_MIN_FRACTION = 0.1
_CAP_PLANES = 8
_CAP_ROUNDNESS = 0.5


def _cone_from_cap(points, noise, size, rng):
    """The cone whose visible base disc is the image's largest round plane, or None.

    RANSAC for planes: three-point trials scored on a subsample; the best few, each refined
    by a fit to its inliers, are taken in turn until one holds _CAP_MIN_FRACTION of the
    points in a round patch (the two in-plane moments within _CAP_ROUNDNESS of each other:
    a disc, not the strip along a generatrix where a tangent plane of the lateral surface
    meets it). A cap seen faces the camera, so the axis points away from it; the disc's
    centre and radius come from the inliers' area-weighted moments (`_disc_moments`), and the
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
            centre, normal, moments = _plane_fit(points[inl])
        else:
            if moments[1] >= _CAP_ROUNDNESS * moments[2]:
                return _cone_on_cap(points, inl, normal, thr, size)
    return None


def _plane_fit(points):
    """Centroid, unit normal and the three second moments (ascending) of `points`."""
    centre = points.mean(0)
    q = points - centre
    moments, vecs = np.linalg.eigh(q.T @ q)
    return centre, vecs[:, 0], moments


def _disc_moments(disc, u):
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
    """`_cone_from_cap`'s cone, given the cap's inliers and the plane's normal."""
    # The lateral surface next to the rim lies within 3 noise levels of the plane too (40 of
    # 860 inliers on tests/test_fit.py's visible cap, all on one side, moving the centroid
    # 3% of r); the moments take the points within half that band, which keeps 87% of the
    # cap's (a symmetric loss) and moves it 0.6% of r.
    centre = points[inl].mean(0)
    inl = np.abs((points - centre) @ normal) < 0.5 * thr
    if inl.sum() < 20:
        return None
    centre, normal, _ = _plane_fit(points[inl])
    u = normal if normal @ centre > 0 else -normal
    base, r = _disc_moments(points[inl], u)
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
        w = _irls_weights(r - slope * z - rho, 1e-4 * size)
    if not (slope > 0 and np.isfinite(slope)):
        return None
    h = r / float(slope)
    return (base, u, h, r) if h > 1e-3 * size else None


def _initial_candidates(obs: _Observation, rng, capped: bool = True):
    """Starting cones (camera frame) from the depth image alone, to be ranked by cost.

    Axis candidates, each with both signs: the plane fit of the directions from the
    tangent-plane apex; the normal of the plane the normals lie on (n . u = sin(alpha));
    the points' principal directions. For each, `_cone_given_axis` (from the normals) and
    `_cone_from_widths` (from the silhouette's width) fill in the rest; the tangent-plane
    apex with its axis is a candidate of its own, and so is the cone on the image's largest
    plane taken as a visible cap (`_cone_from_cap`).
    """
    p, n, points_all, size = _surface_samples(obs, rng)
    if len(p) < _MIN_NORMALS:
        # A needle or a speck a pixel or two wide: no surface normals to start from (every
        # candidate below needs them), rather than a LinAlgError from an empty covariance.
        raise ValueError(
            f"`depth`: only {len(p)} of its {int(obs.valid.sum())} valid pixels have a "
            "measurable surface normal (the object is too thin or too small in the image) "
            "to derive a starting cone from; pass `init`."
        )
    candidates = [_cone_from_apex(_apex_from_tangent_planes(p, n, size), points_all, size)]
    u_g = candidates[0][1]
    # An open cone seen into its open end spoils the least-squares apex (`_apex_by_ransac`).
    # Only there: on capped cones the extra start changed which of two equally good ends a
    # solve reached, and at one of them a single rim pixel's depth, on the cap, dominated the
    # covariance (height std 23x the others' in one of tests/test_fit_noise.py's 50 draws).
    V = None if capped else _apex_by_ransac(p, n, size, rng)
    if V is not None:
        candidates.append(_cone_from_apex(V, points_all, size))
    axes = [u_g]
    cov_n = np.cov(n.T)
    axes.append(np.linalg.eigh(cov_n)[1][:, 0])
    axes.append(n.mean(0) / max(np.linalg.norm(n.mean(0)), 1e-12))
    evecs = np.linalg.eigh(np.cov(points_all.T))[1]
    axes += [evecs[:, 2], evecs[:, 0]]
    for a in axes:
        for u in (a, -a):
            u = u / np.linalg.norm(u)
            candidates.append(_cone_given_axis(p, n, points_all, u, size))
            # The same axis read from the silhouette's width instead of the normals: the
            # start that finds needles seen from the side and cones seen past their cap.
            candidates.append(_cone_from_widths(points_all, u, size))
    cap = _cone_from_cap(points_all, obs.noise, size, rng)
    if cap is not None:
        candidates += [cap, _cone_from_widths(points_all, cap[1], size)]
    return [c for c in candidates if c is not None and all(np.all(np.isfinite(x)) for x in c)]


def _distinct_starts(ranked, n, fields=lambda c: c):
    """The first `n` of `ranked` (best first; `fields(item)` gives `(base, axis, height,
    radius)`) that do not nearly repeat an earlier pick: the axes within 2 degrees, the apices
    within 2% of the height, heights and radii within 5%. Such twins (one axis found by two
    of the candidates' methods) end in the same minimum, and each would cost a refinement."""
    picked = []
    for cone in ranked:
        b, u, h, r = (np.asarray(x, np.float64) for x in fields(cone))
        u = u / np.linalg.norm(u)
        apex = b + h * u
        if not any(
            u @ u2 > math.cos(math.radians(2))
            and np.linalg.norm(apex - a2) < 0.02 * max(h, h2)
            and abs(h / h2 - 1) < 0.05
            and abs(r / r2 - 1) < 0.05
            for u2, a2, h2, r2 in picked
        ):
            picked.append((u, apex, float(h), float(r)))
            yield cone
            if len(picked) == n:
                return


def _to_world(camera: Camera, base_c, u_c):
    R = np.asarray(camera.R, np.float64)
    t = np.asarray(camera.t, np.float64)
    return R.T @ (base_c - t), R.T @ u_c


# ----------------------------------------------------------------------------- the driver


def _positive_number(name, value, what) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise ValueError(f"`{name}` must be {what}, got {value!r}.")
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"`{name}` must be {what}, got {value}.")
    return float(value)


def _check_arguments(camera, init, capped, max_steps, max_rounds) -> None:
    """Type and value checks of `fit_depth`'s arguments other than `depth`, before any work."""
    if not isinstance(camera, Camera):
        raise ValueError(f"`camera` must be a conefit.Camera, got {type(camera).__name__}.")
    if init is not None:
        if not isinstance(init, Cone):
            raise ValueError(f"`init` must be a conefit.Cone or None, got {type(init).__name__}.")
        if init.batch_shape != ():
            raise ValueError(
                f"`init` must be a single cone, got one with batch shape {init.batch_shape}."
            )
        leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(init)]
        # A Cone built by tree operations skips Cone's own checks; these are the ones a fit needs.
        if not all(np.all(np.isfinite(x)) for x in leaves) or not (
            float(init.height) > 0 and float(init.radius) > 0 and np.any(leaves[1] != 0)
        ):
            raise ValueError(
                "`init` must have finite fields, a non-zero axis and height, radius > 0."
            )
    if not isinstance(capped, (bool, np.bool_)):
        raise ValueError(f"`capped` must be True or False, got {capped!r}.")
    for name, value in (("max_steps", max_steps), ("max_rounds", max_rounds)):
        if (
            isinstance(value, (bool, np.bool_))
            or not isinstance(value, (int, np.integer))
            or value < 1
        ):
            raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")


def _check_fixed(fixed, init):
    if isinstance(fixed, str):
        fixed = (fixed,)
    try:
        fixed = tuple(fixed)
    except TypeError:
        raise ValueError(f"`fixed` must be a sequence of field names, got {fixed!r}.") from None
    unknown = [f for f in fixed if f not in FIELDS]
    if unknown:
        raise ValueError(f"`fixed` names unknown fields {unknown}; the fields are {list(FIELDS)}.")
    if fixed and init is None:
        raise ValueError(f"`fixed={fixed}` needs an `init` cone to take the fixed values from.")
    if len(set(fixed)) == len(FIELDS):
        raise ValueError("`fixed` holds every field: there is nothing to fit.")
    return fixed


def _robust_weights(kind, res):
    scale = max(1.4826 * float(np.median(np.abs(res))), 1e-12)
    x = np.abs(res) / scale
    if kind == "huber":
        k = 1.345
        return np.where(x <= k, 1.0, k / np.maximum(x, 1e-300))
    k = 2.385  # cauchy
    return 1 / (1 + (x / k) ** 2)


def fit_depth(
    depth,
    camera: Camera,
    *,
    init: Cone | None = None,
    fixed: Sequence[str] = (),
    capped: bool = True,
    robust: str | None = None,
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    max_rounds: int = 6,
    sigma: float = 1.0,
    silhouette_weight: float = 5e-5,
    noise: float | None = None,
    dtype=None,
    verbose: bool = False,
) -> FitResult:
    """Fit a cone to one depth image.

    **Arguments:**

    - `depth`: `(camera.height, camera.width)` camera-frame z in metres; 0, NaN and inf mark
      invalid pixels. Every valid pixel is taken to be on the cone: mask the background out
      (set it to 0) first. Invalid pixels inside the convex hull of the valid ones (dropouts,
      an occluder masked out) are taken as the cone's with their depth lost, not as
      background: a cone's silhouette is convex (`_enclosed`).
    - `camera`: the `Camera` that took it.
    - `init`: a starting `Cone`; `None` derives starts from the image (tangent planes through
      the apex; axes from the normals and the points' principal directions, each completed
      from the normals and from the silhouette's width; the largest round plane taken as the
      cap), ranks them by the fit's cost and refines the best until one explains the depth.
    - `fixed`: names of Cone fields (`"base"`, `"axis"`, `"height"`, `"radius"`) held at
      `init`'s values.
    - `capped`: whether the base disc is part of the object (False: an open cone).
    - `robust`: `None`, `"huber"` or `"cauchy"`: iteratively reweighted depth residuals,
      for outlier pixels.
    - `solver`: `None` or `"lm"` (Levenberg-Marquardt), `"gauss-newton"`, `"dogleg"`, or an
      optimistix least-squares solver.
    - `rtol`, `atol`: solver tolerances (optimistix's Cauchy test on both the parameters and
      the residuals), in units of the residual rms at the start of each round, with the
      parameters scaled so that a unit step changes the residuals by one rms: "stop when a
      step moves less than this fraction of the noise level". Default 1e-6 for float64
      residuals, 1e-3 for float32 (whose rounding of ~1e4 residuals leaves no finer level).
    - `max_steps`: solver steps per round.
    - `max_rounds`: at most this many rounds of (re-linearise the axis, re-scale, solve).
    - `sigma`: soft-silhouette edge width, pixels.
    - `silhouette_weight`: how many metres of depth residual a fully wrong silhouette pixel
      counts as (default 5e-5: a twentieth of a millimetre, small enough not to bias what the
      depth determines; the silhouette matters only along directions depth cannot see).
    - `noise`: the depth's noise level (standard deviation, metres) the fit is judged
      against: it is converged only where the depth residuals' rms is within 3x of it, and a
      depth that is a plane to within 1.5x of it is taken for a disc seen alone. It weighs no
      residual, but it also sets the thresholds that read the image against its noise (which
      points a start takes for the cap, and the disc's plane; which pixels of an open cone lie
      at an occlusion), so it can change the starts, and a start whose fit is refused is
      followed by the next one. `None` (the default)
      estimates it from the image: the spread of its pixel-to-pixel second differences,
      floored at the rounding of depths stored on a grid (a 16-bit PNG, a stereo sensor's
      disparity). Give it where the depth's errors are not independent from pixel to pixel,
      which that estimate misses: smoothed sensor depth, or a noise-free render of a
      triangle mesh, whose flat facets depart from the cone by up to r (1 - cos(pi / N))
      for N facets around (0.2 mm for a 64-facet mesh of radius 0.15 m) while their second
      differences are 0.
    - `dtype`: the floating dtype of the residual evaluation (default: `depth`'s if it is a
      float32/float64 array, else JAX's default float). The solver's own parameter vector is
      JAX's default float (float64 with `jax_enable_x64`), which works around optimistix
      0.1.0's dtype mismatch for float32 residuals under x64 and costs nothing (7 numbers).
    - `verbose`: print the solver's progress at every step.

    **Returns:** a `FitResult`.

    A capped cone whose depth image is a plane to within its noise (`_planar`; from 300 valid
    pixels up) is its base disc seen alone: the fit is then the disc's (base, the axis pointing
    away from the camera, radius) with the height held below the tallest that keeps the
    lateral surface hidden (`init`'s, if lower), and `unidentified` names the height; with
    `fixed=("height",)` the given height is used and the fit can converge. Where the disc does
    not explain the image, the cone's own starts follow; a planar image then leaves the axis
    and height unidentified only where the fitted apex is not seen outside the rim's ellipse
    (`_planar_ambiguous`: a thin needle seen from the side can be a plane to within its noise).
    """
    _check_arguments(camera, init, capped, max_steps, max_rounds)
    fixed = _check_fixed(fixed, init)
    if robust not in (None, "huber", "cauchy"):
        raise ValueError(f"`robust` must be None, 'huber' or 'cauchy', got {robust!r}.")
    sigma = _positive_number("sigma", sigma, "a positive number of pixels")
    silhouette_weight = _positive_number(
        "silhouette_weight", silhouette_weight, "positive (metres)"
    )
    if dtype is None:
        dt = getattr(depth, "dtype", None)
        dtype = dt if dt in (np.float32, np.float64) else jnp.result_type(float)
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        dtype = jnp.dtype(jnp.float32)
    param_dtype = jnp.result_type(float)
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    solver_ = _make_solver(
        solver, tol if rtol is None else rtol, tol if atol is None else atol, verbose, dtype
    )

    obs = _observe(depth, camera, sigma, capped, _check_noise(noise))
    n_valid = int(obs.valid.sum())
    if n_valid < 20:
        raise ValueError(f"`depth` has {n_valid} valid pixels; a cone fit needs at least 20.")

    rng = np.random.default_rng(0)
    free = (
        ("base" not in fixed),
        ("axis" not in fixed),
        ("radius" not in fixed),
        ("height" not in fixed),
    )
    # Coarse to fine: rank the starts and take the first round on about _COARSE_PIXELS
    # pixels, then refine on all of them (the first round from a rough start takes most steps).
    stride = max(1, n_valid // _COARSE_PIXELS)
    coarse = _make_data(obs, camera, dtype, None, capped, silhouette_weight, sigma, stride)
    data = _make_data(obs, camera, dtype, None, capped, silhouette_weight, sigma)
    _jit_cache.before_compiling(coarse, data)
    coarse_real = _n_real_host(coarse)
    # The base disc seen alone (see `_disc_height_bound`): the disc's start first, with the
    # height held below what would show the lateral surface (the user's, if fixed). Not below
    # _MIN_CONVERGED_PIXELS: there the noise estimate is mostly the surface's own curvature,
    # and a needle of 87 pixels passed `_planar` (bench_init scene 112). `_planar` with the
    # refit lets outliers through, and with them cones whose lateral surface covers under a
    # tenth of the pixels (bench_init scenes 3, 30, 32, 88: in view by 1.6-5.9 degrees): where
    # the disc does not explain the image, the usual starts follow.
    disc_attempts = []
    if _disc_seen_alone(obs, n_valid, capped):
        base_c, u_c, r0 = _disc_start(obs, camera, init)
        if "axis" in fixed:
            u_c = np.asarray(camera.R, np.float64) @ np.asarray(init.direction, np.float64)
        bound = _disc_height_bound(base_c, u_c, r0)
        base_w, u_w = _to_world(camera, base_c, u_c)
        disc_cone = lambda h: _make_cone(
            *(jnp.asarray(x, param_dtype) for x in (base_w, u_w, h, r0))
        )
        if "height" in fixed:
            disc_attempts = [(disc_cone(float(init.height)), free, None, "disc")]
        else:
            h0 = min(r0 if init is None else float(init.height), _DISC_HEIGHT_FRACTION * bound)
            disc_attempts = [(disc_cone(h0), free[:3] + (False,), bound, "disc")]
            if math.isfinite(bound) and robust is None:
                # `_planar` drops the worst 10% of the residuals: a sliver of lateral surface
                # seen just past the rim passes it, and then fixes the height, a little above
                # the bound (bench_init scene 179, in view by 0.5 degrees). Not for robust
                # fits, which cannot tell a sliver's few pixels from outliers: with 5% of a
                # disc's pixels at random depths, this start "converged" on a cone 6x too tall
                # with the radius 1.2 pixel footprints off.
                disc_attempts.append((disc_cone(_DISC_SLIVER_HEIGHT * bound), free, None, "sliver"))

    coarse_lins = {}  # `_jacobian` on `coarse` at each ranked candidate's start, by id(candidate)

    def usual_attempts():
        """The candidates' starts (or `init`), formed only when needed."""
        if init is not None:
            yield jax.tree.map(lambda x: jnp.asarray(x, param_dtype), init), free, None, "usual"
            return
        # Rank the candidates by the fit's own cost at their start (trimmed of the worst 10%
        # of residuals for robust fits, so that outliers do not choose the start).
        ranked = []
        for base_c, u_c, h, r in _initial_candidates(obs, rng, capped):
            base_w, u_w = _to_world(camera, base_c, u_c)
            cand = _make_cone(*(jnp.asarray(x, param_dtype) for x in (base_w, u_w, h, r)))
            model = _Model(cand, _tangent_basis(cand.direction), free)
            # From `_jacobian` on the coarse pixels, which their round compiles anyway: a
            # residuals-only program would be one more compile (1.2-2 s of a first fit, and
            # most calls on images of varied objects are first calls of their padded size:
            # 151 of bench_init's 200), for 0.6 ms a candidate less.
            # Kept: the coarse round of the start that wins begins from it.
            coarse_lins[id(cand)] = lin = _jacobian(model, coarse, _initial_at(model, param_dtype))
            res = np.asarray(lin[1], np.float64)
            if robust is not None:
                res = np.sort(res**2)[: int(0.9 * len(res))]
            cost = float(np.sum(res**2))
            if math.isfinite(cost):
                ranked.append((cost, len(ranked), cand))
        if not ranked:
            raise ValueError(
                "`depth`: no starting cone could be derived from the image; pass `init`."
            )
        ranked = [c for _, _, c in sorted(ranked, key=lambda x: x[:2])]
        starts = list(
            _distinct_starts(
                ranked, _MAX_STARTS, lambda c: (c.base, c.direction, c.height, c.radius)
            )
        )
        yield from ((start, free, None, "usual") for start in starts)

    def attempts():
        yield from disc_attempts
        yield from usual_attempts()

    def solve(solver, model, d, lin=None):
        """(theta, result, steps, cost0, cost1, lin) of a round on `d` from `model`'s start,
        `lin` `_jacobian` at theta where the solver formed it (else None).

        Levenberg-Marquardt (the default) runs from the host around `_jacobian`, the
        executable the polish, the covariance and the rounds' starts use: a solve compiled
        as a program of its own cost about 8 s of a first fit's compiling, once for the
        coarse pixels and once for all of them (`_solvers.levenberg_marquardt_on_host`, the
        same iterates). Other solvers run inside `_solve`. Both start from `lin`, `_jacobian`
        at this start, where the caller has it (the ranking's, the last round's end)."""
        theta0 = _initial_at(model, param_dtype)
        lin = _jacobian(model, d, theta0) if lin is None else lin
        if isinstance(solver, _solvers.LevenbergMarquardt):
            linearise = lambda theta: _jacobian(model, d, theta)
            n_real = coarse_real if d is coarse else _n_real_host(d)
            return _solvers.levenberg_marquardt_on_host(
                linearise, theta0, lin, n_real, solver, max_steps
            )
        return _solve(solver, model, d, theta0, max_steps, lin[:2]) + (None,)

    def robust_weights_at(cone, free, d):
        """`robust`'s weights of the depth residuals of `cone` on `d` (each divided by its
        weight in `d`: the depth misfit itself)."""
        at = _Model(cone, _tangent_basis(cone.direction), free)
        res = np.asarray(_residuals_at(at, d, _initial_at(at, param_dtype)))
        return _robust_weights(
            robust, res[:n_valid] / np.maximum(np.asarray(d.depth_w)[:n_valid], 1e-300)
        )

    def refine(start, free, weights=None):
        """Coarse round, then rounds on every pixel: re-linearise the axis and re-scale the
        parameters at the last solution, and (robust fits) re-weight, until a round no
        longer lowers the cost by `progress`, or a Gauss-Newton step from its end promises
        less than the solver would act on (`_gauss_newton_gain`). A round can stop early
        when Levenberg-Marquardt's damping makes its steps tiny without being at a minimum
        (the Cauchy test cannot tell the two apart); the next round starts undamped.

        `weights`: robust weights to start from (then no coarse round: the start is taken to
        be close already, and the coarse data are unweighted).

        Returns (cone, robust weights, data, steps, result, lin): `lin` is `_jacobian` at the
        cone where the last test formed it, else None."""
        steps, result = 0, optx.RESULTS.successful
        progress = 1e-10 if dtype == jnp.float64 else 1e-5
        current, full = start, data
        if weights is not None:
            full = _make_data(obs, camera, dtype, weights, capped, silhouette_weight, sigma)
        n_real = _n_real_host(data)

        def accept(model, theta, cost0, cost1):
            if np.all(np.isfinite(np.asarray(theta))) and float(cost1) <= float(cost0):
                c = _cone_of(model, theta)
                return _make_cone(c.base, c.axis, c.height, c.radius)
            return None

        coarse_done = stride > 1 and weights is None
        if coarse_done:
            model = _Model(current, _tangent_basis(current.direction), free)
            theta, _, n, cost0, cost1, _ = solve(solver_, model, coarse, coarse_lins.get(id(start)))
            steps += int(n)
            current = accept(model, theta, cost0, cost1) or current
        lin = None  # `_jacobian` at `current` on `full`, where the stopping test below formed it
        for k in range(max_rounds):
            model = _Model(current, _tangent_basis(current.direction), free)
            # A round after the first starts next to the minimum: undamped (see `_solvers`).
            warm = k > 0 or coarse_done
            solver_k = _solvers.with_initial_step(solver_, _WARM_STEP_SIZE) if warm else solver_
            theta, result, n, cost0, cost1, lin_end = solve(solver_k, model, full, lin)
            lin = None
            steps += int(n)
            cost0, cost1 = float(cost0), float(cost1)
            accepted = accept(model, theta, cost0, cost1)
            current = accepted or current
            if robust is not None:
                weights = robust_weights_at(current, free, full)
                full = _make_data(obs, camera, dtype, weights, capped, silhouette_weight, sigma)
                if k < 2:
                    continue
            if not (cost0 - cost1 > progress * cost0):
                break
            if robust is None and k + 1 < max_rounds:
                # Where a Gauss-Newton step from the round's end would lower the loss by less
                # than the solver acts on (`_MIN_REDUCTION`, in units of the residuals' mean
                # square there), another round would end where this one did, and the round
                # that would find that out (2-7 steps, 10-20% of a fit) is skipped. The
                # linearisation is the one the fit ends with (or the polish's first pass);
                # otherwise it is the next round's start.
                at = _Model(current, _tangent_basis(current.direction), free)
                theta_at = _initial_at(at, param_dtype)
                if accepted is not None and lin_end is not None:
                    lin = _rebased(lin_end, model, theta, at, theta_at)
                else:
                    lin = _jacobian(at, full, theta_at)
                if (
                    0.5 * _gauss_newton_gain(*lin[2:]) * n_real
                    <= _MIN_REDUCTION[dtype == jnp.float32] * cost1
                ):
                    return current, weights, full, steps, result, lin
        return current, weights, full, steps, result, None

    # Multi-start only when needed: a fit whose depth residuals are not noise-like (see
    # `_misfit`) was caught in a wrong minimum; the next-ranked start gets its chance.
    steps = 0
    tried = []
    allowed_wrong = _allowed_wrong(n_valid)
    for start, free_k, bound_k, kind in attempts():  # (`free` itself is read by `usual_attempts`)
        weights0 = None
        if bound_k is not None and robust is not None:
            # The disc's start (a trimmed plane fit) is close: weigh its residuals before the
            # first round, which unweighted was dragged off by the outliers it then kept
            # (5% of the pixels at random depths: the disc 7000 pixels off).
            weights0 = robust_weights_at(start, free_k, data)
        current, weights, full, n, result, lin = refine(start, free_k, weights0)
        steps += n
        # Linearised at the solution (delta = 0): the misfit test now, the covariance below.
        model = _Model(current, _tangent_basis(current.direction), free_k)
        theta, J, res = _polished_jacobian(model, full, _initial_at(model, param_dtype), lin)
        J, res = np.asarray(J, np.float64), np.asarray(res, np.float64)
        current = _cone_of(model, theta)
        # The weights the residuals were formed with (robust ones, and 0 on `_occluding` pixels).
        misfit = _misfit(res[:n_valid], np.asarray(full.depth_w, np.float64)[:n_valid], obs.noise)
        wrong = (
            _disagreement(current, camera, obs.valid, capped, (obs.dist_out, obs.dist_in))
            if np.all(np.isfinite(res))
            else 0
        )
        bad = misfit > _MISFIT_LIMIT or wrong > allowed_wrong
        tried.append(
            (
                bad,
                float(np.sum(res**2)),
                len(tried),
                (model, full, theta, J, res, free_k, bound_k, kind),
                result,
                misfit,
                wrong,
            )
        )
        # Below _MIN_CONVERGED_PIXELS the misfit test cannot tell a wrong minimum from noise
        # (the noise estimate is the surface's curvature there), so every start is refined and
        # the least cost kept: a small object's depth cost has minima a pixel's crossing apart
        # (bench_init scene 91, 24 pixels: 2.0 mm rms from the first start, 0.83 mm from the
        # truth or from a later start). 0.1-0.4 s instead of 0.07 s for such objects.
        if not bad and n_valid >= _MIN_CONVERGED_PIXELS:
            break
    _, _, _, (model, data, theta, J, res, free_k, disc_bound, kind), result, misfit, wrong = min(
        tried, key=lambda x: x[:3]
    )

    # Covariance and verdict at the solution.
    nd = len(data.depth_obs)
    Jc, cone_out = _cone_jacobian(model, theta)
    if disc_bound is not None:
        # The bound at the fitted disc, for the message.
        R, t = np.asarray(camera.R, np.float64), np.asarray(camera.t, np.float64)
        disc_bound = _disc_height_bound(
            R @ np.asarray(cone_out.base, np.float64) + t,
            R @ np.asarray(cone_out.direction, np.float64),
            float(cone_out.radius),
        )
    std_cone, converged, message, rms, unidentified = _outcome(
        J,
        res,
        Jc,
        cone_out,
        np.asarray(data.depth_w, np.float64),
        np.asarray(data.band_w) > 0,
        nd,
        free_k,
        silhouette_weight,
        result,
        misfit,
        wrong,
        n_valid,
        kind == "usual" and _planar_ambiguous(obs, cone_out, camera),
        disc_bound,
        (obs.noise, obs.noise_given),
    )
    return _fit_result(cone_out, std_cone, converged, message, steps, rms, unidentified)


def _gauss_newton_gain(JtJ, Jtr) -> float:
    """How much a Gauss-Newton step from the normal equations (J^T J, J^T residuals) would
    lower the sum of squares, |J d|^2 for d = argmin |res + J d|: the gradient in the model's
    own metric, 0 at a stationary point. Columns scaled to unit norm; directions below 1e-12
    of the largest eigenvalue of the scaled J^T J (none seen by the data) contribute nothing.
    From `_jacobian`'s products, not J: scaling and squaring the 640x480 J on the host took
    3 ms a fit."""
    G, Jtr = np.asarray(JtJ, np.float64), np.asarray(Jtr, np.float64)
    if not (np.all(np.isfinite(G)) and np.all(np.isfinite(Jtr))):
        return math.inf
    norms = np.sqrt(np.maximum(np.diag(G), 0))
    inv = 1 / np.where(norms > 0, norms, 1)
    lam, V = np.linalg.eigh(G * np.outer(inv, inv))
    g = V.T @ (Jtr * inv)
    seen = lam > 1e-12 * max(float(lam[-1]), 0.0)
    return float(np.sum(g[seen] ** 2 / lam[seen]))


def _fit_result(cone, std, converged, message, steps, rms, unidentified) -> FitResult:
    """A single-image FitResult (`fit_depth`, `fit_masks`), its cone rebuilt from its fields."""
    return FitResult(
        cone=_make_cone(
            *(jnp.asarray(x) for x in (cone.base, cone.axis, cone.height, cone.radius))
        ),
        std=std,
        converged=converged,
        message=message,
        steps=steps,
        rms=rms,
        unidentified=unidentified,
    )


def _verdict(finite, result, misfit, wrong, allowed_wrong, n_valid, unidentified, noise=None):
    """(ok, message) of a fit from its checks, in order of precedence; shared by `fit_depth`
    and `fit_depth_batch`. `ok` is the solver's success less the checks that failed; the fit
    is converged when it is ok and nothing is unidentified. `noise`: None, or (the noise
    level `misfit` is in units of, in metres; whether the caller gave it)."""
    ok = bool(result == optx.RESULTS.successful)
    if not finite:
        ok = False
        message = "the fit diverged to a degenerate cone; try an `init`"
    elif not ok:
        message = "solver stopped: " + _result_message(result)
    elif misfit > _MISFIT_LIMIT:
        ok = False
        level, given = (None, False) if noise is None else noise
        # A range image (distance along unit rays, what many ray tracers return) passed as z:
        # 3.5-6x with 1 mm noise on bench_fit's scenes, the apex 6-10 mm off.
        causes = [
            "a wrong local minimum",
            "outliers (try robust='huber')",
            "pixels that are not on the cone",
            "depth that is not camera-frame z (a distance along each ray)",
        ]
        if given:
            level_is = f"the given noise level ({_mm(level)})"
        else:
            # The estimate sees only what changes from pixel to pixel: a surface that is not
            # quite a cone (a triangle mesh's flat facets) or smoothed depth leaves residuals
            # far above it at the right cone (a noise-free 64-facet mesh: 180x).
            level_is = "the image's own noise level" + (
                "" if level is None else f" ({_mm(level)}, estimated from the image)"
            )
            causes.append(
                "depth errors that this estimate does not see (a triangle mesh's flat facets, smoothed "
                "depth: pass `noise`, the depth error to accept, in metres)"
            )
        message = (
            f"the depth residuals are {misfit:.1f}x {level_is}: "
            + ", ".join(causes[:-1])
            + ", or "
            + causes[-1]
        )
    elif wrong > allowed_wrong:
        ok = False
        message = (
            f"the fitted cone's silhouette and the valid pixels disagree on {wrong} pixels more "
            "than 1.5 px from the image's edge of the object: a wrong local minimum (try an "
            "`init`), or valid pixels that are not one whole cone"
        )
    elif n_valid < _MIN_CONVERGED_PIXELS and misfit > _SMALL_MISFIT_LIMIT:
        # The misfit test needs the image's noise level, estimated from second differences;
        # on an object this few pixels across those are dominated by the surface's own
        # curvature at the pixel scale, so a wrong minimum passes it (measured: a 31-pixel
        # cone fitted with a 7-sigma wrong axis, misfit 0.37). Only a fit that explains the
        # depth far better than that estimate is trusted.
        ok = False
        of = "given" if noise is not None and noise[1] else "image's estimated"
        message = (
            f"only {n_valid} valid pixels, too few to tell a wrong local minimum from noise "
            f"(depth residuals {misfit:.2g}x the {of} noise level); pass `init`"
        )
    elif unidentified:
        message = "the image does not determine " + ", ".join(unidentified)
    else:
        message = "converged"
    return ok, message


def _mm(metres) -> str:
    return f"{1e3 * metres:.3g} mm"


# A band pixel "sees the rim" when its soft mask changes by more than this per unit of
# log(height) (the rim then moves by a pixel or more per few percent of height); fewer than
# _MIN_RIM_PIXELS such pixels and the height is not taken as determined.
_RIM_SENSITIVITY = 1.0
_MIN_RIM_PIXELS = 20


def capped_hidden_slide(J, nd, silhouette_weight, G_depth) -> bool:
    """Whether the depth residuals leave log h (the last parameter) to the silhouette and
    fewer than _MIN_RIM_PIXELS band pixels respond to it. `G_depth`: J^T J of the depth and
    gap rows (J[:2 nd]), whose diagonal holds their columns' squared norms."""
    diag = np.maximum(np.diag(G_depth), 0)
    depth_info = math.sqrt(diag[-1]) / max(math.sqrt(float(np.sum(diag[:-1]))), 1e-300)
    sees_rim = np.abs(J[2 * nd :, -1]) / silhouette_weight > _RIM_SENSITIVITY
    return depth_info < 1e-6 and int(sees_rim.sum()) < _MIN_RIM_PIXELS


def _inf_fields(std: Cone, names) -> Cone:
    fields = {k: jnp.asarray(getattr(std, k)) for k in FIELDS}
    for k in names:
        fields[k] = jnp.full_like(fields[k], jnp.inf)
    return _make_cone(*(fields[k] for k in FIELDS))


# A fit whose rendered mask disagrees with the valid pixels on more than this many pixels (or
# this fraction of them), counting only pixels over 1.5 px from the observed edge (the
# pixel grid's and the depth sensor's own edge uncertainty), is a wrong minimum.
_MAX_WRONG_PIXELS = 10
_MAX_WRONG_FRACTION = 0.01

_render_mask_jit = jax.jit(render_mask, static_argnames="capped")


def _allowed_wrong(n_valid) -> float:
    return max(_MAX_WRONG_PIXELS, _MAX_WRONG_FRACTION * n_valid)


def _disagreement(cone, camera, mask, capped, distances=None) -> int:
    """Pixels where the cone's rendered mask and the observed `mask` (here: the valid pixels)
    disagree more than 1.5 px from the observed edge. The misfit test sees only the valid pixels' depths and the band
    only pixels near the observed edge: a needle fitted with its axis flipped (apex where
    the base is) explained both to 3x the noise on small images (benchmarks/bench_init.py,
    scenes 11, 24 and 64) while its rendered silhouette covered other pixels."""
    fit = np.asarray(_render_mask_jit(cone, camera, capped=capped))
    if distances is None:
        m = mask.astype(np.uint8)
        distances = (
            cv2.distanceTransform(1 - m, cv2.DIST_L2, 5),
            cv2.distanceTransform(m, cv2.DIST_L2, 5),
        )
    # Of `mask`'s outside and inside; `_observe` has them of the valid pixels and the invalid
    # ones they enclose (`_enclosed`), which count neither way.
    d_out, d_in = distances
    return int(np.sum(fit & (d_out > 1.5)) + np.sum(~fit & mask & (d_in > 1.5)))


# `_depth_step`: the most levels a grid of depth steps is taken for (a 16-bit image's), the
# points it reads, and how far (in steps) a depth may lie from the grid.
_STEP_MAX_LEVELS = 65536
_STEP_SAMPLES = 20000
_STEP_TOLERANCE = 0.02


def _depth_step(z) -> float:
    """The rounding step of depths `z` (valid, > 0) stored on a grid, or 0 if they are not on
    one: a grid of depth (a 16-bit PNG read with a depth scale s: step 1 / s), or of inverse
    depth (a stereo sensor's disparity d = f B / z rounded to 1/k pixel: steps of z^2 / (k f B)
    in depth, taken at the median depth). See `_grid_step`."""
    z = np.asarray(z, np.float64)
    if len(z) > _STEP_SAMPLES:
        z = z[:: len(z) // _STEP_SAMPLES]
    step = _grid_step(z)
    if step == 0 and len(z) and np.all(z > 0):
        inverse = _grid_step(1 / z)
        step = inverse * float(np.median(z)) ** 2
    return step


def _grid_step(z) -> float:
    """The step q of the grid the values `z` lie on, every one of them a + k q for an integer
    k (k up to 65535), or 0 if they are not on one. The step is read from the gaps between
    distinct values: their mean among those under 1.5x the least (a float32 copy rounds each
    level by up to 6e-8 relative, 1e-4 of a millimetre step at 1 m and 1e-3 of a 0.1 mm one;
    the mean of adjacent gaps telescopes, where their median is off by one rounding), then a
    line through (k, level) fixes it; the levels must lie within _STEP_TOLERANCE steps of that
    line. Values with float noise have a least gap near their rounding, and more than 65536
    such gaps across their span: 0."""
    levels = np.unique(z)
    if len(levels) == 2 and len(z) >= 20:
        return float(levels[1] - levels[0])  # a flat patch square to the view, in two steps
    if len(levels) < 3:
        return 0.0
    gaps = np.diff(levels)
    gap = float(gaps.min())
    span = float(levels[-1] - levels[0])
    if not (gap > 0 and span / gap < _STEP_MAX_LEVELS):
        return 0.0
    q0 = float(np.mean(gaps[gaps < 1.5 * gap]))
    k = np.round((levels - levels[0]) / q0)
    q, a = np.polyfit(k, levels, 1)
    if not q > 0:
        return 0.0
    off = np.abs(levels - (a + q * k)) / q
    return float(q) if float(off.max()) < _STEP_TOLERANCE else 0.0


def _image_noise(depth, valid) -> float:
    """The depth image's own noise level, from second differences along rows and columns
    (var(z[i-1] - 2 z[i] + z[i+1]) = 6 sigma^2 for white noise on a surface whose curvature
    is negligible at the pixel scale), with a median against edges and creases."""
    d2 = []
    for z, v in ((depth, valid), (depth.T, valid.T)):
        ok = v[:, :-2] & v[:, 1:-1] & v[:, 2:]
        d2.append((z[:, :-2] - 2 * z[:, 1:-1] + z[:, 2:])[ok])
    d2 = np.concatenate(d2)
    return 1.4826 * float(np.median(np.abs(d2))) / math.sqrt(6) if len(d2) else 0.0


def _misfit(res, weights, noise) -> float:
    """rms of the depth residuals over the image's own noise level (`_image_noise`): about 1
    (or less, for noise-free images) when the model explains the data; a wrong minimum leaves
    residuals far above the noise. Robust fits count only the pixels they kept."""
    res = np.asarray(res, np.float64)
    if weights is not None:
        keep = np.asarray(weights) > 0.5
        res = res[keep] / np.sqrt(np.asarray(weights)[keep])
    if len(res) == 0:
        return np.inf
    rms = float(np.sqrt(np.mean(res**2)))
    floor = 1e3 * np.finfo(np.float32).eps * float(np.median(np.abs(res)) + 1e-300)
    return rms / max(noise, floor, 1e-300)


# Depth explained by a plane to within this many times the image's noise (`_misfit`) is a disc
# seen alone (or any flat patch): a flat cone of any small height fits it as well as the cap
# of any cone, so neither the height nor which way the axis points is determined.
_PLANE_MISFIT = 1.5
_PLANE_SAMPLES = 6000


def _planar(obs: _Observation, refit: bool = False) -> bool:
    """Whether a plane explains the valid depths as well as noise allows (see _PLANE_MISFIT):
    the plane of least perpendicular distance through a subsample of the points (`refit`:
    then refitted to the 90% nearest it), its depth along each pixel's ray, and the rms of the
    90% smallest depth residuals. Both answers come from one pass (the refit's first plane is
    the plain test's), kept on `obs`: `fit_depth` asks for both."""
    if obs.planar is None:
        obs.planar = _plane_tests(obs)
    return obs.planar[refit]


def _plane_tests(obs: _Observation) -> tuple[bool, bool]:
    """`_planar(obs)` and `_planar(obs, refit=True)`."""
    vi, ui = np.nonzero(obs.valid)
    if len(vi) < 3:
        return False, False
    step = max(1, len(vi) // _PLANE_SAMPLES)
    vi, ui = vi[::step], ui[::step]
    z = obs.depth[vi, ui]
    rays = np.stack([obs.ray_x[vi, ui], obs.ray_y[vi, ui], np.ones_like(z)], 1)
    p = rays * z[:, None]
    keep = np.ones(len(z), bool)
    out = []
    for _ in range(2):
        # The refit: a second fit to the 90% of the points nearest the first plane, as outlier
        # depths (5% of the pixels at random depths) tilt a least-squares plane; it passes a
        # cone whose lateral surface covers under a tenth of the pixels too.
        centre = p[keep].mean(0)
        n = np.linalg.svd(p[keep] - centre, full_matrices=False)[2][2]
        along = rays @ n
        if not np.all(np.abs(along) > 1e-12):
            break  # a plane through the camera: not a plane seen
        res = np.abs(z - (centre @ n) / along)
        keep = res <= np.quantile(res, 0.9)
        best = np.sort(res)[: max(1, int(0.9 * len(res)))]
        out.append(bool(_misfit(best, None, obs.noise) <= _PLANE_MISFIT))
    return tuple(out + [False] * (2 - len(out)))


@eqx.filter_jit
def _apex_outside_rim(cone, camera):
    """How far (ideal pixels) the apex's image lies outside the rim's ellipse, max over
    720 directions of n.a - h_E(n) (negative inside)."""
    dtype = camera.fx.dtype
    sil = _silhouette(cone, camera, dtype)
    th = jnp.arange(720, dtype=dtype) * (2 * jnp.pi / 720)
    n = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    nSn = jnp.einsum("ki,ij,kj->k", n, sil["S"], n)
    h_e = n @ sil["c"] + jnp.sqrt(jnp.maximum(nSn, 0))
    return jnp.where(sil["in_front"], jnp.max(n @ sil["a"] - h_e), jnp.inf)


# An apex whose image lies within this many pixels of the inside of the rim's ellipse is not
# seen: the silhouette is (up to the pixels) the ellipse alone (`_planar_ambiguous`; `fit_masks`
# asks it of every view).
_APEX_SEEN_PX = 2.0


def _planar_ambiguous(obs: _Observation, cone, camera: Camera) -> bool:
    """Whether the image leaves a fitted cone's axis and height undetermined because its depth
    is a plane (`_planar`; see `_outcome`): a flat cone of small height and the cap of a tall one
    fit such depth alike, and both outline the rim's ellipse. Not where the fitted cone's apex
    is seen outside that ellipse (by more than _APEX_SEEN_PX): the outline then has the apex's
    vertex, which neither explains, and the silhouette fixes the axis and the height. A needle
    seen from the side, 10 mm thick at 0.55 m (1125 pixels), is a plane to within its noise; so
    is, open, the same needle (`capped=False`, where no disc start is tried at all)."""
    if not _planar(obs):
        return False
    seen = float(_apex_outside_rim(cone, camera))
    return not (math.isfinite(seen) and seen > _APEX_SEEN_PX)


def _disc_seen_alone(obs: _Observation, n_valid: int, capped: bool) -> bool:
    """Whether `fit_depth` tries the disc's starts first (see there): a capped cone, at least
    _MIN_CONVERGED_PIXELS valid pixels, and a plane by `_planar`'s refitted test."""
    return capped and n_valid >= _MIN_CONVERGED_PIXELS and _planar(obs, refit=True)


# ----------------------------------------------------------------------------- a disc seen alone
#
# A planar depth image of a capped cone (`_planar`) is its base disc seen from past the base
# plane, the lateral surface hidden behind it. The disc fixes the base centre, the axis line
# and the radius; which way the axis points is fixed too, bar a cone flat to within the noise
# (one pointing at the camera would show its lateral surface, curved by its height); the height
# is not fixed at all, except from above: a taller cone would show its lateral surface past the
# rim (`_disc_height_bound`). Fitting all four lets the solver wander along that free height
# (bench_init: 21 of 200 scenes, 9 of them ended in wrong minima with the radius 7-180% off);
# `fit_depth` fits the disc with the height held below the bound and says the height is not
# determined.

# The held height as a fraction of `_disc_height_bound` (its lateral surface then stays hidden
# with a margin), and at most the radius (a 45-degree cone) where the bound is far above it.
_DISC_HEIGHT_FRACTION = 0.5
# The second start where the held disc leaves residuals (a sliver of lateral surface): height
# free, just above the bound, so that the sliver is in the model's view from the start.
_DISC_SLIVER_HEIGHT = 1.05


def _disc_height_bound(base_c, u_c, r) -> float:
    """The tallest cone on this disc (camera frame, the camera at the origin, `u_c` pointing
    away from it) whose lateral surface the camera does not see: the camera must be inside the
    cone's nappe continued past the base. With the camera a distance a behind the base plane
    and b off the axis, that is b / (a + h) <= r / h, so h <= r a / (b - r) when b > r, and
    any height when the camera is within the disc's cylinder (b <= r)."""
    c = np.asarray(base_c, np.float64)
    u = np.asarray(u_c, np.float64)
    a = float(u @ c)
    b = float(np.linalg.norm(c - a * u))
    return r * a / (b - r) if b > r and a > 0 else math.inf


def _disc_start(obs: _Observation, camera: Camera, init):
    """(base, axis, radius) in the camera frame, the axis pointing away from the camera: from
    `init` (its axis turned away) or, without one, from the valid pixels: a plane fit (refitted
    to the points within 3 noise levels of it, or while those are under half, to the 90%
    nearest it) and the disc's area-weighted moments over those points (`_disc_moments`)."""
    if init is not None:
        R = np.asarray(camera.R, np.float64)
        t = np.asarray(camera.t, np.float64)
        base = R @ np.asarray(init.base, np.float64) + t
        u = R @ np.asarray(init.direction, np.float64)
        return base, (u if u @ base > 0 else -u), float(init.radius)
    vi, ui = np.nonzero(obs.valid)
    step = max(1, len(vi) // (4 * _PLANE_SAMPLES))
    vi, ui = vi[::step], ui[::step]
    z = obs.depth[vi, ui]
    points = np.stack([obs.ray_x[vi, ui] * z, obs.ray_y[vi, ui] * z, z], 1)
    size = float(np.linalg.norm(points.max(0) - points.min(0)))
    keep = np.ones(len(points), bool)
    for _ in range(4):
        centre, normal, _ = _plane_fit(points[keep])
        off = np.abs((points - centre) @ normal)
        kept = off < max(3 * obs.noise, 1e-6 * size)
        # Until the plane is near the disc (outlier depths tilt the first fits), the 90%
        # nearest it, as in `_planar`.
        keep = kept if kept.sum() >= 0.5 * len(points) else off <= np.quantile(off, 0.9)
    centre, normal, _ = _plane_fit(points[keep])
    u = normal if normal @ centre > 0 else -normal
    base, r = _disc_moments(points[keep], u)
    return base, u, r


def _disc_message(unidentified, bound) -> str:
    limit = "any height" if not math.isfinite(bound) else f"any height below {bound:.4g} m"
    others = [f for f in unidentified if f != "height"]
    also = f"; nor does it determine {', '.join(others)}" if others else ""
    return (
        "the depth is a plane to within its noise: the camera sees the base disc alone, which fixes the base, "
        f"the axis (pointing away from the camera) and the radius; it does not determine the height ({limit} "
        "hides the lateral surface behind the disc; a cone pointing at the camera would have to be flat to within "
        f"the noise){also}; pass `init` with fixed=('height',) to fit the rest at a known height"
    )


def _result_message(result) -> str:
    for name in ("max_steps_reached", "nonlinear_max_steps_reached"):
        if result == optx.RESULTS._name_to_item[name]:
            return "the maximum number of steps was reached"
    if result == optx.RESULTS.nonlinear_divergence:
        return "the iteration diverged"
    return "non-finite values or a singular linear system"


def _unit_diagonal_scale(M) -> np.ndarray:
    """1 / sqrt(diag(M)), 0 where the diagonal is not positive: M * d[:, None] * d[None, :] has a
    unit diagonal (where it carries anything)."""
    a = np.diag(M)
    return np.where(a > 0, 1 / np.sqrt(np.where(a > 0, a, 1)), 0.0)


def _field_covariance(fisher, Jc, cone, free, sandwich=None):
    """Covariance of the Cone's fields from the parameters' Fisher information, and the
    fields the data do not determine. `sandwich`: None, or (A, B) for the covariance
    A^-1 B A^-1 on the determined subspace (see `_outcome`); `fisher` then decides only which
    directions are determined.

    A parameter direction is undetermined when it carries no information (a zero diagonal
    entry) or is a linear combination of others (an eigenvalue of the correlation matrix,
    the Fisher matrix scaled to unit diagonal, below eps^0.75), or when the standard
    deviation it leaves a field exceeds a quarter of the cone's size (a quarter radian for
    the axis). The correlation scaling matters: depth and silhouette carry information on
    scales many orders apart, which is no sign of an undetermined direction.
    """
    size = float(cone.height) + float(cone.radius)
    diag = np.diag(fisher)
    info = diag > 0
    d = _unit_diagonal_scale(fisher)
    corr = fisher * d[:, None] * d[None, :]
    evals, evecs = np.linalg.eigh(corr)
    null = evals <= max(evals[-1], 1.0) * np.finfo(np.float64).eps ** 0.75
    if sandwich is None:
        inv = np.where(null, 0.0, 1 / np.where(null, 1, evals))
        cov = (evecs * inv) @ evecs.T * d[:, None] * d[None, :]
    else:
        A, B = sandwich
        if not null.any():
            # Every direction determined: A^-1 B A^-1 outright, A inverted at unit diagonal
            # (exact algebra). Through the Fisher-scaled basis below it is the same in exact
            # arithmetic, but that basis weighs the depth rows by 1 / var_d and the band's by
            # 1 / var_s where A weighs both by 1: on noise-free depth (var_d floored at 1e-30,
            # var_s ~1e-10) Q^T A Q spans 20 orders of magnitude, is singular to rounding, and
            # the std came out NaN for a fit that is exact (tests/test_adversarial.py::
            # test_along_the_axis, once its fitted point moved by 1e-16 m).
            j = _unit_diagonal_scale(A)
            try:
                inv_A = j[:, None] * np.linalg.inv(A * j[:, None] * j[None, :]) * j[None, :]
            except np.linalg.LinAlgError:
                inv_A = np.full_like(A, np.inf)
            cov = inv_A @ B @ inv_A
        else:
            # theta = Q t over the determined directions (columns scaled to unit information).
            Q = evecs[:, ~null] * d[:, None]
            At = Q.T @ A @ Q
            try:
                inv_At = np.linalg.inv(At)
            except np.linalg.LinAlgError:
                inv_At = np.full_like(At, np.inf)
            cov = Q @ (inv_At @ (Q.T @ B @ Q) @ inv_At) @ Q.T
    null_dirs = [evecs[:, null] * d[:, None]] + [np.eye(len(diag))[:, ~info]]
    null_dirs = np.concatenate(null_dirs, axis=1)
    # Param -> field Jacobians (fields flattened: base 3, axis 3, height 1, radius 1).
    G = _flat_fields(Jc)
    cov_f = G @ cov @ G.T
    std = np.sqrt(np.maximum(np.diag(cov_f), 0))
    # Null directions, mapped to the fields they move.
    null_move = np.abs(G @ null_dirs)
    slices = {
        "base": slice(0, 3),
        "axis": slice(3, 6),
        "height": slice(6, 7),
        "radius": slice(7, 8),
    }
    limits = {"base": 0.25 * size, "axis": 0.25, "height": 0.25 * size, "radius": 0.25 * size}
    unidentified = []
    for name, sl in slices.items():
        moved = null_move.shape[1] > 0 and np.max(null_move[sl]) > 1e-6 * np.max(null_move)
        if moved or np.max(std[sl]) > limits[name] or not np.all(np.isfinite(std[sl])):
            unidentified.append(name)
    std_fields = {name: std[sl] for name, sl in slices.items()}
    for name in unidentified:
        std_fields[name] = np.full_like(std_fields[name], np.inf)
    std_cone = _make_cone(
        jnp.asarray(std_fields["base"]),
        jnp.asarray(std_fields["axis"]),
        jnp.asarray(std_fields["height"][0]),
        jnp.asarray(std_fields["radius"][0]),
    )
    return std_cone, tuple(unidentified)


# `_without_lone_pixels`: a depth pixel whose leverage (its share of the information along some
# direction, J_i (J^T J)^-1 J_i^T) exceeds this is left out of the covariance.
_MAX_LEVERAGE = 0.5


def _row_grams(J, nd):
    """J^T J of the depth rows, of the gap rows and of the rest (band, hinges): the products
    the covariance combines (`_outcome`), one pass over J instead of four (the whole Gram,
    the row-scaled copy and its Gram, the depth rows' Gram: 4 ms of a 640x480 fit)."""
    return tuple(
        J[rows].T @ J[rows] for rows in (slice(0, nd), slice(nd, 2 * nd), slice(2 * nd, None))
    )


def _without_lone_pixels(J, grams, nd, real_d):
    """(J, `_row_grams(J, nd)`) with the depth and gap rows of lone pixels zeroed in J (and
    their grams formed again from it; as given where there are none): pixels that alone carry more than
    _MAX_LEVERAGE of the information along some direction. Not below _MIN_CONVERGED_PIXELS
    pixels, where every pixel's share is large.

    Such a pixel is one whose ray grazes the model at the solution, or meets the rim: its
    depth changes as fast as the inverse square root of its distance from tangency, so its
    linearisation holds over a move far smaller than the fit's own uncertainty, and the pixel
    changes surface part as soon as the model moves. Counted, it "measures" what the fit does
    not: in one of tests/test_fit_noise.py's 50 draws (cap hidden, the height set by the
    silhouette) one rim pixel's depth derivative in log h was 0.52 against at most 5e-7 for
    every other, and the reported std of height, radius and base z came out 22x, 57x and 98x
    those of the other draws, while the fitted cone itself was as close as theirs. The test's
    Cramer-Rao bound leaves such pixels out the same way (those that change surface part
    under a small perturbation)."""
    if int(real_d.sum()) < _MIN_CONVERGED_PIXELS:
        return J, grams
    A = sum(grams)
    j = _unit_diagonal_scale(A)
    inv = j[:, None] * np.linalg.pinv(A * j[:, None] * j[None, :], hermitian=True) * j[None, :]
    Jd = J[:nd]
    leverage = np.sum((Jd @ inv) * Jd, axis=1)
    lone = real_d & (leverage > _MAX_LEVERAGE)
    if not lone.any():
        return J, grams
    J = J.copy()
    J[:nd][lone] = 0
    J[nd : 2 * nd][lone] = 0
    # Formed again, not less the lone rows: they dominated them.
    return J, _row_grams(J[: 2 * nd], nd)[:2] + grams[2:]


def _outcome(
    J,
    res,
    Jc,
    cone_out,
    depth_w,
    band_w,
    nd,
    free,
    silhouette_weight,
    result,
    misfit,
    wrong,
    n_valid,
    planar=False,
    disc_bound=None,
    noise=None,
):
    """One image's (std, converged, message, rms, unidentified) from its linearisation at the
    solution, for `fit_depth` and `fit_depth_batch`: the covariance, and the verdict.
    `planar`: `_planar` of the image's observation, where the fit took it for a cone (axis and
    height then unidentified). `disc_bound`: None, or `_disc_height_bound` where `fit_depth`
    fitted a disc seen alone with the height held (the height then unidentified). `noise`:
    (the noise level `misfit` is in units of, whether the caller gave it), for the message.

    The covariance is the sandwich A^-1 B A^-1 of the solution's linearisation, A = J^T J in
    the weights the solver minimised, B = var_d J_d^T J_d with J_d the depth rows: noise
    enters through the observed depths only. The band residuals are the pixel grid's
    deterministic cut of the rim (the mask of valid pixels is exact), not noise: scaling them
    by their own variance, as a plain Gauss-Newton covariance would, made the reported std of
    height, radius and base z 1.7x, 5.6x and 11.5x their spread over noise draws (float64,
    tests/test_fit_noise.py). Which directions are determined is still read from the
    Gauss-Newton Fisher matrix with the band scaled to unit variance (`_field_covariance`)."""
    real_d = depth_w > 0
    r_depth = res[:nd][real_d] / depth_w[real_d]
    rms = float(np.sqrt(np.mean(r_depth**2)))
    p = 3 * free[0] + 2 * free[1] + free[2] + free[3]  # `_Model.size`
    var_d = max(float(np.sum(res[: 2 * nd] ** 2)) / max(real_d.sum() - p, 1), 1e-30)
    var_s = max(
        float(np.mean(res[2 * nd : 2 * nd + len(band_w)][band_w] ** 2)) if band_w.any() else 1.0,
        1e-30,
    )
    J, (G_d, G_g, G_s) = _without_lone_pixels(J, _row_grams(J, nd), nd, real_d)
    A = G_d + G_g + G_s
    # J^T J with the depth and gap rows in units of var_d, the rest in units of var_s.
    fisher = (G_d + G_g) / var_d + G_s / var_s
    B = var_d * G_d
    finite = (
        np.all(np.isfinite(fisher))
        and all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves((Jc, cone_out)))
        and math.isfinite(rms)
    )
    if finite:
        std_cone, unidentified = _field_covariance(fisher, Jc, cone_out, free, (A, B))
        if free[3] and capped_hidden_slide(J, nd, silhouette_weight, G_d + G_g):
            # Where the slide along the infinite cone is seen only through the rim, and (almost)
            # no band pixel sees the rim - it lies outside the image, or behind the cone - the
            # silhouette's "information" on height is an artefact of where the model's rim
            # happens to graze a few pixels. Base, height and radius are then not determined.
            slid = {
                f
                for f, is_free in zip(("base", "radius", "height"), (free[0], free[2], True))
                if is_free
            }
            unidentified = tuple(sorted(set(unidentified) | slid, key=FIELDS.index))
            std_cone = _inf_fields(std_cone, unidentified)
    else:
        unidentified = tuple(
            f for f, is_free in zip(("base", "axis", "radius", "height"), free) if is_free
        )
        std_cone = jax.tree.map(lambda x: jnp.full_like(jnp.asarray(x), jnp.inf), cone_out)
    flat = tuple(f for f, is_free in zip(("axis", "height"), (free[1], free[3])) if is_free)
    disc = planar and finite and bool(flat) and n_valid >= _MIN_CONVERGED_PIXELS
    if disc:
        # The depth is a plane (`_planar`): whatever the Jacobian at this cone says, the data
        # do not tell a flat cone of small height from the cap of a tall one (bench_init
        # scene 17: a disc-only view fitted, converged, with the axis reversed and h ~ 0).
        unidentified = tuple(sorted(set(unidentified) | set(flat), key=FIELDS.index))
        std_cone = _inf_fields(std_cone, unidentified)
    if disc_bound is not None:
        unidentified = tuple(sorted(set(unidentified) | {"height"}, key=FIELDS.index))
        std_cone = _inf_fields(std_cone, unidentified)
    ok, message = _verdict(
        finite, result, misfit, wrong, _allowed_wrong(n_valid), n_valid, unidentified, noise
    )
    if disc and ok:
        message = (
            "the depth is a plane to within its noise (a disc seen alone): the image does not determine "
            + ", ".join(unidentified)
        )
    if disc_bound is not None and ok:
        message = _disc_message(unidentified, disc_bound)
    converged = ok and not unidentified and math.isfinite(rms)
    return std_cone, converged, message, rms, unidentified
