"""The base disc seen alone: a capped cone whose depth is a plane (`disc_seen_alone`), its
start (`disc_start`), the tallest cone that hides its lateral surface (`disc_height_bound`),
and the plane that a needle seen from the side can also be (`planar_ambiguous`).

A planar depth image of a capped cone (`is_planar`) is its base disc seen from past the base
plane, the lateral surface hidden behind it. The disc fixes the base centre, the axis line and
the radius; which way the axis points is fixed too, bar a cone flat to within the noise (one
pointing at the camera would show its lateral surface, curved by its height); the height is
not fixed at all, except from above: a taller cone would show its lateral surface past the rim
(`disc_height_bound`). Fitting all four lets the solver wander along that free height into
wrong minima, so `fit_depth` fits the disc with the height held below the bound and says the
height is not determined (tests/test_adversarial.py::
test_disc_seen_alone_fits_the_disc_not_the_height).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ._camera import Camera
from ._noise import MIN_CONVERGED_PIXELS, PLANE_SAMPLES, is_planar
from ._programs import apex_outside_rim
from ._starts import disc_moments, plane_fit

if TYPE_CHECKING:
    from ._observation import Observation


# An apex whose image lies within this many pixels of the inside of the rim's ellipse is not
# seen: the silhouette is (up to the pixels) the ellipse alone (`planar_ambiguous`; `fit_masks`
# asks it of every view).
APEX_SEEN_PX = 2.0


def planar_ambiguous(obs: Observation, cone, camera: Camera) -> bool:
    """Whether the image leaves a fitted cone's axis and height undetermined because its depth
    is a plane (`is_planar`; see `_fit.depth_outcome`): a flat cone of small height and the
    cap of a tall one fit such depth alike, and both outline the rim's ellipse. Not where the
    fitted cone's apex is seen outside that ellipse (by more than APEX_SEEN_PX): the outline
    then has the apex's vertex, which neither explains, and the silhouette fixes the axis and
    the height. A thin needle seen from the side can be a plane to within its noise, capped
    or open (`capped=False`, where no disc start is tried at all; tests/test_adversarial.py::
    test_needle_seen_from_the_side_that_looks_planar_is_determined)."""
    if not is_planar(obs):
        return False
    seen = float(apex_outside_rim(cone, camera))
    return not (math.isfinite(seen) and seen > APEX_SEEN_PX)


def disc_seen_alone(obs: Observation, n_valid: int, capped: bool) -> bool:
    """Whether `fit_depth` tries the disc's starts first (see there): a capped cone, at least
    MIN_CONVERGED_PIXELS valid pixels, and a plane by `is_planar`'s refitted test."""
    return capped and n_valid >= MIN_CONVERGED_PIXELS and is_planar(obs, refit=True)


# The held height as a fraction of `disc_height_bound` (its lateral surface then stays hidden
# with a margin), and at most the radius (a 45-degree cone) where the bound is far above it.
DISC_HEIGHT_FRACTION = 0.5


# The second start where the held disc leaves residuals (a sliver of lateral surface): height
# free, just above the bound, so that the sliver is in the model's view from the start.
DISC_SLIVER_HEIGHT = 1.05


def disc_height_bound(base_c, u_c, r) -> float:
    """The tallest cone on this disc (camera frame, the camera at the origin, `u_c` pointing
    away from it) whose lateral surface the camera does not see: the camera must be inside the
    cone's nappe continued past the base. With the camera a distance a behind the base plane
    and b off the axis, that is b / (a + h) <= r / h, so h <= r a / (b - r) when b > r, and
    any height when the camera is within the disc's cylinder (b <= r)."""
    c = np.asarray(base_c, np.float64)
    u = np.asarray(u_c, np.float64)
    a = float(u @ c)
    b = float(np.linalg.norm(c - a * u))
    return r * a / (b - r) if b > r and a > 0 else math.inf


def disc_start(obs: Observation, camera: Camera, init):
    """(base, axis, radius) in the camera frame, the axis pointing away from the camera: from
    `init` (its axis turned away) or, without one, from the valid pixels: a plane fit (refitted
    to the points within 3 noise levels of it, or while those are under half, to the 90%
    nearest it) and the disc's area-weighted moments over those points (`disc_moments`)."""
    if init is not None:
        R = np.asarray(camera.R, np.float64)
        t = np.asarray(camera.t, np.float64)
        base = R @ np.asarray(init.base, np.float64) + t
        u = R @ np.asarray(init.direction, np.float64)
        return base, (u if u @ base > 0 else -u), float(init.radius)
    vi, ui = obs.valid_rc
    step = max(1, len(vi) // (4 * PLANE_SAMPLES))
    vi, ui = vi[::step], ui[::step]
    z = obs.depth[vi, ui]
    points = np.stack([obs.ray_x[vi, ui] * z, obs.ray_y[vi, ui] * z, z], 1)
    size = float(np.linalg.norm(points.max(0) - points.min(0)))
    keep = np.ones(len(points), bool)
    for _ in range(4):
        centre, normal, _ = plane_fit(points[keep])
        off = np.abs((points - centre) @ normal)
        kept = off < max(3 * obs.noise, 1e-6 * size)
        # While the plane is far from the disc (outlier depths tilt the first fits), the 90%
        # nearest it, as in `is_planar`.
        keep = kept if kept.sum() >= 0.5 * len(points) else off <= np.quantile(off, 0.9)
    centre, normal, _ = plane_fit(points[keep])
    u = normal if normal @ centre > 0 else -normal
    base, r = disc_moments(points[keep], u)
    return base, u, r
