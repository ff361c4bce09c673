"""`fit_masks`: a cone from silhouettes of one or more calibrated views, and depth where there
is some.

The residual for a mask is geometric: for every observed edge point (the midpoint between a
pixel inside the mask and its 4-neighbour outside it) the signed distance, in ideal pixels, to
the model's silhouette. The silhouette of a cone wholly in front of the camera is the convex
hull of its rim's image and its apex's image (`_render.silhouette`), the same shape for open
and capped cones, and its signed distance is exact and differentiable (`_render.signed_distance`).
Unlike a soft-mask residual it is linear in how far the model's edge is from the observed one,
so its basin is as wide as the image: a rough start from the visual hull converges.

Edge points of a binary mask are quantised: the true edge crosses the segment between the two
pixel centres somewhere within half a pixel of the midpoint, an error uniform on [-1/2, 1/2]
along the segment, of standard deviation 1/sqrt(12) = 0.29 px (less along the edge normal).
That is the residuals' nominal scale. The errors of neighbouring points are not independent:
along a straight edge they are one sawtooth in where the grid cuts it, so the covariance
takes them from the fitted silhouette cut by the grid at many placements
(`_covariance.mask_grid_forces`).

What one view cannot give: scaling the cone about the camera centre
changes no pixel of its mask, so one mask leaves the scale along the camera ray free. A single
view needs a known height or radius (`fixed=`) or depth; otherwise the scale direction is
reported in `.unidentified` (base, height, radius), or, without an `init`, refused.

Depth images given for some views (`depths=`) add `fit_depth`'s residuals for those views (the
surface continued past its edges, `_render.extended_depth`), in units of each image's own
noise level, in the same least-squares problem.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import optimistix as optx

from . import _jit_cache, _solvers
from ._camera import Camera
from ._cone import Cone
from ._covariance import block_covariance, grid_term, mask_grid_forces
from ._disc import APEX_SEEN_PX
from ._mask_observation import (
    EDGE_SIGMA,
    MaskObservation,
    depth_view,
    edge_views,
    mask_disagreement,
    observe_mask,
)
from ._mask_residuals import Views, count_mask_real
from ._mask_starts import mask_starts
from ._model import Model
from ._observation import Observation, observe_depth
from ._options import FitOptions, check_camera, check_init, check_noise
from ._programs import (
    apex_outside_rim,
    cone_jacobian,
    edge_normals,
    initial_at,
    linearise_masks,
    mask_residuals_at,
    solve_masks,
    tangent_basis_at,
)
from ._result import FIELDS, FitResult, details, fit_result, inf_fields
from ._robust import TUKEY_EFFICIENT, median, robust_scale, tukey
from ._rounds import Attempt, accept, run_attempts
from ._verdict import MASKS, is_bad, verdict


def fit_masks(
    masks: Sequence,
    cameras: Sequence[Camera],
    *,
    init: Cone | None = None,
    fixed: Sequence[str] = (),
    capped: bool = True,
    depths: Sequence | None = None,
    noise: float | None = None,
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    max_rounds: int = 6,
    dtype=None,
    verbose: bool = False,
) -> FitResult:
    """Fit a cone to silhouettes from one or more calibrated views, with depth for some.

    **Arguments:**

    - `masks`: a sequence of V `(camera.height, camera.width)` bool masks (integer: non-zero
      inside), one a view; an entry may be `None` for a view that has a depth image, whose
      valid pixels are then its mask. The largest connected region of each mask, holes filled,
      is taken as the cone (specks of segmentation noise are dropped).
    - `cameras`: a sequence of V `Camera`s, one a view (poses and intrinsics may differ).
    - `init`: a starting `Cone`; `None` derives one from the visual hull of the masks (two or
      more views), then tries up to eight distinct starts until one explains the edges.
    - `fixed`: fields held at `init`'s values (`"base"`, `"axis"`, `"height"`, `"radius"`).
      One view determines everything except the scale along the camera ray: fix `"height"`
      or `"radius"` there, or give a depth image.
    - `capped`: whether the base disc is part of the surface (matters for depth views only:
      open and capped cones have the same silhouette).
    - `depths`: `None`, or V entries each a depth image in metres for that view (0, NaN, inf
      invalid) or `None`; every valid depth pixel is taken to be on the cone.
    - `noise`: the depth images' noise level (standard deviation, metres), which weighs their
      residuals against the edges' (at least 1e-6 of the median depth, as a noise-free
      image's estimate is floored); `None` (the default) takes each image's own estimate, as
      `fit_depth` does (which misses errors that do not change from pixel to pixel: a
      triangle mesh's flat facets, smoothed depth; see `fit_depth`'s `noise`).
    - `solver`, `rtol`, `atol`, `max_steps`, `max_rounds`, `dtype`, `verbose`: as for
      `fit_depth` (the residuals are in units of their nominal noise, so the tolerances read
      as fractions of a standard deviation).

    **Returns:** a `FitResult`. `rms` is the root-mean-square distance from the observed edge
    points to the fitted silhouette, in pixels (about 0.3 for a right fit to a clean binary
    mask, the quantisation). `std` is a sandwich covariance whose edge errors are the pixel
    grid's cut of each view's edge, averaged over where the grid may lie (one error along a
    whole edge, not independent points: `_covariance.block_covariance`), plus what the edge
    residuals show beyond it (flipped pixels, segmentation noise) as independent noise. Its
    curvature is that of the re-weighted fit, whose weights follow the residuals
    (`_robust.tukey_curvature`): a point far out on the weight's slope counts less.

    Raises `ValueError` naming the argument for masks and cameras in different numbers, a
    mask of the wrong size, an empty mask or one that touches all four borders, and for one
    view with nothing fixed and no `init` (say what to fix).
    """
    masks, cameras, depths = _views_in_order(masks, cameras, depths)
    check_init(init)
    options = FitOptions.resolve(
        dtype=dtype, solver=solver, rtol=rtol, atol=atol, verbose=verbose, fixed=fixed,
        init=init, capped=capped, max_steps=max_steps, max_rounds=max_rounds,
    )  # fmt: skip
    problem = MaskProblem.build(masks, cameras, depths, check_noise(noise), options)
    starts = mask_starts(problem, init)
    best, steps = run_attempts(starts, lambda s, k: _attempt(problem, s, k))
    return _outcome(problem, best.fit, steps)


def _views_in_order(masks, cameras, depths):
    """`masks`, `cameras` and `depths` as lists of one entry a view, checked."""
    masks = list(masks) if not isinstance(masks, np.ndarray) or masks.ndim == 3 else [masks]
    cameras = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if len(masks) != len(cameras):
        raise ValueError(
            f"`masks` has {len(masks)} views but `cameras` has {len(cameras)}; "
            "give one camera a view."
        )
    if not masks:
        raise ValueError("`masks` is empty: give at least one view.")
    for i, cam in enumerate(cameras):
        check_camera(cam, f"cameras[{i}]")
    depths = [None] * len(masks) if depths is None else list(depths)
    if len(depths) != len(masks):
        raise ValueError(
            f"`depths` has {len(depths)} entries but there are {len(masks)} views; use None for "
            "a view without depth."
        )
    return masks, cameras, depths


@dataclasses.dataclass(frozen=True)
class MaskProblem:
    """The views observed and made into residual data: what every stage of `fit_masks` reads.

    - `masks`: each view's `MaskObservation` (cleaned mask, edge points).
    - `depths`: (camera, `Observation`) of the views with a depth image.
    - `views`: the residual data, unweighted; `view_order`: the view behind each stacked row
      of `views.edges`.
    - `scale_free`: one mask alone, with nothing fixed that sets the scale along the ray.
    """

    options: FitOptions
    cameras: list[Camera]
    masks: list[MaskObservation]
    depths: list[tuple[Camera, Observation]]
    views: Views
    view_order: list[int]
    scale_free: bool

    @classmethod
    def build(cls, masks, cameras, depths, noise, options: FitOptions) -> MaskProblem:
        depth_obs, mask_obs = [], []
        for i, (m, d, cam) in enumerate(zip(masks, depths, cameras)):
            name = f"masks[{i}]"
            if d is not None:
                do = observe_depth(d, cam, 1.0, noise=noise)
                if do.valid.sum() < 20:
                    raise ValueError(
                        f"`depths[{i}]` has {int(do.valid.sum())} valid pixels; a depth view "
                        "needs at least 20."
                    )
                depth_obs.append((cam, do))
                if m is None:
                    m, name = do.valid, f"depths[{i}] (its valid pixels)"
            elif m is None:
                raise ValueError(f"`masks[{i}]` is None but the view has no depth image either.")
            mask_obs.append(observe_mask(m, cam, name))
        sets_scale = set(options.fixed) & {"base", "height", "radius"}
        scale_free = len(mask_obs) == 1 and not depth_obs and not sets_scale
        _, order = edge_views(mask_obs, cameras, options.dtype)
        problem = cls(options, cameras, mask_obs, depth_obs, None, order, scale_free)
        problem = dataclasses.replace(problem, views=problem.weighted(None))
        _jit_cache.before_compiling(problem.views)
        return problem

    def weighted(self, weights) -> Views:
        """The residual data with each view's edge points weighted by `weights` (None: 1)."""
        dtype = self.options.dtype
        edges, _ = edge_views(self.masks, self.cameras, dtype, weights)
        dv = tuple(depth_view(do, cam, dtype) for cam, do in self.depths)
        return Views(edges, dv, self.options.capped)

    def model(self, cone) -> Model:
        return Model(cone, tangent_basis_at(cone.direction), self.options.free)

    def edge_residuals(self, cone) -> list[np.ndarray]:
        """Signed distances (pixels) of each view's edge points to the silhouette of `cone`."""
        model = self.model(cone)
        theta = initial_at(model, self.options.param_dtype)
        res = np.asarray(mask_residuals_at(model, self.views, theta), np.float64)
        out, i = {}, 0
        for v in self.views.edges:
            for _ in range(v.px.shape[0]):
                out[self.view_order[len(out)]] = res[i : i + v.px.shape[1]] * EDGE_SIGMA
                i += v.px.shape[1]
        return [out[k][: len(o.px)] for k, o in enumerate(self.masks)]


