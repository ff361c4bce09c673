"""What a fit returns: `FitResult`, the `RESULTS` enumeration of outcomes, and their words."""

from __future__ import annotations

import math
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._cone import Cone, to_device
from ._model import make_cone

FIELDS = ("base", "axis", "height", "radius")


class RESULTS(eqx.Enumeration):
    """How a fit ended. `FitResult.result` holds one item (an array of them for a batch);
    `FitResult.message` says it in words, with the figures behind it."""

    converged = "converged"
    unidentified = "the data do not determine every free field"
    plane = "the depth is a plane to within its noise (a disc seen alone)"
    disc_seen_alone = "the depth is the base disc seen alone: the height is not determined"
    diverged = "the fit diverged to a degenerate cone"
    max_steps_reached = "the solver reached its maximum number of steps"
    solver_diverged = "the solver's iteration diverged"
    solver_failed = "the solver met non-finite values or a singular linear system"
    misfit = "the depth residuals are far above the noise level"
    edges_misfit = "the observed edges lie far from the fitted silhouette"
    silhouette_disagrees = "the fitted silhouette and the data disagree away from their edges"
    too_few_pixels = "too few valid pixels to tell a wrong local minimum from noise"


class FitDetails(eqx.Module):
    """The figures a fit's message quotes (array leaves, a leading axis for a batch).

    - `misfit`: depth fits: the depth residuals' rms over the noise level; mask fits: the
      edges' robust rms distance to the fitted silhouette, pixels.
    - `noise`: the depth noise level the misfit is in units of (metres; NaN for masks alone).
    - `noise_given`: whether `noise` is the caller's rather than the image's own estimate.
    - `wrong_pixels`: pixels where the fitted silhouette and the data disagree away from the
      edges.
    - `pixels`: valid depth pixels (fit_depth), mask pixels (fit_masks).
    - `height_bound`: for a disc seen alone, the tallest cone that hides its lateral surface
      (metres, inf where any height does); NaN otherwise.
    - `views`: the number of views (0 for fit_depth).
    - `apex_hidden`: every view's apex image lies inside its rim's (fit_masks).
    - `scale_free`: one mask alone leaves the scale along the camera ray free (fit_masks).
    - `dropped_pixels`: mask pixels outside each mask's largest region, ignored.
    """

    misfit: Float[Array, "*batch"]
    noise: Float[Array, "*batch"]
    noise_given: Bool[Array, "*batch"]
    wrong_pixels: Int[Array, "*batch"]
    pixels: Int[Array, "*batch"]
    height_bound: Float[Array, "*batch"]
    views: Int[Array, "*batch"]
    apex_hidden: Bool[Array, "*batch"]
    scale_free: Bool[Array, "*batch"]
    dropped_pixels: Int[Array, "*batch"]


def details(
    misfit=math.nan,
    noise=math.nan,
    noise_given=False,
    wrong_pixels=0,
    pixels=0,
    height_bound=math.nan,
    views=0,
    apex_hidden=False,
    scale_free=False,
    dropped_pixels=0,
) -> FitDetails:
    """A single fit's `FitDetails`, from Python numbers."""
    f = lambda x: np.asarray(x, np.float64)
    i = lambda x: np.asarray(x, np.int64)
    b = lambda x: np.asarray(x, bool)
    return FitDetails(
        f(misfit), f(noise), b(noise_given), i(wrong_pixels), i(pixels), f(height_bound),
        i(views), b(apex_hidden), b(scale_free), i(dropped_pixels),
    )  # fmt: skip


# Advice the messages give, by key: the library's words. The CLI passes its own words for the
# same keys (`FitResult.describe`), so that each reads as its user calls things.
ADVICE = {
    "init": "pass `init`",
    "try_init": "try an `init`",
    "robust": "try robust='huber'",
    "noise": "pass `noise`, the depth error to accept, in metres",
    "fix_height": "pass `init` with fixed=('height',) to fit the rest at a known height",
    "fix_scale": "fix 'height' or 'radius', or add a view",
    "init_fix_scale": "pass `init` with `fixed=('height',)` (or 'radius')",
}


class AdvisedError(ValueError):
    """A fitter's refusal of its inputs that ends in advice: `text` holds `{advice}` where
    `ADVICE[advice]` goes, and `describe` puts other words there (the CLI's options)."""

    def __init__(self, text: str, advice: str):
        self.text, self.advice = text, advice
        super().__init__(text.format(advice=ADVICE[advice]))

    def describe(self, advice: Mapping[str, str] | None = None) -> str:
        return self.text.format(advice=dict(ADVICE, **(advice or {}))[self.advice])

    def renamed(self, old: str, new: str) -> AdvisedError:
        """The same error naming the argument `new` where it named `old`."""
        return AdvisedError(self.text.replace(old, new, 1), self.advice)


