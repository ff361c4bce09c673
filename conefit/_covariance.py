"""Error bars and what the data determine: the fields' covariance from a fit's linearisation
(`field_covariance`), the depth fit's sandwich covariance (`depth_covariance`) and the mask
fit's block-scaled one (`block_covariance`)."""

from __future__ import annotations

import math

import jax
import numpy as np

from ._cone import to_device
from ._mask_observation import EDGE_SIGMA
from ._model import Free, flat_fields, make_cone
from ._noise import MIN_CONVERGED_PIXELS
from ._result import FIELDS, inf_fields
from ._robust import TUKEY_EFFICIENT, tukey, tukey_curvature

# A band pixel "sees the rim" when its soft mask changes by more than this per unit of
# log(height) (the rim then moves by a pixel or more per few percent of height); fewer than
# _MIN_RIM_PIXELS such pixels and the height is not taken as determined.
_RIM_SENSITIVITY = 1.0
_MIN_RIM_PIXELS = 20


def capped_hidden_slide(J, nd, silhouette_weight, G_depth, band_stride=1) -> bool:
    """Whether the depth residuals leave log h (the last parameter) to the silhouette and
    fewer than _MIN_RIM_PIXELS of the image's band pixels respond to it (J's band rows, every
    `band_stride`-th of them, each counted for `band_stride`). `G_depth`: J^T J of the depth
    and gap rows (J[:2 nd]), whose diagonal holds their columns' squared norms."""
    diag = np.maximum(np.diag(G_depth), 0)
    depth_info = math.sqrt(diag[-1]) / max(math.sqrt(float(np.sum(diag[:-1]))), 1e-300)
    sees_rim = np.abs(J[2 * nd :, -1]) / silhouette_weight > _RIM_SENSITIVITY
    return depth_info < 1e-6 and int(sees_rim.sum()) * band_stride < _MIN_RIM_PIXELS


def _unit_diagonal_scale(M) -> np.ndarray:
    """1 / sqrt(diag(M)), 0 where the diagonal is not positive: M * d[:, None] * d[None, :] has a
    unit diagonal (where it carries anything)."""
    a = np.diag(M)
    return np.where(a > 0, 1 / np.sqrt(np.where(a > 0, a, 1)), 0.0)


def _determined(fisher):
    """The Fisher matrix's correlation eigenbasis: (d, evals, evecs, null), d its unit-diagonal
    scale, `null` the eigenvalues below eps^0.75 of the largest (`field_covariance`)."""
    d = _unit_diagonal_scale(fisher)
    evals, evecs = np.linalg.eigh(fisher * d[:, None] * d[None, :])
    null = evals <= max(evals[-1], 1.0) * np.finfo(np.float64).eps ** 0.75
    return d, evals, evecs, null


