"""The depth fit's residuals, traced (`depth_residuals`), and the data they read (`DepthData`).

For every valid pixel, the depth of the model's surfaces continued past their edges
(`_render.extended_depth`) minus the observed depth: continuous where the model's rim crosses
a pixel, so no pixel flips between "hit" and "miss" and stalls the solver. For the pixels in a
band around the observed silhouette, a small weight times (soft mask - observed mask): the only
information along the slide of the base along the infinite cone, weighted low so that it
hardly biases what depth determines. Two hinges keep a model from leaving the observed
silhouette where no band pixel would see it (`hull_hinge`, `front_hinge`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._camera import Camera
from ._render import camera_frame, extended_depth, signed_distance, silhouette


class DepthData(eqx.Module):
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
    z_floor: Array  # camera-frame z below which no point of the cone lies (`front_hinge`)
    touches: Array  # 1.0 where the object touches the image border, else 0.0 (`hull_hinge`)
    capped: bool = eqx.field(static=True)


# The containment hinge (`hull_hinge`): the apex's image and _HINGE_RIM_POINTS points of the
# rim's lie in the cone's silhouette, so in the observed one up to its pixel quantisation
# (< ~1 px: the hull of pixel centres, chords of a curved edge). Beyond _HINGE_MARGIN_PX
# each pixel counts as _HINGE_WEIGHT metres of depth.
_HINGE_RIM_POINTS = 8
_HINGE_MARGIN_PX = 3.0
_HINGE_WEIGHT = 1e-3


# `front_hinge`: the floor is this fraction of the least observed depth (room for a needle's
# unseen tip).
FRONT_FLOOR = 0.5


def front_hinge(frame, data):
    """How far (metres) the apex and the rim's nearest point lie in front of `data.z_floor`.

    The point of a convex object with the least z is seen (anything hiding it would be nearer
    still), so when the object lies wholly inside the image no point of the cone is nearer
    than the least observed depth, up to where the pixels sample it: FRONT_FLOOR of it
    leaves room for a needle pointing at the camera, whose tip no pixel ray meets. A model
    reaching behind the camera has no silhouette (`_render.silhouette`), so neither the band
    nor `hull_hinge` could pull it back (tests/test_adversarial.py::
    test_regression_hinges_zero_at_truth_and_positive_past_the_silhouette)."""
    u, base, r = frame["u"], frame["base"], frame["r"]
    across = 1 - u[2] * u[2]
    pos = across > 0
    rim_z = base[2] - r * jnp.where(pos, jnp.sqrt(jnp.where(pos, across, 1)), 0)
    z = jnp.stack([frame["apex"][2], rim_z])
    return jnp.maximum(data.z_floor - z, 0)


def hull_hinge(sil, data, dtype):
    """How far (pixels, beyond the margin) the apex's image and points of the rim's lie
    outside the observed silhouette's convex hull: 0 for the right cone.

    The band residuals see only pixels near the observed silhouette, so a model reaching far
    past it (a thin needle fitted several times too long: its depth is almost the same along
    that slide) meets no other residual, and would be reported converged with its apex far off
    (tests/test_adversarial.py::test_regression_far_needle_fitted_right). A hinge is 0 near
    the truth, so it biases nothing."""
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
    # half-planes, extended beyond the image, cut into the part the image does not show, and
    # would shrink a fitted disc cut by the border
    # (tests/test_adversarial.py::
    # test_regression_disc_cut_by_the_border_is_fitted_from_its_visible_arc).
    W, H = data.camera.width, data.camera.height
    beyond = (
        (points[:, 0] < -0.5)
        | (points[:, 0] > W - 0.5)
        | (points[:, 1] < -0.5)
        | (points[:, 1] > H - 0.5)
    )
    outside = jnp.where(beyond & (data.touches > 0), 0, outside)
    return jnp.where(sil["in_front"], jnp.maximum(outside - _HINGE_MARGIN_PX, 0), 0)


def depth_residual_parts(theta, args):
    """The residuals in the pieces of `depth_residuals`' layout, each in the parameters' dtype."""
    model, data = args
    dtype = data.depth_obs.dtype
    cone = model.cone(theta, dtype)
    frame = camera_frame(cone, data.camera, dtype)
    depth, gap = extended_depth(frame, data.depth_x, data.depth_y, data.capped)
    r_depth = (depth - data.depth_obs) * data.depth_w
    r_gap = gap * data.depth_w
    sil = silhouette(cone, data.camera, dtype)
    sd = signed_distance(sil, data.band_px, data.band_py)
    soft = jax.nn.sigmoid(-sd / data.sigma)
    # A cone reaching behind the camera has no closed-form silhouette: no silhouette residual
    # (and no gradient) until the depth residuals bring it back in front.
    r_sil = (
        jnp.where(sil["in_front"], soft - data.band_obs, 0) * data.band_w * data.silhouette_weight
    )
    r_hinge = hull_hinge(sil, data, dtype) * _HINGE_WEIGHT
    r_front = front_hinge(frame, data)
    # The solver works in the parameters' dtype (see `solve_depth`).
    return tuple(r.astype(theta.dtype) for r in (r_depth, r_gap, r_sil, r_hinge, r_front))


def depth_residuals(theta, args):
    """Layout: depth (nd), gap (nd), band (nb), hinges (1 + _HINGE_RIM_POINTS + 2)."""
    return jnp.concatenate(depth_residual_parts(theta, args))


def count_real(data):
    """The number of residuals that are not padding (depth and band entries of nonzero
    weight), as a JAX integer, inside a jit (`count_real_host` from the host)."""
    return jnp.sum(data.depth_w > 0) + jnp.sum(data.band_w > 0)
