"""Bad input, across the API and the command line: a catalogue, each entry tested.

The library raises `ValueError` naming the argument (in backticks); the command line prints
one line on stderr, `conefit <command>: error: <what>`, with no traceback, exits with 2, leaves
every input file as it was and writes no output, not even a temporary. Untrusted files run no
code and cannot make conefit allocate what their headers claim: a crafted file is refused
from its header.

Catalogue, each bad input with where it is tested (in this file unless a test is named with
its file):

1.  Cone with NaN/inf fields, zero axis, height/radius <= 0, wrong shapes, strings:
    `test_cone_invalid`
2.  Camera with NaN/inf/0/negative focal lengths, NaN principal point, bad sizes, non-rotation or
    reflected R, non-finite t, bad distortion: test_camera.py::test_invalid_arguments_raise,
    ::test_reflection_and_unsupported_models_say_why, ::test_from_opencv_invalid,
    ::test_look_at_invalid, `test_camera_invalid`
3.  intersect: origins/directions of the wrong shape: test_intersect.py::test_bad_shapes,
    `test_intersect_invalid`
4.  fit_depth: depth of the wrong shape, integer depth: test_fit.py::test_bad_depth_shape,
    ::test_integer_depth
5.  fit_depth: a bool mask or complex array as depth: `test_fit_depth_wrong_dtype`
6.  fit_depth: depth with no valid pixel (0, NaN, inf): test_fit.py::test_no_valid_pixels
7.  fit_depth: negative depths: `test_fit_depth_negative`
8.  fit_depth: 0, NaN, +inf, -inf are invalid markers, honoured alike (not errors):
    `test_invalid_markers_are_honoured`
9.  fit_depth: camera not a Camera, init not a single Cone, init with bad values:
    `test_fit_depth_bad_camera_and_init`
10. fit_depth: `fixed` naming an unknown field / without init:
    test_fit.py::test_fixed_unknown_field, ::test_fixed_needs_init
11. fit_depth: `fixed` holding every field, not a sequence: `test_fit_depth_bad_fixed`
12. fit_depth: bad robust / solver: test_fit.py::test_bad_robust_and_solver
13. fit_depth: sigma, silhouette_weight, max_steps, max_rounds, capped out of range or of the wrong
    type: `test_fit_depth_bad_options`
14. depth scale 0, negative, NaN, inf, a string, a bool: test_io.py::test_invalid_depth_scale (API);
    `test_cli_errors[depth-scale-negative]`, test_cli.py::test_render_errors (CLI)
15. depth scale missing (the option without its value): `test_cli_usage_errors`,
    `test_cli_usage_error_is_one_line`
16. write_depth/read_depth: depth array of the wrong shape; bad expected_shape: `test_io_bad_arrays`
17. depth file missing, a directory, empty, text named .png, 8-bit, colour:
    test_io.py::test_depth_missing_file, ::test_depth_directory, ::test_depth_empty_file,
    ::test_depth_text_named_png, ::test_depth_8bit_png, ::test_depth_colour_png;
    `test_cli_errors[depth-missing]`
18. depth file unreadable (no read permission): `test_cli_errors[depth-unreadable]`
19. truncated PNG; PNG with a corrupt chunk; nothing on stderr from libpng:
    test_io.py::test_depth_truncated_png, `test_truncated_and_corrupt_png_are_silent`,
    `test_cli_errors[depth-truncated-png]`, `[depth-png-crc]`
20. PNG header declaring 100000x100000, or a size its data do not hold: `test_huge_declared_image`,
    `test_cli_errors[depth-huge-png]`, `[depth-png-short-data]`
21. TIFF header declaring 60000x60000: `test_huge_declared_image`,
    `test_cli_errors[depth-huge-tiff]`
22. .npy with a pickled object (code in __reduce__):
    test_io.py::test_depth_pickled_npy_is_not_unpickled, `test_cli_errors[depth-pickle-npy]`
23. .npy header with a huge shape; truncated .npy: `test_npy_huge_header_allocates_nothing`,
    `test_cli_errors[depth-huge-npy]`, `[depth-truncated-npy]`
24. depth negative in a file; wrong size for the camera: test_io.py::test_depth_negative,
    ::test_depth_wrong_size; `test_cli_errors[depth-negative]`, `[depth-wrong-size]`
25. depth file with no valid pixel (CLI): `test_cli_errors[depth-no-valid-pixel]`
26. calibration missing keys (OpenCV and plain JSON): test_io.py::test_camera_missing_key,
    ::test_camera_plain_json_missing_and_unknown_keys; `test_cli_errors[camera-missing-key]`
27. calibration R not a rotation / a reflection: test_io.py::test_camera_not_a_rotation,
    ::test_camera_reflection; `test_cli_errors[camera-not-rotation]`
28. calibration with NaN focal length, skew, binary, a directory:
    test_io.py::test_camera_nan_focal_length, ::test_camera_skew, ::test_camera_binary_file;
    `test_cli_errors[camera-nan-fx]`, `[camera-directory]`
29. deeply nested JSON (cone, calibration), nested YAML: `test_deeply_nested_files`,
    `test_cli_errors[camera-nested-json]`, `[init-nested-json]`, `[cone-nested-json]`
30. YAML with a `!!python/object/apply` tag: `test_yaml_python_tag_runs_nothing`
31. JSON integer of 5000 digits (beyond Python's int-conversion limit):
    `test_cli_errors[init-huge-integer]`
32. cone file with NaN, zero axis, unknown key: test_io.py::test_cone_bad_file,
    test_cli.py::test_render_errors[cone-bad-key]; `test_cli_errors[init-nan]`, `[cone-zero-axis]`
33. `--fix` naming an unknown field, `--fix` without `--init`: test_cli.py::test_fit_option_errors
34. unknown option; an option without its value; no command:
    test_cli.py::test_usage_errors_are_argparse; `test_cli_usage_errors`;
    `test_cli_usage_error_is_one_line`
35. output in a missing folder (render, fit --json):
    test_cli.py::test_render_errors[depth-dir-missing]; `test_cli_errors[json-dir-missing]`
36. output that is a directory / that is an input: test_cli.py::test_render_errors,
    ::test_fit_option_errors; `test_cli_errors[overlay-is-directory]`
37. no traceback end to end, in a fresh process: `test_subprocess_no_traceback`
38. masks and cameras in different numbers: test_fit_masks.py::test_counts_must_match;
    test_cli_many.py::test_mask_view_errors
"""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import tracemalloc
import zlib