def field_covariance(fisher, Jc, cone, sandwich=None):
    """Covariance of the Cone's fields from the parameters' Fisher information, and the
    fields the data do not determine. `sandwich`: None, or (A, B) for the covariance
    A^-1 B A^-1 on the determined subspace (see `depth_covariance`); `fisher` then decides
    only which directions are determined.

    A parameter direction is undetermined when it carries no information (a zero diagonal
    entry) or is a linear combination of others (an eigenvalue of the correlation matrix,
    the Fisher matrix scaled to unit diagonal, below eps^0.75), or when the standard
    deviation it leaves a field exceeds a quarter of the cone's size (a quarter radian for
    the axis). The correlation scaling matters: depth and silhouette carry information on
    scales many orders apart, which is no sign of an undetermined direction.
    """
    size = float(cone.height) + float(cone.radius)
    diag = np.diag(fisher)
    info = diag > 0
    d, evals, evecs, null = _determined(fisher)
    if sandwich is None:
        inv = np.where(null, 0.0, 1 / np.where(null, 1, evals))
        cov = (evecs * inv) @ evecs.T * d[:, None] * d[None, :]
    else:
        A, B = sandwich
        if not null.any():
            # Every direction determined: A^-1 B A^-1 outright, A inverted at unit diagonal
            # (exact algebra). Through the Fisher-scaled basis below it is the same in exact
            # arithmetic, but that basis weighs the depth rows by 1 / var_d and the band's by
            # 1 / var_s where A weighs both by 1: on noise-free depth (var_d floored at 1e-30,
            # var_s ~1e-10) Q^T A Q spans 20 orders of magnitude, is singular to rounding, and
            # the std of an exact fit would be NaN (tests/test_fit.py::
            # test_regression_sandwich_covariance_of_a_noise_free_fit_is_finite).
            j = _unit_diagonal_scale(A)
            try:
                inv_A = j[:, None] * np.linalg.inv(A * j[:, None] * j[None, :]) * j[None, :]
            except np.linalg.LinAlgError:
                inv_A = np.full_like(A, np.inf)
            cov = inv_A @ B @ inv_A
        else:
            # theta = Q t over the determined directions (columns scaled to unit information).
            Q = evecs[:, ~null] * d[:, None]
            At = Q.T @ A @ Q
            try:
                inv_At = np.linalg.inv(At)
            except np.linalg.LinAlgError:
                inv_At = np.full_like(At, np.inf)
            cov = Q @ (inv_At @ (Q.T @ B @ Q) @ inv_At) @ Q.T
    null_dirs = [evecs[:, null] * d[:, None]] + [np.eye(len(diag))[:, ~info]]
    null_dirs = np.concatenate(null_dirs, axis=1)
    # Param -> field Jacobians (fields flattened: base 3, axis 3, height 1, radius 1).
    G = flat_fields(Jc)
    cov_f = G @ cov @ G.T
    std = np.sqrt(np.maximum(np.diag(cov_f), 0))
    # Null directions, mapped to the fields they move.
    null_move = np.abs(G @ null_dirs)
    slices = {
        "base": slice(0, 3),
        "axis": slice(3, 6),
        "height": slice(6, 7),
        "radius": slice(7, 8),
    }
    limits = {"base": 0.25 * size, "axis": 0.25, "height": 0.25 * size, "radius": 0.25 * size}
    unidentified = []
    for name, sl in slices.items():
        moved = null_move.shape[1] > 0 and np.max(null_move[sl]) > 1e-6 * np.max(null_move)
        if moved or np.max(std[sl]) > limits[name] or not np.all(np.isfinite(std[sl])):
            unidentified.append(name)
    std_fields = {name: std[sl] for name, sl in slices.items()}
    for name in unidentified:
        std_fields[name] = np.full_like(std_fields[name], np.inf)
    std_cone = make_cone(
        to_device(std_fields["base"]),
        to_device(std_fields["axis"]),
        to_device(std_fields["height"][0]),
        to_device(std_fields["radius"][0]),
    )
    return std_cone, tuple(unidentified)


# `without_lone_pixels`: a depth pixel whose leverage (its share of the information along some
# direction, J_i (J^T J)^-1 J_i^T) exceeds this is left out of the covariance.
_MAX_LEVERAGE = 0.5


def row_grams(J, nd):
    """J^T J of the depth rows, of the gap rows and of the rest (band, hinges): the products
    the covariance combines (`depth_covariance`), one pass over J instead of four (the whole
    Gram, the row-scaled copy and its Gram, the depth rows' Gram)."""
    return tuple(
        J[rows].T @ J[rows] for rows in (slice(0, nd), slice(nd, 2 * nd), slice(2 * nd, None))
    )


