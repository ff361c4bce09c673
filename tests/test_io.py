"""Files: round trips within their quantisation, and one clear InputError per bad file.

All of it is NumPy and OpenCV on 32x24 images; JAX only builds a few Cameras and Cones.
"""

import json
import os
import pickle
import re

import cv2
import numpy as np
import pytest

import conefit
from conefit._camera import Camera
from conefit._io import InputError, atomic_write, ensure_not_input
from conefit._io_camera import read_camera, write_camera
from conefit._io_cone import cone_to_dict, read_cone, write_json
from conefit._io_decode import exr_supported
from conefit._io_images import read_depth, read_mask, write_depth, write_mask

HEIGHT, WIDTH = 24, 32


def _depth(seed=0):
    """A 32x24 depth in metres between 0.3 and 4, with invalid pixels of every kind."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 4.0, (HEIGHT, WIDTH)).astype(np.float32)
    depth[0, 0] = 0
    depth[0, 1] = np.nan
    depth[0, 2] = np.inf
    depth[0, 3] = -np.inf
    return depth


def _valid(depth):
    return np.where(np.isfinite(depth), depth, 0).astype(np.float32)


def _fails(match, fn, path, *args, **kwargs):
    """`fn(path, ...)` raises InputError: one line, naming `path`, matching `match`."""
    with pytest.raises(InputError) as info:
        fn(path, *args, **kwargs)
    message = str(info.value)
    assert str(path) in message
    assert "\n" not in message
    assert re.search(match, message), message
    return message


def _no_temp_files(directory):
    return [p.name for p in directory.iterdir() if ".tmp-" in p.name] == []


# ---------------------------------------------------------------------- depth round trips


@pytest.mark.parametrize("depth_scale", [1000.0, 5000.0, 250.0])
def test_depth_png_round_trip(tmp_path, depth_scale):
    depth = _depth()
    path = tmp_path / "d.png"
    write_depth(path, depth, depth_scale=depth_scale)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (HEIGHT, WIDTH)
    back = read_depth(path, depth_scale=depth_scale, expected_shape=(HEIGHT, WIDTH))
    assert back.dtype == np.float32 and back.shape == (HEIGHT, WIDTH)
    # Rounding to the nearest unit of 1/depth_scale m errs by at most half a unit; the float32
    # result of units / depth_scale adds at most one float32 rounding of the depth.
    tol = 0.5 / depth_scale + np.finfo(np.float32).eps * np.nanmax(_valid(depth))
    assert np.max(np.abs(back - _valid(depth))) <= tol
    assert np.all(back[0, :4] == 0)


@pytest.mark.parametrize("ext", [".tif", ".tiff", ".npy"])
def test_depth_float_round_trip_is_exact(tmp_path, ext):
    depth = _depth()
    path = tmp_path / f"d{ext}"
    write_depth(path, depth)
    back = read_depth(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, _valid(depth))
    assert _no_temp_files(tmp_path)


def test_depth_tiff_written_by_opencv_with_nan_and_inf(tmp_path):
    depth = _depth()
    path = tmp_path / "d.tiff"
    assert cv2.imwrite(str(path), depth)
    np.testing.assert_array_equal(read_depth(path), _valid(depth))


def test_depth_uint16_tiff_is_in_units(tmp_path):
    units = np.arange(HEIGHT * WIDTH, dtype=np.uint16).reshape(HEIGHT, WIDTH)
    path = tmp_path / "d.tif"
    assert cv2.imwrite(str(path), units)
    # float32 division, exact to float32 rounding.
    np.testing.assert_allclose(read_depth(path, depth_scale=100), units / 100, rtol=1e-7)


def test_depth_npy_integer_and_float64(tmp_path):
    units = np.arange(HEIGHT * WIDTH, dtype=np.int32).reshape(HEIGHT, WIDTH)
    np.save(tmp_path / "i.npy", units)
    back = read_depth(tmp_path / "i.npy", depth_scale=10)
    np.testing.assert_allclose(back, units / 10, rtol=1e-7)
    depth = _depth().astype(np.float64)
    np.save(tmp_path / "f.npy", depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "f.npy"), _valid(depth.astype(np.float32)))


def test_depth_accepts_jax_arrays(tmp_path):
    import jax.numpy as jnp

    depth = _valid(_depth())
    write_depth(tmp_path / "d.npy", jnp.asarray(depth))
    np.testing.assert_array_equal(read_depth(tmp_path / "d.npy"), depth)


def test_depth_exr(tmp_path):
    path = tmp_path / "d.exr"
    if exr_supported():
        write_depth(path, _depth())
        np.testing.assert_array_equal(read_depth(path), _valid(_depth()))
    else:
        # This OpenCV build has no OpenEXR codec: a clear error, and nothing written.
        _fails("no OpenEXR support", write_depth, path, _depth())
        assert list(tmp_path.iterdir()) == []
        path.write_bytes(b"\x76\x2f\x31\x01" + bytes(64))
        _fails("no OpenEXR support", read_depth, path)


# ---------------------------------------------------------------------- bad depth files


def test_depth_missing_file(tmp_path):
    _fails("no such file", read_depth, tmp_path / "missing.png")


def test_depth_directory(tmp_path):
    (tmp_path / "dir.png").mkdir()
    _fails("directory", read_depth, tmp_path / "dir.png")


def test_depth_text_named_png(tmp_path):
    path = tmp_path / "text.png"
    path.write_text("this is not an image\n")
    _fails("not an image", read_depth, path)


def test_depth_empty_file(tmp_path):
    path = tmp_path / "empty.png"
    path.write_bytes(b"")
    _fails("empty file", read_depth, path)


def test_depth_truncated_png(tmp_path, capfd):
    path = tmp_path / "cut.png"
    write_depth(path, _depth())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _fails("truncated or corrupt PNG", read_depth, path)
    # OpenCV's own warning is silenced: the CLI prints the InputError's one line only.
    assert "WARN" not in capfd.readouterr().err


def test_depth_8bit_png(tmp_path):
    path = tmp_path / "d8.png"
    cv2.imwrite(str(path), np.full((HEIGHT, WIDTH), 100, np.uint8))
    message = _fails(r"8-bit image; a depth PNG must be 16-bit \(uint16\)", read_depth, path)
    assert message == f"{path}: 8-bit image; a depth PNG must be 16-bit (uint16)"


def test_depth_colour_png(tmp_path):
    path = tmp_path / "colour.png"
    cv2.imwrite(str(path), np.full((HEIGHT, WIDTH, 3), 1000, np.uint16))
    _fails(r"3-channel \(colour\) image; a depth PNG must have one channel", read_depth, path)


def test_depth_wrong_size(tmp_path):
    path = tmp_path / "d.png"
    write_depth(path, _depth())
    message = _fails("32x24 but the camera is 16x12", read_depth, path, expected_shape=(12, 16))
    assert message == f"{path}: image is 32x24 but the camera is 16x12"


class _CreatesFileWhenUnpickled:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_depth_pickled_npy_is_not_unpickled(tmp_path):
    marker = tmp_path / "unpickled"
    path = tmp_path / "evil.npy"
    np.save(path, np.array([_CreatesFileWhenUnpickled(marker)], dtype=object), allow_pickle=True)
    _fails("Python objects", read_depth, path)
    _fails("Python objects", read_mask, path)
    assert not marker.exists()


def test_depth_plain_pickle_named_npy(tmp_path):
    path = tmp_path / "p.npy"
    path.write_bytes(pickle.dumps(np.zeros((2, 2))))
    _fails("not a NumPy .npy file", read_depth, path)


@pytest.mark.parametrize("shape", [(HEIGHT, WIDTH, 2), (WIDTH,), ()])
def test_depth_npy_wrong_dimensions(tmp_path, shape):
    path = tmp_path / "nd.npy"
    np.save(path, np.ones(shape, np.float32))
    _fails(r"must be 2-D \(height, width\)", read_depth, path)


@pytest.mark.parametrize("dtype", [np.bool_, np.complex64])
def test_depth_npy_wrong_dtype(tmp_path, dtype):
    path = tmp_path / "b.npy"
    np.save(path, np.ones((HEIGHT, WIDTH), dtype))
    _fails("a depth .npy must hold floats", read_depth, path)


@pytest.mark.parametrize("ext", [".tiff", ".npy"])
def test_depth_negative(tmp_path, ext):
    depth = _depth()
    depth[5, 5] = -0.25
    depth[6, 6] = -1.5
    path = tmp_path / f"neg{ext}"
    if ext == ".npy":
        np.save(path, depth)
    else:
        cv2.imwrite(str(path), depth)
    _fails(r"2 negative depths \(min -1\.5 m\)", read_depth, path)


def test_depth_negative_integer_npy(tmp_path):
    path = tmp_path / "neg.npy"
    units = np.full((HEIGHT, WIDTH), 500, np.int16)
    units[1, 1] = -3
    np.save(path, units)
    _fails("1 negative depths", read_depth, path)


def test_write_depth_refuses_negative(tmp_path):
    depth = _depth()
    depth[3, 3] = -1
    _fails("negative depths", write_depth, tmp_path / "neg.tiff", depth)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("depth_scale", [0, -1000, float("nan"), float("inf"), "mm", True])
def test_invalid_depth_scale(tmp_path, depth_scale):
    path = tmp_path / "d.png"
    write_depth(path, _depth())
    for call in (
        lambda: read_depth(path, depth_scale=depth_scale),
        lambda: write_depth(tmp_path / "out.png", _depth(), depth_scale=depth_scale),
    ):
        with pytest.raises(InputError, match="`depth_scale`"):
            call()
    assert not (tmp_path / "out.png").exists()


def test_write_depth_unknown_extension(tmp_path):
    _fails("unknown depth format '.jpg'", write_depth, tmp_path / "d.jpg", _depth())


def test_depth_png_out_of_range_keeps_existing_file(tmp_path):
    path = tmp_path / "d.png"
    write_depth(path, _depth())
    before = path.read_bytes()
    far = _depth()
    far[4, 4] = 70.0  # 70000 mm > 65535
    message = _fails("depth range does not fit a 16-bit PNG", write_depth, path, far)
    assert "--depth-scale" in message
    assert path.read_bytes() == before
    assert _no_temp_files(tmp_path)
    # The suggested scale does fit.
    scale = float(re.search(r"at most ([0-9.]+)", message)[1])
    write_depth(path, far, depth_scale=scale)
    assert abs(read_depth(path, depth_scale=scale)[4, 4] - 70.0) <= 0.5 / scale + 1e-5


def test_depth_png_refuses_depths_that_round_to_invalid(tmp_path):
    depth = _valid(_depth())
    depth[2, 2] = 1e-4  # 0.1 mm rounds to 0 mm, which would read back as invalid
    _fails("would round to 0", write_depth, tmp_path / "d.png", depth)


# ---------------------------------------------------------------------- masks


def _mask():
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[5:15, 8:20] = True
    return mask


@pytest.mark.parametrize("ext", [".png", ".npy"])
def test_mask_round_trip(tmp_path, ext):
    path = tmp_path / f"m{ext}"
    write_mask(path, _mask())
    back = read_mask(path, expected_shape=(HEIGHT, WIDTH))
    assert back.dtype == np.bool_
    np.testing.assert_array_equal(back, _mask())
    if ext == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint8 and set(np.unique(raw)) == {0, 255}
    assert _no_temp_files(tmp_path)


def test_mask_nonzero_is_inside(tmp_path):
    image = np.where(_mask(), 1, 0).astype(np.uint8)
    image[0, 0] = 7
    cv2.imwrite(str(tmp_path / "m.png"), image)
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), image != 0)
    np.save(tmp_path / "m.npy", image.astype(np.int64))
    np.testing.assert_array_equal(read_mask(tmp_path / "m.npy"), image != 0)


def test_mask_grey_saved_as_rgb_is_accepted(tmp_path):
    grey = _mask().astype(np.uint8) * 255
    cv2.imwrite(str(tmp_path / "m.png"), np.stack([grey] * 3, axis=-1))
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), _mask())


def test_mask_colour(tmp_path):
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[..., 2] = _mask() * 255
    cv2.imwrite(str(tmp_path / "m.png"), image)
    _fails("colour image whose channels differ", read_mask, tmp_path / "m.png")


def test_mask_with_alpha(tmp_path):
    image = np.full((HEIGHT, WIDTH, 4), 255, np.uint8)
    cv2.imwrite(str(tmp_path / "m.png"), image)
    _fails("4-channel", read_mask, tmp_path / "m.png")


def test_mask_16bit(tmp_path):
    write_depth(tmp_path / "m.png", _depth())
    _fails(r"16-bit image \(a depth image\?\); a mask must be 8-bit", read_mask, tmp_path / "m.png")


def test_mask_jpeg(tmp_path):
    cv2.imwrite(str(tmp_path / "m.jpg"), _mask().astype(np.uint8) * 255)
    _fails("JPEG", read_mask, tmp_path / "m.jpg")


def test_mask_wrong_size(tmp_path):
    write_mask(tmp_path / "m.png", _mask())
    path = tmp_path / "m.png"
    _fails("image is 32x24 but the camera is 64x48", read_mask, path, expected_shape=(48, 64))


def test_mask_float_npy(tmp_path):
    np.save(tmp_path / "m.npy", _mask().astype(np.float32))
    _fails("a mask .npy must be bool or integer", read_mask, tmp_path / "m.npy")


def test_mask_missing_and_text(tmp_path):
    _fails("no such file", read_mask, tmp_path / "missing.png")
    (tmp_path / "t.png").write_text("hello")
    _fails("not an image", read_mask, tmp_path / "t.png")


# ---------------------------------------------------------------------- cameras


def _camera(**kwargs):
    rvec = np.array([0.1, -0.2, 0.3])
    fields = dict(
        fx=525.5,
        fy=520.25,
        cx=15.5,
        cy=11.75,
        width=WIDTH,
        height=HEIGHT,
        R=cv2.Rodrigues(rvec)[0],
        t=[0.1, -0.05, 1.5],
        dist=[0.1, -0.02, 0.001, 0.002, 0.003],
    )
    fields.update(kwargs)
    return Camera(**fields)


def _assert_same_camera(a, b):
    assert (a.width, a.height) == (b.width, b.height)
    for name in ("fx", "fy", "cx", "cy", "R", "t", "dist"):
        # Text round trips of float64 values: OpenCV prints 17 significant digits.
        np.testing.assert_allclose(
            np.asarray(getattr(a, name)),
            np.asarray(getattr(b, name)),
            rtol=1e-15,
            atol=1e-15,
            err_msg=name,
        )


@pytest.mark.parametrize("name", ["cam.yaml", "cam.yml", "cam.json"])
def test_camera_round_trip(tmp_path, name):
    camera = _camera()
    path = tmp_path / name
    write_camera(path, camera)
    _assert_same_camera(read_camera(path), camera)
    assert _no_temp_files(tmp_path)
    # And OpenCV itself reads what was written.
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = storage.getNode("camera_matrix").mat()
    np.testing.assert_allclose(K, np.asarray(camera.K), rtol=1e-15)
    assert storage.getNode("image_width").real() == WIDTH
    assert storage.getNode("distortion_coefficients").mat().shape == (1, 5)
    storage.release()
    if name != "cam.json":
        assert path.read_text().startswith("%YAML:1.0\n")


def test_camera_round_trip_rational_model(tmp_path):
    camera = _camera(dist=[0.1, -0.02, 0.001, 0.002, 0.003, 0.01, 0.02, 0.03])
    write_camera(tmp_path / "c.yaml", camera)
    _assert_same_camera(read_camera(tmp_path / "c.yaml"), camera)


def _write_calibration_sample(path, K, dist, **pose):
    """A file as OpenCV's calibration sample (samples/cpp/calibration.cpp) writes it."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("calibration_time", "Mon Jan  1 00:00:00 2024")
    storage.write("nframes", 12)
    storage.write("image_width", WIDTH)
    storage.write("image_height", HEIGHT)
    storage.write("board_width", 9)
    storage.write("board_height", 6)
    storage.write("square_size", 0.025)
    storage.write("flags", 0)
    storage.write("camera_matrix", K)
    storage.write("distortion_coefficients", dist)
    storage.write("avg_reprojection_error", 0.21)
    storage.write("per_view_reprojection_errors", np.full((12, 1), 0.2, np.float32))
    storage.write("extrinsic_parameters", np.zeros((12, 6)))
    for key, value in pose.items():
        storage.write(key, value)
    storage.release()


