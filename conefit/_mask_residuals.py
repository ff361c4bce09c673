"""The mask fit's residuals, traced (`mask_residuals`), and the data they read (`Views`).

For every observed edge point, the signed distance in ideal pixels to the model's silhouette
(`_render.signed_distance`, exact and differentiable); for the views with depth, the depth
fit's residuals in units of each image's noise level.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._camera import Camera
from ._render import camera_frame, extended_depth, signed_distance, silhouette

# Residual, in nominal units, of an edge point of a view that the model reaches behind: a
# constant (no gradient) that makes such a step costly, so the solver steps back.
BEHIND = 1e3


class EdgeView(eqx.Module):
    """The edge points of one or more views of one image size, stacked on a leading view
    axis (one vmapped trace for all of them, whatever their number)."""

    camera: Camera  # fields with a leading view axis
    px: Array  # (V, n) ideal pixel coordinates of the observed edge points
    py: Array
    w: Array  # 1 / EDGE_SIGMA times the robust weight; 0 for padding


class DepthView(eqx.Module):
    """The valid pixels of one view's depth image."""

    camera: Camera
    x: Array  # ideal normalised ray coordinates of the valid pixels
    y: Array
    obs: Array  # observed z, metres
    w: Array  # 1 / the image's noise level; 0 for padding


class Views(eqx.Module):
    """What `mask_residuals` reads: the edge points of every view, and the depth views."""

    edges: tuple[EdgeView, ...]
    depths: tuple[DepthView, ...]
    capped: bool = eqx.field(static=True)


def edge_residuals(cone, v: EdgeView, dtype):
    """One view's weighted signed distances of the edge points to the cone's silhouette."""
    sil = silhouette(cone, v.camera, dtype)
    sd = signed_distance(sil, v.px, v.py)
    return jnp.where(sil["in_front"], sd, BEHIND) * v.w


def mask_residuals(theta, args):
    """Layout: each `EdgeView`'s points, view by view, then each depth view's depth and gap
    residuals; in theta's dtype."""
    model, views = args
    dtype = views.edges[0].px.dtype
    cone = model.cone(theta, dtype)
    out = []
    for v in views.edges:
        out.append(jax.vmap(edge_residuals, in_axes=(None, 0, None))(cone, v, dtype).reshape(-1))
    for d in views.depths:
        frame = camera_frame(cone, d.camera, dtype)
        depth, gap = extended_depth(frame, d.x, d.y, views.capped)
        out += [(depth - d.obs) * d.w, gap * d.w]
    return jnp.concatenate(out).astype(theta.dtype)


def count_mask_real(views, xp=jnp):
    """The non-padding residuals: `xp=jnp` inside a jit, `np` from the host (where eager jnp
    operations would compile a kernel each)."""
    return sum(xp.sum(xp.asarray(v.w) > 0) for v in views.edges) + sum(
        2 * xp.sum(xp.asarray(d.w) > 0) for d in views.depths
    )
