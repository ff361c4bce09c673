"""Fitting a batch of depth images at once, spread over the visible devices.

`fit_depth_batch` runs `fit_depth`'s stages on B images in lock step:

- per image, on the host and in numpy: the observation (valid pixels, silhouette band, noise
  level) and the candidate starting cones, exactly as `fit_depth` derives them;
- for the whole batch, in one compiled call each: the ranking of every image's candidates by
  the fit's own cost, every Levenberg-Marquardt round (the coarse round, then the rounds on
  every pixel), the residuals behind the misfit test, and the linearisation behind the
  covariance. Each maps the single-image computation over the batch (`jax.vmap`; for the
  solver rounds on CPU devices `lax.map`, see `_batch_programs`), jitted with its inputs and
  outputs sharded along the batch axis over a 1-D `Mesh` of the devices
  (`NamedSharding(mesh, PartitionSpec("batch"))`), so that XLA's partitioner gives each device
  its slice of the batch;
- between those calls, on the host, the per-image decisions of `fit_depth`: accept a round's
  result, stop the rounds when one no longer lowers the cost, try the next start when the
  residuals are not noise-like or the rendered mask is unlike the valid pixels, and the
  covariance and verdict (`_fit.depth_outcome`).

So that the batch stacks, every image's pixel arrays are padded (with zero weight, the way
`fit_depth` pads to its own bucket) to the largest bucket in the batch, and B is padded to a
multiple of the device count with copies of the last image (their results are dropped). An
image that is done while others still need another round or start rides along in that call,
restarted from its own solution (a few steps; its result is not used).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh, NamedSharding

from . import _jit_cache, _solvers
from ._batch_programs import AXIS, SPEC, linearise_all, rank_all, solve_all
from ._camera import Camera
from ._cone import Cone
from ._depth_data import DepthProblem, bucket
from ._depth_starts import Start, after_early, early_start
from ._disc import disc_seen_alone
from ._fit import depth_outcome, fit_depth
from ._model import make_cone
from ._noise import MIN_CONVERGED_PIXELS, depth_misfit
from ._options import WARM_STEP_SIZE, FitOptions, check_noise, positive_number
from ._ranking import MAX_STARTS, rank_starts, to_world
from ._result import FIELDS, AdvisedError, FitResult, details, fit_result, stacked
from ._starts import MAX_CANDIDATES, staged_candidates
from ._verdict import DEPTH, is_bad, silhouette_disagreement


def _cone_arrays(cone, dtype):
    return tuple(np.asarray(getattr(cone, f), dtype) for f in FIELDS)


def _stack_cones(cones, dtype) -> Cone:
    """A Cone of numpy arrays with a leading axis from a list of per-image field tuples."""
    return make_cone(*(np.stack([np.asarray(c[k], dtype) for c in cones]) for k in range(4)))


def _pad_data(data, n, nb):
    """`make_depth_data`'s output padded (zero weight, as it pads) to n depth and nb band
    entries, as numpy arrays."""
    grow = lambda a, m: np.concatenate(
        [np.asarray(a), np.zeros(m - a.shape[0], np.asarray(a).dtype)]
    )
    where = lambda d: (
        d.depth_x,
        d.depth_y,
        d.depth_obs,
        d.depth_w,
        d.band_px,
        d.band_py,
        d.band_obs,
        d.band_w,
    )
    sizes = (n,) * 4 + (nb,) * 4
    data = eqx.tree_at(where, data, tuple(grow(a, m) for a, m in zip(where(data), sizes)))
    return jax.tree.map(np.asarray, data)


def _stack(trees, sharding):
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *trees)
    return jax.device_put(stacked, sharding)


@contextlib.contextmanager
def _naming(i):
    """`fit_depth`'s ValueErrors about `depth`, re-raised naming `depths[i]`."""
    try:
        yield
    except AdvisedError as e:
        raise e.renamed("`depth`", f"`depths[{i}]`") from None
    except ValueError as e:
        raise ValueError(str(e).replace("`depth`", f"`depths[{i}]`", 1)) from None