_K = np.array([[500.0, 0.0, 16.0], [0.0, 505.0, 12.0], [0.0, 0.0, 1.0]])
_DIST = np.array([[0.1], [-0.05], [0.001], [0.0005], [0.01]])


@pytest.mark.parametrize("name", ["sample.yaml", "sample.json"])
def test_camera_opencv_calibration_sample(tmp_path, name):
    path = tmp_path / name
    _write_calibration_sample(path, _K, _DIST)
    camera = read_camera(path)
    assert (camera.width, camera.height) == (WIDTH, HEIGHT)
    np.testing.assert_array_equal(np.asarray(camera.K), _K)
    np.testing.assert_array_equal(np.asarray(camera.dist)[:5], _DIST.ravel())
    np.testing.assert_array_equal(np.asarray(camera.R), np.eye(3))
    np.testing.assert_array_equal(np.asarray(camera.t), np.zeros(3))


def test_camera_rvec_tvec_equals_rodrigues(tmp_path):
    rvec = np.array([[0.3], [-0.1], [0.7]])
    tvec = np.array([[0.2], [0.1], [2.0]])
    path = tmp_path / "pose.yaml"
    _write_calibration_sample(path, _K, _DIST.T, rvec=rvec, tvec=tvec)
    camera = read_camera(path)
    np.testing.assert_allclose(np.asarray(camera.R), cv2.Rodrigues(rvec)[0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(camera.t), tvec.ravel())


def test_camera_R_t_any_shape(tmp_path):
    R = cv2.Rodrigues(np.array([0.0, 0.5, 0.0]))[0]
    path = tmp_path / "pose.yaml"
    _write_calibration_sample(path, _K, _DIST, R=R, t=np.array([1.0, 2.0, 3.0]))
    camera = read_camera(path)
    np.testing.assert_allclose(np.asarray(camera.R), R, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(camera.t), [1.0, 2.0, 3.0])


def test_camera_opencv4_yaml_text(tmp_path):
    path = tmp_path / "old.yml"
    path.write_text(
        "%YAML:1.0\n---\nimage_width: 32\nimage_height: 24\n"
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 5.0e+02, 0., 1.6e+01, 0., 5.05e+02, 1.2e+01, 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
        "   data: [ 1.e-01, -5.e-02, 1.e-03, 5.e-04, 1.e-02 ]\n"
    )
    camera = read_camera(path)
    np.testing.assert_array_equal(np.asarray(camera.K), _K)
    np.testing.assert_array_equal(np.asarray(camera.dist)[:5], _DIST.ravel())


def test_camera_ros_style_yaml(tmp_path):
    path = tmp_path / "ros.yaml"
    path.write_text(
        "image_width: 32\nimage_height: 24\ncamera_name: cam\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 16, 0, 505, 12, 0, 0, 1]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n"
        "  data: [0.1, -0.05, 0.001, 0.0005, 0.01]\n"
    )
    np.testing.assert_array_equal(np.asarray(read_camera(path).K), _K)


def test_camera_plain_json(tmp_path):
    path = tmp_path / "plain.json"
    rvec = [0.1, 0.2, 0.3]
    path.write_text(
        json.dumps(
            dict(
                fx=500,
                fy=505,
                cx=16,
                cy=12,
                width=32,
                height=24,
                dist=[0.1, 0, 0, 0],
                rvec=rvec,
                tvec=[0, 0, 1],
            )
        )
    )
    camera = read_camera(path)
    np.testing.assert_array_equal(np.asarray(camera.K), _K)
    np.testing.assert_allclose(np.asarray(camera.R), cv2.Rodrigues(np.array(rvec))[0], atol=1e-15)
    np.testing.assert_array_equal(np.asarray(camera.t), [0, 0, 1])
    np.testing.assert_array_equal(np.asarray(camera.dist), [0.1, 0, 0, 0, 0, 0, 0, 0])


def test_camera_plain_json_minimal(tmp_path):
    path = tmp_path / "plain.json"
    path.write_text('{"fx": 500, "fy": 505, "cx": 16, "cy": 12, "width": 32, "height": 24}')
    camera = read_camera(path)
    np.testing.assert_array_equal(np.asarray(camera.dist), np.zeros(8))
    np.testing.assert_array_equal(np.asarray(camera.R), np.eye(3))


def test_camera_rounded_rotation_is_snapped(tmp_path):
    R = np.round(cv2.Rodrigues(np.array([0.2, 0.4, -0.3]))[0], 6)
    path = tmp_path / "r6.yaml"
    _write_calibration_sample(path, _K, _DIST, R=R)
    R_read = np.asarray(read_camera(path).R)
    np.testing.assert_allclose(R_read.T @ R_read, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(R_read, R, atol=1e-6)


# ---------------------------------------------------------------------- bad calibrations


def test_camera_missing_file(tmp_path):
    _fails("no such file", read_camera, tmp_path / "missing.yaml")


def test_camera_missing_key(tmp_path):
    path = tmp_path / "c.yaml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", _K)
    storage.write("image_width", WIDTH)
    storage.release()
    _fails("missing key image_height", read_camera, path)


def test_camera_plain_json_missing_and_unknown_keys(tmp_path):
    path = tmp_path / "c.json"
    path.write_text('{"fx": 500, "fy": 505, "cx": 16, "cy": 12, "width": 32}')
    _fails("missing key height", read_camera, path)
    path.write_text(
        '{"fx": 500, "fy": 505, "cx": 16, "cy": 12, "width": 32, "height": 24, '
        '"dsit": [0, 0, 0, 0]}'
    )
    _fails("unknown key 'dsit' \\(did you mean 'dist'\\?\\)", read_camera, path)
    path.write_text('{"foo": 1}')
    _fails("not a calibration", read_camera, path)


@pytest.mark.parametrize(
    "content, match",
    [
        ("this is not a calibration\n", "not an OpenCV YAML/JSON calibration"),
        ("%YAML:1.0\ncamera_matrix: [1, 2,\n", r"not an OpenCV YAML/JSON calibration \(line \d+:"),
        ('{"camera_matrix": [1, 2', r"not valid JSON \(line 1"),
        ("", "empty file"),
        ("[1, 2, 3]", "the top level must be a map"),
        (
            '{"camera_matrix": 1, "image_width": 32, "image_height": 24}',
            "must be 3x3, got a scalar",
        ),
    ],
)
def test_camera_not_a_calibration(tmp_path, capfd, content, match):
    path = tmp_path / "c.yaml"
    path.write_text(content)
    _fails(match, read_camera, path)
    assert capfd.readouterr().err == ""


def test_camera_binary_file(tmp_path):
    path = tmp_path / "c.yaml"
    write_depth(tmp_path / "c.yaml.png", _depth())
    path.write_bytes((tmp_path / "c.yaml.png").read_bytes())
    _fails("not a text file", read_camera, path)


def _sample_with(tmp_path, name="c.yaml", K=_K, dist=_DIST, **pose):
    path = tmp_path / name
    _write_calibration_sample(path, np.asarray(K, np.float64), np.asarray(dist, np.float64), **pose)
    return path


def test_camera_nan_focal_length(tmp_path):
    K = _K.copy()
    K[0, 0] = np.nan
    _fails("`camera_matrix` must be finite", read_camera, _sample_with(tmp_path, K=K))
    path = tmp_path / "plain.json"
    path.write_text('{"fx": NaN, "fy": 505, "cx": 16, "cy": 12, "width": 32, "height": 24}')
    _fails("focal length fx = nan must be finite and > 0", read_camera, path)


def test_camera_negative_focal_length(tmp_path):
    K = _K.copy()
    K[1, 1] = -505
    path = _sample_with(tmp_path, K=K)
    _fails("focal length fy = -505.0 must be finite and > 0", read_camera, path)


def test_camera_skew(tmp_path):
    K = _K.copy()
    K[0, 1] = 0.5
    path = _sample_with(tmp_path, K=K)
    _fails(r"skew K\[0,1\] = 0.5; cameras with skew are not supported", read_camera, path)


def test_camera_bad_last_row(tmp_path):
    K = _K.copy()
    K[2, 2] = 2
    path = _sample_with(tmp_path, K=K)
    _fails(r"must be \[\[fx, 0, cx\], \[0, fy, cy\], \[0, 0, 1\]\]", read_camera, path)


def test_camera_matrix_not_3x3(tmp_path):
    _fails("`camera_matrix` must be 3x3, got 2x3", read_camera, _sample_with(tmp_path, K=_K[:2]))


def test_camera_not_a_rotation(tmp_path):
    R = np.diag([1.0, 2.0, 1.0])
    path = _sample_with(tmp_path, R=R)
    _fails(r"`R` is not a rotation: max \|R\^T R - I\| = 3", read_camera, path)


def test_camera_reflection(tmp_path):
    R = np.diag([1.0, 1.0, -1.0])
    _fails("reflection", read_camera, _sample_with(tmp_path, R=R))


def test_camera_R_and_rvec(tmp_path):
    path = _sample_with(tmp_path, R=np.eye(3), rvec=np.zeros((3, 1)))
    _fails("both `R` and `rvec`", read_camera, path)


def test_camera_bad_sizes(tmp_path):
    base = dict(fx=500, fy=505, cx=16, cy=12, width=32, height=24)
    path = tmp_path / "c.json"
    for key, value in [("width", 32.5), ("height", 0), ("width", "32"), ("height", True)]:
        path.write_text(json.dumps({**base, key: value}))
        _fails(f"`{key}` must be a positive integer", read_camera, path)


def test_camera_wrong_distortion_length_wraps_camera_error(tmp_path):
    # Three coefficients pass this module's checks and fail in Camera: its ValueError comes
    # back as an InputError with the file name in front.
    path = _sample_with(tmp_path, dist=[[0.1, 0.0, 0.0]])
    _fails("`dist` must have 0, 4, 5 or 8 coefficients", read_camera, path)


def test_camera_14_coefficients_with_zero_extras_are_cut(tmp_path):
    dist = np.zeros((1, 14))
    dist[0, :5] = _DIST.ravel()
    camera = read_camera(_sample_with(tmp_path, dist=dist))
    np.testing.assert_array_equal(np.asarray(camera.dist)[:5], _DIST.ravel())
    dist[0, 12] = 0.01
    _fails("not supported", read_camera, _sample_with(tmp_path, name="tilt.yaml", dist=dist))


def test_write_camera_unknown_extension(tmp_path):
    _fails("unknown calibration format '.txt'", write_camera, tmp_path / "c.txt", _camera())


# ---------------------------------------------------------------------- cones and JSON


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_cone_round_trip(tmp_path):
    cone = conefit.Cone([0.1, -0.2, 1.5], [0.0, 0.0, 2.0], 0.3, 0.1)
    path = tmp_path / "cone.json"
    write_json(path, cone_to_dict(cone))
    assert _no_temp_files(tmp_path)
    saved = json.loads(path.read_text())
    assert saved["axis"] == [0.0, 0.0, 1.0]
    np.testing.assert_allclose(saved["apex"], [0.1, -0.2, 1.8], rtol=1e-15)
    back = read_cone(path)
    for name in ("base", "height", "radius", "apex", "direction"):
        np.testing.assert_allclose(
            np.asarray(getattr(back, name)),
            np.asarray(getattr(cone, name)),
            rtol=1e-15,
            err_msg=name,
        )


def test_cone_minimal_and_fit_output(tmp_path):
    cone = {"base": [0, 0, 1], "axis": [0, 1, 0], "height": 0.5, "radius": 0.25}
    back = read_cone(_write(tmp_path / "c.json", cone))
    np.testing.assert_array_equal(np.asarray(back.apex), [0, 0.5, 1])
    fit = {
        **cone,
        "apex": [0, 0.5, 1],
        "std": {"height": 0.01},
        "converged": True,
        "message": "ok",
        "steps": 12,
        "rms": 0.001,
        "unidentified": [],
    }
    read_cone(_write(tmp_path / "fit.json", fit))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"hieght": 0.5}, "unknown key 'hieght' \\(did you mean 'height'\\?\\)"),
        ({"height": None}, "`height` must be a number"),
        ({"radius": "0.1"}, "`radius` must be a number"),
        ({"base": [0, 0]}, "`base` must be a list of 3 numbers"),
        ({"axis": [0, 0, "1"]}, "`axis` must be a number"),
        ({"base": [0, True, 1]}, "`base` must be a number"),
        ({"axis": [0, 0, 0]}, "`axis` must be non-zero"),
        ({"height": -0.5}, "`height` must be > 0"),
        ({"radius": 0}, "`radius` must be > 0"),
        ({"apex": [0, 0, 9]}, "`apex` .* disagrees"),
    ],
)
def test_cone_bad_file(tmp_path, change, match):
    cone = {"base": [0, 0, 1], "axis": [0, 0, 1], "height": 0.5, "radius": 0.25}
    cone.update(change)
    if "hieght" in change:
        del cone["height"]
    _fails(match, read_cone, _write(tmp_path / "cone.json", cone))


