"""Files: depth images, masks, calibrations and cones, read with checks and written atomically.

Everything here is NumPy and OpenCV; JAX is touched only when a `Camera` or `Cone` is built.
Every file that cannot be read, or holds something inconsistent, raises `InputError`, whose
message is one line that starts with the file's path (as given) and says what is wrong, e.g.
`depth.png: 8-bit image; a depth PNG must be 16-bit (uint16)`. The command line prints exactly
that line. Writers go through `atomic_write`: a temporary file beside the target, then
`os.replace`, so a target is either untouched or complete.

Depth convention: a depth image is a float32 `(height, width)` array of camera-frame z in
metres, with 0 marking an invalid pixel (the fitter also treats NaN and inf as invalid). In files,
integer samples are units of `1 / depth_scale` metres (`depth_scale` is units per metre; the
default 1000 is millimetres, as RealSense and Open3D write them) and floating samples are metres.
"""

from __future__ import annotations

import contextlib
import difflib
import io
import json
import math
import os
import re
import secrets
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping
from typing import IO, Any

# OpenCV reads this when its EXR codec is first used; it must be set before that, and setting
# it before the import is the documented way. `setdefault` leaves a user's explicit choice alone.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "InputError",
    "atomic_write",
    "cone_to_dict",
    "ensure_not_input",
    "read_camera",
    "read_cone",
    "read_depth",
    "read_mask",
    "write_camera",
    "write_depth",
    "write_json",
    "write_mask",
]


class InputError(ValueError):
    """A file that cannot be read or written, or holds something inconsistent.

    `str(error)` is one line, `"{path}: {reason}"` (just the reason for a bad option that
    belongs to no file). `path` and `reason` are also attributes, `path` being `None` then.
    """

    def __init__(self, path: str | os.PathLike | None, reason: str):
        self.path = None if path is None else os.fspath(path)
        # One line, whatever an underlying library put into its message.
        self.reason = " ".join(str(reason).split())
        message = self.reason if self.path is None else f"{self.path}: {self.reason}"
        super().__init__(message)

    def __reduce__(self):
        return type(self), (self.path, self.reason)


# ---------------------------------------------------------------------- atomic writes


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """Write a file all at once: a binary file object for a temporary beside `path`.

    The temporary is named `.{name}.tmp-{random}{suffix}` in the target's directory (the real
    extension stays last, so format detection by name still works on it). When the block ends
    normally the data is flushed to disk and the temporary replaces `path` with `os.replace`,
    atomic on POSIX and Windows; when it raises, the temporary is removed and `path` is left as
    it was. The file gets the permissions of a newly created file (the umask applies).

    OS errors while opening or replacing (no such directory, permission denied, `path` is a
    directory) become `InputError` naming `path`; exceptions from the block pass through.
    """
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise InputError(path, f"cannot write: directory {directory!r} does not exist")
    _, suffix = os.path.splitext(name)
    while True:
        temp = os.path.join(directory, f".{name}.tmp-{secrets.token_hex(4)}{suffix}")
        try:
            # Exclusive creation with the umask's permissions (mkstemp's would be 0o600).
            file = open(temp, "xb")
            break
        except FileExistsError:
            continue
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror}") from err
    try:
        with file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        try:
            os.replace(temp, path)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror}") from err
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise


def _write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path) as file:
        file.write(data)


def ensure_not_input(
    output_path: str | os.PathLike, input_paths: Iterable[str | os.PathLike | None]
) -> None:
    """Raise `InputError` if `output_path` is the same file as one of `input_paths`.

    Compared by resolved path (symlinks, `..`) and, where both exist, by `os.path.samefile`
    (hard links). `None` entries are skipped, so optional inputs can be passed as they are.
    """
    out = os.fspath(output_path)
    out_real = os.path.realpath(out)
    for input_path in input_paths:
        if input_path is None:
            continue
        inp = os.fspath(input_path)
        same = os.path.realpath(inp) == out_real
        if not same and os.path.exists(out) and os.path.exists(inp):
            same = os.path.samefile(out, inp)
        if same:
            raise InputError(out, f"output is the input file {inp}; refusing to overwrite an input")


# ---------------------------------------------------------------------- reading raw arrays

