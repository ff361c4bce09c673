"""Where `fit_depth` starts from: the disc's starts, then `init` or the image's ranked
candidates (`depth_starts`), each a `Start`."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any, NamedTuple

import jax
import numpy as np

from ._cone import to_device
from ._depth_data import DepthProblem
from ._disc import (
    DISC_HEIGHT_FRACTION,
    DISC_SLIVER_HEIGHT,
    disc_height_bound,
    disc_seen_alone,
    disc_start,
)
from ._model import Free, make_cone
from ._programs import initial_at, linearise_depth
from ._ranking import MAX_STARTS, rank_starts, to_world
from ._result import AdvisedError
from ._starts import staged_candidates
from ._verdict import DEPTH


class Start(NamedTuple):
    """A cone to refine from, and how.

    - `free`: the fields the fit moves from it.
    - `height_bound`: for the disc seen alone with its height held, the tallest cone that
      hides the lateral surface (metres); None otherwise.
    - `kind`: "disc", "sliver" (the disc's starts) or "usual".
    - `coarse`: `linearise_depth` on the coarse pixels at this start, where the ranking formed
      it (the coarse round begins from it); None otherwise.
    """

    cone: Any
    free: Free
    height_bound: float | None = None
    kind: str = "usual"
    coarse: tuple | None = None


def depth_starts(problem: DepthProblem, init) -> Iterator[Start]:
    """The disc's starts where the image is its base disc seen alone, then `init` or the
    candidates ranked by the fit's own cost, formed only when asked for."""
    yield from _disc_starts(problem, init)
    free, dtype = problem.options.free, problem.options.param_dtype
    if init is not None:
        yield Start(jax.tree.map(lambda x: to_device(x, dtype), init), free)
        return
    for start in _ranked_candidates(problem):  # device arrays for the starts tried, in turn
        yield start._replace(cone=jax.tree.map(to_device, start.cone))


def _disc_starts(problem: DepthProblem, init) -> list[Start]:
    """The base disc seen alone (see `disc_height_bound`): the disc with the height held below
    what would show the lateral surface (the user's, if fixed), then, where that bound is
    finite, a start with the height free just above it (a sliver of lateral surface seen past
    the rim passes `is_planar`'s trimmed test and fixes the height a little above the bound).
    Not for robust fits, which cannot tell a sliver's few pixels from outliers
    (tests/test_adversarial.py)."""
    o, camera, obs = problem.options, problem.camera, problem.obs
    if not disc_seen_alone(obs, problem.n_valid, o.capped):
        return []
    base_c, u_c, r0 = disc_start(obs, camera, init)
    if "axis" in o.fixed:
        u_c = np.asarray(camera.R, np.float64) @ np.asarray(init.direction, np.float64)
    bound = disc_height_bound(base_c, u_c, r0)
    base_w, u_w = to_world(camera, base_c, u_c)
    cone = lambda h: make_cone(*(to_device(x, o.param_dtype) for x in (base_w, u_w, h, r0)))
    if "height" in o.fixed:
        return [Start(cone(float(init.height)), o.free, None, "disc")]
    h0 = min(r0 if init is None else float(init.height), DISC_HEIGHT_FRACTION * bound)
    starts = [Start(cone(h0), o.free._replace(height=False), bound, "disc")]
    if math.isfinite(bound) and problem.robust is None:
        starts.append(Start(cone(DISC_SLIVER_HEIGHT * bound), o.free, None, "sliver"))
    return starts


# A cone of one of `staged_candidates`' stages (the tangent-plane cones, then the cap's) whose
# cost on the coarse pixels is at most this many times that of residuals at the noise level
# (its variance a depth pixel) is refined before the next stages are derived: its depth rms is
# then within the misfit test's 3x of the noise (`_verdict.DEPTH`), as a converged fit's must
# be, and the rest (the per-axis fits, some half of the starts' work, and their coarse
# linearisations) are needed only where its fit is refused.
EARLY_COST = DEPTH.misfit**2


def _ranked_candidates(problem: DepthProblem) -> Iterator[Start]:
    """The image's candidate cones ranked by the fit's cost at their start on the coarse
    pixels (trimmed of the worst 10% of residuals for robust fits, so that outliers do not
    choose the start), less near repeats, at most MAX_STARTS, formed as they are asked for.
    The cost comes from `linearise_depth`, which the coarse round compiles anyway (a
    residuals-only program would be one more compile), and the winner's coarse round starts
    from it. A least-squares fit tries a first-stage cone (tangent planes, the cap) within
    EARLY_COST of the noise first, and derives and ranks the other candidates only if its fit is
    refused (the cone tried is not tried again)."""
    o = problem.options
    stages, every = staged_candidates(problem.obs, np.random.default_rng(0), o.capped)
    made, early = [], None
    for stage in stages if problem.robust is None else ():
        new = [(c, _candidate(problem, c)) for c in stage()]
        made += new
        k = early_start(problem, _costs(problem, [s for _, s in new]))
        if k is not None:
            early = new[k][1]
            yield early
            break
    # The stages' starts as they are (their linearisations formed), the rest new.
    starts = [next((s for f, s in made if f is c), None) or _candidate(problem, c)
              for c in every()]  # fmt: skip
    ranked = rank_starts(
        starts, _costs(problem, starts), MAX_STARTS, lambda s: (s.cone.base, s.cone.direction,
                                                                s.cone.height, s.cone.radius)
    )  # fmt: skip
    if not ranked and early is None:
        raise AdvisedError(
            "`depth`: no starting cone could be derived from the image; {advice}.", "init"
        )
    yield from after_early(ranked, early)


def early_start(problem: DepthProblem, costs) -> int | None:
    """Which of a stage's candidates (their coarse `costs`) is tried before the next stages are
    derived: the cheapest, where it is within EARLY_COST of noise-level residuals on the coarse
    pixels (a least-squares fit's; `fit_depth_batch` orders its starts alike)."""
    if not len(costs):
        return None
    floor = -(-problem.n_valid // problem.stride) * problem.obs.noise**2
    best = int(np.argmin(costs))
    return best if costs[best] <= EARLY_COST * floor else None


def after_early(ranked: list, early) -> list:
    """The ranked starts to try after the early one (None: all of them), less it: at most
    MAX_STARTS in all."""
    if early is None:
        return ranked
    return [s for s in ranked if s is not early][: MAX_STARTS - 1]


def _candidate(problem: DepthProblem, camera_cone) -> Start:
    """A candidate (camera frame) as a `Start` with its coarse linearisation dispatched."""
    o = problem.options
    base_w, u_w = to_world(problem.camera, camera_cone[0], camera_cone[1])
    # numpy fields, which the compiled calls take as they are: the same numbers as device
    # arrays made one by one (about 1 ms a candidate), made for the starts tried
    # (`depth_starts`).
    cand = make_cone(*(np.asarray(x, o.param_dtype) for x in (base_w, u_w, *camera_cone[2:])))
    model = problem.model(cand, o.free)
    lin = linearise_depth(model, problem.coarse, initial_at(model, o.param_dtype))
    return Start(cand, o.free, coarse=lin)


def _costs(problem: DepthProblem, starts) -> list[float]:
    """Each start's cost on the coarse pixels (read once every linearisation is dispatched:
    each runs while the host makes the next one's call)."""
    costs = []
    for start in starts:
        res = np.asarray(start.coarse[1], np.float64)
        if problem.robust is not None:
            res = np.sort(res**2)[: int(0.9 * len(res))]
        costs.append(float(np.sum(res**2)))
    return costs