def test_cone_missing_key_not_json_and_missing_file(tmp_path):
    _fails(
        "missing key radius",
        read_cone,
        _write(tmp_path / "a.json", {"base": [0, 0, 1], "axis": [0, 0, 1], "height": 1}),
    )
    (tmp_path / "b.json").write_text("{base: [0, 0, 1]}")
    _fails("not valid JSON", read_cone, tmp_path / "b.json")
    _fails("a cone must be a JSON object", read_cone, _write(tmp_path / "c.json", [1, 2]))
    _fails("no such file", read_cone, tmp_path / "missing.json")
    infinite = {"base": [0, 0, 1], "axis": [0, 0, 1], "height": float("inf"), "radius": 1}
    _fails("`height` must be finite", read_cone, _write(tmp_path / "d.json", infinite))


def test_write_json_numpy_and_jax_values(tmp_path):
    import jax.numpy as jnp

    write_json(
        tmp_path / "o.json",
        {"a": np.arange(3), "b": jnp.ones(2), "c": np.float32(0.5), "d": float("inf")},
    )
    assert json.loads((tmp_path / "o.json").read_text()) == {
        "a": [0, 1, 2],
        "b": [1.0, 1.0],
        "c": 0.5,
        "d": float("inf"),
    }


# ---------------------------------------------------------------------- atomic writes


