"""Depth images and masks: read with checks, written atomically.

Depth convention: a depth image is a float32 `(height, width)` array of camera-frame z in
metres, with 0 marking an invalid pixel (the fitter also treats NaN and inf as invalid). In files,
integer samples are units of `1 / depth_scale` metres (`depth_scale` is units per metre; the
default 1000 is millimetres, as RealSense and Open3D write them) and floating samples are metres.
"""

from __future__ import annotations

import io
import math
import os
from typing import Any

import cv2
import numpy as np

from ._io import InputError, opencv_reason, quiet_opencv, write_bytes
from ._io_decode import exr_supported, exr_unsupported, read_array

_DEPTH_EXTENSIONS = (".png", ".tif", ".tiff", ".exr", ".npy")


def _describe(array: np.ndarray, kind: str) -> str:
    """'8-bit image', '3-channel 16-bit image', 'int64 array of shape (2, 3, 4)', ..."""
    if kind == "npy":
        return f"{array.dtype} array of shape {array.shape}"
    bits = {
        np.uint8: "8-bit",
        np.int8: "8-bit signed",
        np.uint16: "16-bit",
        np.int16: "16-bit signed",
        np.int32: "32-bit integer",
        np.float16: "float16",
        np.float32: "float32",
        np.float64: "float64",
    }.get(array.dtype.type, str(array.dtype))
    channels = 1 if array.ndim == 2 else array.shape[-1]
    return f"{channels}-channel {bits} image" if channels != 1 else f"{bits} image"


def _check_shape(path, array: np.ndarray, kind: str, what: str, expected_shape) -> None:
    if kind != "npy" and array.ndim == 3:
        colour = " (colour)" if array.shape[2] in (3, 4) else ""
        raise InputError(
            path, f"{array.shape[2]}-channel{colour} image; a {what} must have one channel"
        )
    if array.ndim != 2:
        raise InputError(
            path, f"array of shape {array.shape}; a {what} must be 2-D (height, width)"
        )
    if expected_shape is not None and array.shape != expected_shape:
        (h, w), (eh, ew) = array.shape, expected_shape
        raise InputError(path, f"image is {w}x{h} but the camera is {ew}x{eh}")


def _expected_shape(expected_shape) -> tuple[int, int] | None:
    if expected_shape is None:
        return None
    try:
        shape = tuple(int(s) for s in expected_shape)
    except (TypeError, ValueError):
        shape = ()
    if len(shape) != 2 or min(shape) <= 0:
        raise ValueError(
            "`expected_shape` must be (height, width) of positive integers, "
            f"got {expected_shape!r}."
        )
    return shape


def _depth_scale(depth_scale) -> float:
    if isinstance(depth_scale, (bool, np.bool_)):
        scale = math.nan
    else:
        try:
            scale = float(depth_scale)
        except (TypeError, ValueError):
            scale = math.nan
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(
            None,
            "`depth_scale` (depth units per metre) must be a finite number > 0, "
            f"got {depth_scale!r}",
        )
    return scale


# ---------------------------------------------------------------------- depth