def _solve_round(problem: MaskProblem, model, views):
    """(theta, result, steps, cost0, cost1) of one round: Levenberg-Marquardt (the default)
    from the host around `linearise_masks`, which the covariance compiles anyway; other solvers
    in `solve_masks`."""
    o = problem.options
    theta0 = initial_at(model, o.param_dtype)
    if isinstance(o.solver, _solvers.LevenbergMarquardt):
        linearise = lambda theta: linearise_masks(model, views, theta)
        n_real = int(count_mask_real(views, np))
        out = _solvers.levenberg_marquardt_on_host(
            linearise, theta0, linearise(theta0), n_real, o.solver, o.max_steps
        )
        return out[:5]
    return solve_masks(o.solver, model, views, theta0, o.max_steps)


def _edge_scale(res) -> float:
    """The scale of one view's edge residuals (pixels) its Tukey weights take, floored at the
    quantisation level."""
    return robust_scale(res, EDGE_SIGMA)


def _edge_weights(per_view) -> list[np.ndarray]:
    """Tukey weights of each view's edge residuals (`_edge_scale`): segmentation errors and
    flipped pixels next to the edge lose their pull, and a clean mask keeps every point at
    full weight."""
    return [tukey(r, _edge_scale(r), TUKEY_EFFICIENT) for r in per_view]


