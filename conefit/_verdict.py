"""The verdict on a fit: its checks in order of precedence (`verdict`), with one `Thresholds`
record per kind of data, and the check that the fitted silhouette covers what the data do
(`silhouette_disagreement`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import optimistix as optx

from ._noise import MIN_CONVERGED_PIXELS
from ._observation import silhouette_distances, valid_box
from ._programs import render_mask_at
from ._result import RESULTS


@dataclasses.dataclass(frozen=True)
class Thresholds:
    """Where a fit's checks draw the line.

    - `misfit`: the residuals' misfit (depth: rms over the noise level; masks: robust rms
      distance of the edges, pixels) above which the fit does not explain the data.
    - `wrong_pixels`, `wrong_fraction`: pixels (or a fraction of the object's) where the
      fitted silhouette and the data may disagree more than 1.5 px from the observed edge
      (the pixel grid's and a sensor's own edge uncertainty); more is a wrong minimum.
    - `misfit_result`: the RESULTS item of a misfit.
    - `silhouette_first`: whether the silhouette check takes precedence over the misfit.
    - `few_pixels`, `small_misfit`: below `few_pixels` pixels the noise level the misfit is
      read against is not trusted, and only a misfit under `small_misfit` passes (depth).
    """

    misfit: float
    wrong_pixels: int
    wrong_fraction: float
    misfit_result: RESULTS
    silhouette_first: bool = False
    few_pixels: int = 0
    small_misfit: float = np.inf

    def wrong_limit(self, pixels) -> float:
        return max(self.wrong_pixels, self.wrong_fraction * pixels)


# Depth: residuals 3x the image's noise level do not explain it (1 for a right fit to Gaussian
# noise, well below 1 for noise-free images). Under MIN_CONVERGED_PIXELS the noise estimate is
# dominated by the surface's own curvature at the pixel scale, so a wrong minimum passes it
# (tests/test_fit.py): only a fit that explains the depth to a thousandth of it is trusted.
DEPTH = Thresholds(
    misfit=3.0,
    wrong_pixels=10,
    wrong_fraction=0.01,
    misfit_result=RESULTS.misfit,
    few_pixels=MIN_CONVERGED_PIXELS,
    small_misfit=1e-3,
)
# Masks: the edges within a pixel (robust rms) of the fitted silhouette; the quantisation
# alone leaves 0.29 px.
MASKS = Thresholds(
    misfit=1.0,
    wrong_pixels=10,
    wrong_fraction=0.002,
    misfit_result=RESULTS.edges_misfit,
    silhouette_first=True,
)


def is_bad(thresholds: Thresholds, misfit, wrong, pixels) -> bool:
    """Whether the checks say a wrong minimum: the next start gets its chance."""
    return misfit > thresholds.misfit or wrong > thresholds.wrong_limit(pixels)


def verdict(
    thresholds: Thresholds, *, finite, solver_result, misfit, wrong, pixels, unidentified
) -> RESULTS:
    """How a fit ended, from its checks in order of precedence: a degenerate cone, the solver's
    own failure, a misfit or a silhouette unlike the data (whichever `thresholds` puts first),
    too few pixels to trust the misfit, fields the data do not determine."""
    if not finite:
        return RESULTS.diverged
    if solver_result != optx.RESULTS.successful:
        return solver_outcome(solver_result)
    checks = [
        (misfit > thresholds.misfit, thresholds.misfit_result),
        (wrong > thresholds.wrong_limit(pixels), RESULTS.silhouette_disagrees),
    ]
    for failed, item in checks[::-1] if thresholds.silhouette_first else checks:
        if failed:
            return item
    if pixels < thresholds.few_pixels and misfit > thresholds.small_misfit:
        return RESULTS.too_few_pixels
    return RESULTS.unidentified if unidentified else RESULTS.converged


def solver_outcome(result) -> RESULTS:
    """The RESULTS item of an unsuccessful optimistix result."""
    if result in (optx.RESULTS.max_steps_reached, optx.RESULTS.nonlinear_max_steps_reached):
        return RESULTS.max_steps_reached
    if result == optx.RESULTS.nonlinear_divergence:
        return RESULTS.solver_diverged
    return RESULTS.solver_failed


def silhouette_disagreement(cone, camera, mask, capped, distances=None) -> int:
    """Pixels where the cone's rendered mask and the observed `mask` disagree more than 1.5 px
    from the observed edge. The misfit test sees only the observed pixels and the band only
    pixels near the observed edge: a needle fitted with its axis flipped (apex where the base
    is) explains both while its rendered silhouette covers other pixels
    (tests/test_adversarial.py). `distances`: the silhouette's `Distances`, where the caller
    has them (`observe_depth` leaves out of both the invalid pixels that the valid ones
    enclose, which count neither way); they hold every pixel of `mask`."""
    fit = np.asarray(render_mask_at[capped](cone, camera))
    if distances is None:
        box = valid_box(mask, 2)
        distances = silhouette_distances(mask[box], box)
    box = distances.box
    inside = fit[box]
    # Outside the box every pixel lies more than 1.5 px from the silhouette.
    outside = int(np.sum(fit)) - int(np.sum(inside))
    return outside + int(
        np.sum(inside & (distances.out > 1.5))
        + np.sum(~inside & mask[box] & (distances.inside > 1.5))
    )