def read_depth(
    path: str | os.PathLike,
    *,
    depth_scale: float = 1000.0,
    expected_shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """Read a depth image in metres.

    **Arguments:**

    - `path`: a 16-bit PNG, a float32 TIFF (`.tif`, `.tiff`), an OpenEXR file (`.exr`, where
      this OpenCV build has the codec), or a `.npy` array (loaded without pickle).
    - `depth_scale`: integer units per metre, for PNG and integer samples: metres =
      value / depth_scale. Default 1000 (millimetres).
    - `expected_shape`: the calibration's `(height, width)`; a different image size is an error.

    **Returns:** a float32 array of shape `(height, width)`: camera-frame z in metres, with 0 for
    every invalid pixel.

    Integer samples (a uint16 PNG or TIFF, an integer `.npy`) are units of `1 / depth_scale` m,
    0 meaning invalid; floating samples (TIFF, EXR, float `.npy`) are metres, with 0, NaN and inf
    invalid (set to 0). A PNG must be single-channel uint16: an 8-bit PNG is almost always a
    visualisation, not depth. A negative finite depth is an error, not an invalid pixel: sensors
    and renderers mark holes with 0 or NaN, never with negative numbers, so a negative value
    means the file is something else (disparity, a signed offset, a point cloud's x or y), and
    quietly dropping those pixels would fit a cone to whatever is left.

    Raises `InputError` (naming the file) for a missing or unreadable file, a file that is not
    a depth image of these kinds, a different size than `expected_shape`, or negative depths.
    """
    scale = _depth_scale(depth_scale)
    expected_shape = _expected_shape(expected_shape)
    raw, kind = read_array(
        path,
        expected_shape,
        jpeg="JPEG image; a depth image must be a 16-bit PNG, a float32 TIFF or EXR, or .npy",
    )
    what = "depth PNG" if kind == "png" else "depth image"
    _check_shape(path, raw, kind, what, expected_shape=None)
    if kind != "npy" and raw.dtype not in (np.uint16, np.float32, np.float64):
        if what == "depth PNG":
            expected = "16-bit (uint16)"
        else:
            expected = "float32 metres (or 16-bit integer units)"
        raise InputError(path, f"{_describe(raw, kind)}; a {what} must be {expected}")
    if kind == "npy" and not (
        np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)
    ):
        extra = " (a mask?)" if raw.dtype == np.bool_ else ""
        raise InputError(
            path,
            f"{raw.dtype} array{extra}; a depth .npy must hold floats (metres) or integers "
            "(units of 1/depth_scale metres)",
        )
    _check_shape(path, raw, kind, what, expected_shape)

    if np.issubdtype(raw.dtype, np.integer):
        valid = raw != 0
        depth = raw.astype(np.float64) / scale
    else:
        valid = np.isfinite(raw) & (raw != 0)
        depth = raw
    negative = valid & (depth < 0)
    if np.any(negative):
        raise InputError(
            path,
            f"{int(negative.sum())} negative depths (min {float(depth[negative].min()):.6g} m); "
            "depth must be >= 0 (invalid pixels are 0, NaN or inf)",
        )
    out = np.where(valid, depth, 0).astype(np.float32)
    # A float64 depth beyond float32's range would become inf: invalid like any other inf.
    out[~np.isfinite(out)] = 0
    return out


def write_depth(path: str | os.PathLike, depth_m: Any, *, depth_scale: float = 1000.0) -> None:
    """Write a depth image in metres, atomically, in the format the extension names.

    **Arguments:**

    - `path`: `.png` (uint16 units, rounded to the nearest unit), `.tif`/`.tiff`/`.exr`
      (float32 metres) or `.npy` (float32 metres).
    - `depth_m`: array of shape `(height, width)`, metres; 0, NaN and inf are invalid and are
      written as 0.
    - `depth_scale`: units per metre for `.png`; ignored otherwise.

    Raises `InputError` naming the file for an unknown extension, negative depths, a PNG whose
    depth range does not fit 16 bits at this `depth_scale` (or whose smallest depths would
    round to the invalid 0), or a failed write. The target is untouched on failure.
    """
    scale = _depth_scale(depth_scale)
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in _DEPTH_EXTENSIONS:
        raise InputError(
            path,
            f"unknown depth format {ext or '(no extension)'!r}; use .png (16-bit), "
            ".tif/.tiff or .exr (float32 metres), or .npy",
        )
    depth = np.asarray(depth_m)
    if depth.ndim != 2 or not (
        np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)
    ):
        raise ValueError(
            f"`depth_m` must be a real array of shape (height, width), got {depth.dtype} "
            f"of shape {depth.shape}."
        )
    depth = depth.astype(np.float64)
    valid = np.isfinite(depth) & (depth != 0)
    if np.any(valid & (depth < 0)):
        negative = valid & (depth < 0)
        raise InputError(
            path,
            f"{int(negative.sum())} negative depths (min {depth[negative].min():.6g} m); "
            "depth must be >= 0 (0, NaN or inf for invalid pixels)",
        )
    depth = np.where(valid, depth, 0)

    if ext == ".png":
        units = np.rint(depth * scale)
        limit = np.iinfo(np.uint16).max
        if np.any(units > limit):
            deepest = float(depth.max())
            raise InputError(
                path,
                f"depth range does not fit a 16-bit PNG: {deepest:.6g} m at depth scale "
                f"{scale:g} is {deepest * scale:.0f} units > {limit}; use a smaller "
                f"--depth-scale (at most {math.floor(limit / deepest * 1e3) / 1e3:g}) "
                "or a .tiff or .npy output",
            )
        if np.any(valid & (units == 0)):
            raise InputError(
                path,
                f"{int((valid & (units == 0)).sum())} depths below half a unit "
                f"({0.5 / scale:.3g} m) would round to 0, the invalid value; use a larger "
                "--depth-scale or a .tiff or .npy output",
            )
        _write_image(path, ".png", units.astype(np.uint16))
    elif ext == ".npy":
        buffer = io.BytesIO()
        np.save(buffer, np.ascontiguousarray(depth, dtype=np.float32), allow_pickle=False)
        write_bytes(path, buffer.getvalue())
    else:
        if ext == ".exr" and not exr_supported():
            raise exr_unsupported(path)
        _write_image(path, ext, depth.astype(np.float32))