def without_lone_pixels(J, grams, nd, real_d):
    """(J, `row_grams(J, nd)`) with the depth and gap rows of lone pixels zeroed in J (and
    their grams formed again from it; as given where there are none): pixels that alone carry
    more than _MAX_LEVERAGE of the information along some direction. Not below
    MIN_CONVERGED_PIXELS pixels, where every pixel's share is large
    (tests/test_fit.py::test_lone_pixel_left_out_of_the_covariance).

    Such a pixel is one whose ray grazes the model at the solution, or meets the rim: its
    depth changes as fast as the inverse square root of its distance from tangency, so its
    linearisation holds over a move far smaller than the fit's own uncertainty, and the pixel
    changes surface part as soon as the model moves. Counted, it "measures" what the fit does
    not: with the cap hidden, one rim pixel can dominate the information on log h, and the
    reported std of height, radius and base z come out many times too large while the fitted
    cone is as close as ever (tests/test_fit_noise.py::
    test_regression_no_draw_reports_an_outlier_std). The tests' Cramer-Rao bound leaves such
    pixels out the same way (those that change surface part under a small perturbation)."""
    if int(real_d.sum()) < MIN_CONVERGED_PIXELS:
        return J, grams
    A = sum(grams)
    j = _unit_diagonal_scale(A)
    inv = j[:, None] * np.linalg.pinv(A * j[:, None] * j[None, :], hermitian=True) * j[None, :]
    Jd = J[:nd]
    leverage = np.sum((Jd @ inv) * Jd, axis=1)
    lone = real_d & (leverage > _MAX_LEVERAGE)
    if not lone.any():
        return J, grams
    J = J.copy()
    J[:nd][lone] = 0
    J[nd : 2 * nd][lone] = 0
    # Formed again, not less the lone rows: they dominated them.
    return J, row_grams(J[: 2 * nd], nd)[:2] + grams[2:]


def _is_finite(*trees) -> bool:
    """Whether every leaf of `trees` is finite."""
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(trees))


def _all_unknown(free: Free, cone):
    """Every free field unidentified, every std inf: a linearisation that is not finite."""
    unidentified = tuple(f for f, is_free in zip(FIELDS, free) if is_free)
    return inf_fields(cone, FIELDS), unidentified


def _fibonacci_lattice(n: int, m: int) -> np.ndarray:
    """The rank-1 lattice of `n` points (k / n, frac(k m / n)) over the unit square, centred
    on the origin: for consecutive Fibonacci numbers m < n the most even cover of the square
    by n points, so that a mean over it is close to the mean over the square."""
    k = np.arange(n)
    return np.stack([(k + 0.5) / n, ((k * m) % n + 0.5) / n], axis=1) - 0.5


# The pixel grid's placements the grid terms average over (`depth_grid_forces`,
# `mask_grid_forces`).
GRID_SHIFTS = _fibonacci_lattice(34, 21)


def _sigmoid(x):
    return 0.5 * (1 + np.tanh(0.5 * x))


def band_distances(res_band, observed, rows, cols, shape, sigma, silhouette_weight):
    """The band pixels' signed distances (pixels) to the fitted silhouette, read back from
    their residuals (res = (sigmoid(-d / sigma) - observed) * silhouette_weight), and the
    unit normals of the edge (the distances' gradient), by central differences between
    neighbouring band pixels (one-sided at the band's border): (d, nx, ny). `rows`, `cols`:
    the band pixels' places in the image, in the residuals' order."""
    n = len(rows)
    soft = np.clip(res_band[:n] / silhouette_weight + observed[:n], 1e-12, 1 - 1e-12)
    d = -sigma * np.log(soft / (1 - soft))
    field = np.full((shape[0] + 2, shape[1] + 2), np.nan)
    field[rows + 1, cols + 1] = d
    normal = []
    for dv, du in ((0, 1), (1, 0)):
        ahead = field[rows + 1 + dv, cols + 1 + du]
        behind = field[rows + 1 - dv, cols + 1 - du]
        both = np.isfinite(ahead) & np.isfinite(behind)
        g = np.where(both, (ahead - behind) / 2, np.nan)
        g = np.where(np.isfinite(g), g, np.where(np.isfinite(ahead), ahead - d, behind))
        g = np.where(np.isfinite(g), g, d - behind)
        normal.append(np.where(np.isfinite(g), g, 0.0))
    nx, ny = normal
    length = np.hypot(nx, ny)
    unit = length > 0
    pad = lambda a: np.concatenate([a, np.zeros(len(res_band) - n)])
    return (
        pad(d),
        pad(np.where(unit, nx / np.where(unit, length, 1), 0)),
        pad(np.where(unit, ny / np.where(unit, length, 1), 0)),
    )


