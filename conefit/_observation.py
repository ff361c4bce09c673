"""What a depth image says before any model (`observe_depth`): its valid pixels and their
rays, the invalid pixels the object encloses, the silhouette band, the silhouette's hull, the
occluding edges of an open cone, and the noise level. Host code: numpy and OpenCV."""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import threading
from typing import NamedTuple

import cv2
import numpy as np

from ._camera import Camera
from ._depth_residuals import FRONT_FLOOR
from ._noise import depth_step, image_noise
from ._programs import pixel_rays_at

# Half-planes of the observed silhouette's convex hull (`_observed_hull`) that `hull_hinge`
# tests against: a fixed number, so that `DepthData` has one static shape for every image.
_HULL_EDGES = 128


class Distances(NamedTuple):
    """L2 distance transforms (`cv2.DIST_L2`, 5x5 mask) of a silhouette's outside (`out`: each
    pixel's distance from the silhouette) and inside (`inside`: from the background), on the
    window `box` of the image (the whole image where the silhouette is empty) that holds the
    silhouette with at least 2 pixels around it: every pixel outside `box` lies more than
    1.5 px outside."""

    out: np.ndarray
    inside: np.ndarray
    box: tuple[slice, slice]


@dataclasses.dataclass
class Observation:
    """What `observe_depth` reads from a depth image, in the camera frame: every stage of a
    depth fit starts from it."""

    valid: np.ndarray  # (H, W) bool
    depth: np.ndarray  # (H, W) float64, 0 where invalid
    ray_x: np.ndarray  # (H, W) ideal normalised coordinates
    ray_y: np.ndarray
    band: np.ndarray  # (H, W) bool: pixels near the observed silhouette
    noise: float  # the depth noise level the fit is judged against, metres (`observe_depth`)
    hull_n: np.ndarray  # (_HULL_EDGES, 2), see `_observed_hull`
    hull_d: np.ndarray
    z_floor: float  # see `front_hinge`; -inf where the object touches the image border
    touches: bool  # whether the object touches the image border
    occluding: (
        np.ndarray
    )  # (H, W) bool: within _OCCLUSION_PX of a depth jump inside the object (open cones)
    distances: Distances  # of the observed silhouette, on `box` (`silhouette_disagreement`)
    planar: tuple | None = None  # `_plane_tests`, once asked
    noise_given: bool = False  # whether `noise` is the caller's, not the image's estimate

    @functools.cached_property
    def valid_rc(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the valid pixels, row by row: `np.nonzero(valid)`, computed once for
        the stages that read it (the residual data, the plane tests, the disc's start)."""
        return nonzero_in(self.valid[self.box], self.box)

    @functools.cached_property
    def band_rc(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the silhouette band's pixels: `np.nonzero(band)`, computed once."""
        return nonzero_in(self.band[self.box], self.box)

    @property
    def box(self) -> tuple[slice, slice]:
        """The valid pixels' bounding box, grown by the band's reach + 2 (`observe_depth`):
        every valid and band pixel lies in it."""
        return self.distances.box


# The last few cameras' pixel rays on the host, by intrinsics: fits of a sequence of images
# from one camera (a sensor's stream) then compute them, undistortion included, and convert
# them to float64 once (tests/test_fit.py::test_pixel_rays_cached_by_intrinsics).
_RAYS_CACHE: collections.OrderedDict = collections.OrderedDict()
# Two entries: 1280x960 rays take 20 MB.
_RAYS_CACHE_SIZE = 2
# Fits may run in threads: the cache's reads and writes hold this lock.
_RAYS_LOCK = threading.Lock()


def pixel_rays_host(camera) -> tuple[np.ndarray, np.ndarray]:
    """`camera.pixel_rays()` as read-only float64 numpy arrays (x, y), cached by the camera's
    size, intrinsics, distortion and dtype (its pose does not enter: the rays are in the
    camera frame)."""
    fields = (camera.fx, camera.fy, camera.cx, camera.cy, camera.dist)
    key = (camera.width, camera.height, str(np.asarray(camera.fx).dtype)) + tuple(
        np.asarray(a).tobytes() for a in fields
    )
    with _RAYS_LOCK:
        rays = _RAYS_CACHE.get(key)
        if rays is not None:
            _RAYS_CACHE.move_to_end(key)
            return rays
    x, y = pixel_rays_at(camera)
    rays = tuple(np.asarray(a, np.float64) for a in (x, y))
    for a in rays:
        a.setflags(write=False)
    with _RAYS_LOCK:
        _RAYS_CACHE[key] = rays
        while len(_RAYS_CACHE) > _RAYS_CACHE_SIZE:
            _RAYS_CACHE.popitem(last=False)
    return rays


def observe_depth(
    depth, camera: Camera, sigma: float, capped: bool = True, noise: float | None = None
) -> Observation:
    """The image's valid pixels, rays, silhouette band, hull and noise level: `noise` if the
    caller gives one (checked by `check_noise`), else the image's own (see below)."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"`depth` must be a 2-D (height, width) image, got shape {depth.shape}.")
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"`depth` is {depth.shape[1]}x{depth.shape[0]} but the camera is "
            f"{camera.width}x{camera.height} (width x height)."
        )
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"`depth` must hold floats in metres, got dtype {depth.dtype}.")
    depth = depth.astype(np.float64)
    # 0, NaN and inf (either sign) mark invalid pixels; a negative finite depth marks nothing
    # and means the image is something else (disparity, a signed offset, one coordinate of a
    # point cloud): dropping those pixels would fit a cone to whatever is left.
    negative = np.isfinite(depth) & (depth < 0)
    if np.any(negative):
        raise ValueError(
            f"`depth` has {int(negative.sum())} negative values "
            f"(min {depth[negative].min():.6g} m);"
            " depths are camera-frame z > 0, with 0, NaN or inf marking invalid pixels."
        )
    valid = np.isfinite(depth) & (depth > 0)
    check_background_value(depth, valid)
    depth = np.where(valid, depth, 0.0)
    x, y = pixel_rays_host(camera)
    width = 3 * sigma + 2
    b = int(math.ceil(width))  # the band's reach, whole pixels
    # Everything below looks at most b pixels past a valid pixel (the band, the distance
    # transforms within its width, the dilations), or only at valid pixels and their
    # neighbours (the noise, the occluding edges): it runs on the valid pixels' bounding box
    # grown by b + 2 (`box`), the same numbers as on the whole image at a fraction of it.
    box = valid_box(valid, b + 2)
    v, z = valid[box], depth[box]
    # Invalid pixels inside the hull of the valid ones see the cone (`enclosed_pixels`): they are
    # neither background nor depth. The silhouette's pixels are those of `valid | enclosed`,
    # and the band leaves the enclosed ones out: read as background, a dropout inside the
    # object would pull the rim towards the hole and fail the rendered-mask check
    # (tests/test_fit.py::test_lost_depth_inside_the_object_is_not_background).
    hull = _valid_hull(valid, x, y, camera, box)
    enclosed = enclosed_pixels(valid, x, y, camera, hull)[box]
    distances = silhouette_distances(v | enclosed, box)
    band = np.where(v, distances.inside <= width, distances.out <= width) & ~enclosed
    # Nor the pixels within the band's width of where lost depth inside the hull meets invalid
    # pixels outside it: where lost depth (an occluder masked out) crosses the silhouette's
    # edge, the valid pixels' hull closes the gap with a chord, inside the cone's curved edge
    # by its sagitta, and the invalid pixels past the chord may be the cone's as well as
    # background; read as either, they pull the fitted rim in. The valid pixels there go too,
    # or the band's inner half alone would pull the rim out
    # (tests/test_fit.py::test_regression_occluder_across_the_edge_biases_no_height).
    # Dropouts inside the object do not meet the outside's invalid pixels and take nothing
    # more from the band.
    if enclosed.any():
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        crossing = enclosed & cv2.dilate((~v & ~enclosed).astype(np.uint8), cross).astype(bool)
        if crossing.any():
            disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * b + 1, 2 * b + 1))
            band &= ~cv2.dilate(crossing.astype(np.uint8), disc).astype(bool)
    # Where the object reaches the image border its silhouette is not seen: the pixels there
    # say nothing about where the cone ends, so they are left out of the band.
    H, W = valid.shape
    rows = np.arange(H)[box[0], None]
    cols = np.arange(W)[None, box[1]]
    border = (rows < b) | (rows >= H - b) | (cols < b) | (cols >= W - b)
    near_cut = cv2.dilate(
        (v & border).astype(np.uint8), np.ones((2 * b + 1, 2 * b + 1), np.uint8)
    ).astype(bool)
    band &= ~near_cut
    # Floored at _NOISE_FLOOR of the depth: a plane rendered in float64 has second differences
    # at rounding level, and against so small a noise level the depth residuals that a disc's
    # fit keeps (pulled by its silhouette) would read as a wrong minimum. And at the rounding
    # of depths stored on a grid of steps q (a 16-bit PNG: q = 1 / depth scale; a stereo
    # sensor's disparity, see `depth_step`), whose error, uniform in [-q/2, q/2], is
    # q / sqrt(12) rms: on a smooth surface most second differences of such depths are 0
    # (tests/test_fit.py::test_depth_rounded_to_a_grid_converges).
    zv = z[v]
    given = noise is not None
    if not given:
        noise = max(
            image_noise(z, v),
            _NOISE_FLOOR * (float(np.median(zv)) if len(zv) else 0.0),
            depth_step(zv) / math.sqrt(12),
        )
    hull_n, hull_d = _observed_hull(valid, x, y, camera, hull)
    touches = valid[0].any() or valid[-1].any() or valid[:, 0].any() or valid[:, -1].any()
    z_floor = -1e30 if touches or not len(zv) else FRONT_FLOOR * float(zv.min())
    # Only an open cone can hide part of itself inside its silhouette (see `occluding_pixels`).
    occluding = np.zeros_like(valid)
    if not capped:
        occluding[box] = occluding_pixels(z, v, noise)
    band_full = np.zeros_like(valid)
    band_full[box] = band
    return Observation(
        valid,
        depth,
        x,
        y,
        band_full,
        noise,
        hull_n,
        hull_d,
        z_floor,
        bool(touches),
        occluding,
        distances,
        noise_given=given,
    )


def valid_box(valid, margin) -> tuple[slice, slice]:
    """The bounding box of `valid`'s True pixels grown by `margin` (clipped to the image): row
    and column slices; the whole image where none is True."""
    rows, cols = np.nonzero(valid.any(1))[0], np.nonzero(valid.any(0))[0]
    if not len(rows):
        return np.s_[:, :]
    H, W = valid.shape
    return (
        slice(max(rows[0] - margin, 0), min(rows[-1] + margin + 1, H)),
        slice(max(cols[0] - margin, 0), min(cols[-1] + margin + 1, W)),
    )


def nonzero_in(window, box) -> tuple[np.ndarray, np.ndarray]:
    """`np.nonzero(window)` of the window `box` of an image, as the image's rows and columns
    (row by row in the window is row by row in the image): the image's own `np.nonzero` where
    its True pixels all lie in the window."""
    rows, cols = np.nonzero(window)
    return rows + (box[0].start or 0), cols + (box[1].start or 0)


def silhouette_distances(silhouette, box) -> Distances:
    """`Distances` of a silhouette held whole in the window `box` of the image (`silhouette`: that
    window, bool), at least 2 pixels from the window's edges except where they are the image's.
    Within the window they are the whole image's transforms to the bit wherever a pixel lies
    within the window's margin of the silhouette (a shortest 5x5-mask path between two pixels
    stays within their bounding box; the farthest pixels' sums can round differently), and the
    inside's everywhere."""
    m = silhouette.astype(np.uint8)
    return Distances(
        cv2.distanceTransform(1 - m, cv2.DIST_L2, 5), cv2.distanceTransform(m, cv2.DIST_L2, 5), box
    )


# `check_background_value`: one depth value on at least this share of the valid pixels, and
# this many times the median of the others, is a background or no-data value, not the cone.
_BACKGROUND_SHARE = 0.05
_BACKGROUND_RATIO = 10.0


def check_background_value(depth, valid) -> None:
    """Raise where the valid depths' largest value fills a share of them and lies far beyond the
    rest: a renderer's or sensor's background or no-data value left in (Blender's Z pass puts
    1e10 m behind the object, a 16-bit sensor image 65535, 65.5 m at 1000 units per metre),
    which `fit_depth` would take as cone pixels, and its fit fail with a misleading message. A
    cone's depths are continuous: a value repeated that often (a disc facing the camera,
    rounded to a grid) is not 10x the median of the others."""
    z = depth[valid]
    if len(z) < 20:
        return
    top = z.max()
    at_top = z == top
    n = int(at_top.sum())
    if n < _BACKGROUND_SHARE * len(z) or n == len(z):
        return
    rest = float(np.median(z[~at_top]))
    if top > _BACKGROUND_RATIO * rest:
        raise ValueError(
            f"`depth` has {n} valid pixels ({100 * n / len(z):.0f}%) at the same depth "
            f"{top:.6g} m, {top / rest:.3g}x the median of the others: a background or no-data "
            "value? Set such pixels to 0, NaN or inf (invalid): every valid pixel is taken to be "
            "on the cone."
        )


# The least depth noise level `observe_depth` assumes, relative to the depth (1 nm at 1 m): far
# below any sensor's, and float32's rounding (6e-8 relative).
_NOISE_FLOOR = 1e-9


# `occluding_pixels`: a jump between neighbouring valid pixels of more than _JUMP_RELATIVE of
# their depth (and _JUMP_NOISE noise levels) and _JUMP_RATIO times the steps either side of it
# is an occluding edge; the pixels within _OCCLUSION_PX of it are left to the silhouette.
_JUMP_RELATIVE = 0.05
_JUMP_NOISE = 10.0
_JUMP_RATIO = 3.0
_OCCLUSION_PX = 2


def occluding_pixels(depth, valid, noise):
    """Pixels within _OCCLUSION_PX of a depth discontinuity inside the valid region.

    Looking into an open cone's open end, the near rim hides part of the inner wall: a jump
    of a large fraction of the depth between neighbouring pixels. Which surface such a pixel
    sees flips as the model's rim moves by a fraction of a pixel, so its depth residual jumps
    and has no useful derivative, and the solve stalls off the truth
    (tests/test_fit.py::test_open_cone_open_end_visible). `fit_depth(capped=False)` leaves
    these pixels to the silhouette. A capped cone is convex and has no such edge (and a limb,
    seen at grazing incidence, steepens gradually: the ratio test spares it;
    tests/test_init.py::test_regression_occluding_pixels_only_inside_an_open_cone)."""
    jump = np.zeros_like(valid)
    for z, v, out in ((depth, valid, jump), (depth.T, valid.T, jump.T)):
        d = np.abs(np.diff(z, axis=1))
        ok = v[:, 1:] & v[:, :-1]
        d = np.where(ok, d, 0.0)
        left = np.pad(d, ((0, 0), (1, 0)))[:, :-1]
        right = np.pad(d, ((0, 0), (0, 1)))[:, 1:]
        big = d > np.maximum(_JUMP_RELATIVE * np.minimum(z[:, 1:], z[:, :-1]), _JUMP_NOISE * noise)
        big &= ok & (d > _JUMP_RATIO * np.maximum(left, right))
        out[:, 1:] |= big
        out[:, :-1] |= big
    if not jump.any():
        return jump
    k = 2 * _OCCLUSION_PX + 1
    return cv2.dilate(jump.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool) & valid


# `enclosed_pixels`: how far inside the valid pixels' hull (ideal pixels) an invalid pixel's centre
# must lie to be taken as enclosed, against the rounding of the hull's float32 search.
ENCLOSED_MARGIN_PX = 0.01


def ideal_px(camera, ray_x, ray_y, rows, cols):
    """(N, 2) ideal (undistorted) pixel positions of the pixels (rows, cols)."""
    fx, fy, cx, cy = (float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy"))
    return np.stack([fx * ray_x[rows, cols] + cx, fy * ray_y[rows, cols] + cy], axis=-1)


def _valid_hull(valid, ray_x, ray_y, camera, box=np.s_[:, :]):
    """(rows, cols, ideal pixel positions) of the valid pixels on the edge of their set, and the
    indices of those on its convex hull (`cv2.convexHull` of the float32 positions), None where
    there are fewer than 3: what `enclosed_pixels` and `_observed_hull` both start from. `box`:
    a window of the image that holds every valid pixel, with a pixel around them except at the
    image's border (`valid_box`), for the erosion to run on."""
    v = valid[box]
    edge = v & ~cv2.erode(v.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0).astype(bool)
    vi, ui = nonzero_in(edge, box)
    pts = ideal_px(camera, ray_x, ray_y, vi, ui)
    if len(pts) < 3:
        return vi, ui, pts, None
    return vi, ui, pts, cv2.convexHull(pts.astype(np.float32), returnPoints=False).reshape(-1)


def enclosed_pixels(valid, ray_x, ray_y, camera, hull=None) -> np.ndarray:
    """The invalid pixels whose centres lie inside the convex hull of the valid pixels' centres,
    in ideal (undistorted) pixel coordinates: (H, W) bool.

    A cone is a convex solid, and a central projection maps segments in front of the camera to
    segments, so the image of the part of it in front of the camera is convex in ideal pixel
    coordinates, and so is every pixel inside the hull of pixels that see it: such an invalid
    pixel sees the cone too, and its depth was lost (a sensor's dropout, a specular spot, an
    occluder the caller masked out), not the background. (Open cones too: a ray into the open
    end meets the inner surface. The one exception, a camera inside an open cone looking out
    of its opening, loses the opening's pixels as background, not information.) A valid pixel
    off the cone (a flying pixel) widens the hull; the pixels it encloses are then taken as
    unknown, which drops silhouette information but biases nothing.

    Point in convex polygon by the wedge around the vertices' centroid that holds the pixel
    (binary search on the vertices' angles), then the side of that wedge's edge. `hull`:
    `_valid_hull`'s answer, if the caller has it."""
    out = np.zeros_like(valid)
    _, _, pts, idx = _valid_hull(valid, ray_x, ray_y, camera) if hull is None else hull
    if idx is None or len(idx) < 3:
        return out
    v = pts[idx]
    e = np.roll(v, -1, axis=0) - v
    area = 0.5 * np.sum(v[:, 0] * e[:, 1] - v[:, 1] * e[:, 0])
    if not abs(area) > 1.0:  # (ideal pixels^2) a line of pixels encloses nothing
        return out
    if area < 0:
        v = v[::-1]
    c = v.mean(axis=0)
    ang = np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0])
    first = int(np.argmin(ang))
    v, ang = np.roll(v, -first, axis=0), np.roll(ang, -first)
    e = np.roll(v, -1, axis=0) - v
    # Candidates: the invalid pixels of the valid ones' box, widened by 3 px. Where distortion
    # bends the ideal hull's edges further out than that (a long straight edge near the image's
    # border), some enclosed pixels are missed and stay background: information lost, never a
    # background pixel taken for the cone.
    box = valid_box(valid, 3)
    qi, qu = nonzero_in(~valid[box], box)
    if len(qi) == 0:
        return out
    q = ideal_px(camera, ray_x, ray_y, qi, qu)
    k = np.searchsorted(ang, np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0]), side="right") - 1
    k = np.where(k < 0, len(v) - 1, k)
    d = q - v[k]
    inside = (e[k, 0] * d[:, 1] - e[k, 1] * d[:, 0]) >= ENCLOSED_MARGIN_PX * np.linalg.norm(
        e[k], axis=1
    )
    out[qi[inside], qu[inside]] = True
    return out