class FitResult(eqx.Module):
    """The outcome of a fit (`fit_depth`, `fit_masks`), or of a batch of them
    (`fit_depth_batch`: every leaf has a leading batch axis; `results[k]` is image k's).

    **Fields:**

    - `cone`: the fitted `Cone` (world frame, metres; `axis` of unit length).
    - `std`: a Cone-shaped pytree of standard deviations of each field (metres; for `axis`,
      of each component of the unit axis), from the linearisation at the solution, 0 for
      fixed fields, `inf` for fields the data do not determine: the spread that the data's
      noise and the pixel grid's cut of the silhouette leave each field, over where the grid
      may lie (a sandwich covariance; `fit_depth`: the depth noise and the band's grid error,
      `fit_masks`: each edge's grid error and the edge residuals' excess over it).
    - `result`: a `RESULTS` item, how the fit ended.
    - `converged`: bool array; the solver met its tolerances and every free field is
      determined by the data. Never true for an answer the data do not support.
    - `steps`: int array, solver steps taken (all rounds and starts together).
    - `rms`: float array, root-mean-square residual at the solution: depth residual in
      metres (`fit_depth`), edge distance in pixels (`fit_masks`).
    - `unidentified`: bool array `(*batch, 4)`, one entry per field in `FIELDS` order (base,
      axis, height, radius): True where the data do not determine that field.
      `unidentified_names` gives their names.
    - `details`: the figures behind the message (`FitDetails`).

    `message` says why the fit stopped, in words.
    """

    cone: Cone
    std: Cone
    result: RESULTS
    converged: Bool[Array, "*batch"]
    steps: Int[Array, "*batch"]
    rms: Float[Array, "*batch"]
    unidentified: Bool[Array, "*batch 4"]
    details: FitDetails

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.converged))

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("a single fit's FitResult has no length")
        return self.batch_shape[0]

    def __getitem__(self, k) -> FitResult:
        """Image `k`'s FitResult of a batch (a slice gives a smaller batch)."""
        if not self.batch_shape:
            raise TypeError("a single fit's FitResult cannot be indexed")
        return jax.tree.map(lambda x: x[k], self)

    @property
    def unidentified_names(self) -> tuple[str, ...] | tuple[tuple[str, ...], ...]:
        """The names of the fields the data do not determine (a tuple of them per image for a
        batch)."""
        mask = np.asarray(self.unidentified)
        if mask.ndim > 1:
            return tuple(self[k].unidentified_names for k in range(len(self)))
        return tuple(f for f, u in zip(FIELDS, mask) if u)

    @property
    def message(self) -> str | tuple[str, ...]:
        """Why the fit stopped, in words (a tuple of them for a batch)."""
        return self.describe()

    def describe(self, advice: Mapping[str, str] | None = None) -> str | tuple[str, ...]:
        """`message`, with `advice` (keys as in `ADVICE`) in place of the library's words for
        what to try next."""
        words = dict(ADVICE, **(advice or {}))
        if self.batch_shape:
            return tuple(self[k].describe(advice) for k in range(len(self)))
        return _describe(self, words)


def fit_result(cone, std, result, steps, rms, unidentified, fit_details) -> FitResult:
    """A single fit's FitResult; `unidentified`: field names. Converged where `result` is.
    The outcome's figures stay numpy float64 (host values: no float32 rounding without x64)."""
    mask = np.array([f in unidentified for f in FIELDS])
    fields = (cone.base, cone.axis, cone.height, cone.radius)
    return FitResult(
        cone=make_cone(*(to_device(x) for x in fields)),
        std=std,
        result=result,
        converged=np.asarray(bool(result == RESULTS.converged)),
        steps=np.asarray(steps, np.int64),
        rms=np.asarray(rms, np.float64),
        unidentified=mask,
        details=fit_details,
    )


def stacked(results) -> FitResult:
    """One batch FitResult from single ones: every leaf stacked on a new leading axis (numpy
    leaves as numpy, JAX arrays as JAX arrays)."""
    stack = lambda *xs: np.stack(xs) if isinstance(xs[0], np.ndarray) else jnp.stack(xs)
    return jax.tree.map(stack, *results)


def inf_fields(std: Cone, names) -> Cone:
    """`std` with the fields `names` set to inf."""
    fields = {k: to_device(getattr(std, k)) for k in FIELDS}
    for k in names:
        fields[k] = to_device(np.full_like(np.asarray(fields[k]), np.inf))
    return make_cone(*(fields[k] for k in FIELDS))


