"""Pictures of a fit: the fitted cone's silhouette and axis drawn over the depth image (or the
mask) it was fitted to; and the one compiled render of depth and mask the commands use."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import conefit

from ._io import InputError, atomic_write


def render_images(cone, camera, capped: bool):
    """Depth (metres, 0 on a miss) and mask as NumPy arrays, rendered in one compiled call."""
    depth, mask = _render_jit(cone, camera, capped)
    return np.asarray(depth), np.asarray(mask)


def _render_both(cone, camera, capped):
    return (
        conefit.render_depth(cone, camera, capped=capped),
        conefit.render_mask(cone, camera, capped=capped),
    )


def _axis_ends(cone, camera):
    """Camera-frame z and pixel coordinates of the base centre and the apex, shapes (2,), (2, 2)."""
    ends = jnp.stack([cone.base, cone.apex])
    return camera.world_to_camera(ends)[:, 2], camera.project(ends)


# One compiled program each (per image size), instead of one per operation run eagerly.
_render_jit = jax.jit(_render_both, static_argnums=2)
_axis_jit = jax.jit(_axis_ends)


def write_overlay(path, depth, camera, cone, *, mask=None) -> None:
    """Write a PNG picture of a fit, atomically: the depth colour-mapped (near blue, far red,
    invalid black), or, for a mask view (`depth` None), the mask in grey on black; the fitted
    cone's silhouette outlined in white, and its axis drawn from the projected base centre to
    the projected apex (a circle marks the apex).

    `depth` is `(height, width)` metres with 0 invalid, `mask` `(height, width)` bool; `camera`
    and `cone` as for rendering.
    """
    import cv2

    if depth is None:
        image = np.zeros((camera.height, camera.width, 3), np.uint8)
        image[np.asarray(mask, dtype=bool)] = 128
    else:
        depth = np.asarray(depth, dtype=np.float64)
        valid = np.isfinite(depth) & (depth > 0)
        grey = np.zeros(depth.shape, np.uint8)
        if np.any(valid):
            lo, hi = depth[valid].min(), depth[valid].max()
            spread = hi - lo if hi > lo else 1.0
            grey[valid] = np.clip(np.rint((depth[valid] - lo) / spread * 255), 0, 255).astype(
                np.uint8
            )
        image = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
        image[~valid] = 0

    _, silhouette = render_images(cone, camera, capped=True)
    contours, _ = cv2.findContours(
        silhouette.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    cv2.drawContours(image, contours, -1, (255, 255, 255), 1)

    ends_z, pixels = (np.asarray(a, dtype=np.float64) for a in _axis_jit(cone, camera))
    in_front = ends_z > 0
    if np.all(in_front) and np.all(np.isfinite(pixels)):
        # cv2 needs ints; far off-image ends are clipped, which keeps the visible part of the line.
        limit = 8 * max(camera.width, camera.height)
        (u0, v0), (u1, v1) = np.clip(np.rint(pixels), -limit, limit).astype(int)
        cv2.line(image, (u0, v0), (u1, v1), (255, 255, 255), 1, cv2.LINE_AA)
        cv2.circle(image, (u1, v1), 2, (255, 255, 255), 1, cv2.LINE_AA)

    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError(path, "OpenCV failed to encode the overlay PNG")
    with atomic_write(path) as file:
        file.write(encoded.tobytes())
