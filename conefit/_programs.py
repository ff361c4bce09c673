"""Every compiled program the single-image fitters call from the host, in one place: the
number of programs a fit compiles is the number of distinct entry points here that it calls
(and their static arguments and padded sizes). `fit_depth_batch`'s are in `_batch_programs`.

These are `jax.jit`, not `eqx.filter_jit`, where every leaf of their arguments is an array or a
static field: the fitters call them from the host dozens of times a fit, and `jax.jit`'s
dispatch is the cheaper.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._depth_residuals import count_real, depth_residual_parts, depth_residuals
from ._executables import KeptOnDisk
from ._mask_residuals import count_mask_real, mask_residuals
from ._model import make_cone, tangent_basis
from ._polish import depth_sees_height, polish_keeps, polish_update
from ._render import _render_mask, signed_distance_and_normal, silhouette
from ._solve import jacfwd_in, linearise_normal, solve_scaled


@functools.partial(jax.jit, static_argnums=1)
def initial_at(model, dtype):
    """`model.initial(dtype)` from the host: one dispatch instead of a dozen eager operations,
    and a fit makes many such calls. Equal to the eager value to rounding (XLA may fuse the
    apex's base + h u into one multiply-add)."""
    return model.initial(dtype)


@eqx.filter_jit
def solve_depth(solver, model, data, theta0, max_steps, linearised=None):
    """`solve_scaled` on `depth_residuals`: `fit_depth_batch`'s solves (under `vmap`), and
    `fit_depth`'s with a solver other than its Levenberg-Marquardt (which runs from the host
    around `linearise_depth`, `_solvers.levenberg_marquardt_on_host`). `fit_depth` passes
    `linearised` from `linearise_depth`, the executable that also serves the polish and the
    covariance: each copy of the residual's tangent graph in an executable costs XLA seconds
    to compile, and the solve then holds one (its steps') instead of two."""
    n_real = count_real(data)
    return solve_scaled(
        depth_residuals,
        solver,
        model,
        data,
        theta0,
        max_steps,
        n_real,
        linearised,
        data.depth_obs.dtype,
    )


@jax.jit
def cone_of(model, theta):
    """`model.cone(theta)` from the host, in theta's dtype."""
    return model.cone(theta, theta.dtype)


@jax.jit
def depth_residual_parts_at(model, data, theta):
    """`depth_residual_parts` from the host (`_linearise.depth_residuals_at` joins them)."""
    return depth_residual_parts(theta, (model, data))


# `linearise_normal` from the host, at every step of `fit_depth`'s solver: `jax.jit` for its
# cheaper dispatch (see above), its executables kept on disk where JAX's compilation cache is
# on (`_executables`: its tracing is the costliest of any program here). Returns
# `linearise_normal`'s four.
linearise_depth = KeptOnDisk(linearise_normal, jax.tree.structure((0, 0, 0, 0)))


# J A for `rebased`, by XLA for the reason `linearise_normal` gives (a tiny program), in A's
# dtype (J may be the residuals' float32).
matmul_at = jax.jit(lambda J, A: J.astype(A.dtype) @ A)


# The float32 height polish's steps, from the host (`_linearise.polished_jacobian`). The
# programs a fit calls a few times at most are kept on disk like `linearise_depth` (the test of
# whether the polish runs here; `cone_jacobian`, `pixel_rays_at`, `render_mask_at` below): each
# saves a later process 20-250 ms of tracing and lowering for some 50 us more a call. The
# polish's steps, up to six a fit, stay a `jax.jit`.
polish_update_at = jax.jit(polish_update)
polish_keeps_at = jax.jit(polish_keeps)
depth_sees_height_at = KeptOnDisk(depth_sees_height, jax.tree.structure(0))


def _edge_normals(model, edges, theta):
    """For each `EdgeView` (views stacked), the unit normals of the fitted silhouette's edge
    nearest each edge point, and the points' signed distances (`_covariance.mask_grid_forces`)."""

    def one(v):
        dtype = v.px.dtype
        sil = silhouette(model.cone(theta, dtype), v.camera, dtype)
        return signed_distance_and_normal(sil, v.px, v.py)

    return tuple(jax.vmap(one)(v) for v in edges)


def _edge_normals_structure(model, edges, theta):
    """`_edge_normals`' output structure: one (distances, normals' x, y) per `EdgeView`."""
    return jax.tree.structure(tuple((0, 0, 0) for _ in edges))


edge_normals = KeptOnDisk(_edge_normals, _edge_normals_structure, name="edge_normals")


@jax.jit
def band_edges_at(cone, data):
    """The signed distances (pixels) of `data`'s band pixels to `cone`'s silhouette and the unit
    normals of its nearest edge points (`_covariance.depth_grid_forces`' `sd, nx, ny`), for a
    band subsample (`fit_depth`'s `max_pixels`), whose pixels lack the neighbours that
    `_covariance.band_distances` takes its normals from."""
    dtype = data.band_px.dtype
    cone = jax.tree.map(lambda x: jnp.asarray(x, dtype), cone)
    return signed_distance_and_normal(
        silhouette(cone, data.camera, dtype), data.band_px, data.band_py
    )


def _cone_jacobian(model, theta):
    """(the Cone's fields' Jacobian in theta, as a Cone of Jacobians; the Cone) at theta."""
    dtype = theta.dtype
    f = lambda th: model.cone(th, dtype)
    return jax.jacfwd(f)(theta), f(theta)


def _two_cones(*args):
    """`_cone_jacobian`'s output structure."""
    cone = make_cone(*(np.zeros(()),) * 4)
    return jax.tree.structure((cone, cone))


cone_jacobian = KeptOnDisk(_cone_jacobian, _two_cones, name="cone_jacobian")


def _pixel_rays(camera):
    """`camera.pixel_rays()` (`_observation.pixel_rays_host` caches the result)."""
    return camera.pixel_rays()


pixel_rays_at = KeptOnDisk(_pixel_rays, jax.tree.structure((0, 0)), name="pixel_rays")


def _render_mask_program(capped: bool):
    """`render_mask(cone, camera, capped=capped)` kept on disk."""

    def render(cone, camera):
        return _render_mask(cone, camera, capped)

    return KeptOnDisk(render, jax.tree.structure(0), name=f"render_mask_{capped}")


# `render_mask` for the silhouette check (`_verdict.silhouette_disagreement`), by `capped`.
render_mask_at = {capped: _render_mask_program(capped) for capped in (True, False)}


@eqx.filter_jit
def apex_outside_rim(cone, camera):
    """How far (ideal pixels) the apex's image lies outside the rim's ellipse, max over
    720 directions of n.a - h_E(n) (negative inside)."""
    dtype = camera.fx.dtype
    sil = silhouette(cone, camera, dtype)
    th = jnp.arange(720, dtype=dtype) * (2 * jnp.pi / 720)
    n = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    nSn = jnp.einsum("ki,ij,kj->k", n, sil["S"], n)
    h_e = n @ sil["c"] + jnp.sqrt(jnp.maximum(nSn, 0))
    return jnp.where(sil["in_front"], jnp.max(n @ sil["a"] - h_e), jnp.inf)


# The mask fitter's programs (`fit_masks`).


@eqx.filter_jit
def solve_masks(solver, model, views, theta0, max_steps):
    """`solve_scaled` on `mask_residuals`, in the residuals' dtype."""
    return solve_scaled(
        mask_residuals,
        solver,
        model,
        views,
        theta0,
        max_steps,
        count_mask_real(views),
        eval_dtype=views.edges[0].px.dtype,
    )


# The mask fitter's host-called programs are kept on disk like the depth fit's (`KeptOnDisk`):
# tracing and lowering them costs a second `conefit fit --mask` of three views some 2.5 s.


def _mask_cost(model, views, theta):
    """The mask fit's sum of squares at theta (the starts' ranking)."""
    r = mask_residuals(theta, (model, views))
    return jnp.sum(r * r)


mask_cost = KeptOnDisk(_mask_cost, jax.tree.structure(0), name="mask_cost")


def _mask_residuals(model, views, theta):
    """`mask_residuals` from the host, compiled: evaluated eagerly, they dispatch hundreds of
    small operations."""
    return mask_residuals(theta, (model, views))


mask_residuals_at = KeptOnDisk(_mask_residuals, jax.tree.structure(0), name="mask_residuals")


def _linearise_masks(model, views, theta):
    """(J, residuals) of `mask_residuals` from one forward pass, in the residuals' dtype
    (`jacfwd_in`)."""
    return jacfwd_in(lambda t: mask_residuals(t, (model, views)), theta, views.edges[0].px.dtype)


linearise_masks = KeptOnDisk(_linearise_masks, jax.tree.structure((0, 0)), name="linearise_masks")


def _ideal_pixels(camera, u, v):
    """Ideal (undistorted) pixel coordinates of the image pixels (u, v)."""
    x, y = camera.undistort(u, v)
    return camera.fx * x + camera.cx, camera.fy * y + camera.cy


ideal_pixels_at = KeptOnDisk(_ideal_pixels, jax.tree.structure((0, 0)), name="ideal_pixels")


# The parameterisation's axis basis, from the host (each new start and round builds a `Model`).
tangent_basis_at = jax.jit(tangent_basis)