_NPY_MAGIC = b"\x93NUMPY"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_IMAGE_MAGICS = {
    "png": (_PNG_MAGIC,),
    "jpeg": (b"\xff\xd8\xff",),
    "tiff": (b"II*\x00", b"MM\x00*"),
    "exr": (_EXR_MAGIC,),
}
_DEPTH_EXTENSIONS = (".png", ".tif", ".tiff", ".exr", ".npy")
# The most pixels (array elements, for .npy) conefit decodes from one file: 2^27, e.g.
# 16384 x 8192, far beyond any depth sensor. A header declaring more is a crafted or corrupt
# file; it is refused from the header, before any memory is allocated for the pixels (OpenCV's
# own limit, 2^30, would still let a 30000 x 30000 header allocate gigabytes).
_MAX_PIXELS = 1 << 27


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    # OpenCV logs its own warnings to stderr ("PNG input buffer is incomplete"); the reason
    # reaches the user in the InputError instead, as the one line the CLI promises.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def _exr_supported() -> bool:
    return bool(cv2.haveImageWriter("probe.exr"))


def _exr_unsupported(path) -> InputError:
    return InputError(
        path,
        f"this OpenCV build ({cv2.__version__}) has no OpenEXR support; "
        "use a float32 TIFF (.tiff) or .npy instead",
    )


def _read_bytes(path) -> bytes:
    try:
        with open(path, "rb") as file:
            data = file.read()
    except FileNotFoundError as err:
        raise InputError(path, "no such file") from err
    except IsADirectoryError as err:
        raise InputError(path, "is a directory, not a file") from err
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror or err}") from err
    if not data:
        raise InputError(path, "empty file")
    return data


