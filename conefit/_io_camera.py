"""Calibrations: OpenCV FileStorage YAML/JSON and plain JSON, read into a `conefit.Camera` with
every field checked, and written back as OpenCV FileStorage."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from ._io import (
    InputError,
    json_number,
    opencv_reason,
    parse_json,
    quiet_opencv,
    read_bytes,
    shape_text,
    unknown_keys,
    write_bytes,
)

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
    data = read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(
            path, "not a text file (expected OpenCV YAML/JSON or JSON calibration)"
        ) from err
    if text.lstrip().startswith("{"):
        content = parse_json(path, text)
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
    with quiet_opencv():
        values = _read_filestorage(path, _OPENCV_CAMERA_KEYS + _OPENCV_CAMERA_OPTIONAL)
    return _opencv_camera(path, values)


def read_cameras(paths: Sequence[str | os.PathLike]) -> dict:
    """`{path: read_camera(path)}`, each distinct calibration file read once."""
    return {path: read_camera(path) for path in dict.fromkeys(paths)}


def _read_filestorage(path, keys: Iterable[str]) -> dict[str, Any]:
    """The given top-level keys of a FileStorage file, as floats, strings and float64 arrays."""
    try:
        storage = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:
        # A parse failure surfaces as SystemError with the cv2.error as its cause.
        cause = err.__cause__ if isinstance(err.__cause__, cv2.error) else err
        reason = opencv_reason(cause)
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
        raise InputError(path, f"`{key}` is not a valid matrix ({opencv_reason(err)})") from err
    return None


def _opencv_camera(path, values: Mapping[str, Any]):
    missing = [k for k in _OPENCV_CAMERA_KEYS if k not in values]
    if missing:
        raise InputError(path, f"missing key{'s' * (len(missing) > 1)} {', '.join(missing)}")
    K = _matrix(path, "camera_matrix", values["camera_matrix"])
    if K.shape != (3, 3):
        raise InputError(path, f"`camera_matrix` must be 3x3, got {shape_text(K.shape)}")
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
        raise InputError(path, unknown_keys(unknown, _PLAIN_CAMERA_KEYS + _PLAIN_CAMERA_OPTIONAL))
    missing = [k for k in _PLAIN_CAMERA_KEYS if k not in content]
    if missing:
        raise InputError(path, f"missing key{'s' * (len(missing) > 1)} {', '.join(missing)}")
    fields = dict(content)
    for name in ("fx", "fy", "cx", "cy"):
        fields[name] = json_number(path, name, content[name])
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
                path, f"`{dist_name}` must be 1xN or Nx1, got {shape_text(dist.shape)}"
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
                raise InputError(path, f"`{name}` must have 3 elements, got {shape_text(t.shape)}")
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
            raise InputError(path, f"`rvec` must have 3 elements, got {shape_text(rvec.shape)}")
        if not np.all(np.isfinite(rvec)):
            raise InputError(path, f"`rvec` must be finite, got {rvec.reshape(-1).tolist()}")
        return cv2.Rodrigues(rvec.reshape(3, 1))[0]
    if fields.get("R") is None:
        return None
    R = _matrix(path, "R", fields["R"])
    if R.shape != (3, 3):
        raise InputError(path, f"`R` must be 3x3, got {shape_text(R.shape)}")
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
    with quiet_opencv():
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
    write_bytes(path, text.encode("utf-8"))