def _observed_hull(valid, ray_x, ray_y, camera, hull=None):
    """Half-planes (n, d: n.p <= d inside) of the convex hull of the valid pixels, in ideal
    pixel coordinates, `_HULL_EDGES` of them (a hull with more vertices keeps every k-th:
    an inscribed polygon, inside by a fraction of a pixel). Edges along the image border are
    left out (padding: n = 0, d = huge): past a border the cone may go on. `hull`:
    `_valid_hull`'s answer, if the caller has it."""
    H, W = valid.shape
    vi, ui, pts, idx = _valid_hull(valid, ray_x, ray_y, camera) if hull is None else hull
    hull_n = np.zeros((_HULL_EDGES, 2))
    hull_d = np.full(_HULL_EDGES, 1e30)
    if idx is None:
        return hull_n, hull_d
    if len(idx) > _HULL_EDGES:
        idx = idx[np.linspace(0, len(idx), _HULL_EDGES, endpoint=False).astype(int)]
    if len(idx) < 3:
        return hull_n, hull_d
    p, q = pts[idx], pts[np.roll(idx, -1)]
    pix_p = np.stack([ui[idx], vi[idx]], 1)
    pix_q = np.roll(pix_p, -1, axis=0)
    n = np.stack([q[:, 1] - p[:, 1], p[:, 0] - q[:, 0]], 1)
    length = np.linalg.norm(n, axis=1)
    keep = length > 0
    n = n / np.where(keep, length, 1)[:, None]
    centroid = pts[idx].mean(0)
    n = np.where((np.sum(n * (centroid - p), 1) > 0)[:, None], -n, n)
    on_border = np.zeros(len(idx), bool)
    for axis, last in ((0, W - 1), (1, H - 1)):
        for value in (0, last):
            on_border |= (pix_p[:, axis] == value) & (pix_q[:, axis] == value)
    keep &= ~on_border
    k = int(keep.sum())
    hull_n[:k] = n[keep]
    hull_d[:k] = np.sum(n[keep] * p[keep], 1)
    return hull_n, hull_d
