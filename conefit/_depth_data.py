"""A depth image made into a least-squares problem: `DepthProblem`, and the padded residual
data (`DepthData`) for its pixels."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from . import _jit_cache
from ._camera import Camera
from ._depth_residuals import DepthData
from ._model import Model
from ._observation import Observation, ideal_px, observe_depth
from ._options import FitOptions
from ._programs import tangent_basis_at


def count_real_host(data) -> int:
    """`count_real` from the host, in numpy: eager jnp operations compile a kernel each on first
    use."""
    return int(np.sum(np.asarray(data.depth_w) > 0) + np.sum(np.asarray(data.band_w) > 0))


def bucket(n: int) -> int:
    """Round up to a size from a sparse ladder (powers of 2 and 1.5 times them), so that
    images of different sizes share compilations."""
    size = 256
    while size < n:
        size = int(size * 1.5) if (size & (size - 1)) == 0 else size * 4 // 3
    return size


def pad_rows(a, n, value=0):
    """`a` padded with `value` along its first axis to `n` rows."""
    a = np.asarray(a)
    out = np.full((n,) + a.shape[1:], value, dtype=a.dtype)
    out[: len(a)] = a
    return out


def band_pixels(obs):
    """(rows, cols) of the silhouette band's pixels, in the order of `DepthData`'s band
    residuals (before a coarse stage's stride)."""
    return obs.band_rc


def make_depth_data(
    obs, camera, dtype, weights, capped, silhouette_weight, sigma, stride=1, random_band=False
) -> DepthData:
    """Residual inputs for every valid pixel and band pixel, or a uniform subsample of one in
    `stride` of them (the same least-squares problem): every `stride`-th valid pixel, and
    every `stride`-th band pixel (the coarse stage) or, `random_band`, as many drawn at random
    (`fit_depth`'s `max_pixels`). `weights`: None, or robust weights of the pixels taken, in
    order."""
    vi, ui = obs.valid_rc
    vi, ui = vi[::stride], ui[::stride]
    w = np.ones(len(vi)) if weights is None else weights
    w = w * ~obs.occluding[vi, ui]  # see `occluding_pixels` (none where capped)
    n = bucket(len(vi))
    bi, bu = band_pixels(obs)
    if random_band and stride > 1:
        # Every k-th band pixel in the image's order is a lattice that aliases with the edge:
        # on bench_fit's scene (k = 11) it pulled the fitted silhouette outward by 0.2 px, at
        # 2 std and the same in every noise draw. Drawn at random, the subsample's error is
        # the pixel grid's, which the covariance's grid term counts
        # (tests/test_max_pixels.py::test_max_pixels_error_bars_cover_the_error). Seeded by the
        # band's size: a fit is the same every time it runs.
        rng = np.random.default_rng(len(bi))
        pick = np.sort(rng.choice(len(bi), -(-len(bi) // stride), replace=False))
        bi, bu = bi[pick], bu[pick]
    else:
        bi, bu = bi[::stride], bu[::stride]
    nb = bucket(len(bi))
    px, py = ideal_px(camera, obs.ray_x, obs.ray_y, bi, bu).T
    # Cast by numpy (the same rounding), then handed over in one `jax.device_put` of the whole
    # tree (`to_device`: `jnp.asarray` would run a program, compiled on first use, for each
    # shape and dtype; one transfer of every field costs about what one such call does each).
    np_dtype = np.dtype(dtype)
    arr = lambda a: np.asarray(a, np_dtype)
    data = DepthData(
        camera=jax.tree.map(arr, camera),
        depth_x=arr(pad_rows(obs.ray_x[vi, ui], n)),
        depth_y=arr(pad_rows(obs.ray_y[vi, ui], n)),
        depth_obs=arr(pad_rows(obs.depth[vi, ui], n)),
        depth_w=arr(pad_rows(w, n)),
        band_px=arr(pad_rows(px, nb)),
        band_py=arr(pad_rows(py, nb)),
        band_obs=arr(pad_rows(obs.valid[bi, bu].astype(np.float64), nb)),
        band_w=arr(pad_rows(np.ones(len(bi)), nb)),
        silhouette_weight=arr(silhouette_weight),
        sigma=arr(sigma),
        hull_n=arr(obs.hull_n),
        hull_d=arr(obs.hull_d),
        z_floor=arr(obs.z_floor),
        touches=arr(float(obs.touches)),
        capped=capped,
    )
    return jax.device_put(data)


# The coarse round and the start ranking run on about this many pixels, a uniform subsample.
COARSE_PIXELS = 2000
# Fewer valid pixels than this and a fit is refused.
MIN_PIXELS = 20


def check_max_pixels(max_pixels) -> int | None:
    """`fit_depth`'s `max_pixels`: None, or an integer of at least COARSE_PIXELS. The fit reads
    no fewer pixels than its coarse stage: below it a fit costs what its starts cost, and its
    error bars stop covering the error (at 500 of bench_coverage's scenes' pixels 91.5% of the
    components within 2 std and a largest |z| of 8.1, against 97.8% and 3.2 at 2000:
    benchmarks/RESULTS.md)."""
    if max_pixels is None:
        return None
    if (
        isinstance(max_pixels, (bool, np.bool_))
        or not isinstance(max_pixels, (int, np.integer))
        or max_pixels < COARSE_PIXELS
    ):
        raise ValueError(
            f"`max_pixels` must be None or an integer of at least {COARSE_PIXELS} (the coarse "
            f"stage's pixels; fewer buy no speed), got {max_pixels!r}."
        )
    return int(max_pixels)


def strides(n_valid: int, max_pixels: int | None) -> tuple[int, int]:
    """(the coarse stage's stride, the fit's): the fit reads one in k of the `n_valid` pixels,
    k the least that leaves at most `max_pixels` (1 for None); the coarse stage one in
    n_valid // COARSE_PIXELS, and no fewer than the fit (the same data, and no coarse round,
    where the fit's subsample is no larger than the coarse one: `max_pixels` close to
    COARSE_PIXELS)."""
    fit = 1 if max_pixels is None else max(1, -(-n_valid // max_pixels))
    return max(fit, n_valid // COARSE_PIXELS), fit


# The depth noise level up to which `silhouette_weight` is used as given (`band_weight`): twice
# the 1 mm its default is set for, so that images of about that noise, whose estimated noise
# scatters by several percent about it, are fitted with the weight as given.
BAND_WEIGHT_NOISE = 2e-3


def band_weight(silhouette_weight: float, noise: float, robust: str | None = None) -> float:
    """The silhouette band's weight (metres of depth a fully wrong pixel counts as) for depth
    of noise level `noise`: `silhouette_weight` up to BAND_WEIGHT_NOISE, in proportion to the
    noise above it, so that the band's pull against the depth residuals' stays what it is
    there. The band is the only information along the slide of the base along the infinite
    cone. Against depth noise of a centimetre, a band weighted for a millimetre is outweighed
    by the depth residuals' own bias at the grazing limb, and the fitted silhouette of a
    small far cone slides outward by half a pixel
    (tests/test_calibration.py::test_regression_silhouette_holds_against_centimetre_depth_noise).

    A robust fit (`robust` not None) keeps the weight as given: its depth residuals are those
    of the inliers, whose noise the image's estimate, over every pixel, outliers included, does
    not measure (30% of the pixels replaced by depths across 1.5 m read as 0.15 m of noise;
    tests/test_adversarial.py::test_thirty_percent_outliers)."""
    if robust is not None:
        return silhouette_weight
    return silhouette_weight * max(1.0, noise / BAND_WEIGHT_NOISE)


@dataclasses.dataclass(frozen=True)
class DepthProblem:
    """One depth image, observed and made into residual data: what every stage of `fit_depth`
    reads. `coarse` holds one in `stride` of the pixels, `data` one in `fit_stride` (all of
    them unless `fit_depth`'s `max_pixels` asks for fewer; `coarse` is `data` where the two
    strides are equal)."""

    options: FitOptions
    camera: Camera
    obs: Observation
    sigma: float
    silhouette_weight: float
    robust: str | None
    n_valid: int
    stride: int
    coarse: DepthData
    data: DepthData
    coarse_real: int
    n_real: int
    fit_stride: int

    @classmethod
    def build(
        cls, depth, camera, options, *, sigma, silhouette_weight, robust, noise, max_pixels=None
    ):
        """Observe `depth` (`observe_depth`) and make its coarse and fit residual data (every
        pixel, or at most `max_pixels` of them: `strides`); a `ValueError` under MIN_PIXELS
        valid pixels."""
        obs = observe_depth(depth, camera, sigma, options.capped, noise)
        n_valid = int(obs.valid.sum())
        if n_valid < MIN_PIXELS:
            raise ValueError(
                f"`depth` has {n_valid} valid pixels; a cone fit needs at least {MIN_PIXELS}."
            )
        stride, fit_stride = strides(n_valid, max_pixels)
        silhouette_weight = band_weight(silhouette_weight, obs.noise, robust)
        make = lambda k, random_band=False: make_depth_data(
            obs, camera, options.dtype, None, options.capped, silhouette_weight, sigma, k,
            random_band,
        )  # fmt: skip
        data = make(fit_stride, True)
        coarse = data if stride == fit_stride else make(stride)
        _jit_cache.before_compiling(coarse, data)
        return cls(
            options, camera, obs, sigma, silhouette_weight, robust, n_valid, stride, coarse,
            data, count_real_host(coarse), count_real_host(data), fit_stride,
        )  # fmt: skip

    @property
    def n_fit(self) -> int:
        """The pixels `data` holds, one in `fit_stride` of the valid ones (its real depth rows,
        first in its layout)."""
        return -(-self.n_valid // self.fit_stride)

    @property
    def has_coarse_stage(self) -> bool:
        """Whether `coarse` is a smaller subsample than `data` (a coarse round runs first)."""
        return self.stride > self.fit_stride

    def weighted(self, weights) -> DepthData:
        """`data` with the depth residuals weighted by `weights` (robust fits; one weight per
        pixel of `data`)."""
        o = self.options
        return make_depth_data(
            self.obs, self.camera, o.dtype, weights, o.capped, self.silhouette_weight, self.sigma,
            self.fit_stride, True,
        )  # fmt: skip

    def real_count(self, data: DepthData) -> int:
        """The non-padding residuals of `data` (counted once for `coarse` and `data`)."""
        if data is self.coarse:
            return self.coarse_real
        return self.n_real if data is self.data else count_real_host(data)

    def model(self, cone, free) -> Model:
        """The parameterisation about `cone`, its axis's tangent plane as the axis's basis."""
        return Model(cone, tangent_basis_at(cone.direction), free)
