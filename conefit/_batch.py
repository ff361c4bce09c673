"""Fitting a batch of depth images at once, spread over the visible devices.

`fit_depth_batch` runs `fit_depth`'s algorithm (`conefit/_fit.py`) on B images in lock step:

- per image, on the host and in numpy: the observation (valid pixels, silhouette band, noise
  level) and the candidate starting cones, exactly as `fit_depth` derives them;
- for the whole batch, in one compiled call each: the ranking of every image's candidates by
  the fit's own cost, every Levenberg-Marquardt round (the coarse round, then the rounds on
  every pixel), the residuals behind the misfit test, and the linearisation behind the
  covariance. Each maps the single-image computation over the batch (`jax.vmap`; for the
  solver rounds on CPU devices `lax.map`, see `_over_batch`), jitted with its inputs and
  outputs sharded along the batch axis over a 1-D `Mesh` of the devices
  (`NamedSharding(mesh, PartitionSpec("batch"))`), so that XLA's partitioner gives each device
  its slice of the batch;
- between those calls, on the host, the per-image decisions of `fit_depth`: accept a round's
  result, stop the rounds when one no longer lowers the cost, try the next start when the
  residuals are not noise-like or the rendered mask is unlike the valid pixels, and the
  covariance and `unidentified` logic.

So that the batch stacks, every image's pixel arrays are padded (with zero weight, the way
`fit_depth` pads to its own bucket) to the largest bucket in the batch, and B is padded to a
multiple of the device count with copies of the last image (their results are dropped). An
image that is done while others still need another round or start rides along in that call,
restarted from its own solution (a few steps; its result is not used).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _jit_cache, _solvers
from ._camera import Camera
from ._cone import Cone
from ._fit import (
    _COARSE_PIXELS,
    _MAX_CANDIDATES,
    _MAX_STARTS,
    _MISFIT_LIMIT,
    _WARM_STEP_SIZE,
    FIELDS,
    FitResult,
    _allowed_wrong,
    _bucket,
    _check_arguments,
    _check_fixed,
    _check_noise,
    _disagreement,
    _disc_seen_alone,
    _distinct_starts,
    _initial_candidates,
    _make_cone,
    _make_data,
    _make_solver,
    _misfit,
    _Model,
    _observe,
    _outcome,
    _planar_ambiguous,
    _polished_linearisation,
    _positive_number,
    _residuals,
    _solve,
    _tangent_basis,
    _to_world,
    fit_depth,
)

_AXIS = "batch"
_SPEC = PartitionSpec(_AXIS)


# ----------------------------------------------------------------------------- compiled calls
#
# Every function below takes cones (a Cone with a leading batch axis, in the parameters' dtype)
# and builds the solver's `_Model` inside the trace, so that the tangent basis of each axis is
# computed there too. `_over_batch` maps a one-image function over the leading axis: vmap on
# each device's slice, shard_map over the mesh.


def _over_batch(fn, mesh, sequential):
    """`fn` (one image) mapped over the leading axis of its arguments, that axis sharded over
    `mesh`. XLA's partitioner gives each device its slice.

    `sequential` (CPU devices): each device runs its images one after another (`lax.map`), each
    image's solver loop for its own number of steps. Otherwise `vmap`: the whole slice in lock
    step, which is what an accelerator wants, but on a CPU a whole fit took 3.2x the CPU time
    of the sequential map (54.8 s against 17.1 s for 8 images at 640x480 float32, both after
    compilation, `benchmarks/bench_batch.py`'s images): a vmapped solver loop runs the
    slowest image's steps for every image, and optimistix's accept/reject `cond` becomes a
    `select` that evaluates both branches (the Jacobian at every step). With several CPU
    devices the batch is a `(devices, B / devices)` grid: vmap over the sharded first axis (one
    row per device), `lax.map` along the second.

    (Not `jax.shard_map`: inside it, lineax's operator-structure checks in optimistix 0.1.0
    fail, "Incompatible linear operator structures".)
    """
    sharding = NamedSharding(mesh, _SPEC)
    constrain = lambda tree: jax.tree.map(
        lambda x: jax.lax.with_sharding_constraint(x, sharding), tree
    )
    one = lambda args: fn(*args)

    def run(*args):
        args = constrain(args)
        if not sequential:
            return constrain(jax.vmap(fn)(*args))
        if mesh.size == 1:
            return constrain(jax.lax.map(one, args))
        grid = jax.tree.map(lambda x: x.reshape((mesh.size, -1) + x.shape[1:]), args)
        out = jax.vmap(lambda a: jax.lax.map(one, a))(constrain(grid))
        return constrain(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out))

    return run


def _model(cone, free):
    return _Model(cone, _tangent_basis(cone.direction), free)


def _next_cone(model, theta):
    c = model.cone(theta, theta.dtype)
    return _make_cone(c.base, c.axis, c.height, c.radius)


@eqx.filter_jit
def _solve_all(solver, mesh, sequential, free, max_steps, cones, data):
    """One round for every image: (next cone, whether it is finite, result, steps, cost at
    the start, cost at the end)."""

    def one(cone, d):
        model = _model(cone, free)
        theta, result, steps, cost0, cost1 = _solve(
            solver, model, d, model.initial(cone.height.dtype), max_steps
        )
        return _next_cone(model, theta), jnp.all(jnp.isfinite(theta)), result, steps, cost0, cost1

    return _over_batch(one, mesh, sequential)(cones, data)


@eqx.filter_jit
def _rank_all(mesh, free, cones, data):
    """The fit's cost at each of every image's candidates: cones `(B, K)`, data `(B,)`."""

    def one(cands, d):
        def cost(cone):
            model = _model(cone, free)
            r = _residuals(model.initial(cone.height.dtype), (model, d))
            return jnp.sum(r * r)

        return jax.vmap(cost)(cands)

    return _over_batch(one, mesh, False)(cones, data)


@eqx.filter_jit
def _linearise_all(mesh, free, cones, data):
    """Every image's residual Jacobian and residuals at its cone (re-linearised there), the
    Jacobian of the Cone's fields with respect to the parameters, and the Cone itself."""

    def one(cone, d):
        model = _model(cone, free)
        theta = model.initial(cone.height.dtype)
        theta, J, res = _polished_linearisation(model, d, theta)  # as `fit_depth` does
        Jc = jax.jacfwd(lambda th: model.cone(th, th.dtype))(theta)
        return J, res, Jc, _next_cone(model, theta)

    return _over_batch(one, mesh, False)(cones, data)


# ----------------------------------------------------------------------------- host side


def _cone_arrays(cone, dtype):
    return tuple(np.asarray(getattr(cone, f), dtype) for f in FIELDS)


def _stack_cones(cones, dtype) -> Cone:
    """A Cone of numpy arrays with a leading axis from a list of per-image field tuples."""
    return _make_cone(*(np.stack([np.asarray(c[k], dtype) for c in cones]) for k in range(4)))


def _pad_data(data, n, nb):
    """`_make_data`'s output padded (zero weight, as `_make_data` pads) to n depth and nb band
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
    except ValueError as e:
        raise ValueError(str(e).replace("`depth`", f"`depths[{i}]`", 1)) from None


def _check_noises(noise, batch) -> list[float | None]:
    """`fit_depth_batch`'s `noise` as one entry per image (each checked by `_check_noise`)."""
    if isinstance(noise, (str, bytes)):
        raise ValueError(
            f"`noise` must be None, a positive number of metres or a sequence of {batch}, "
            f"got {noise!r}."
        )
    if noise is None or np.ndim(noise) == 0:
        return [_check_noise(noise)] * batch
    noises = list(noise)  # np.ndim >= 1: a sequence or an array
    if len(noises) != batch:
        raise ValueError(f"`noise` has {len(noises)} entries for {batch} images.")
    out = []
    for i, n in enumerate(noises):
        try:
            out.append(_check_noise(n))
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
                f"`camera_or_cameras` holds {len(cameras)} cameras but `depths` holds {batch} images; "
                "pass one camera for all or one per image."
            )
    else:
        raise ValueError(
            f"`camera_or_cameras` must be a Camera or a sequence of Cameras, got {type(camera_or_cameras).__name__}."
        )
    for i, cam in enumerate(cameras):
        if (cam.height, cam.width) != (height, width):
            raise ValueError(
                f"`camera_or_cameras[{i}]` is {cam.width}x{cam.height} but the images in `depths` are "
                f"{width}x{height} (width x height)."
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
        f"`init` must be one Cone (base (3,)) or one per image (base ({batch}, 3)), got base of shape "
        f"{fields[0].shape} and height of shape {fields[2].shape}."
    )


