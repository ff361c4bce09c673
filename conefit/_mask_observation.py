"""What a mask says before any model: the cleaned silhouette, its edge points
(`observe_mask`), and the residual data of the views (`edge_views`, `depth_view`); the check
that a fitted silhouette covers the masks (`mask_disagreement`)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera
from ._depth_data import bucket, pad_rows
from ._mask_residuals import DepthView, EdgeView
from ._programs import ideal_pixels_at
from ._verdict import silhouette_disagreement as _fit_disagreement

# Nominal standard deviation of a binary mask's edge point along the edge normal: the
# uniform [-1/2, 1/2] pixel quantisation of the midpoint between two pixel centres.
EDGE_SIGMA = 1 / math.sqrt(12)


def mask_disagreement(cone, cameras, obs) -> int:
    """Pixels, over all views, where the fitted cone's rendered mask and the observed one
    disagree more than 1.5 px away from the observed edge (`_verdict.silhouette_disagreement`,
    summed). The edge residuals are one-sided (observed edge points to the model's
    silhouette) and re-weighted, so a model whose silhouette sprouts a narrow spike (a flat
    cone's apex flipped to the wrong side, poking out of the rim's ellipse) can fit them all
    but a few; the rendered mask shows the spike."""
    return sum(_fit_disagreement(cone, cam, o.mask, True) for cam, o in zip(cameras, obs))


def clean_mask(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The largest 8-connected region of the mask with its holes filled (background regions,
    8-connected, that do not reach the image border): isolated flipped pixels and specks of
    segmentation noise go, thin parts of the silhouette (a needle's tip) stay. Returns the mask
    and the number of pixels of other regions dropped.

    Both regions are taken 8-connected so that the edge's noise is cleaned alike on both sides:
    a background pixel flipped on just outside the edge touches the region at a corner and
    stays, and so does one flipped off just inside, which touches the background at a corner
    (with 4-connected holes it was filled, and masks with flipped edge pixels grew outward by
    0.16 px per flipped pixel: tests/test_fit_masks.py::
    test_regression_flipped_edge_pixels_do_not_grow_the_mask)."""
    m = mask.astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return mask.astype(bool), 0
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = 1 + int(np.argmax(areas))
    out = labels == keep
    dropped = int(areas.sum() - areas[keep - 1])
    nb, blabels, bstats, _ = cv2.connectedComponentsWithStats(
        (~out).astype(np.uint8), connectivity=8
    )
    h, w = out.shape
    for k in range(1, nb):
        x, y, bw, bh = bstats[k, :4]
        if x > 0 and y > 0 and x + bw < w and y + bh < h:
            out |= blabels == k
    return out, dropped


def edge_points(mask: np.ndarray):
    """Midpoints (u, v) between each pixel inside and its 4-neighbour outside."""
    hv, hu = np.nonzero(mask[:, :-1] != mask[:, 1:])
    vv, vu = np.nonzero(mask[:-1, :] != mask[1:, :])
    u = np.concatenate([hu + 0.5, vu.astype(np.float64)])
    v = np.concatenate([hv.astype(np.float64), vv + 0.5])
    return u, v


def touches_borders(mask: np.ndarray) -> int:
    """How many of the image's four borders the mask touches."""
    return int(mask[0].any()) + int(mask[-1].any()) + int(mask[:, 0].any()) + int(mask[:, -1].any())


@dataclasses.dataclass
class MaskObservation:
    """What `observe_mask` reads from one view's mask."""

    mask: np.ndarray  # cleaned
    u: np.ndarray  # observed edge points, image pixels
    v: np.ndarray
    px: np.ndarray  # the same, ideal (undistorted) pixels
    py: np.ndarray
    dropped: int


def observe_mask(mask, camera: Camera, name: str) -> MaskObservation:
    """The cleaned mask (`clean_mask`) and its edge points, in image and ideal pixels; a
    `ValueError` naming `name` for a mask that is malformed, empty, out of view or too small."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"`{name}` must be a 2-D (height, width) mask, got shape {mask.shape}.")
    if mask.shape != (camera.height, camera.width):
        raise ValueError(
            f"`{name}` is {mask.shape[1]}x{mask.shape[0]} but its camera is "
            f"{camera.width}x{camera.height} (width x height)."
        )
    if not (mask.dtype == np.bool_ or np.issubdtype(mask.dtype, np.integer)):
        raise ValueError(
            f"`{name}` must be a bool (or integer, non-zero inside) mask, got dtype {mask.dtype}."
        )
    mask = mask != 0
    if not mask.any():
        raise ValueError(f"`{name}` is empty: no pixel is inside the silhouette.")
    clean, dropped = clean_mask(mask)
    if touches_borders(clean) == 4:
        raise ValueError(
            f"`{name}` touches all four image borders: the cone's silhouette is not in view."
        )
    u, v = edge_points(clean)
    if len(u) < 12:
        raise ValueError(
            f"`{name}` has {int(clean.sum())} pixels inside: too small a silhouette to fit."
        )
    n = bucket(len(u))
    pu, pv = ideal_pixels_at(camera, jnp.asarray(pad_rows(u, n)), jnp.asarray(pad_rows(v, n)))
    return MaskObservation(
        clean,
        u,
        v,
        np.asarray(pu, np.float64)[: len(u)],
        np.asarray(pv, np.float64)[: len(u)],
        dropped,
    )


def edge_views(
    obs: list[MaskObservation], cameras, dtype, weights=None
) -> tuple[tuple[EdgeView, ...], list[int]]:
    """Edge residual inputs, one `EdgeView` for each image size, views padded to a common
    bucket. Returns the `EdgeView`s and the indices of the views in the order their rows are
    stacked (image size by image size)."""
    groups: dict[tuple[int, int], list[int]] = {}
    for k, cam in enumerate(cameras):
        groups.setdefault((cam.width, cam.height), []).append(k)
    arr = lambda a: jnp.asarray(a, dtype)
    out = []
    for members in groups.values():
        n = bucket(max(len(obs[k].px) for k in members))
        w = [np.ones(len(obs[k].px)) if weights is None else weights[k] for k in members]
        cams = [jax.tree.map(arr, cameras[k]) for k in members]
        out.append(
            EdgeView(
                camera=jax.tree.map(lambda *xs: jnp.stack(xs), *cams),
                px=arr(np.stack([pad_rows(obs[k].px, n) for k in members])),
                py=arr(np.stack([pad_rows(obs[k].py, n) for k in members])),
                w=arr(np.stack([pad_rows(wk / EDGE_SIGMA, n) for wk in w])),
            )
        )
    return tuple(out), [m for members in groups.values() for m in members]


def depth_view(obs, camera, dtype) -> DepthView:
    """A depth view's residual inputs: its valid pixels, weighted by 1 / its noise level."""
    vi, ui = np.nonzero(obs.valid)
    n = bucket(len(vi))
    # Noise-free images have a noise level of 0: floor it at a relative 1e-6 of the depth.
    noise = max(obs.noise, 1e-6 * float(np.median(obs.depth[vi, ui])))
    arr = lambda a: jnp.asarray(a, dtype)
    return DepthView(
        camera=jax.tree.map(arr, camera),
        x=arr(pad_rows(obs.ray_x[vi, ui], n)),
        y=arr(pad_rows(obs.ray_y[vi, ui], n)),
        obs=arr(pad_rows(obs.depth[vi, ui], n)),
        w=arr(pad_rows(np.full(len(vi), 1 / noise), n)),
    )