def _write_image(path, ext: str, image: np.ndarray) -> None:
    try:
        with quiet_opencv():
            ok, buffer = cv2.imencode(ext, image)
    except cv2.error as err:
        raise InputError(path, f"OpenCV cannot encode it ({opencv_reason(err)})") from err
    if not ok:
        raise InputError(path, f"OpenCV failed to encode a {ext} image")
    write_bytes(path, buffer.tobytes())


# ---------------------------------------------------------------------- masks


def read_mask(
    path: str | os.PathLike, *, expected_shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Read a silhouette mask: a bool array of shape `(height, width)`, True inside.

    **Arguments:**

    - `path`: an 8-bit single-channel image (PNG; any lossless format OpenCV decodes), or a
      `.npy` bool or integer array. Non-zero is inside.
    - `expected_shape`: the calibration's `(height, width)`; a different size is an error.

    A 3-channel image whose channels are all equal (grey saved as RGB, as many editors do) is
    read as grey; one with colour, or with an alpha channel, is an error, since which channel
    is the mask would be a guess. JPEG is refused: its compression noise around the edge would
    all count as inside. A 16-bit image is refused too (it is most likely a depth image).
    """
    expected_shape = _expected_shape(expected_shape)
    raw, kind = read_array(
        path,
        expected_shape,
        jpeg="JPEG image; JPEG is lossy, and its noise around the silhouette would count as "
        "inside: save the mask as PNG",
    )
    if kind == "npy":
        if not (raw.dtype == np.bool_ or np.issubdtype(raw.dtype, np.integer)):
            raise InputError(path, f"{raw.dtype} array; a mask .npy must be bool or integer")
        _check_shape(path, raw, kind, "mask", expected_shape)
        return raw != 0
    if raw.dtype != np.uint8:
        hint = " (a depth image?)" if raw.dtype == np.uint16 else ""
        raise InputError(
            path, f"{_describe(raw, kind)}{hint}; a mask must be 8-bit (uint8), non-zero inside"
        )
    if raw.ndim == 3 and raw.shape[2] == 3:
        if not (np.all(raw[..., 1:] == raw[..., :1])):
            raise InputError(
                path,
                "colour image whose channels differ; a mask must be single-channel grey "
                "(non-zero inside)",
            )
        raw = raw[..., 0]
    _check_shape(path, raw, kind, "mask", expected_shape)
    return raw != 0


def write_mask(path: str | os.PathLike, mask: Any) -> None:
    """Write a mask atomically: `.png` as 8-bit 0/255, or `.npy` as bool.

    `mask` has shape `(height, width)`; non-zero (or True) is inside.
    """
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".png", ".npy"):
        raise InputError(path, f"unknown mask format {ext or '(no extension)'!r}; use .png or .npy")
    mask = np.asarray(mask)
    if mask.ndim != 2 or not (mask.dtype == np.bool_ or np.issubdtype(mask.dtype, np.number)):
        raise ValueError(
            f"`mask` must be a bool or numeric array of shape (height, width), got {mask.dtype} "
            f"of shape {mask.shape}."
        )
    inside = mask != 0
    if ext == ".npy":
        buffer = io.BytesIO()
        np.save(buffer, np.ascontiguousarray(inside), allow_pickle=False)
        write_bytes(path, buffer.getvalue())
    else:
        _write_image(path, ".png", inside.astype(np.uint8) * np.uint8(255))
