"""`fit_depth`: one cone from one depth image, render-and-compare least squares.

The stages, each in the module named after it: the image observed (`_observation`), made into
a least-squares problem (`_depth_data.DepthProblem`, residuals in `_depth_residuals`), starts
from the image (`_depth_starts`), rounds of solves from each start and the attempts over the
starts (`_rounds`), each attempt assessed (`_attempt` below), then error bars (`_covariance`)
and the verdict (`_verdict`) at the best one (`_outcome`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from ._camera import Camera
from ._cone import Cone
from ._covariance import band_distances, depth_covariance, depth_grid_forces, grid_term
from ._depth_data import DepthProblem, band_pixels, check_max_pixels
from ._depth_starts import Start, depth_starts
from ._disc import disc_height_bound, planar_ambiguous
from ._linearise import polished_jacobian
from ._noise import MIN_CONVERGED_PIXELS, depth_misfit
from ._options import FitOptions, check_camera, check_init, check_noise, positive_number
from ._programs import band_edges_at, cone_jacobian, cone_of, initial_at
from ._result import RESULTS, FitResult, details, fit_result, inf_fields
from ._rounds import Attempt, depth_rounds, depth_weights, run_attempts
from ._verdict import DEPTH, is_bad, silhouette_disagreement, verdict


def fit_depth(
    depth,
    camera: Camera,
    *,
    init: Cone | None = None,
    fixed: Sequence[str] = (),
    capped: bool = True,
    robust: str | None = None,
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    max_rounds: int = 6,
    sigma: float = 1.0,
    silhouette_weight: float = 5e-5,
    noise: float | None = None,
    max_pixels: int | None = None,
    dtype=None,
    verbose: bool = False,
) -> FitResult:
    """Fit a cone to one depth image.

    **Arguments:**

    - `depth`: `(camera.height, camera.width)` camera-frame z in metres; 0, NaN and inf mark
      invalid pixels. Every valid pixel is taken to be on the cone: mask the background out
      (set it to 0) first. Invalid pixels inside the convex hull of the valid ones (dropouts,
      an occluder masked out) are taken as the cone's with their depth lost, not as
      background: a cone's silhouette is convex (`_observation.enclosed_pixels`).
    - `camera`: the `Camera` that took it.
    - `init`: a starting `Cone`; `None` derives starts from the image (tangent planes through
      the apex; axes from the normals and the points' principal directions, each completed
      from the normals and from the silhouette's width; the largest round plane taken as the
      cap), ranks them by the fit's cost and refines the best until one explains the depth;
      a least-squares fit refines a tangent-plane cone, or else the cap's, whose depth
      residuals would already pass the misfit test below first, before the per-axis candidates
      are derived (`_depth_starts.EARLY_COST`).
    - `fixed`: names of Cone fields (`"base"`, `"axis"`, `"height"`, `"radius"`) held at
      `init`'s values.
    - `capped`: whether the base disc is part of the object (False: an open cone).
    - `robust`: `None`, `"huber"` or `"cauchy"`: iteratively reweighted depth residuals,
      for outlier pixels.
    - `solver`: `None` or `"lm"` (Levenberg-Marquardt), `"gauss-newton"`, `"dogleg"`, or an
      optimistix least-squares solver.
    - `rtol`, `atol`: solver tolerances (optimistix's Cauchy test on both the parameters and
      the residuals), in units of the residual rms at the start of each round, with the
      parameters scaled so that a unit step changes the residuals by one rms: "stop when a
      step moves less than this fraction of the noise level". Default 1e-6 for float64
      residuals, 1e-3 for float32 (whose rounding of ~1e4 residuals leaves no finer level).
      A float32 solve also stops at the loss's floor (`_options.LOSS_FLOOR`): where steps
      that each move the fit by less than about 0.6 standard deviations no longer lower
      the loss as the linear model promises.
    - `max_steps`: solver steps per round.
    - `max_rounds`: at most this many rounds of (re-linearise the axis, re-scale, solve).
    - `sigma`: soft-silhouette edge width, pixels.
    - `silhouette_weight`: how many metres of depth residual a fully wrong silhouette pixel
      counts as (default 5e-5: a twentieth of a millimetre, small enough not to bias what the
      depth determines; the silhouette matters only along directions depth cannot see), for
      depth noise up to 2 mm; above it, in proportion to the noise level (`noise` or the
      image's estimate), so that the silhouette keeps its pull against noisier depth (not for
      `robust` fits, whose inliers' noise the image's estimate does not measure).
    - `noise`: the depth's noise level (standard deviation, metres) the fit is judged
      against: it is converged only where the depth residuals' rms is within 3x of it, and a
      depth that is a plane to within 1.5x of it is taken for a disc seen alone. It weighs no
      residual, but it also sets the thresholds that read the image against its noise (which
      points a start takes for the cap, and the disc's plane; which pixels of an open cone lie
      at an occlusion), so it can change the starts, and a start whose fit is refused is
      followed by the next one. `None` (the default)
      estimates it from the image: the spread of its pixel-to-pixel second differences,
      floored at the rounding of depths stored on a grid (a 16-bit PNG, a stereo sensor's
      disparity). Give it where the depth's errors are not independent from pixel to pixel,
      which that estimate misses: smoothed sensor depth, or a noise-free render of a
      triangle mesh, whose flat facets depart from the cone by up to r (1 - cos(pi / N))
      for N facets around (0.2 mm for a 64-facet mesh of radius 0.15 m) while their second
      differences are 0.
    - `max_pixels`: `None` (the default) fits every valid pixel; an integer (at least 2000,
      the coarse stage's size) fits one in k of them, k the least that leaves at most
      `max_pixels`, and as many of the silhouette band's pixels, drawn at random: the same
      least-squares problem on a uniform subsample, faster, with error bars that grow about
      as sqrt(k) and are computed for the subsample. The starts and the silhouette check still
      read the whole image. What it buys on this project's scenes: docs/performance.md.
    - `dtype`: the floating dtype of the residual evaluation (default: `depth`'s if it is a
      float32/float64 array, else JAX's default float). The solver's own parameter vector is
      JAX's default float (float64 with `jax_enable_x64`), which works around optimistix
      0.1.0's dtype mismatch for float32 residuals under x64 and costs nothing (7 numbers).
    - `verbose`: print the solver's progress at every step.

    **Returns:** a `FitResult`.

    A capped cone whose depth image is a plane to within its noise (`_noise.is_planar`; from
    300 valid pixels up) is its base disc seen alone: the fit is then the disc's (base, the axis
    pointing away from the camera, radius) with the height held below the tallest that keeps the
    lateral surface hidden (`init`'s, if lower), and the height is unidentified; with
    `fixed=("height",)` the given height is used and the fit can converge. Where the disc does
    not explain the image, the cone's own starts follow; a planar image then leaves the axis
    and height unidentified only where the fitted apex is not seen outside the rim's ellipse
    (`_disc.planar_ambiguous`: a thin needle seen from the side can be a plane to within its noise).
    """
    check_camera(camera)
    check_init(init)
    options = FitOptions.resolve(
        dtype=dtype, data_dtype=getattr(depth, "dtype", None), solver=solver, rtol=rtol,
        atol=atol, verbose=verbose, fixed=fixed, init=init, capped=capped,
        max_steps=max_steps, max_rounds=max_rounds,
    )  # fmt: skip
    if robust not in (None, "huber", "cauchy"):
        raise ValueError(f"`robust` must be None, 'huber' or 'cauchy', got {robust!r}.")
    problem = DepthProblem.build(
        depth, camera, options,
        sigma=positive_number("sigma", sigma, "a positive number of pixels"),
        silhouette_weight=positive_number(
            "silhouette_weight", silhouette_weight, "positive (metres)"
        ),
        robust=robust, noise=check_noise(noise), max_pixels=check_max_pixels(max_pixels),
    )  # fmt: skip
    best, steps = run_attempts(depth_starts(problem, init), lambda s, k: _attempt(problem, s, k))
    return _outcome(problem, best.fit, steps)


class _Solution(NamedTuple):
    """An attempt's end, linearised (the polished parameters where the polish ran)."""

    start: Start
    model: Any
    data: Any
    theta: Any
    J: np.ndarray
    res: np.ndarray
    result: Any
    misfit: float
    wrong: int


def _attempt(problem: DepthProblem, start: Start, index: int) -> Attempt:
    """Refine from `start` and assess the end: the misfit of the depth residuals against the
    image's noise and the silhouette against the valid pixels. A wrong minimum is `bad`, and
    the next start gets its chance. Under MIN_CONVERGED_PIXELS the misfit cannot tell a wrong
    minimum from noise (the noise estimate is the surface's own curvature there), so every
    start is refined and the least cost kept."""
    obs, o = problem.obs, problem.options
    weights = None
    if start.height_bound is not None and problem.robust is not None:
        # The disc's start (a trimmed plane fit) is close: weigh its residuals before the
        # first round, which unweighted is dragged off by the outliers it then keeps.
        weights = depth_weights(problem, start.cone, start.free, problem.data)
    refined = depth_rounds(problem, start, weights)
    model = problem.model(refined.cone, start.free)
    theta0 = initial_at(model, o.param_dtype)
    theta, J, res = polished_jacobian(model, refined.data, theta0, refined.lin)
    J, res = np.asarray(J, np.float64), np.asarray(res, np.float64)
    n, k = problem.n_valid, problem.n_fit
    # In the weights the residuals were formed with (robust ones, 0 on occluding pixels).
    misfit = depth_misfit(res[:k], np.asarray(refined.data.depth_w, np.float64)[:k], obs.noise)
    wrong = 0
    if np.all(np.isfinite(res)):
        distances = obs.distances
        wrong = silhouette_disagreement(
            cone_of(model, theta), problem.camera, obs.valid, o.capped, distances
        )
    bad = is_bad(DEPTH, misfit, wrong, n)
    solution = _Solution(start, model, refined.data, theta, J, res, refined.result, misfit, wrong)
    final = not bad and n >= MIN_CONVERGED_PIXELS
    return Attempt(bad, False, float(np.sum(res**2)), index, refined.steps, final, solution)


def _outcome(problem: DepthProblem, s: _Solution, steps: int) -> FitResult:
    """The FitResult at the best attempt: covariance, unidentified fields and the verdict."""
    Jc, cone = cone_jacobian(s.model, s.theta)
    std, unidentified, result, rms, bound = depth_outcome(
        problem, s.J, s.res, Jc, cone, s.data, s.start, s.result, s.misfit, s.wrong
    )
    obs = problem.obs
    fit_details = details(
        misfit=s.misfit, noise=obs.noise, noise_given=obs.noise_given, wrong_pixels=s.wrong,
        pixels=problem.n_valid, height_bound=bound,
    )  # fmt: skip
    return fit_result(cone, std, result, steps, rms, unidentified, fit_details)


def _band_grid(problem: DepthProblem, J, res, cone, data, nd, band_w):
    """`depth_covariance`'s `grid`: (B_grid, the band rows' curvature) from the band at the
    solution `cone` (`depth_grid_forces`, `grid_term`). The distances and edge normals are
    read back from the residuals and their neighbours' (`_covariance.band_distances`) where
    the fit reads the whole band (None where `data` holds the coarse subsample instead), and
    computed at the cone (`band_edges_at`, a program of its own) where it reads a subsample
    (`max_pixels`)."""
    nb, sigma, weight = len(band_w), float(data.sigma), problem.silhouette_weight
    band_res = res[2 * nd : 2 * nd + nb]
    if problem.fit_stride == 1:
        rows, cols = band_pixels(problem.obs)
        if len(rows) != int(band_w.sum()):
            return None
        observed = np.asarray(data.band_obs, np.float64)
        shape = problem.obs.band.shape
        sd, nx, ny = band_distances(band_res, observed, rows, cols, shape, sigma, weight)
    else:
        sd, nx, ny = (np.asarray(a, np.float64) for a in band_edges_at(cone, data))
    live = band_w * (band_res != 0)  # 0 where the model reaches behind the camera
    forces, curvature = depth_grid_forces(J[2 * nd : 2 * nd + nb], sd, nx, ny, sigma, live, weight)
    return grid_term(forces), curvature


def depth_outcome(problem: DepthProblem, J, res, Jc, cone, data, start: Start, solver_result,
                  misfit, wrong):  # fmt: skip
    """(std, unidentified, result, rms, height bound) of one image's fit at `cone` (also
    `fit_depth_batch`'s).

    A depth that is a plane (`is_planar`) leaves the axis and the height unidentified,
    whatever the Jacobian at the cone says (a flat cone of small height and the cap of a tall
    one fit it alike), unless the fitted apex is seen outside the rim (`planar_ambiguous`).
    The disc seen alone with its height held leaves the height unidentified, and the message
    quotes the bound at the fitted disc."""
    free = start.free
    nd = len(data.depth_obs)
    depth_w = np.asarray(data.depth_w, np.float64)
    band_w = np.asarray(data.band_w) > 0
    grid = _band_grid(problem, J, res, cone, data, nd, band_w)
    std, unidentified, finite, rms = depth_covariance(
        J, res, Jc, cone, depth_w, band_w, nd, free, problem.silhouette_weight, grid,
        problem.fit_stride,
    )  # fmt: skip
    unidentified, planar, bound = set(unidentified), False, np.nan
    flat = {f for f in ("axis", "height") if getattr(free, f)}
    if start.kind == "usual" and finite and flat and problem.n_valid >= MIN_CONVERGED_PIXELS:
        planar = planar_ambiguous(problem.obs, cone, problem.camera)
        unidentified |= flat if planar else set()
    if start.height_bound is not None:
        unidentified.add("height")
        R, t = np.asarray(problem.camera.R, np.float64), np.asarray(problem.camera.t, np.float64)
        base, u = np.asarray(cone.base, np.float64), np.asarray(cone.direction, np.float64)
        bound = disc_height_bound(R @ base + t, R @ u, float(cone.radius))
    std = inf_fields(std, unidentified)
    result = verdict(
        DEPTH, finite=finite, solver_result=solver_result, misfit=misfit, wrong=wrong,
        pixels=problem.n_valid, unidentified=bool(unidentified),
    )  # fmt: skip
    if result in (RESULTS.converged, RESULTS.unidentified):
        if start.height_bound is not None:
            result = RESULTS.disc_seen_alone
        elif planar:
            result = RESULTS.plane
    return std, tuple(unidentified), result, rms, bound