def mask_rounds(problem: MaskProblem, start):
    """Rounds from `start`, the edge points re-weighted after each (`_edge_weights`), until
    the weights settle and a round no longer makes progress: (cone, weights, steps, result)."""
    o = problem.options
    weights, steps, result = None, 0, optx.RESULTS.successful
    current, views = start, problem.views
    for k in range(o.max_rounds):
        model = problem.model(current)
        theta, result, n, cost0, cost1 = _solve_round(problem, model, views)
        steps += int(n)
        cost0, cost1 = float(cost0), float(cost1)
        current = accept(model, theta, cost0, cost1) or current
        new = _edge_weights(problem.edge_residuals(current))
        changed = weights is None or any(np.max(np.abs(a - b)) > 1e-3 for a, b in zip(new, weights))
        weights, views = new, problem.weighted(new)
        if k >= 1 and not changed and not (cost0 - cost1 > o.progress * cost0):
            break
    return current, weights, steps, result


class _Solution(NamedTuple):
    cone: Any  # `cone_jacobian`'s, at the solution
    std: Any
    unidentified: tuple[str, ...]
    finite: bool
    result: Any
    res: np.ndarray  # edge residuals, pixels
    misfit: float
    wrong: int
    apex_hidden: bool


def _covariance(problem: MaskProblem, cone, weights, per_view):
    """(cone, std, unidentified, finite) at `cone`: the Gauss-Newton covariance with each block
    of residuals (all edges; each depth view) scaled by its own residual variance. `per_view`:
    `problem.edge_residuals(cone)`."""
    model = problem.model(cone)
    views = problem.weighted(weights)
    theta = initial_at(model, problem.options.param_dtype)
    J, res = (np.asarray(x, np.float64) for x in linearise_masks(model, views, theta))
    ne = sum(v.px.size for v in views.edges)
    live = np.concatenate([np.asarray(v.w).reshape(-1) > 0 for v in views.edges])
    blocks, i = [(slice(0, ne), live)], ne
    for d in views.depths:
        live = np.asarray(d.w) > 0
        blocks.append((slice(i, i + 2 * len(d.x)), np.concatenate([live, live])))
        i += 2 * len(d.x)
    edge_grid, edge_curvature = _edge_grid(problem, model, views, theta, J, per_view)
    grids = [edge_grid] + [None] * len(views.depths)
    curvature = np.ones(len(res))
    curvature[:ne] = edge_curvature
    Jc, cone_out = cone_jacobian(model, theta)
    free = problem.options.free
    return cone_out, *block_covariance(J, res, blocks, Jc, cone_out, free, grids, curvature)