def depth_grid_forces(J_band, sd, nx, ny, sigma, band_w, silhouette_weight, shifts=GRID_SHIFTS):
    """The band's pull J_s^T r_s on the parameters with the pixel grid moved by each of
    `shifts` (K, 2), the fitted cone taken as the truth: (K, p).

    The valid mask samples the silhouette at pixel centres. Under the right cone a band pixel
    at signed distance d from its edge has the residual soft(d) - [d < 0] (soft: the model's
    sigmoid of width `sigma`), a fixed function of where the grid cuts the edge; moving the
    grid by s moves d to d + n.s (n = (nx, ny) the distance's gradient, exact for a straight
    edge and to s^2 / (2 R) for one of curvature radius R), and scales the pixel's row of the
    Jacobian by the sigmoid's slope at d + n.s over its slope at d (the rest of the row, the
    distance's derivative in the parameters, changes with the nearest edge point, not with a
    sub-pixel move). `J_band`, `sd`, ...: the band rows of J (in the solver's weights) and
    `band_distances` at the solution."""
    # On the live rows only (padding and rows behind the camera pull with weight 0).
    band_w = np.asarray(band_w, np.float64)
    rows = np.flatnonzero(band_w > 0)
    sd, nx, ny = (np.asarray(a, np.float64)[rows] for a in (sd, nx, ny))
    moved = sd[None] + shifts[:, :1] * nx[None] + shifts[:, 1:] * ny[None]
    soft, soft0 = _sigmoid(-moved / sigma), _sigmoid(-sd / sigma)
    slope, slope0 = soft * (1 - soft), soft0 * (1 - soft0)
    ratio = slope / np.where(slope0 > 0, slope0, 1)
    miss = soft - (moved < 0)
    r = miss * (band_w[rows] * silhouette_weight)[None]
    # The band cost's curvature along each row over J_i J_i^T: 1 + (soft - observed) soft'' /
    # soft'^2 (soft'' / soft'^2 = (1 - 2 soft) / (soft (1 - soft)) for the sigmoid), the
    # Gauss-Newton term's share of the Hessian and the residual's own curvature; at
    # residuals of order 0.5, as a binary mask's are, the latter is not small.
    curvature = (1 + miss * (1 - 2 * soft) / np.maximum(slope, 1e-300)) * ratio**2
    # Averaged over the placements: the expected cost's curvature, not negative where it is
    # minimised (a guard: single placements can leave a misclassified pixel's term below 0).
    row_curvature = np.zeros(len(band_w))
    row_curvature[rows] = np.maximum(np.mean(curvature, axis=0), 0)
    return (r * ratio) @ np.asarray(J_band)[rows], row_curvature