import cv2
import numpy as np
import pytest

import conefit
from conefit._cli import main
from conefit._io import InputError
from conefit._io_camera import read_camera, write_camera
from conefit._io_cone import read_cone, write_json
from conefit._io_images import read_depth, read_mask, write_depth
from conefit._observation import observe_depth

# A small camera and images: nothing here renders or fits, so nothing compiles but the
# pixel-ray grid of this one camera size.
W, H = 48, 36
CAMERA = conefit.Camera(50.0, 50.0, (W - 1) / 2, (H - 1) / 2, W, H)
CONE = {"base": [0.0, 0.0, 1.2], "axis": [0.0, 0.0, -1.0], "height": 0.3, "radius": 0.1}


def _blob_depth():
    """A 48x36 depth in metres: a disc of valid pixels between 0.9 and 1.1 m, 0 around it."""
    v, u = np.mgrid[0:H, 0:W]
    inside = (u - 24.0) ** 2 + (v - 18.0) ** 2 < 12.0**2
    return np.where(inside, 1.0 + 0.1 * np.cos(u / 5.0), 0.0)


# ---------------------------------------------------------------------- crafted files


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png(width, height, data=b"\x00" * 64, bits=16):
    """A PNG whose header declares `width` x `height` grey pixels and whose image data is
    `data`, deflated: small on disk whatever it claims."""
    header = struct.pack(">IIBBBBB", width, height, bits, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(data))
        + _png_chunk(b"IEND", b"")
    )