def _edge_grid(problem: MaskProblem, model, views, theta, J, per_view):
    """((B_grid, var_grid), curvature) of the edge points (`block_covariance`): each view's
    pulls over the pixel grid's placements (`_covariance.mask_grid_forces`, the re-weighting at
    each view's `_edge_scale` of its residuals `per_view`; the views' placements independent,
    so their terms add), the mean square residual they stand for, and the edge rows' curvature
    factors."""
    B, square, count, row, k, curvature = 0.0, 0.0, 0, 0, 0, []
    for v, normals in zip(views.edges, edge_normals(model, views.edges, theta)):
        sd, nx, ny = (np.asarray(x, np.float64) for x in normals)
        robust = np.asarray(v.w, np.float64) * EDGE_SIGMA
        for j in range(v.px.shape[0]):
            view = problem.view_order[k]
            obs, n = problem.masks[view], v.px.shape[1]
            horizontal = np.zeros(n, bool)
            horizontal[: len(obs.u)] = obs.u % 1 != 0  # (u + 1/2, v): a pair along x
            scale = _edge_scale(per_view[view])
            g, var, c = mask_grid_forces(
                J[row : row + n], robust[j], sd[j], nx[j], ny[j], horizontal, scale
            )
            live = int(np.sum(robust[j] > 0))
            B, square, count = B + grid_term(g), square + var * live, count + live
            curvature.append(c)
            row, k = row + n, k + 1
    return (B, square / max(count, 1)), np.concatenate(curvature)


def _attempt(problem: MaskProblem, start, index: int) -> Attempt:
    """Refine from `start` and assess the end. Where the apex hides in the rim's image in every
    view, the masks are ellipses, which fix the rim (base, radius, the axis up to its sign) and
    say nothing of the apex: a region of apexes fits, which the local covariance cannot see.
    A wrong minimum (`is_bad`), or an end the views do not determine (the mirror image of a
    flat cone) that another start may resolve, gives the next start its chance."""
    free = problem.options.free
    cone, weights, steps, result = mask_rounds(problem, start)
    per_view = problem.edge_residuals(cone)
    res = np.concatenate(per_view)
    misfit = 1.4826 * median(np.abs(res))
    cone_out, std, unidentified, finite = _covariance(problem, cone, weights, per_view)
    apex_hidden = False
    if finite and not problem.depths and free.height:
        seen = max(float(apex_outside_rim(cone, cam)) for cam in problem.cameras)
        apex_hidden = seen <= APEX_SEEN_PX
    if apex_hidden:
        hidden = {"height"} | ({"axis"} if free.axis else set())
        unidentified = tuple(sorted(set(unidentified) | hidden, key=FIELDS.index))
        std = inf_fields(std, unidentified)
    wrong = mask_disagreement(cone, problem.cameras, problem.masks) if finite else 0
    bad = not finite or is_bad(MASKS, misfit, wrong, _area(problem))
    unresolved = bool(unidentified) and not problem.scale_free
    fit = _Solution(cone_out, std, unidentified, finite, result, res, misfit, wrong, apex_hidden)
    cost = float(np.sum(res**2))
    return Attempt(bad, unresolved, cost, index, steps, not (bad or unresolved), fit)


def _area(problem: MaskProblem) -> int:
    return sum(int(o.mask.sum()) for o in problem.masks)


def _outcome(problem: MaskProblem, s: _Solution, steps: int) -> FitResult:
    result = verdict(
        MASKS, finite=s.finite, solver_result=s.result, misfit=s.misfit, wrong=s.wrong,
        pixels=_area(problem), unidentified=bool(s.unidentified),
    )  # fmt: skip
    fit_details = details(
        misfit=s.misfit, wrong_pixels=s.wrong, pixels=_area(problem), views=len(problem.masks),
        apex_hidden=s.apex_hidden, scale_free=problem.scale_free,
        dropped_pixels=sum(o.dropped for o in problem.masks),
    )  # fmt: skip
    rms = float(np.sqrt(np.mean(s.res**2)))
    return fit_result(s.cone, s.std, result, steps, rms, s.unidentified, fit_details)