def as_mm(metres) -> str:
    return f"{1e3 * metres:.3g} mm"


def _describe(fit: FitResult, words: Mapping[str, str]) -> str:
    d = jax.tree.map(lambda x: np.asarray(x).item(), fit.details)
    names = fit.unidentified_names
    item = fit.result
    what = "the views" if d.views else "the image"
    if item == RESULTS.converged:
        if d.dropped_pixels:
            return (
                f"converged ({d.dropped_pixels} mask pixels outside the largest region were "
                "ignored)"
            )
        return "converged"
    if item == RESULTS.unidentified:
        message = f"{what} do not determine " if d.views else f"{what} does not determine "
        message += ", ".join(names)
        if d.apex_hidden:
            message += (
                " (the apex's image lies inside the rim's in every view: the silhouettes are"
                " ellipses)"
            )
        if d.scale_free:
            message += (
                f" (one mask leaves the scale along the camera ray free: {words['fix_scale']})"
            )
        return message
    if item == RESULTS.plane:
        return (
            "the depth is a plane to within its noise (a disc seen alone): the image does not "
            "determine " + ", ".join(names)
        )
    if item == RESULTS.disc_seen_alone:
        return _disc_message(names, d.height_bound, words)
    if item == RESULTS.diverged:
        return f"the fit diverged to a degenerate cone; {words['try_init']}"
    if item == RESULTS.max_steps_reached:
        return "solver stopped: the maximum number of steps was reached"
    if item == RESULTS.solver_diverged:
        return "solver stopped: the iteration diverged"
    if item == RESULTS.solver_failed:
        return "solver stopped: non-finite values or a singular linear system"
    if item == RESULTS.misfit:
        return _misfit_message(d, words)
    if item == RESULTS.edges_misfit:
        return (
            f"the observed edges lie {d.misfit:.2f} px (robust rms) from the fitted silhouette: "
            "a wrong local minimum, or masks that are not of one cone"
        )
    if item == RESULTS.silhouette_disagrees:
        if d.views:
            return (
                "the fitted silhouette disagrees with the masks away from their edges: a wrong "
                "local minimum, or masks that are not of one cone"
            )
        return (
            f"the fitted cone's silhouette and the valid pixels disagree on {d.wrong_pixels} "
            "pixels more than 1.5 px from the image's edge of the object: a wrong local minimum "
            f"({words['try_init']}), or valid pixels that are not one whole cone"
        )
    if item == RESULTS.too_few_pixels:
        of = "given" if d.noise_given else "image's estimated"
        return (
            f"only {d.pixels} valid pixels, too few to tell a wrong local minimum from noise "
            f"(depth residuals {d.misfit:.2g}x the {of} noise level); {words['init']}"
        )
    raise AssertionError(f"no words for {item}")


def _misfit_message(d, words) -> str:
    # A range image (distance along unit rays) passed as z leaves 3.5-6x with 1 mm noise.
    causes = [
        "a wrong local minimum",
        f"outliers ({words['robust']})",
        "pixels that are not on the cone",
        "depth that is not camera-frame z (a distance along each ray)",
    ]
    if d.noise_given:
        level_is = f"the given noise level ({as_mm(d.noise)})"
    else:
        # The estimate sees only what changes from pixel to pixel: a triangle mesh's flat
        # facets or smoothed depth leave residuals far above it at the right cone.
        level_is = "the image's own noise level"
        if math.isfinite(d.noise):
            level_is += f" ({as_mm(d.noise)}, estimated from the image)"
        causes.append(
            "depth errors that this estimate does not see (a triangle mesh's flat facets, "
            f"smoothed depth: {words['noise']})"
        )
    return (
        f"the depth residuals are {d.misfit:.1f}x {level_is}: "
        + ", ".join(causes[:-1])
        + ", or "
        + causes[-1]
    )


def _disc_message(unidentified, bound, words) -> str:
    limit = "any height" if not math.isfinite(bound) else f"any height below {bound:.4g} m"
    others = [f for f in unidentified if f != "height"]
    also = f"; nor does it determine {', '.join(others)}" if others else ""
    return (
        "the depth is a plane to within its noise: the camera sees the base disc alone, which "
        "fixes the base, the axis (pointing away from the camera) and the radius; it does not "
        f"determine the height ({limit} hides the lateral surface behind the disc; a cone "
        f"pointing at the camera would have to be flat to within the noise){also}; "
        f"{words['fix_height']}"
    )