def _npy_header(path, data: bytes) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, dtype and data offset from a .npy header, parsed as data (`ast.literal_eval`
    inside NumPy, header length capped by NumPy), before anything is allocated."""
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        # Versions 2.0 and 3.0 differ only in the header's length field and text encoding,
        # which agree for every numeric dtype.
        read = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else (np.lib.format.read_array_header_2_0 if version in ((2, 0), (3, 0)) else None)
        )
        if read is None:
            raise ValueError(f"unsupported .npy format version {version}")
        shape, _, dtype = read(stream)
    except (ValueError, OSError, EOFError, SyntaxError) as err:
        raise InputError(path, f"corrupt .npy header ({err})") from err
    return tuple(shape), dtype, stream.tell()


def _load_npy(path, data: bytes) -> np.ndarray:
    if not data.startswith(_NPY_MAGIC):
        raise InputError(path, "not a NumPy .npy file (no NPY header)")
    shape, dtype, offset = _npy_header(path, data)
    if dtype.hasobject:
        # Unpickling runs arbitrary code; an object array has no business in a depth file.
        raise InputError(
            path,
            "holds Python objects (needs pickle), which conefit does not load; "
            "save a numeric array",
        )
    count = math.prod(shape)
    if count > _MAX_PIXELS:
        raise InputError(
            path,
            f"its header declares an array of shape {shape} ({count} elements), more "
            f"than the {_MAX_PIXELS} conefit reads",
        )
    needed, present = count * dtype.itemsize, len(data) - offset
    if present < needed:
        # Checked here because NumPy allocates the whole declared array before it reads.
        raise InputError(
            path,
            f"truncated .npy file: its header declares {dtype} of shape {shape} "
            f"({needed} bytes) but {present} bytes follow",
        )
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as err:
        if "pickle" in str(err).lower():
            raise InputError(
                path,
                "holds Python objects (needs pickle), which conefit does not load; "
                "save a numeric array",
            ) from err
        raise InputError(path, f"corrupt .npy file ({err})") from err
    except (OSError, EOFError) as err:
        raise InputError(path, f"corrupt or truncated .npy file ({err})") from err
    if not isinstance(array, np.ndarray):
        raise InputError(path, "not a single NumPy array")
    return array


# Adam7 passes: (first column, first row, column step, row step).
_ADAM7 = (
    (0, 0, 8, 8),
    (4, 0, 8, 8),
    (0, 4, 4, 8),
    (2, 0, 4, 4),
    (0, 2, 2, 4),
    (1, 0, 2, 2),
    (0, 1, 1, 2),
)
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def _check_png(path, data: bytes, expected_shape) -> None:
    """Refuse a PNG unless its chunks are all present and intact, its header declares the
    expected size (and at most `_MAX_PIXELS`), and its data hold all the pixels it declares.

    libpng prints its complaints about such files to stderr itself (past OpenCV's log level)
    and OpenCV allocates the declared image before libpng finds the data short, so these are
    caught here, from the chunk structure, before decoding.
    """
    corrupt = "truncated or corrupt PNG"
    pos, ihdr, idat = len(_PNG_MAGIC), None, []
    while True:
        if pos + 12 > len(data):
            raise InputError(path, f"{corrupt} (it ends before its IEND chunk)")
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise InputError(path, f"{corrupt} (its {kind!r} chunk runs past the end of the file)")
        body = data[pos + 8 : end - 4]
        if zlib.crc32(kind + body) != struct.unpack(">I", data[end - 4 : end])[0]:
            raise InputError(path, f"{corrupt} (CRC mismatch in its {kind!r} chunk)")
        if ihdr is None and kind != b"IHDR":
            raise InputError(path, f"{corrupt} (the first chunk is {kind!r}, not IHDR)")
        if kind == b"IHDR":
            if length != 13:
                raise InputError(path, f"{corrupt} (IHDR of {length} bytes, not 13)")
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos = end
    width, height, bits, colour, _, _, interlace = ihdr
    if width == 0 or height == 0 or colour not in _PNG_CHANNELS:
        raise InputError(
            path, f"{corrupt} (header declares {width}x{height}, colour type {colour})"
        )
    _check_size(path, width, height, expected_shape)
    bits_per_pixel = _PNG_CHANNELS[colour] * bits
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    needed = 0
    for x0, y0, dx, dy in passes:
        w, h = -(-(width - x0) // dx), -(-(height - y0) // dy)
        if w > 0 and h > 0:
            needed += h * (1 + -(-(w * bits_per_pixel) // 8))  # a filter byte per row
    try:
        present = len(zlib.decompressobj().decompress(b"".join(idat), needed))
    except zlib.error as err:
        raise InputError(path, f"{corrupt} (its image data does not inflate: {err})") from err
    if present < needed:
        raise InputError(
            path,
            f"{corrupt} (its image data holds {present} of the {needed} bytes its "
            f"{width}x{height} header declares)",
        )


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a classic TIFF's first image directory, or None where it cannot be
    read (OpenCV then reports the file as it finds it)."""
    order = "<" if data[:2] == b"II" else ">"
    try:
        (offset,) = struct.unpack(order + "I", data[4:8])
        (count,) = struct.unpack(order + "H", data[offset : offset + 2])
        sizes = {}
        for i in range(count):
            entry = data[offset + 2 + 12 * i : offset + 14 + 12 * i]
            tag, kind, n = struct.unpack(order + "HHI", entry[:8])
            if tag in (256, 257) and n == 1 and kind in (3, 4):
                fmt = order + ("H" if kind == 3 else "I")
                sizes[tag] = struct.unpack(fmt, entry[8 : 8 + struct.calcsize(fmt)])[0]
    except struct.error:
        return None
    if 256 in sizes and 257 in sizes:
        return sizes[256], sizes[257]
    return None


def _check_size(path, width: int, height: int, expected_shape) -> None:
    if width * height > _MAX_PIXELS:
        raise InputError(
            path,
            f"its header declares a {width}x{height} image ({width * height} pixels), more "
            f"than the {_MAX_PIXELS} conefit reads",
        )
    if expected_shape is not None and (height, width) != tuple(expected_shape):
        eh, ew = expected_shape
        raise InputError(path, f"image is {width}x{height} but the camera is {ew}x{eh}")


def _check_declared_size(path, data: bytes, expected_shape) -> None:
    """Refuse, from the header alone, a PNG or TIFF whose declared size is over `_MAX_PIXELS`
    or differs from `expected_shape` (height, width), before decoding allocates it (and a PNG
    whose chunks are damaged, see `_check_png`)."""
    if data.startswith(_PNG_MAGIC):
        _check_png(path, data, expected_shape)
    elif data.startswith(_IMAGE_MAGICS["tiff"]):
        size = _tiff_size(data)
        if size is not None:
            _check_size(path, *size, expected_shape)


def _decode_image(path, data: bytes) -> np.ndarray:
    if data.startswith(_EXR_MAGIC) and not _exr_supported():
        raise _exr_unsupported(path)
    try:
        with _quiet_opencv():
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise InputError(path, f"OpenCV cannot decode it ({_opencv_reason(err)})") from err
    if image is None:
        if data.startswith(_PNG_MAGIC):
            raise InputError(path, "truncated or corrupt PNG")
        raise InputError(path, "not an image OpenCV can decode (expected PNG, TIFF, EXR or .npy)")
    return image


def _read_array(path, expected_shape=None, jpeg=None) -> tuple[np.ndarray, str]:
    """The raw array of an image or .npy file, and its format, told by content: "npy", "png",
    "jpeg", "tiff", "exr" or "image" (another format OpenCV decodes).

    A PNG or TIFF whose header declares another size than `expected_shape` (height, width), or
    more than `_MAX_PIXELS`, is refused before it is decoded; so is a JPEG, with the reason
    `jpeg`, where that is given."""
    data = _read_bytes(path)
    if str(path).lower().endswith(".npy") or data.startswith(_NPY_MAGIC):
        return _load_npy(path, data), "npy"
    if str(path).lower().endswith(".exr") and not _exr_supported():
        raise _exr_unsupported(path)
    if jpeg is not None and data.startswith(_IMAGE_MAGICS["jpeg"]):
        raise InputError(path, jpeg)
    _check_declared_size(path, data, expected_shape)
    image = _decode_image(path, data)
    for fmt, magics in _IMAGE_MAGICS.items():
        if data.startswith(magics):
            return image, fmt
    return image, "image"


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
    raw, kind = _read_array(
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
        _write_bytes(path, buffer.getvalue())
    else:
        if ext == ".exr" and not _exr_supported():
            raise _exr_unsupported(path)
        _write_image(path, ext, depth.astype(np.float32))


def _write_image(path, ext: str, image: np.ndarray) -> None:
    try:
        with _quiet_opencv():
            ok, buffer = cv2.imencode(ext, image)
    except cv2.error as err:
        raise InputError(path, f"OpenCV cannot encode it ({_opencv_reason(err)})") from err
    if not ok:
        raise InputError(path, f"OpenCV failed to encode a {ext} image")
    _write_bytes(path, buffer.tobytes())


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
    raw, kind = _read_array(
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
        _write_bytes(path, buffer.getvalue())
    else:
        _write_image(path, ".png", inside.astype(np.uint8) * np.uint8(255))


# ---------------------------------------------------------------------- cameras

_PLAIN_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
_PLAIN_CAMERA_OPTIONAL = ("dist", "R", "t", "rvec", "tvec")
_OPENCV_CAMERA_KEYS = ("camera_matrix", "image_width", "image_height")
_OPENCV_CAMERA_OPTIONAL = ("distortion_coefficients", "R", "t", "rvec", "tvec")
# A rotation read from text is rounded to the digits it was printed with (6 for many tools).
# Anything within sqrt(float32 eps) of orthonormal, what `Camera` itself accepts at JAX's default
# precision, is such a rounding and is snapped to the nearest rotation, so that float64 work
# downstream sees an exact one; anything further off is some other matrix and an error.
_ROTATION_TOL = float(np.sqrt(np.finfo(np.float32).eps))


def read_camera(path: str | os.PathLike):
    """Read a calibration into a `conefit.Camera`.

    **Formats** (told apart by content; the extension does not matter):

    - OpenCV `FileStorage` YAML or JSON, as `cv2.FileStorage` and OpenCV's calibration sample
      write it: `camera_matrix` (3x3), `image_width`, `image_height`, optionally
      `distortion_coefficients` (1xN or Nx1, N = 4, 5 or 8; absent means none; 12 or 14 whose
      thin-prism and tilt terms are all zero are cut to 8), and a world-to-camera pose
      `x_cam = R @ x_world + t` given as `R` (3x3) and/or `t` (3 elements, any shape), or as
      `rvec` (Rodrigues, radians) and/or `tvec`. Other keys (`avg_reprojection_error`,
      `calibration_time`, ...) are ignored. Matrices written as plain `rows`/`cols`/`data` maps
      (ROS camera_info YAML) are read too.
    - Plain JSON `{"fx", "fy", "cx", "cy", "width", "height"}` with optional `"dist"`, `"R"`,
      `"t"`, `"rvec"`, `"tvec"`; other keys are an error, so that a typo is not ignored.

    Focal lengths must be finite and > 0, sizes positive integers, the camera matrix
    `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` (skew is not supported), and `R` a rotation
    (within rounding, then snapped to the nearest one). Every problem raises `InputError`
    naming the file, including a `ValueError` from `Camera` itself.
    """
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(
            path, "not a text file (expected OpenCV YAML/JSON or JSON calibration)"
        ) from err
    if text.lstrip().startswith("{"):
        content = _parse_json(path, text)
        if not isinstance(content, dict):
            raise InputError(path, "the JSON must be an object of calibration fields")
        if "camera_matrix" not in content:
            if not any(k in content for k in _PLAIN_CAMERA_KEYS):
                raise InputError(
                    path,
                    "not a calibration: expected OpenCV's camera_matrix, image_width, "
                    "image_height or plain fx, fy, cx, cy, width, height",
                )
            return _plain_camera(path, content)
    # OpenCV YAML, or OpenCV JSON: read both by OpenCV itself, so its matrix encodings
    # (`!!opencv-matrix`, `type_id`, `opencv-nd-matrix`, the `dt` codes) mean what OpenCV means.
    with _quiet_opencv():
        values = _read_filestorage(path, _OPENCV_CAMERA_KEYS + _OPENCV_CAMERA_OPTIONAL)
    return _opencv_camera(path, values)


def _parse_json(path, text: str) -> Any:
    """`json.loads` (data only: objects, arrays, strings, numbers), every failure an
    `InputError`: bad syntax, nesting deeper than Python's recursion limit, and integers with
    more digits than Python converts (`sys.get_int_max_str_digits`)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(
            path, f"not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})"
        ) from err
    except RecursionError:
        # Raised and unwound inside the decoder: the interpreter is fine afterwards.
        raise InputError(path, "not valid JSON for conefit: nested too deeply") from None
    except ValueError as err:
        raise InputError(path, f"not valid JSON ({err})") from err


def _opencv_reason(err: BaseException) -> str:
    """The informative tail of an OpenCV error: 'line 3: Missing , between the elements'."""
    message = str(err)
    match = re.search(r"\((\d+)\): ([^']*)'", message)
    if match:
        return f"line {match[1]}: {match[2].strip()}"
    match = re.search(r"error: \([-\d]+:[^)]*\) (.*)", message)
    return match[1].strip() if match else message.strip()


def _read_filestorage(path, keys: Iterable[str]) -> dict[str, Any]:
    """The given top-level keys of a FileStorage file, as floats, strings and float64 arrays."""
    try:
        storage = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:
        # A parse failure surfaces as SystemError with the cv2.error as its cause.
        cause = err.__cause__ if isinstance(err.__cause__, cv2.error) else err
        reason = _opencv_reason(cause)
        if "buf" in reason:
            reason = "nothing to read"
        raise InputError(path, f"not an OpenCV YAML/JSON calibration ({reason})") from err
    try:
        if not storage.isOpened():
            raise InputError(path, "OpenCV cannot open it as a YAML/JSON calibration")
        root = storage.root()
        if not root.isMap():
            raise InputError(path, "not a calibration: the top level must be a map of keys")
        present = set(root.keys())
        return {key: _node_value(path, key, storage.getNode(key)) for key in keys if key in present}
    finally:
        storage.release()


def _node_value(path, key: str, node) -> Any:
    try:
        if node.isInt() or node.isReal():
            return node.real()
        if node.isString():
            return node.string()
        if node.isSeq():
            items = [_node_value(path, key, node.at(i)) for i in range(node.size())]
            try:
                return np.asarray(items, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(path, f"`{key}` must be numbers, got {items!r}") from None
        if node.isMap():
            fields = set(node.keys())
            if {"rows", "cols", "data"} <= fields and "dt" not in fields:
                # ROS camera_info style: a matrix without OpenCV's type tag.
                rows, cols = node.getNode("rows").real(), node.getNode("cols").real()
                data = np.asarray(_node_value(path, key, node.getNode("data")), np.float64)
                if data.size != rows * cols:
                    raise InputError(
                        path, f"`{key}` says {rows:g}x{cols:g} but holds {data.size} numbers"
                    )
                return data.reshape(int(rows), int(cols))
            matrix = node.mat()
            if matrix is None:
                raise InputError(path, f"`{key}` is a map, not a matrix")
            return np.asarray(matrix, dtype=np.float64)
    except cv2.error as err:
        raise InputError(path, f"`{key}` is not a valid matrix ({_opencv_reason(err)})") from err
    return None


def _opencv_camera(path, values: Mapping[str, Any]):
    missing = [k for k in _OPENCV_CAMERA_KEYS if k not in values]
    if missing:
        raise InputError(path, f"missing key{'s' * (len(missing) > 1)} {', '.join(missing)}")
    K = _matrix(path, "camera_matrix", values["camera_matrix"])
    if K.shape != (3, 3):
        raise InputError(path, f"`camera_matrix` must be 3x3, got {_shape_text(K.shape)}")
    if not np.all(np.isfinite(K)):
        raise InputError(path, f"`camera_matrix` must be finite, got {K.tolist()}")
    if K[0, 1] != 0:
        raise InputError(
            path,
            f"`camera_matrix` has skew K[0,1] = {K[0, 1]:.6g}; cameras with skew are not supported",
        )
    if K[1, 0] != 0 or tuple(K[2]) != (0.0, 0.0, 1.0):
        raise InputError(
            path, f"`camera_matrix` must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )
    fields = {
        "fx": K[0, 0],
        "fy": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "width": values["image_width"],
        "height": values["image_height"],
        "dist": values.get("distortion_coefficients"),
    }
    for name in ("R", "t", "rvec", "tvec"):
        fields[name] = values.get(name)
    return _build_camera(
        path,
        fields,
        names={"width": "image_width", "height": "image_height", "dist": "distortion_coefficients"},
    )


def _plain_camera(path, content: Mapping[str, Any]):
    unknown = [k for k in content if k not in _PLAIN_CAMERA_KEYS + _PLAIN_CAMERA_OPTIONAL]
    if unknown:
        raise InputError(path, _unknown_keys(unknown, _PLAIN_CAMERA_KEYS + _PLAIN_CAMERA_OPTIONAL))
    missing = [k for k in _PLAIN_CAMERA_KEYS if k not in content]
    if missing:
        raise InputError(path, f"missing key{'s' * (len(missing) > 1)} {', '.join(missing)}")
    fields = dict(content)
    for name in ("fx", "fy", "cx", "cy"):
        fields[name] = _number(path, name, content[name])
    for name in _PLAIN_CAMERA_OPTIONAL:
        if content.get(name) is not None:
            fields[name] = _matrix(path, name, content[name])
    return _build_camera(path, fields, names={})


def _build_camera(path, fields: dict[str, Any], names: Mapping[str, str]):
    for name in ("fx", "fy"):
        if not (math.isfinite(fields[name]) and fields[name] > 0):
            raise InputError(path, f"focal length {name} = {fields[name]} must be finite and > 0")
    for name in ("cx", "cy"):
        if not math.isfinite(fields[name]):
            raise InputError(path, f"principal point {name} = {fields[name]} must be finite")
    sizes = {}
    for name in ("width", "height"):
        value = fields[name]
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not (float(value).is_integer() and value > 0)
        ):
            raise InputError(
                path, f"`{names.get(name, name)}` must be a positive integer, got {value!r}"
            )
        sizes[name] = int(value)

    dist = fields.get("dist")
    if dist is not None:
        dist_name = names.get("dist", "dist")
        dist = _matrix(path, dist_name, dist)
        if sum(d != 1 for d in dist.shape) > 1:
            raise InputError(
                path, f"`{dist_name}` must be 1xN or Nx1, got {_shape_text(dist.shape)}"
            )
        dist = dist.reshape(-1)
        # calibrateCamera with the rational model and a thin-prism/tilt-capable flag set can
        # write 12 or 14 coefficients whose extra terms are zero: the same lens as the first 8.
        if dist.size in (12, 14) and not np.any(dist[8:]):
            dist = dist[:8]
        if not np.all(np.isfinite(dist)):
            raise InputError(path, f"`{dist_name}` must be finite, got {dist.tolist()}")

    R = _rotation(path, fields)
    t = None
    for name in ("t", "tvec"):
        if fields.get(name) is not None:
            if t is not None:
                raise InputError(path, "both `t` and `tvec` given; give one translation")
            t = _matrix(path, name, fields[name])
            if t.size != 3:
                raise InputError(path, f"`{name}` must have 3 elements, got {_shape_text(t.shape)}")
            t = t.reshape(3)
            if not np.all(np.isfinite(t)):
                raise InputError(path, f"`{name}` must be finite, got {t.tolist()}")

    from ._camera import Camera

    try:
        # Python floats and lists, so that the Camera takes JAX's default float.
        return Camera(
            float(fields["fx"]),
            float(fields["fy"]),
            float(fields["cx"]),
            float(fields["cy"]),
            sizes["width"],
            sizes["height"],
            R=None if R is None else R.tolist(),
            t=None if t is None else t.tolist(),
            dist=None if dist is None or dist.size == 0 else dist.tolist(),
        )
    except ValueError as err:
        raise InputError(path, str(err)) from err


def _rotation(path, fields: Mapping[str, Any]) -> np.ndarray | None:
    if fields.get("R") is not None and fields.get("rvec") is not None:
        raise InputError(path, "both `R` and `rvec` given; give one rotation")
    if fields.get("rvec") is not None:
        rvec = _matrix(path, "rvec", fields["rvec"])
        if rvec.size != 3:
            raise InputError(path, f"`rvec` must have 3 elements, got {_shape_text(rvec.shape)}")
        if not np.all(np.isfinite(rvec)):
            raise InputError(path, f"`rvec` must be finite, got {rvec.reshape(-1).tolist()}")
        return cv2.Rodrigues(rvec.reshape(3, 1))[0]
    if fields.get("R") is None:
        return None
    R = _matrix(path, "R", fields["R"])
    if R.shape != (3, 3):
        raise InputError(path, f"`R` must be 3x3, got {_shape_text(R.shape)}")
    if not np.all(np.isfinite(R)):
        raise InputError(path, f"`R` must be finite, got {R.tolist()}")
    error = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if not error <= _ROTATION_TOL:
        raise InputError(
            path, f"`R` is not a rotation: max |R^T R - I| = {error:.3g} > {_ROTATION_TOL:.1g}"
        )
    if np.linalg.det(R) < 0:
        raise InputError(path, "`R` is a reflection (det = -1), not a rotation")
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def _matrix(path, key: str, value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.dtype == np.float64:
        return value
    if isinstance(value, (str, bytes, bool, dict)) or value is None:
        raise InputError(path, f"`{key}` must be numbers, got {value!r}")
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"`{key}` must be numbers, got {value!r}") from None
    if _has_bool(value):
        raise InputError(path, f"`{key}` must be numbers, got {value!r}")
    return array


def _has_bool(value) -> bool:
    if isinstance(value, bool):
        return True
    if isinstance(value, (list, tuple)):
        return any(_has_bool(v) for v in value)
    return False


def _number(path, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"`{key}` must be a number, got {value!r}")
    return float(value)


def _shape_text(shape: tuple[int, ...]) -> str:
    return "x".join(str(s) for s in shape) if shape else "a scalar"


def _unknown_keys(unknown: Iterable[str], known: Iterable[str]) -> str:
    parts = []
    for key in unknown:
        close = difflib.get_close_matches(str(key), list(known), n=1)
        parts.append(f"{key!r} (did you mean {close[0]!r}?)" if close else repr(key))
    return f"unknown key{'s' * (len(parts) > 1)} {', '.join(parts)}; expected {', '.join(known)}"


def write_camera(path: str | os.PathLike, camera) -> None:
    """Write a Camera atomically as OpenCV FileStorage: JSON for `.json`, YAML otherwise (headed
    `%YAML:1.0`, as OpenCV 4 writes it and every OpenCV version reads it).

    Keys: `image_width`, `image_height`, `camera_matrix` (3x3), `distortion_coefficients`
    (1x5, or 1x8 when the rational terms k4..k6 are used), `R` (3x3) and `t` (3x1). Readable
    by `read_camera`, `cv2.FileStorage` and OpenCV's calibration sample.
    """
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".yaml", ".yml", ".json"):
        raise InputError(
            path,
            f"unknown calibration format {ext or '(no extension)'!r}; use .yaml, .yml or .json",
        )
    fx, fy, cx, cy = (float(np.asarray(getattr(camera, k))) for k in ("fx", "fy", "cx", "cy"))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = np.asarray(camera.dist, dtype=np.float64).reshape(-1)
    if dist.size > 5 and not np.any(dist[5:]):
        dist = dist[:5]
    elif dist.size < 5:
        dist = np.pad(dist, (0, 5 - dist.size))
    with _quiet_opencv():
        storage = cv2.FileStorage(
            ".json" if ext == ".json" else ".yaml",
            cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY,
        )
        storage.write("image_width", int(camera.width))
        storage.write("image_height", int(camera.height))
        storage.write("camera_matrix", K)
        storage.write("distortion_coefficients", dist.reshape(1, -1))
        storage.write("R", np.asarray(camera.R, dtype=np.float64).reshape(3, 3))
        # As a 3x1 matrix rather than a 1-D array, which OpenCV 5 writes as `opencv-nd-matrix`
        # and OpenCV 4 cannot read.
        storage.write("t", np.asarray(camera.t, dtype=np.float64).reshape(3, 1))
        text = storage.releaseAndGetString()
    if text.startswith("%YAML") and "\n" in text:
        # OpenCV 5 heads YAML with "%YAML 1.2", which OpenCV 3 and 4 do not accept; all of them
        # read the "%YAML:1.0" that OpenCV 4 writes (the body is the same).
        text = "%YAML:1.0" + text[text.index("\n") :]
    _write_bytes(path, text.encode("utf-8"))


# ---------------------------------------------------------------------- cones and JSON

_CONE_KEYS = ("base", "axis", "height", "radius")
# A fit's JSON output describes a cone too, so that it can be passed back as an initial guess:
# these of its keys are known and ignored (`apex` is checked against the others).
_FIT_OUTPUT_KEYS = ("apex", "std", "converged", "message", "steps", "rms", "unidentified")


def read_cone(path: str | os.PathLike):
    """Read a `conefit.Cone` from JSON `{"base": [x, y, z], "axis": [x, y, z], "height": h,
    "radius": r}` (metres; `axis` any non-zero length, pointing from the base to the apex).

    The output of `write_json(path, cone_to_dict(cone))` and a fit's JSON output are read too:
    their `apex` must agree with the other fields, and the fit's statistics are ignored. Any
    other key is an error naming it (so that `"hieght"` is not silently dropped), as are
    missing keys, wrong lengths, non-numbers and values `Cone` refuses (zero axis, height or
    radius <= 0, non-finite).
    """
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(path, "not a text file (expected a cone as JSON)") from err
    content = _parse_json(path, text)
    if not isinstance(content, dict):
        raise InputError(path, 'a cone must be a JSON object {"base", "axis", "height", "radius"}')
    unknown = [k for k in content if k not in _CONE_KEYS + _FIT_OUTPUT_KEYS]
    if unknown:
        raise InputError(path, _unknown_keys(unknown, _CONE_KEYS))
    missing = [k for k in _CONE_KEYS if k not in content]
    if missing:
        raise InputError(path, f"missing key{'s' * (len(missing) > 1)} {', '.join(missing)}")
    base, axis = (_vector3(path, k, content[k]) for k in ("base", "axis"))
    height, radius = (_number(path, k, content[k]) for k in ("height", "radius"))

    from ._cone import Cone

    try:
        cone = Cone(base, axis, height, radius)
    except ValueError as err:
        raise InputError(path, str(err)) from err
    if "apex" in content:
        apex = np.asarray(_vector3(path, "apex", content["apex"]))
        expected = np.asarray(base) + height * np.asarray(axis) / np.linalg.norm(axis)
        # The apex is written from float32 or float64 values and rounded to ~17 digits; a
        # mismatch beyond float32 rounding of the cone's size means someone edited one of them.
        scale = np.linalg.norm(base) + height + radius
        tol = 16 * np.finfo(np.float32).eps * scale
        if not np.all(np.abs(apex - expected) <= tol):
            raise InputError(
                path,
                f"`apex` {apex.tolist()} disagrees with base + height * axis/|axis| = "
                f"{expected.tolist()}; remove it or fix it",
            )
    return cone


def _vector3(path, key: str, value: Any) -> list[float]:
    if not isinstance(value, list) or len(value) != 3:
        raise InputError(path, f"`{key}` must be a list of 3 numbers, got {value!r}")
    return [_number(path, key, v) for v in value]


def cone_to_dict(cone) -> dict[str, Any]:
    """A Cone as plain Python: `base`, `axis` (unit length), `height`, `radius`, `apex`.

    Lists of floats (nested for a batched cone) and floats, ready for `write_json`.
    """
    return {
        "base": np.asarray(cone.base, dtype=np.float64).tolist(),
        "axis": np.asarray(cone.direction, dtype=np.float64).tolist(),
        "height": np.asarray(cone.height, dtype=np.float64).tolist(),
        "radius": np.asarray(cone.radius, dtype=np.float64).tolist(),
        "apex": np.asarray(cone.apex, dtype=np.float64).tolist(),
    }


def _json_default(value):
    # NumPy and JAX arrays and scalars; anything else is the caller's mistake.
    if hasattr(value, "__array__"):
        return np.asarray(value).tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write `obj` as indented JSON atomically; NumPy and JAX arrays become lists.

    Non-finite floats are written as `NaN` / `Infinity`, as Python's `json` reads them back
    (an unidentified field's standard deviation may be inf).
    """
    text = json.dumps(obj, indent=2, default=_json_default) + "\n"
    _write_bytes(path, text.encode("utf-8"))