def mask_grid_forces(J_edge, robust, sd, nx, ny, horizontal, scale, shifts=GRID_SHIFTS):
    """One view's edge points' pull on the parameters with the pixel grid moved by each of
    `shifts` (K, 2), the fitted cone taken as the truth: (forces (K, p), var_grid, curvature).

    An edge point is the midpoint of a pixel pair (horizontal or vertical) that the edge
    crosses; its residual is its signed distance to the edge. Moving the grid by s moves the
    crossing along the pair's axis a by (d + n.s) / n_a pixels (d the point's distance at the
    solution, n its edge normal), and the point steps by whole pixels with it, so the
    residual becomes r_s = n_a wrap((d + n.s) / n_a), wrap(x) = x - round(x): the sawtooth
    that one placement of the grid cuts along a whole edge, the same for every point of a
    straight one. The Jacobian rows stay those of the points (the distance's derivative in the
    parameters depends on the point through its edge normal only).

    The fit re-weights its points (Tukey's biweight at `scale`) until the weights settle, so
    at each placement a point pulls with psi(r_s) = w(r_s)^2 r_s, its weight that of its own
    residual there, and the fit's curvature along its row is psi'(r_s) averaged over the
    placements (`_robust.tukey_curvature`). That holds for the points the sawtooth can explain,
    |d| <= |n_a| / 2. A point past the sawtooth's reach (a flipped pixel's, segmentation
    noise's) is not the grid's: it adds no pull here, and its curvature is psi' at its own
    residual; `block_covariance` counts its error as independent noise.

    `J_edge`: the view's rows of J (in the solver's weights: the robust weight over
    EDGE_SIGMA); `robust`: the points' robust weights (0 on padding); `sd`, `nx`, `ny`:
    `_programs.edge_normals` at the solution; `horizontal`: the pairs' axes. Returns the pulls
    at each placement, the mean square of the residuals they stand for over the view's live
    points (in the solver's units, `block_covariance`'s var_grid), and each row's factor in
    the curvature A = J^T diag(curvature) J (0 on padding)."""
    sd, nx, ny, robust = (np.asarray(a, np.float64) for a in (sd, nx, ny, robust))
    n_a = np.where(horizontal, nx, ny)
    n_a = np.where(np.abs(n_a) > 1e-9, n_a, 1e-9)
    live = robust > 0
    saw = live & (np.abs(sd) <= np.abs(n_a) / 2)
    t = (sd[None] + shifts[:, :1] * nx[None] + shifts[:, 1:] * ny[None]) / n_a[None]
    r = n_a[None] * (t - np.round(t))
    w2 = tukey(r, scale, TUKEY_EFFICIENT) ** 2
    # psi(r_s) over the row's own weight: J_i = robust_i j_i / EDGE_SIGMA, so psi(r_s) j_i /
    # EDGE_SIGMA^2 = res_s J_i with res_s as below, the residual the pull stands for.
    own = np.where(live, robust, 1)
    res = np.where(saw[None], w2 * r / (EDGE_SIGMA * own[None]), 0.0)
    var_grid = float(np.sum(res**2)) / len(shifts) / max(int(live.sum()), 1)
    at_own = tukey_curvature(sd, scale, TUKEY_EFFICIENT)
    over_grid = np.mean(w2 * tukey_curvature(r, scale, TUKEY_EFFICIENT), axis=0) / own**2
    curvature = np.where(saw, over_grid, at_own) * live
    return res @ J_edge, var_grid, curvature


def grid_term(forces) -> np.ndarray:
    """B's share from the pixel grid: the mean of g g^T over the grid's placements, g the
    silhouette residuals' pull J_s^T r_s at each (`depth_grid_forces`, `mask_grid_forces`).
    A mask samples the silhouette at pixel centres, so even the right cone's silhouette
    residuals are not zero but a fixed function of where the grid cuts its edge; over the
    placements a scene can have (uniform within a pixel) they are the error the fit inherits,
    in the same units as var_d J_d^T J_d. The mean square, not the variance: a pull that the
    placements share is a bias, an error like the rest."""
    forces = np.asarray(forces, np.float64)
    return forces.T @ forces / max(len(forces), 1)


def depth_covariance(
    J, res, Jc, cone, depth_w, band_w, nd, free: Free, silhouette_weight, grid=None, band_stride=1
):
    """(std, unidentified, finite, rms) of a depth fit from its linearisation at the solution
    (J, res in the layout of `depth_residuals`; Jc, cone: `cone_jacobian` there).

    The covariance is the sandwich A^-1 B A^-1, A = J^T J in the weights the solver minimised,
    B = var_d J_d^T J_d with J_d the depth rows: noise enters through the observed depths
    only. The band residuals are the pixel grid's deterministic cut of the rim (the mask of
    valid pixels is exact), not noise: scaled by their own variance, as a plain Gauss-Newton
    covariance would, they overstate the std of height, radius and base z several times
    (tests/test_fit_noise.py). Which directions are determined is read from the Gauss-Newton
    Fisher matrix with the band scaled to unit variance (`field_covariance`). `band_stride`:
    J holds every `band_stride`-th band pixel (`capped_hidden_slide`)."""
    real_d = depth_w > 0
    r_depth = res[:nd][real_d] / depth_w[real_d]
    rms = float(np.sqrt(np.mean(r_depth**2)))
    var_d = max(float(np.sum(res[: 2 * nd] ** 2)) / max(real_d.sum() - free.size, 1), 1e-30)
    band = res[2 * nd : 2 * nd + len(band_w)][band_w]
    var_s = max(float(np.mean(band**2)) if band_w.any() else 1.0, 1e-30)
    J, (G_d, G_g, G_s) = without_lone_pixels(J, row_grams(J, nd), nd, real_d)
    # J^T J with the depth and gap rows in units of var_d, the rest in units of var_s.
    fisher = (G_d + G_g) / var_d + G_s / var_s
    finite = _is_finite(fisher, Jc, cone) and math.isfinite(rms)
    if not finite:
        return *_all_unknown(free, cone), False, rms
    A, B = G_d + G_g + G_s, var_d * G_d
    if grid is not None:
        B_grid, curvature = grid
        Jb = J[2 * nd : 2 * nd + len(curvature)]
        A = A + (Jb * (curvature - 1)[:, None]).T @ Jb
        B = B + B_grid
    std, unidentified = field_covariance(fisher, Jc, cone, (A, B))
    if free.height and capped_hidden_slide(J, nd, silhouette_weight, G_d + G_g, band_stride):
        # The slide along the infinite cone is seen only through the rim, and (almost) no band
        # pixel sees the rim (outside the image, or behind the cone): the silhouette's
        # "information" on height is an artefact of where the model's rim grazes a few pixels.
        slid = {f for f in ("base", "radius") if getattr(free, f)} | {"height"}
        unidentified = tuple(sorted(set(unidentified) | slid, key=FIELDS.index))
        std = inf_fields(std, unidentified)
    return std, unidentified, True, rms