def _tiff(width, height):
    """A little-endian TIFF header and first directory declaring `width` x `height` float32
    pixels, with 16 bytes of strip data."""
    entries = [
        (256, 4, 1, width),
        (257, 4, 1, height),
        (258, 3, 1, 32),
        (259, 3, 1, 1),
        (262, 3, 1, 1),
        (273, 4, 1, 8),
        (277, 3, 1, 1),
        (278, 4, 1, height),
        (279, 4, 1, 16),
        (339, 3, 1, 3),
    ]
    ifd = struct.pack("<H", len(entries))
    for tag, kind, count, value in entries:
        ifd += struct.pack("<HHI", tag, kind, count) + struct.pack("<I", value)
    ifd += struct.pack("<I", 0)
    return b"II*\x00" + struct.pack("<I", 24) + b"\x00" * 16 + ifd


def _npy(shape, dtype="<f8", data=b"\x00" * 64):
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue() + data


class _CreatesFileWhenUnpickled:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


NESTED = 100_000  # far past Python's recursion limit (1000) and OpenCV's nesting limit


# ------------------------------------------------------------------ 1-3: Cone, Camera, intersect


@pytest.mark.parametrize(
    "name, value",
    [
        ("base", [np.nan, 0.0, 0.0]),
        ("base", [0.0, 0.0]),
        ("axis", [0.0, 0.0, 0.0]),
        ("axis", [0.0, np.inf, 1.0]),
        ("height", np.inf),
        ("height", 0.0),
        ("height", "tall"),
        ("radius", -0.1),
        ("radius", np.nan),
        ("radius", None),
    ],
)
def test_cone_invalid(name, value):
    fields = {"base": [0.0, 0.0, 0.0], "axis": [0.0, 0.0, 1.0], "height": 0.4, "radius": 0.1}
    with pytest.raises(ValueError, match=f"`{name}`"):
        conefit.Cone(**{**fields, name: value})


@pytest.mark.parametrize(
    "name, value",
    [
        ("t", [0.0, np.inf, 0.0]),
        ("R", np.eye(3)[[1, 0, 2]]),  # a permutation with det -1: a reflection
        ("R", [[1.0, 0, 0], [0, 1, 0]]),
        ("dist", [0.0, np.nan, 0.0, 0.0, 0.0]),
    ],
)
def test_camera_invalid(name, value):
    with pytest.raises(ValueError, match=f"`{name}`"):
        conefit.Camera(50.0, 50.0, 23.5, 17.5, W, H, **{name: value})


def test_intersect_invalid():
    cone = conefit.Cone(**{k: v for k, v in CONE.items()})
    with pytest.raises(ValueError, match="`origins`"):
        conefit.intersect(cone, np.zeros((4, 2)), np.ones((4, 3)))
    with pytest.raises(ValueError, match="`directions`"):
        conefit.intersect(cone, np.zeros(3), np.float64(1.0))


# ---------------------------------------------------------------------- 5-13: fit_depth


def test_fit_depth_wrong_dtype():
    depth = _blob_depth()
    with pytest.raises(ValueError, match="`depth` must hold floats"):
        conefit.fit_depth(depth > 0, CAMERA)
    with pytest.raises(ValueError, match="`depth` must hold floats"):
        conefit.fit_depth(depth.astype(np.complex128), CAMERA)


def test_fit_depth_negative():
    depth = _blob_depth()
    depth[18, 24] = -0.5
    depth[18, 25] = -1.0
    before = depth.copy()
    with pytest.raises(ValueError, match=r"`depth` has 2 negative values \(min -1 m\)"):
        conefit.fit_depth(depth, CAMERA)
    np.testing.assert_array_equal(depth, before)  # the caller's array is not modified