def test_atomic_write_failure_leaves_target_untouched(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("original")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as file:
            file.write(b"partial")
            raise RuntimeError("boom")
    assert path.read_text() == "original"
    assert _no_temp_files(tmp_path)


def test_atomic_write_replaces_and_keeps_extension_last(tmp_path):
    path = tmp_path / "out.png"
    with atomic_write(path) as file:
        temp = file.name
        file.write(b"new")
    assert os.path.basename(temp).startswith(".out.png.tmp-") and temp.endswith(".png")
    assert path.read_bytes() == b"new"
    assert _no_temp_files(tmp_path)
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_atomic_write_missing_directory(tmp_path):
    _fails("directory .* does not exist", write_mask, tmp_path / "nope" / "m.png", _mask())


def test_atomic_write_onto_directory(tmp_path):
    (tmp_path / "d.png").mkdir()
    _fails("cannot write", write_mask, tmp_path / "d.png", _mask())
    assert _no_temp_files(tmp_path)


def test_ensure_not_input(tmp_path):
    depth = tmp_path / "d.png"
    write_depth(depth, _depth())
    ensure_not_input(tmp_path / "fit.json", [depth, None])
    ensure_not_input(tmp_path / "new.png", [tmp_path / "missing.png"])
    _fails("output is the input file", ensure_not_input, depth, [tmp_path / "m.png", depth])
    _fails("output is the input file", ensure_not_input, tmp_path / "sub" / ".." / "d.png", [depth])
    os.symlink(depth, tmp_path / "link.png")
    _fails("output is the input file", ensure_not_input, tmp_path / "link.png", [depth])
    os.link(depth, tmp_path / "hard.png")
    _fails("output is the input file", ensure_not_input, tmp_path / "hard.png", [depth])


def test_input_error_is_a_value_error_with_path_and_reason():
    error = InputError("a.png", "bad\nthing")
    assert isinstance(error, ValueError)
    assert (str(error), error.path, error.reason) == ("a.png: bad thing", "a.png", "bad thing")
    assert str(pickle.loads(pickle.dumps(error))) == "a.png: bad thing"