def _curvature_matrix(J, curvature, fisher):
    """J^T diag(curvature) J (`block_covariance`), the negative factors taken as 0 where the
    whole is not positive definite on the directions `fisher` determines."""
    if curvature is None:
        return J.T @ J
    A = J.T @ (J * curvature[:, None])
    d, _, evecs, null = _determined(fisher)
    Q = evecs[:, ~null] * d[:, None]
    if Q.shape[1] and np.linalg.eigvalsh(Q.T @ A @ Q)[0] > 0:
        return A
    return J.T @ (J * np.maximum(curvature, 0)[:, None])


def block_covariance(J, res, blocks, Jc, cone, free: Free, grids=None, curvature=None):
    """(std, unidentified, finite) of a fit from its linearisation (J, res in the weights the
    solver minimised). Which directions are determined is read from the Gauss-Newton Fisher
    matrix with each block of residuals (`blocks`: (rows, live mask) pairs) scaled by its own
    residual variance; without `grids` that is also the covariance.

    `grids`, one per block: None, or (B_grid, var_grid), the pixel grid's share of the block's
    errors (`grid_term` of its pulls over the grid's placements, and the mean square residual
    they stand for). The covariance is then the sandwich A^-1 B A^-1, B the sum over the
    blocks of B_grid + max(var - var_grid, 0) J_b^T J_b: the grid's error, coherent along an
    edge, and what the residuals show beyond it (flipped pixels, segmentation noise, depth
    noise) as independent noise. A = J^T diag(curvature) J, the curvature of the equations the
    fit solves (`_robust.tukey_curvature` for re-weighted rows; None: 1 for every row, plain
    least squares). Should A not be positive definite on the determined directions (many
    residuals far out on the weight's slope), the negative factors are taken as 0."""
    scale = np.zeros(len(res))
    variances = []
    for rows, live in blocks:
        r = res[rows][live]
        var = max(float(np.sum(r**2)) / max(len(r) - free.size, 1), 1e-30)
        scale[rows] = np.where(live, 1 / math.sqrt(var), 0)
        variances.append(var)
    Jw = J * scale[:, None]
    fisher = Jw.T @ Jw
    if not _is_finite(fisher, Jc, cone):
        return *_all_unknown(free, cone), False
    sandwich = None
    if grids is not None:
        B = np.zeros_like(fisher)
        for (rows, live), var, grid in zip(blocks, variances, grids):
            Jb = J[rows][live]
            B_grid, var_grid = grid if grid is not None else (0.0, 0.0)
            B = B + B_grid + max(var - var_grid, 0.0) * Jb.T @ Jb
        sandwich = (_curvature_matrix(J, curvature, fisher), B)
    std, unidentified = field_covariance(fisher, Jc, cone, sandwich)
    return std, tuple(sorted(unidentified, key=FIELDS.index)), True