def _check_noises(noise, batch) -> list[float | None]:
    """`fit_depth_batch`'s `noise` as one entry per image (each checked by `check_noise`)."""
    if isinstance(noise, (str, bytes)):
        raise ValueError(
            f"`noise` must be None, a positive number of metres or a sequence of {batch}, "
            f"got {noise!r}."
        )
    if noise is None or np.ndim(noise) == 0:
        return [check_noise(noise)] * batch
    noises = list(noise)  # np.ndim >= 1: a sequence or an array
    if len(noises) != batch:
        raise ValueError(f"`noise` has {len(noises)} entries for {batch} images.")
    out = []
    for i, n in enumerate(noises):
        try:
            out.append(check_noise(n))
        except ValueError as err:
            raise ValueError(str(err).replace("`noise`", f"`noise[{i}]`", 1)) from None
    return out


def _check_cameras(camera_or_cameras, batch, height, width) -> list[Camera]:
    if isinstance(camera_or_cameras, Camera):
        cameras = [camera_or_cameras] * batch
    elif isinstance(camera_or_cameras, Sequence) and all(
        isinstance(c, Camera) for c in camera_or_cameras
    ):
        cameras = list(camera_or_cameras)
        if len(cameras) != batch:
            raise ValueError(
                f"`camera_or_cameras` holds {len(cameras)} cameras but `depths` holds {batch} "
                "images; pass one camera for all or one per image."
            )
    else:
        raise ValueError(
            "`camera_or_cameras` must be a Camera or a sequence of Cameras, got "
            f"{type(camera_or_cameras).__name__}."
        )
    for i, cam in enumerate(cameras):
        if (cam.height, cam.width) != (height, width):
            raise ValueError(
                f"`camera_or_cameras[{i}]` is {cam.width}x{cam.height} but the images in "
                f"`depths` are {width}x{height} (width x height)."
            )
    return cameras


def _check_init(init, batch, dtype):
    """None, or one field tuple per image, from one Cone for all or a Cone with a leading
    batch axis of length B."""
    if init is None:
        return None
    if not isinstance(init, Cone):
        raise ValueError(f"`init` must be None or a Cone, got {type(init).__name__}.")
    fields = _cone_arrays(init, dtype)
    # A Cone built by tree operations skips Cone's own checks; these are the ones a fit needs.
    if not all(np.all(np.isfinite(f)) for f in fields) or not (
        np.all(fields[2] > 0) and np.all(fields[3] > 0) and np.all(np.any(fields[1] != 0, axis=-1))
    ):
        raise ValueError("`init` must have finite fields, a non-zero axis and height, radius > 0.")
    if (
        fields[0].shape == (3,)
        and all(f.shape == () for f in fields[2:])
        and fields[1].shape == (3,)
    ):
        return [fields] * batch
    if (
        fields[0].shape == (batch, 3)
        and fields[1].shape == (batch, 3)
        and all(f.shape == (batch,) for f in fields[2:])
    ):
        return [tuple(f[i] for f in fields) for i in range(batch)]
    raise ValueError(
        f"`init` must be one Cone (base (3,)) or one per image (base ({batch}, 3)), got base of "
        f"shape {fields[0].shape} and height of shape {fields[2].shape}."
    )