def _merged(batch, alone, rest, sub, sharding, n_devices) -> FitResult:
    """One batch FitResult from single-image ones (`alone`, by index) and a batch one for
    the other indices (`rest`, `sub`)."""
    where = {i: (alone[i], None) for i in alone} | {i: (sub, j) for j, i in enumerate(rest)}

    def field(tree_of, name):
        def one(i):
            r, j = where[i]
            x = np.asarray(getattr(tree_of(r), name))
            return x if j is None else x[j]

        return np.stack([one(i) for i in range(batch)])

    def static(name):
        return tuple(
            getattr(r, name) if j is None else getattr(r, name)[j]
            for r, j in (where[i] for i in range(batch))
        )

    cone = _make_cone(*(field(lambda r: r.cone, f) for f in FIELDS))
    if batch % n_devices == 0:
        cone = jax.device_put(cone, sharding)
    return FitResult(
        cone=jax.tree.map(jnp.asarray, cone),
        std=jax.tree.map(jnp.asarray, _make_cone(*(field(lambda r: r.std, f) for f in FIELDS))),
        converged=static("converged"),
        message=static("message"),
        steps=static("steps"),
        rms=static("rms"),
        unidentified=static("unidentified"),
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
    multiple of their number. The static fields `converged`, `message`, `steps`, `rms` and
    `unidentified` are tuples of length B, one entry per image (tuples, not arrays, because
    they are static fields of an `eqx.Module` and have to be hashable).

    **Raises:** `ValueError` naming the argument: `depths` not 3-D or not floats, an image
    with fewer than 20 valid pixels (named by its index), a camera count other than 1 or B,
    a camera of another size than the images, a malformed `init`, or any of `fit_depth`'s
    option errors.
    """
    depths = np.asarray(depths)
    if depths.ndim != 3 or depths.shape[0] == 0:
        raise ValueError(
            f"`depths` must be a 3-D (batch, height, width) stack of images, got shape {depths.shape}."
        )
    if not np.issubdtype(depths.dtype, np.floating):
        raise ValueError(f"`depths` must hold floats in metres, got dtype {depths.dtype}.")
    batch, height, width = depths.shape
    cameras = _check_cameras(camera_or_cameras, batch, height, width)
    _check_arguments(cameras[0], None, capped, max_steps, max_rounds)  # `init` is checked below
    fixed = _check_fixed(fixed, init)
    sigma = _positive_number("sigma", sigma, "a positive number of pixels")
    silhouette_weight = _positive_number(
        "silhouette_weight", silhouette_weight, "positive (metres)"
    )
    max_steps = int(max_steps)
    if dtype is None:
        dtype = depths.dtype if depths.dtype in (np.float32, np.float64) else jnp.result_type(float)
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        dtype = jnp.dtype(jnp.float32)
    param_dtype = np.dtype(jnp.result_type(float))
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    solver_ = _make_solver(
        solver, tol if rtol is None else rtol, tol if atol is None else atol, False, dtype
    )
    inits = _check_init(init, batch, param_dtype)
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("`devices` is empty.")
    mesh = Mesh(np.array(devices), (_AXIS,))
    sequential = all(d.platform == "cpu" for d in devices)
    sharding = NamedSharding(mesh, _SPEC)
    free = ("base" not in fixed, "axis" not in fixed, "radius" not in fixed, "height" not in fixed)

    # ------------------------------------------------------------------ per image, numpy
    noises = _check_noises(noise, batch)
    obs, n_valid = [], []
    for i in range(batch):
        with _naming(i):
            o = _observe(depths[i], cameras[i], sigma, capped, noises[i])
        n = int(o.valid.sum())
        if n < 20:
            raise ValueError(f"`depths[{i}]` has {n} valid pixels; a cone fit needs at least 20.")
        obs.append(o)
        n_valid.append(n)
    discs = [i for i in range(batch) if _disc_seen_alone(obs[i], n_valid[i], capped)]
    if discs:
        # `fit_depth` fits a disc seen alone with its height held (see `_fit._disc_start`),
        # another set of parameters than the batch's: those images go through `fit_depth`
        # one by one, and the rest through the batch.
        options = dict(
            fixed=fixed,
            capped=capped,
            solver=solver,
            rtol=rtol,
            atol=atol,
            max_steps=max_steps,
            max_rounds=max_rounds,
            sigma=sigma,
            silhouette_weight=silhouette_weight,
            dtype=dtype,
        )
        cone_at = lambda fields: _make_cone(*(jnp.asarray(x) for x in fields))
        alone = {
            i: fit_depth(
                depths[i],
                cameras[i],
                init=None if inits is None else cone_at(inits[i]),
                noise=noises[i],
                **options,
            )
            for i in discs
        }
        rest = [i for i in range(batch) if i not in alone]
        sub = None
        if rest:
            sub_init = (
                None
                if inits is None
                else cone_at(np.stack(f) for f in zip(*(inits[i] for i in rest)))
            )
            sub = fit_depth_batch(
                depths[rest],
                [cameras[i] for i in rest],
                init=sub_init,
                devices=devices,
                noise=[noises[i] for i in rest],
                **options,
            )
        return _merged(batch, alone, rest, sub, sharding, len(devices))
    strides = [max(1, n // _COARSE_PIXELS) for n in n_valid]
    coarse = [
        _make_data(o, c, dtype, None, capped, silhouette_weight, sigma, k)
        for o, c, k in zip(obs, cameras, strides)
    ]
    full = [
        _make_data(o, c, dtype, None, capped, silhouette_weight, sigma)
        for o, c in zip(obs, cameras)
    ]
    padded = -(-batch // len(devices)) * len(devices)
    rows = list(range(batch)) + [batch - 1] * (padded - batch)  # image behind each batch row

    def stacked(datas):
        n = max(_bucket(d.depth_obs.shape[0]) for d in datas)
        nb = max(_bucket(d.band_obs.shape[0]) for d in datas)
        return _stack([_pad_data(datas[i], n, nb) for i in rows], sharding)

    coarse_b, full_b = stacked(coarse), stacked(full)
    _jit_cache.before_compiling(coarse_b, full_b)

    # ------------------------------------------------------------------ starts
    if inits is None:
        cands = []
        for i in range(batch):
            cs = []
            with _naming(i):
                candidates = _initial_candidates(obs[i], np.random.default_rng(0), capped)
            for base_c, u_c, h, r in candidates:
                base_w, u_w = _to_world(cameras[i], base_c, u_c)
                cs.append(tuple(np.asarray(x, param_dtype) for x in (base_w, u_w, h, r)))
            if not cs:
                raise ValueError(
                    f"`depths[{i}]`: no starting cone could be derived from the image; pass `init`."
                )
            cands.append(cs)
        k_max = max(_MAX_CANDIDATES, max(len(c) for c in cands))
        grid = [[cands[i][min(k, len(cands[i]) - 1)] for k in range(k_max)] for i in rows]
        grid_cones = _make_cone(
            *(np.stack([np.stack([c[f] for c in row]) for row in grid]) for f in range(4))
        )
        costs = np.asarray(
            _rank_all(mesh, free, jax.device_put(grid_cones, sharding), coarse_b), np.float64
        )
        starts = []
        for i in range(batch):
            ranked = [
                (float(costs[i, k]), k)
                for k in range(len(cands[i]))
                if math.isfinite(float(costs[i, k]))
            ]
            if not ranked:
                raise ValueError(
                    f"`depths[{i}]`: no starting cone could be derived from the image; pass `init`."
                )
            starts.append(
                list(_distinct_starts([cands[i][k] for _, k in sorted(ranked)], _MAX_STARTS))
            )
    else:
        starts = [[c] for c in inits]

    # ------------------------------------------------------------------ rounds, all images at once
    def solve(cones, data, warm=False):
        solver_k = _solvers.with_initial_step(solver_, _WARM_STEP_SIZE) if warm else solver_
        out = _solve_all(
            solver_k,
            mesh,
            sequential,
            free,
            max_steps,
            jax.device_put(_stack_cones([cones[i] for i in rows], param_dtype), sharding),
            data,
        )
        nxt, finite, result, steps, cost0, cost1 = out
        nxt = _cone_arrays(nxt, param_dtype)
        return (
            [tuple(f[i] for f in nxt) for i in range(batch)],
            np.asarray(finite),
            result,
            np.asarray(steps),
            np.asarray(cost0, np.float64),
            np.asarray(cost1, np.float64),
        )

    progress = 1e-10 if dtype == jnp.float64 else 1e-5
    successful = optx.RESULTS.successful
    tried = [[] for _ in range(batch)]
    done = [False] * batch
    total_steps = [0] * batch
    current = [s[0] for s in starts]
    for p in range(max(len(s) for s in starts)):
        active = [i for i in range(batch) if not done[i] and p < len(starts[i])]
        if not active:
            break
        for i in active:
            current[i] = starts[i][p]
        results = {i: successful for i in active}
        # The coarse round, for the images whose coarse data are a proper subsample.
        if any(strides[i] > 1 for i in active):
            nxt, finite, _, steps, cost0, cost1 = solve(current, coarse_b)
            for i in active:
                if strides[i] > 1:
                    total_steps[i] += int(steps[i])
                    if finite[i] and cost1[i] <= cost0[i]:
                        current[i] = nxt[i]
        running = list(active)
        for k in range(max_rounds):
            if not running:
                break
            # As in `fit_depth`: a round that starts next to a minimum (after the coarse round,
            # or after a first round) starts undamped. One trust-region size for the call:
            # undamped only when that holds for every image in it.
            warm = k > 0 or all(strides[i] > 1 for i in running)
            nxt, finite, result, steps, cost0, cost1 = solve(current, full_b, warm)
            still = []
            for i in running:
                total_steps[i] += int(steps[i])
                results[i] = jax.tree.map(lambda x: x[i], result)
                if finite[i] and cost1[i] <= cost0[i]:
                    current[i] = nxt[i]
                if cost0[i] - cost1[i] > progress * cost0[i]:
                    still.append(i)
            running = still
        # The misfit and mask tests of `fit_depth`: residuals far above the image's own noise
        # level, or a rendered mask unlike the valid pixels, mean a wrong minimum, and the
        # next-ranked start gets its chance.
        # (`_linearise_all` rather than a residual-only function: one compilation less, for
        # the price of a Jacobian, about one solver step.)
        last = (
            list(current),
            _linearise_all(
                mesh,
                free,
                jax.device_put(_stack_cones([current[i] for i in rows], param_dtype), sharding),
                full_b,
            ),
        )
        res = np.asarray(last[1][1], np.float64)
        depth_w = np.asarray(full_b.depth_w, np.float64)
        for i in active:
            misfit = _misfit(res[i, : n_valid[i]], depth_w[i, : n_valid[i]], obs[i].noise)
            cone_i = _make_cone(*(np.asarray(x) for x in current[i]))
            wrong = (
                _disagreement(
                    cone_i, cameras[i], obs[i].valid, capped, (obs[i].dist_out, obs[i].dist_in)
                )
                if np.all(np.isfinite(res[i]))
                else 0
            )
            bad = misfit > _MISFIT_LIMIT or wrong > _allowed_wrong(n_valid[i])
            tried[i].append(
                (
                    bad,
                    float(np.sum(res[i] ** 2)),
                    len(tried[i]),
                    current[i],
                    results[i],
                    misfit,
                    wrong,
                )
            )
            if not bad:
                done[i] = True
    best = [min(t, key=lambda x: x[:3]) for t in tried]

    # ------------------------------------------------------------------ covariance
    if all(best[i][3] is last[0][i] for i in range(batch)):  # the usual case: the last start won
        J_all, res_all, Jc_all, cone_all = last[1]
    else:
        cones = jax.device_put(_stack_cones([best[i][3] for i in rows], param_dtype), sharding)
        J_all, res_all, Jc_all, cone_all = _linearise_all(mesh, free, cones, full_b)
    J_all, res_all = np.asarray(J_all, np.float64), np.asarray(res_all, np.float64)
    Jc_np = jax.tree.map(np.asarray, Jc_all)
    cone_np = jax.tree.map(np.asarray, cone_all)
    nd = full_b.depth_obs.shape[1]
    depth_w_all = np.asarray(full_b.depth_w, np.float64)
    band_w_all = np.asarray(full_b.band_w) > 0
    outcomes = []
    for i in range(batch):
        pick = lambda tree: jax.tree.map(lambda x: x[i], tree)
        outcomes.append(
            _outcome(
                J_all[i],
                res_all[i],
                pick(Jc_np),
                pick(cone_np),
                depth_w_all[i],
                band_w_all[i],
                nd,
                free,
                silhouette_weight,
                best[i][4],
                best[i][5],
                best[i][6],
                n_valid[i],
                _planar_ambiguous(obs[i], pick(cone_np), cameras[i]),
                None,
                (obs[i].noise, obs[i].noise_given),
            )
        )
    std = _make_cone(*(np.stack([np.asarray(getattr(o[0], f)) for o in outcomes]) for f in FIELDS))
    cone = cone_all if padded == batch else jax.tree.map(lambda x: x[:batch], cone_all)
    return FitResult(
        cone=_make_cone(cone.base, cone.axis, cone.height, cone.radius),
        std=jax.tree.map(jnp.asarray, std),
        converged=tuple(o[1] for o in outcomes),
        message=tuple(o[2] for o in outcomes),
        steps=tuple(total_steps),
        rms=tuple(o[3] for o in outcomes),
        unidentified=tuple(o[4] for o in outcomes),
    )