def test_invalid_markers_are_honoured():
    """0, NaN, +inf and -inf all mark a pixel invalid, with identical effect: the observation
    that every fit starts from (valid pixels, depths, silhouette band, noise level) is the
    same whichever marker the holes carry. Exact equality: no arithmetic touches the markers."""
    depth = _blob_depth()
    holes = depth == 0
    holes[18, 20:28] = True  # holes inside the object too
    reference = observe_depth(np.where(holes, 0.0, depth), CAMERA, 1.0)
    for marker in (np.nan, np.inf, -np.inf):
        marked = np.where(holes, marker, depth)
        kept = marked.copy()
        obs = observe_depth(marked, CAMERA, 1.0)
        np.testing.assert_array_equal(obs.valid, reference.valid)
        np.testing.assert_array_equal(obs.depth, reference.depth)
        np.testing.assert_array_equal(obs.band, reference.band)
        assert obs.noise == reference.noise
        np.testing.assert_array_equal(marked, kept)


def test_fit_depth_bad_camera_and_init():
    depth = _blob_depth()
    cone = conefit.Cone(**CONE)
    with pytest.raises(ValueError, match="`camera` must be a conefit.Camera, got dict"):
        conefit.fit_depth(depth, {"fx": 50.0})
    with pytest.raises(ValueError, match="`init` must be a conefit.Cone or None, got dict"):
        conefit.fit_depth(depth, CAMERA, init=dict(CONE))
    batched = conefit.Cone(np.zeros((2, 3)), np.tile([0.0, 0.0, 1.0], (2, 1)), [0.3, 0.4], 0.1)
    with pytest.raises(
        ValueError, match=r"`init` must be a single cone, got one with batch shape \(2,\)"
    ):
        conefit.fit_depth(depth, CAMERA, init=batched)
    # A Cone rebuilt by a tree operation skips Cone's checks: fit_depth does them.
    import jax

    negative = jax.tree.map(lambda x: -x, cone)
    with pytest.raises(ValueError, match="`init` must have finite fields"):
        conefit.fit_depth(depth, CAMERA, init=negative)


def test_fit_depth_bad_fixed():
    depth = _blob_depth()
    cone = conefit.Cone(**CONE)
    with pytest.raises(ValueError, match="`fixed` holds every field"):
        conefit.fit_depth(depth, CAMERA, init=cone, fixed=("base", "axis", "height", "radius"))
    with pytest.raises(ValueError, match="`fixed` must be a sequence of field names, got 3"):
        conefit.fit_depth(depth, CAMERA, init=cone, fixed=3)
    with pytest.raises(ValueError, match="`fixed` names unknown fields"):
        conefit.fit_depth(depth, CAMERA, init=cone, fixed="apex")


@pytest.mark.parametrize(
    "name, value",
    [
        ("sigma", 0.0),
        ("sigma", "wide"),
        ("sigma", np.nan),
        ("sigma", True),
        ("silhouette_weight", -1.0),
        ("silhouette_weight", np.inf),
        ("max_steps", 0),
        ("max_steps", 10.5),
        ("max_rounds", -1),
        ("capped", "yes"),
    ],
)
def test_fit_depth_bad_options(name, value):
    with pytest.raises(ValueError, match=f"`{name}`"):
        conefit.fit_depth(_blob_depth(), CAMERA, **{name: value})


# ---------------------------------------------------------------------- 16, 19-23, 29-30: files