def fit_depth_batch(
    depths,
    camera_or_cameras: Camera | Sequence[Camera],
    *,
    init: Cone | None = None,
    fixed: Sequence[str] = (),
    capped: bool = True,
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    max_rounds: int = 6,
    sigma: float = 1.0,
    silhouette_weight: float = 5e-5,
    noise=None,
    dtype=None,
    devices: Sequence[jax.Device] | None = None,
) -> FitResult:
    """Fit a cone to each of a batch of depth images, in one compiled call per stage, with the
    batch spread over the devices.

    The answer for each image is `fit_depth`'s on that image (the same starts, rounds,
    multi-start rule, misfit and mask tests and covariance; results agree within rounding and
    the solver's tolerance), computed for all images together: see this module's docstring.
    Images whose depth is a plane (a capped cone's base disc seen alone) are fitted by
    `fit_depth` itself, one by one, and their results put in their places.
    (`fit_depth` skips a last round where a Gauss-Newton step from the one before promises
    less than the solver acts on; the batch runs it, for one round's more steps.)

    **Arguments:**

    - `depths`: `(B, height, width)` camera-frame z in metres, B >= 1; 0, NaN and inf mark
      invalid pixels. Every valid pixel is taken to be on the cone (and, as in `fit_depth`,
      every invalid one inside their convex hull).
    - `camera_or_cameras`: one `Camera` for every image, or a sequence of B cameras, all of
      the images' size.
    - `init`: `None` (derive a start from each image), one `Cone` for every image, or a Cone
      whose fields carry a leading batch axis of length B (base `(B, 3)`, height `(B,)`).
    - `fixed`, `capped`, `solver`, `rtol`, `atol`, `max_steps`, `max_rounds`, `sigma`,
      `silhouette_weight`, `dtype`: as for `fit_depth`, the same for every image. (`robust`
      is not offered: its re-weighting rounds are not batched; fit such images with
      `fit_depth`.)
    - `noise`: as for `fit_depth` (None: each image's own estimate), one level for every
      image, or a sequence of B levels (None entries estimated).
    - `devices`: the devices to spread the batch over (default `jax.devices()`). The batch is
      padded to a multiple of their number with copies of its last image.

    **Returns:** one `FitResult` for the whole batch. `cone` and `std` are Cones whose fields
    have a leading batch axis of length B (`cone.base` `(B, 3)`, `cone.height` `(B,)`, ...);
    `cone`'s fields are JAX arrays sharded along that axis over `devices` when B is a
    multiple of their number. Every other leaf has the same leading axis, and `results[k]` is
    image k's FitResult.

    **Raises:** `ValueError` naming the argument: `depths` not 3-D or not floats, an image
    with fewer than 20 valid pixels (named by its index), a camera count other than 1 or B,
    a camera of another size than the images, a malformed `init`, or any of `fit_depth`'s
    option errors.
    """
    depths = _check_depths(depths)
    batch, height, width = depths.shape
    cameras = _check_cameras(camera_or_cameras, batch, height, width)
    options = FitOptions.resolve(
        dtype=dtype, data_dtype=depths.dtype, solver=solver, rtol=rtol, atol=atol, fixed=fixed,
        init=init, capped=capped, max_steps=max_steps, max_rounds=max_rounds,
    )  # fmt: skip
    sigma = positive_number("sigma", sigma, "a positive number of pixels")
    silhouette_weight = positive_number("silhouette_weight", silhouette_weight, "positive (metres)")
    inits = _check_init(init, batch, options.param_dtype)
    grid = _Grid.over(devices, batch)
    noises = _check_noises(noise, batch)
    problems = []
    for i in range(batch):
        with _naming(i):
            problems.append(
                DepthProblem.build(
                    depths[i],
                    cameras[i],
                    options,
                    sigma=sigma,
                    silhouette_weight=silhouette_weight,
                    robust=None,
                    noise=noises[i],
                )  # fmt: skip
            )
    discs = [i for i, p in enumerate(problems) if disc_seen_alone(p.obs, p.n_valid, capped)]
    if discs:
        kwargs = dict(
            fixed=fixed, capped=capped, solver=solver, rtol=rtol, atol=atol, max_steps=max_steps,
            max_rounds=max_rounds, sigma=sigma, silhouette_weight=silhouette_weight,
            dtype=options.dtype,
        )  # fmt: skip
        return _with_discs_alone(depths, cameras, inits, noises, discs, grid, kwargs)
    coarse, full = grid.stack([p.coarse for p in problems]), grid.stack([p.data for p in problems])
    _jit_cache.before_compiling(coarse, full)
    starts = _starts(problems, grid, coarse, inits)
    best, steps = _lock_step(problems, grid, coarse, full, starts)
    return _outcome(problems, grid, full, best, steps)


