"""Image and .npy files decoded with care: the format told by content, and a size declared in a
header checked before anything is allocated for it.

A crafted or corrupt file runs no code (a .npy is loaded without pickle) and cannot make
conefit allocate what its header claims: it is refused from the header, as one `InputError`.
"""

from __future__ import annotations

import io
import math
import struct
import zlib

import cv2
import numpy as np

from ._io import InputError, opencv_reason, quiet_opencv, read_bytes

_NPY_MAGIC = b"\x93NUMPY"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_IMAGE_MAGICS = {
    "png": (_PNG_MAGIC,),
    "jpeg": (b"\xff\xd8\xff",),
    "tiff": (b"II*\x00", b"MM\x00*"),
    "exr": (_EXR_MAGIC,),
}
# The most pixels (array elements, for .npy) conefit decodes from one file: 2^27, e.g.
# 16384 x 8192, far beyond any depth sensor. A header declaring more is a crafted or corrupt
# file; it is refused from the header, before any memory is allocated for the pixels (OpenCV's
# own limit, 2^30, would still let a 30000 x 30000 header allocate gigabytes).
_MAX_PIXELS = 1 << 27


def exr_supported() -> bool:
    """Whether this OpenCV build reads and writes OpenEXR."""
    return bool(cv2.haveImageWriter("probe.exr"))


def exr_unsupported(path) -> InputError:
    """The error for an EXR file where `exr_supported()` is false."""
    return InputError(
        path,
        f"this OpenCV build ({cv2.__version__}) has no OpenEXR support; "
        "use a float32 TIFF (.tiff) or .npy instead",
    )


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
    if data.startswith(_EXR_MAGIC) and not exr_supported():
        raise exr_unsupported(path)
    try:
        with quiet_opencv():
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise InputError(path, f"OpenCV cannot decode it ({opencv_reason(err)})") from err
    if image is None:
        if data.startswith(_PNG_MAGIC):
            raise InputError(path, "truncated or corrupt PNG")
        raise InputError(path, "not an image OpenCV can decode (expected PNG, TIFF, EXR or .npy)")
    return image


def read_array(path, expected_shape=None, jpeg=None) -> tuple[np.ndarray, str]:
    """The raw array of an image or .npy file, and its format, told by content: "npy", "png",
    "jpeg", "tiff", "exr" or "image" (another format OpenCV decodes).

    A PNG or TIFF whose header declares another size than `expected_shape` (height, width), or
    more than `_MAX_PIXELS`, is refused before it is decoded; so is a JPEG, with the reason
    `jpeg`, where that is given."""
    data = read_bytes(path)
    if str(path).lower().endswith(".npy") or data.startswith(_NPY_MAGIC):
        return _load_npy(path, data), "npy"
    if str(path).lower().endswith(".exr") and not exr_supported():
        raise exr_unsupported(path)
    if jpeg is not None and data.startswith(_IMAGE_MAGICS["jpeg"]):
        raise InputError(path, jpeg)
    _check_declared_size(path, data, expected_shape)
    image = _decode_image(path, data)
    for fmt, magics in _IMAGE_MAGICS.items():
        if data.startswith(magics):
            return image, fmt
    return image, "image"