def test_io_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="`depth_m`"):
        write_depth(tmp_path / "d.npy", np.ones((H, W, 2)))
    with pytest.raises(ValueError, match="`depth_m`"):
        write_depth(tmp_path / "d.npy", np.array(["1.0"]))
    write_depth(tmp_path / "ok.npy", _blob_depth())
    for bad in ((H,), (0, W), "36x48"):
        with pytest.raises(ValueError, match="`expected_shape`"):
            read_depth(tmp_path / "ok.npy", expected_shape=bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.npy"]


def test_truncated_and_corrupt_png_are_silent(tmp_path, capfd):
    """Refused from the chunk structure, before libpng (which prints its own complaints on
    the process's stderr, past OpenCV's logging) sees the file: stderr stays empty."""
    good = tmp_path / "good.png"
    write_depth(good, _blob_depth())
    data = good.read_bytes()
    capfd.readouterr()
    cases = {
        "cut.png": (data[:-6], "ends before its IEND chunk"),
        "cut-idat.png": (data[:-20], "chunk runs past the end of the file"),
        "crc.png": (data[:60] + bytes([data[60] ^ 0xFF]) + data[61:], "CRC mismatch"),
        "short.png": (_png(W, H, data=b"\x00" * 100), f"holds 100 of the {H * (1 + 2 * W)} bytes"),
        "bad-zlib.png": (
            data[:8]
            + _png_chunk(b"IHDR", data[16:29])
            + _png_chunk(b"IDAT", b"junk")
            + _png_chunk(b"IEND", b""),
            "does not inflate",
        ),
    }
    for name, (content, reason) in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        for read in (read_depth, read_mask):
            with pytest.raises(InputError, match="truncated or corrupt PNG") as info:
                read(path)
            assert reason in str(info.value), info.value
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("kind", ["png", "tiff"])
def test_huge_declared_image(tmp_path, capfd, kind):
    """A few hundred bytes declaring 1e10 (PNG) or 3.6e9 (TIFF) pixels: refused from the
    header, quickly and with no MemoryError; with the camera's size given, any other declared
    size is refused from the header too."""
    big = _png(100_000, 100_000) if kind == "png" else _tiff(60_000, 60_000)
    path = tmp_path / f"big.{kind}"
    path.write_bytes(big)
    for read in (read_depth, read_mask):
        with pytest.raises(InputError, match=r"header declares a \d+x\d+ image .* more than"):
            read(path)
    other = _png(4000, 3000) if kind == "png" else _tiff(4000, 3000)
    path.write_bytes(other)
    with pytest.raises(InputError, match=f"image is 4000x3000 but the camera is {W}x{H}"):
        read_depth(path, expected_shape=(H, W))
    assert capfd.readouterr().err == ""


def test_npy_huge_header_allocates_nothing(tmp_path):
    """A .npy header claiming 8000 x 8000 float64 (512 MB) over 64 bytes of data: NumPy alone
    allocates the whole array before it finds the data short. Refused from the header: the
    Python-side peak allocation (NumPy reports its buffers to tracemalloc) stays far below
    the claim - 16 MB is room for the file's bytes and the interpreter's own bookkeeping."""
    claim = tmp_path / "claim.npy"
    claim.write_bytes(_npy((8000, 8000)))
    huge = tmp_path / "huge.npy"
    huge.write_bytes(_npy((100_000, 100_000)))
    tracemalloc.start()
    try:
        with pytest.raises(
            InputError,
            match=r"truncated .npy file: its header declares float64 "
            r"of shape \(8000, 8000\) \(512000000 bytes\) but 64 bytes follow",
        ):
            read_depth(claim)
        with pytest.raises(InputError, match=r"shape \(100000, 100000\) \(10000000000 elements\)"):
            read_depth(huge)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16e6, peak
    # An object dtype is refused from the header (never unpickled), a bad header cleanly.
    (tmp_path / "obj.npy").write_bytes(_npy((2,), dtype="|O"))
    with pytest.raises(InputError, match="Python objects"):
        read_depth(tmp_path / "obj.npy")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': oops}\n")
    with pytest.raises(InputError, match="corrupt .npy header"):
        read_mask(tmp_path / "junk.npy")


@pytest.mark.parametrize("opening", ["[", '{"fx": ', '{"base": '])
def test_deeply_nested_files(tmp_path, opening):
    path = tmp_path / "nested.json"
    closing = "]" * NESTED + ("}" if opening.startswith("{") else "")
    path.write_text(opening + "[" * NESTED + closing)
    for read in (read_camera, read_cone):
        with pytest.raises(InputError, match="nested|Too many nested") as info:
            read(path)
        assert "\n" not in str(info.value)
    yaml = tmp_path / "nested.yaml"
    yaml.write_text("%YAML:1.0\n---\ncamera_matrix: " + "[" * NESTED + "]" * NESTED + "\n")
    with pytest.raises(InputError, match="Too many nested"):
        read_camera(yaml)


def test_yaml_python_tag_runs_nothing(tmp_path):
    """YAML is parsed by OpenCV's FileStorage, as data: a PyYAML code tag is a string."""
    marker = tmp_path / "ran"
    path = tmp_path / "cam.yaml"
    path.write_text(
        "%YAML:1.0\n---\n"
        f'image_width: !!python/object/apply:os.system ["touch {marker}"]\n'
        "image_height: 36\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 50., 0., 23.5, 0., 50., 17.5, 0., 0., 1. ]\n"
    )
    with pytest.raises(InputError, match="`image_width` must be numbers"):
        read_camera(path)
    assert not marker.exists()


# ---------------------------------------------------------------------- the command line


def _snapshot(directory):
    """Every file under `directory` with its bytes and modification time."""
    out = {}
    for root, _, files in os.walk(directory):
        for name in files:
            path = os.path.join(root, name)
            out[os.path.relpath(path, directory)] = (
                open(path, "rb").read(),
                os.stat(path).st_mtime_ns,
            )
    return out


@pytest.fixture
def files(tmp_path):
    """Good inputs in `tmp_path`: cam.yaml (OpenCV), depth.png (16-bit mm), cone.json."""
    write_camera(tmp_path / "cam.yaml", CAMERA)
    write_depth(tmp_path / "depth.png", _blob_depth())
    write_json(tmp_path / "cone.json", CONE)
    return tmp_path


def _write(name, content):
    def setup(tmp):
        path = tmp / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)

    return setup