@dataclasses.dataclass(frozen=True)
class _Grid:
    """The devices a batch is spread over: B padded to a multiple of their number with copies
    of the last image (`rows`: the image behind each batch row)."""

    mesh: Any
    sharding: Any
    sequential: bool
    rows: list[int]

    @classmethod
    def over(cls, devices, batch) -> _Grid:
        devices = list(jax.devices() if devices is None else devices)
        if not devices:
            raise ValueError("`devices` is empty.")
        mesh = Mesh(np.array(devices), (AXIS,))
        padded = -(-batch // len(devices)) * len(devices)
        rows = list(range(batch)) + [batch - 1] * (padded - batch)
        sequential = all(d.platform == "cpu" for d in devices)
        return cls(mesh, NamedSharding(mesh, SPEC), sequential, rows)

    @property
    def batch(self) -> int:
        return self.rows[-1] + 1

    def stack(self, datas):
        """Every image's data padded to the batch's largest bucket, stacked by rows, sharded."""
        n = max(bucket(d.depth_obs.shape[0]) for d in datas)
        nb = max(bucket(d.band_obs.shape[0]) for d in datas)
        return _stack([_pad_data(datas[i], n, nb) for i in self.rows], self.sharding)

    def cones(self, cones, dtype):
        """A per-image list of field tuples as one sharded Cone, by rows."""
        return jax.device_put(_stack_cones([cones[i] for i in self.rows], dtype), self.sharding)


def _check_depths(depths) -> np.ndarray:
    depths = np.asarray(depths)
    if depths.ndim != 3 or depths.shape[0] == 0:
        raise ValueError(
            "`depths` must be a 3-D (batch, height, width) stack of images, got shape "
            f"{depths.shape}."
        )
    if not np.issubdtype(depths.dtype, np.floating):
        raise ValueError(f"`depths` must hold floats in metres, got dtype {depths.dtype}.")
    return depths


def _with_discs_alone(depths, cameras, inits, noises, discs, grid, kwargs) -> FitResult:
    """`fit_depth` fits a disc seen alone with its height held (`_depth_starts`), another set
    of parameters than the batch's: those images go through `fit_depth` one by one, the rest
    through the batch, and the results are put in their places."""
    batch = grid.batch
    cone_at = lambda fields: make_cone(*(jnp.asarray(x) for x in fields))
    results = {
        i: fit_depth(
            depths[i],
            cameras[i],
            init=None if inits is None else cone_at(inits[i]),
            noise=noises[i],
            **kwargs,
        )  # fmt: skip
        for i in discs
    }
    rest = [i for i in range(batch) if i not in results]
    if rest:
        sub_init = None
        if inits is not None:
            sub_init = cone_at(np.stack(f) for f in zip(*(inits[i] for i in rest)))
        sub = fit_depth_batch(
            depths[rest], [cameras[i] for i in rest], init=sub_init,
            devices=list(grid.mesh.devices.flat), noise=[noises[i] for i in rest], **kwargs,
        )  # fmt: skip
        results |= {i: sub[j] for j, i in enumerate(rest)}
    merged = stacked([results[i] for i in range(batch)])
    if len(grid.rows) == batch:
        merged = eqx.tree_at(lambda r: r.cone, merged, jax.device_put(merged.cone, grid.sharding))
    return merged


def _starts(problems, grid, coarse, inits) -> list[list[tuple]]:
    """Every image's starts: its `init`, or its candidates ranked by the fit's cost at their
    start on the coarse pixels (all images' candidates in one compiled call), less near
    repeats, at most MAX_STARTS, as `fit_depth` ranks them."""
    if inits is not None:
        return [[c] for c in inits]
    options = problems[0].options
    cands, stage_indices = [], []
    for i, p in enumerate(problems):
        with _naming(i):
            stages, every = staged_candidates(p.obs, np.random.default_rng(0), options.capped)
            found = every()
        # Where each stage's cones are in the list (`fit_depth`'s early start is one of them).
        stage_indices.append(
            [[k for k, c in enumerate(found) if any(c is f for f in st())] for st in stages]
        )
        cs = []
        for base_c, u_c, h, r in found:
            base_w, u_w = to_world(p.camera, base_c, u_c)
            cs.append(tuple(np.asarray(x, options.param_dtype) for x in (base_w, u_w, h, r)))
        if not cs:
            raise AdvisedError(
                f"`depths[{i}]`: no starting cone could be derived from the image; {{advice}}.",
                "init",
            )
        cands.append(cs)
    k_max = max(MAX_CANDIDATES, max(len(c) for c in cands))
    rows = [[cands[i][min(k, len(cands[i]) - 1)] for k in range(k_max)] for i in grid.rows]
    cones = make_cone(
        *(np.stack([np.stack([c[f] for c in row]) for row in rows]) for f in range(4))
    )
    cones = jax.device_put(cones, grid.sharding)
    costs = np.asarray(rank_all(grid.mesh, options.free, cones, coarse), np.float64)
    starts = []
    for i, cs in enumerate(cands):
        cost = [float(c) for c in costs[i, : len(cs)]]
        ranked = rank_starts(cs, cost, MAX_STARTS)
        # `fit_depth`'s early start first (`_depth_starts.early_start`), where it has one.
        early = None
        for at in stage_indices[i]:
            k = early_start(problems[i], [cost[j] for j in at])
            if k is not None:
                early = cs[at[k]]
                break
        if not ranked and early is None:
            raise AdvisedError(
                f"`depths[{i}]`: no starting cone could be derived from the image; {{advice}}.",
                "init",
            )
        starts.append(([early] if early is not None else []) + after_early(ranked, early))
    return starts


def _solve(problems, grid, cones, data, warm=False):
    """One round for every image from `cones` (a field tuple each): (next cones, finite,
    result, steps, cost0, cost1), per image."""
    o = problems[0].options
    solver = _solvers.with_initial_step(o.solver, WARM_STEP_SIZE) if warm else o.solver
    out = solve_all(
        solver, grid.mesh, grid.sequential, o.free, o.max_steps, grid.cones(cones, o.param_dtype),
        data,
    )  # fmt: skip
    nxt, finite, result, steps, cost0, cost1 = out
    nxt = _cone_arrays(nxt, o.param_dtype)
    return (
        [tuple(f[i] for f in nxt) for i in range(grid.batch)],
        np.asarray(finite),
        result,
        np.asarray(steps),
        np.asarray(cost0, np.float64),
        np.asarray(cost1, np.float64),
    )


def _rounds(problems, grid, coarse, full, current, active, steps) -> dict:
    """`fit_depth`'s rounds (`_rounds.depth_rounds`) for the `active` images in lock step: a
    coarse round where the coarse data are a proper subsample, then rounds on every pixel
    until each image's round makes no progress. Updates `current` and `steps`; returns each
    active image's last solver result. One trust-region size a call: undamped only where
    that holds for every image in it."""
    o = problems[0].options
    results = {i: optx.RESULTS.successful for i in active}
    strided = [i for i in active if problems[i].has_coarse_stage]
    if strided:
        nxt, finite, _, n, cost0, cost1 = _solve(problems, grid, current, coarse)
        for i in strided:
            steps[i] += int(n[i])
            if finite[i] and cost1[i] <= cost0[i]:
                current[i] = nxt[i]
    running = list(active)
    for k in range(o.max_rounds):
        if not running:
            break
        warm = k > 0 or all(problems[i].has_coarse_stage for i in running)
        nxt, finite, result, n, cost0, cost1 = _solve(problems, grid, current, full, warm)
        still = []
        for i in running:
            steps[i] += int(n[i])
            results[i] = jax.tree.map(lambda x, i=i: x[i], result)
            if finite[i] and cost1[i] <= cost0[i]:
                current[i] = nxt[i]
            if cost0[i] - cost1[i] > o.progress * cost0[i]:
                still.append(i)
        running = still
    return results


def _lock_step(problems, grid, coarse, full, starts):
    """Each image's attempts, its p-th start in the p-th pass for every image not yet done,
    assessed as `fit_depth` assesses them: (each image's best (bad, cost, index, cone, result,
    misfit, wrong), the last pass's linearisation, each image's steps)."""
    o = problems[0].options
    batch = grid.batch
    tried, done, steps = [[] for _ in range(batch)], [False] * batch, [0] * batch
    current = [s[0] for s in starts]
    last = None
    for p in range(max(len(s) for s in starts)):
        active = [i for i in range(batch) if not done[i] and p < len(starts[i])]
        if not active:
            break
        for i in active:
            current[i] = starts[i][p]
        results = _rounds(problems, grid, coarse, full, current, active, steps)
        # One linearisation for the misfit test and, where the last start wins, the covariance.
        lin = linearise_all(grid.mesh, o.free, grid.cones(current, o.param_dtype), full)
        last = (list(current), lin)
        res = np.asarray(lin[1], np.float64)
        depth_w = np.asarray(full.depth_w, np.float64)
        for i in active:
            pb, n = problems[i], problems[i].n_valid
            misfit = depth_misfit(res[i, :n], depth_w[i, :n], pb.obs.noise)
            wrong = 0
            if np.all(np.isfinite(res[i])):
                cone = make_cone(*(np.asarray(x) for x in current[i]))
                distances = pb.obs.distances
                wrong = silhouette_disagreement(cone, pb.camera, pb.obs.valid, o.capped, distances)
            bad = is_bad(DEPTH, misfit, wrong, n)
            cost = float(np.sum(res[i] ** 2))
            tried[i].append((bad, cost, len(tried[i]), current[i], results[i], misfit, wrong))
            done[i] = not bad and n >= MIN_CONVERGED_PIXELS
    best = [min(t, key=lambda x: x[:3]) for t in tried]
    return (best, last), steps


def _outcome(problems, grid, full, best_last, steps) -> FitResult:
    """Each image's covariance and verdict at its best attempt (`_fit.depth_outcome`), as one
    batch FitResult."""
    (best, last), o = best_last, problems[0].options
    batch = grid.batch
    if all(best[i][3] is last[0][i] for i in range(batch)):  # the usual case: the last start won
        lin = last[1]
    else:
        lin = linearise_all(
            grid.mesh, o.free, grid.cones([b[3] for b in best], o.param_dtype), full
        )
    J_all, res_all, Jc_all, cone_all = jax.tree.map(np.asarray, lin)
    results = []
    for i, pb in enumerate(problems):
        pick = lambda tree, i=i: jax.tree.map(lambda x: x[i], tree)
        data = pick(full)
        _, _, _, _, solver_result, misfit, wrong = best[i]
        J, res = J_all[i].astype(np.float64), res_all[i].astype(np.float64)
        std, unidentified, result, rms, _ = depth_outcome(
            pb, J, res, pick(Jc_all), pick(cone_all), data, Start(None, o.free), solver_result,
            misfit, wrong,
        )  # fmt: skip
        fit_details = details(
            misfit=misfit, noise=pb.obs.noise, noise_given=pb.obs.noise_given,
            wrong_pixels=wrong, pixels=pb.n_valid,
        )  # fmt: skip
        results.append(
            fit_result(pick(cone_all), std, result, steps[i], rms, unidentified, fit_details)
        )
    out = stacked(results)
    cone = lin[3] if len(grid.rows) == batch else jax.tree.map(lambda x: x[:batch], lin[3])
    return eqx.tree_at(
        lambda r: r.cone, out, make_cone(cone.base, cone.axis, cone.height, cone.radius)
    )
