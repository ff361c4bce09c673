"""The renders' tiles (`_camera.map_pixel_rays`): an image cut into tiles, each computed only
where it meets a box outside which the result is known to be 0."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# The image is cut into this many rows and columns of tiles, so that
# the loop over them costs the same few microseconds a tile at every image size. Images of
# fewer pixels than this (below 640x480) are not cut: a whole render of 320x240 takes about a
# millisecond, less than the tiled program's extra second of compiling would take back in a
# thousand calls.
PIXEL_TILES = (8, 8)
MIN_TILED_PIXELS = 1 << 18


def by_tiles(cam, dtype, fn, box, rays):
    """`_camera.map_pixel_rays`' pinhole branch tile by tile: `fn(*rays(cam.dist, x, y))` on
    each tile's normalised pixel coordinates (x, y) where the tile meets `box`, 0 elsewhere."""
    lo, hi = box
    (rows, cols), (H, W) = PIXEL_TILES, (cam.height, cam.width)
    th, tw = -(-H // rows), -(-W // cols)
    probe = jax.eval_shape(
        fn, jax.ShapeDtypeStruct((th, tw), dtype), jax.ShapeDtypeStruct((th, tw), dtype)
    )

    def tile(k):
        v0, u0 = (k // cols) * th, (k % cols) * tw
        meets = (u0 <= hi[0]) & (u0 + tw - 1 >= lo[0]) & (v0 <= hi[1]) & (v0 + th - 1 >= lo[1])

        def work():
            u = (u0 + jnp.arange(tw)).astype(dtype)[None, :]
            v = (v0 + jnp.arange(th)).astype(dtype)[:, None]
            x, y = cam._normalised(*jnp.broadcast_arrays(u, v))
            return fn(*rays(cam.dist, x, y))

        return jax.lax.cond(meets, work, lambda: jnp.zeros(probe.shape, probe.dtype))

    out = jax.lax.map(tile, jnp.arange(rows * cols))
    out = out.reshape(rows, cols, th, tw).transpose(0, 2, 1, 3).reshape(rows * th, cols * tw)
    return out[:H, :W]