def _truncated_png(tmp):
    data = (tmp / "depth.png").read_bytes()
    (tmp / "bad.png").write_bytes(data[: len(data) // 2])


def _crc_png(tmp):
    data = bytearray((tmp / "depth.png").read_bytes())
    data[45] ^= 0x55  # inside the IDAT chunk's data
    (tmp / "bad.png").write_bytes(bytes(data))


def _pickle_npy(tmp):
    np.save(
        tmp / "bad.npy",
        np.array([_CreatesFileWhenUnpickled(tmp / "ran")], dtype=object),
        allow_pickle=True,
    )


def _truncated_npy(tmp):
    np.save(tmp / "bad.npy", _blob_depth().astype(np.float32))
    data = (tmp / "bad.npy").read_bytes()
    (tmp / "bad.npy").write_bytes(data[:-100])


def _negative_tiff(tmp):
    depth = _blob_depth().astype(np.float32)
    depth[3, 3] = -2.0
    cv2.imwrite(str(tmp / "bad.tiff"), depth)


def _camera_without(key):
    def setup(tmp):
        text = (tmp / "cam.yaml").read_text()
        lines = text.splitlines(keepends=True)
        start = next(i for i, line in enumerate(lines) if line.startswith(key + ":"))
        end = next(
            (i for i in range(start + 1, len(lines)) if not lines[i].startswith(" ")), len(lines)
        )
        (tmp / "bad.yaml").write_text("".join(lines[:start] + lines[end:]))

    return setup


def _camera_json(**change):
    content = {"fx": 50.0, "fy": 50.0, "cx": 23.5, "cy": 17.5, "width": W, "height": H, **change}
    return _write("bad.json", json.dumps(content))


def _unreadable(tmp):
    os.chmod(tmp / "depth.png", 0)


FIT = ["fit", "{tmp}/depth.png", "--camera", "{tmp}/cam.yaml"]
RENDER = [
    "render",
    "--camera",
    "{tmp}/cam.yaml",
    "--cone",
    "{tmp}/cone.json",
    "--depth",
    "{tmp}/out.png",
]

# (id, argv, setup(tmp) or None, what the one line must contain)
CLI_CASES = [
    (
        "depth-missing",
        ["fit", "{tmp}/nope.png", "--camera", "{tmp}/cam.yaml"],
        None,
        "nope.png: no such file",
    ),
    ("depth-unreadable", FIT, _unreadable, "depth.png: cannot read: Permission denied"),
    (
        "depth-truncated-png",
        ["fit", "{tmp}/bad.png", "--camera", "{tmp}/cam.yaml"],
        _truncated_png,
        "bad.png: truncated or corrupt PNG",
    ),
    (
        "depth-png-crc",
        ["fit", "{tmp}/bad.png", "--camera", "{tmp}/cam.yaml"],
        _crc_png,
        "CRC mismatch",
    ),
    (
        "depth-huge-png",
        ["fit", "{tmp}/bad.png", "--camera", "{tmp}/cam.yaml"],
        _write("bad.png", _png(100_000, 100_000)),
        "header declares a 100000x100000 image",
    ),
    (
        "depth-png-short-data",
        ["fit", "{tmp}/bad.png", "--camera", "{tmp}/cam.yaml"],
        _write("bad.png", _png(W, H)),
        "its image data holds 64 of the",
    ),
    (
        "depth-huge-tiff",
        ["fit", "{tmp}/bad.tiff", "--camera", "{tmp}/cam.yaml"],
        _write("bad.tiff", _tiff(60_000, 60_000)),
        "header declares a 60000x60000 image",
    ),
    (
        "depth-pickle-npy",
        ["fit", "{tmp}/bad.npy", "--camera", "{tmp}/cam.yaml"],
        _pickle_npy,
        "holds Python objects",
    ),
    (
        "depth-huge-npy",
        ["fit", "{tmp}/bad.npy", "--camera", "{tmp}/cam.yaml"],
        _write("bad.npy", _npy((100_000, 100_000))),
        "(10000000000 elements)",
    ),
    (
        "depth-truncated-npy",
        ["fit", "{tmp}/bad.npy", "--camera", "{tmp}/cam.yaml"],
        _truncated_npy,
        "truncated .npy file",
    ),
    (
        "depth-negative",
        ["fit", "{tmp}/bad.tiff", "--camera", "{tmp}/cam.yaml"],
        _negative_tiff,
        "1 negative depths (min -2 m)",
    ),
    (
        "depth-wrong-size",
        ["fit", "{tmp}/bad.png", "--camera", "{tmp}/cam.yaml"],
        lambda tmp: write_depth(tmp / "bad.png", np.ones((H, W + 1))),
        f"image is {W + 1}x{H} but the camera is {W}x{H}",
    ),
    (
        "depth-no-valid-pixel",
        ["fit", "{tmp}/bad.png", "--camera", "{tmp}/cam.yaml"],
        lambda tmp: write_depth(tmp / "bad.png", np.zeros((H, W))),
        "`depth` has 0 valid pixels",
    ),
    (
        "depth-scale-negative",
        FIT + ["--depth-scale", "-1"],
        None,
        "--depth-scale must be a finite number > 0",
    ),
    (
        "camera-missing-key",
        ["fit", "{tmp}/depth.png", "--camera", "{tmp}/bad.yaml"],
        _camera_without("camera_matrix"),
        "bad.yaml: missing key camera_matrix",
    ),
    (
        "camera-not-rotation",
        ["fit", "{tmp}/depth.png", "--camera", "{tmp}/bad.json"],
        _camera_json(R=[[2.0, 0, 0], [0, 2, 0], [0, 0, 2]]),
        "`R` is not a rotation",
    ),
    (
        "camera-nan-fx",
        RENDER[:2] + ["{tmp}/bad.json"] + RENDER[3:],
        _camera_json(fx=float("nan")),
        "focal length fx = nan",
    ),
    (
        "camera-nested-json",
        ["fit", "{tmp}/depth.png", "--camera", "{tmp}/bad.json"],
        _write("bad.json", '{"fx": ' + "[" * NESTED + "]" * NESTED + "}"),
        "nested too deeply",
    ),
    ("camera-directory", ["fit", "{tmp}/depth.png", "--camera", "{tmp}"], None, "is a directory"),
    (
        "init-nested-json",
        FIT + ["--init", "{tmp}/bad.json"],
        _write("bad.json", '{"base": ' + "[" * NESTED + "]" * NESTED + "}"),
        "bad.json: not valid JSON for conefit: nested too deeply",
    ),
    (
        "init-huge-integer",
        FIT + ["--init", "{tmp}/bad.json"],
        _write("bad.json", '{"height": 1' + "0" * 5000 + "}"),
        "bad.json: not valid JSON",
    ),
    (
        "init-nan",
        FIT + ["--init", "{tmp}/bad.json"],
        _write("bad.json", json.dumps({**CONE, "height": float("nan")})),
        "`height` must be finite",
    ),
    (
        "cone-zero-axis",
        RENDER[:4] + ["{tmp}/bad.json"] + RENDER[5:],
        _write("bad.json", json.dumps({**CONE, "axis": [0, 0, 0]})),
        "`axis` must be non-zero",
    ),
    (
        "cone-nested-json",
        RENDER[:4] + ["{tmp}/bad.json"] + RENDER[5:],
        _write("bad.json", "[" * NESTED + "]" * NESTED),
        "nested too deeply",
    ),
    ("json-dir-missing", FIT + ["--json", "{tmp}/no/such/fit.json"], None, "does not exist"),
    ("overlay-is-directory", FIT + ["--overlay", "{tmp}"], None, "is a directory"),
]


@pytest.mark.parametrize(
    "argv, setup, expected", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES]
)
def test_cli_errors(capfd, monkeypatch, files, argv, setup, expected):
    if setup is _unreadable and os.geteuid() == 0:
        # Root reads files without read permission: the refusal the OS gives everyone else
        # is simulated at the one place conefit opens the file.
        real_open = open

        def refusing_open(path, *args, **kwargs):
            if os.fspath(path).endswith("depth.png"):
                raise PermissionError(13, "Permission denied", os.fspath(path))
            return real_open(path, *args, **kwargs)

        monkeypatch.setattr(conefit._io, "open", refusing_open, raising=False)
    if setup is not None:
        setup(files)
    before = _snapshot(files)
    code = main([a.replace("{tmp}", str(files)) for a in argv])
    out, err = capfd.readouterr()
    command = argv[0]
    assert code == 2, (code, err)
    assert out == ""
    assert err.startswith(f"conefit {command}: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert expected in err, err
    # Inputs untouched (bytes and mtime), no output, no temporary, no code run.
    assert _snapshot(files) == before
    assert not (files / "ran").exists()


def test_cli_usage_errors(capfd, files):
    """Unknown options, an option without its value, no command: argparse's exit 2, no
    traceback, nothing written."""
    before = _snapshot(files)
    fit = [a.replace("{tmp}", str(files)) for a in FIT]
    for argv, expected in (
        (fit + ["--bogus"], "unrecognized arguments: --bogus"),
        (fit + ["--depth-scale"], "argument --depth-scale: expected one argument"),
        (["fit"], "required"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ):
        code = main(argv)
        out, err = capfd.readouterr()
        assert code == 2 and out == "", (argv, code, out)
        assert expected in err and "Traceback" not in err, (argv, err)
    assert _snapshot(files) == before


def test_cli_usage_error_is_one_line(capfd, files):
    fit = [a.replace("{tmp}", str(files)) for a in FIT]
    for extra in (["--bogus"], ["--depth-scale"]):
        assert main(fit + extra) == 2
        err = capfd.readouterr().err
        assert err.count("\n") == 1 and err.startswith("conefit fit: error: "), err


def test_subprocess_no_traceback(files):
    """End to end in a fresh process (`python -m conefit`): a truncated depth PNG gives exit 2
    and exactly one line on stderr (libpng's and the interpreter's own output included), and
    touches nothing."""
    _truncated_png(files)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["XDG_CACHE_HOME"] = str(files / "xdg")
    before = _snapshot(files)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "conefit",
            "fit",
            str(files / "bad.png"),
            "--camera",
            str(files / "cam.yaml"),
            "--json",
            str(files / "fit.json"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("conefit fit: error: "), (
        proc.stderr
    )
    assert "Traceback" not in proc.stderr
    assert "bad.png: truncated or corrupt PNG" in proc.stderr
    after = {k: v for k, v in _snapshot(files).items() if not k.startswith("xdg")}
    assert after == before
