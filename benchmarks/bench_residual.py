"""The residual evaluation inside `fit_depth`, against the same residuals in numpy + OpenCV.

    python benchmarks/bench_residual.py [--repeats 30] [--results benchmarks/RESULTS.md]

Scene: `bench_fit.py`'s (cone ~1 m away, cap hidden, 640x480, f = 500, 1 mm noise), the
residuals evaluated at a cone 1 mm / 0.5 deg off the truth, in float32. What one solver step
of `fit_depth` needs is the residual vector and its Jacobian (7 columns) on the valid pixels and
the silhouette band; `fit_depth` evaluates them in one compiled call each.

The numpy + OpenCV baseline computes the same information the way numpy code would: the depth
residual on the valid pixels from the textbook intersection (`numpy_reference.py`), and the
soft-silhouette residual on the band pixels from the textbook mask rendered on the band's
bounding box, two distance transforms and a sigmoid (the soft mask of `bench_render.py`'s
baseline, on the crop). Its Jacobian is by forward differences: 8 residual evaluations. (It is
not the same function: no gap or hinge terms, and a distance transform's pixel-grid signed
distance for the exact one; it is what a numpy implementation costs.)
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import bench_fit as bf  # noqa: E402
from bench_init import machine_lines, replace_section, table  # noqa: E402
from numpy_reference import textbook_intersect  # noqa: E402

import conefit  # noqa: E402
from conefit import (  # noqa: E402
    _depth_data,
    _linearise,
    _model,
    _observation,
    _programs,
)


def timed(f, repeats):
    f()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return statistics.median(out), min(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--results", default=None, help="markdown file to write the section into")
    args = ap.parse_args(argv)
    lines = machine_lines([os.path.relpath(sys.argv[0])] + sys.argv[1:])

    truth, cam = bf.truth("hidden"), bf.camera("640x480")
    _, depths = bf.noisy_depths(truth, cam, 1, 0)
    depth = depths[0].astype(np.float32)
    rot = np.deg2rad(0.5)
    axis = np.asarray(truth.axis, np.float64)
    axis = axis + np.cross(axis, [1.0, 0.0, 0.0]) * np.tan(rot)
    cone = conefit.Cone(
        jnp.asarray(np.asarray(truth.base) + 1e-3),
        jnp.asarray(axis / np.linalg.norm(axis)),
        truth.height,
        truth.radius,
    )

    # conefit: the fit's own residual function and Jacobian, compiled, data on the device.
    obs = _observation.observe_depth(depth, cam, 1.0)
    data = _depth_data.make_depth_data(obs, cam, jnp.float32, None, True, 5e-5, 1.0)
    model = _model.Model(
        cone, _model.tangent_basis(cone.direction), _model.Free(True, True, True, True)
    )
    theta = model.initial(jnp.float64)
    res = lambda: jax.block_until_ready(_linearise.depth_residuals_at(model, data, theta))
    jac = lambda: jax.block_until_ready(_programs.linearise_depth(model, data, theta))
    t0 = time.perf_counter()
    res()
    jac()
    compile_s = time.perf_counter() - t0

    # numpy + OpenCV: depth on the valid pixels, soft mask on the band's bounding box.
    valid, band = obs.valid, obs.band
    rx, ry = obs.ray_x.astype(np.float32), obs.ray_y.astype(np.float32)
    vi, ui = np.nonzero(valid)
    dirs_valid = np.stack([rx[vi, ui], ry[vi, ui], np.ones(len(vi), np.float32)], 1)
    z_obs = depth[vi, ui]
    bi, bj = np.nonzero(band)
    r0, r1, c0, c1 = bi.min(), bi.max() + 1, bj.min(), bj.max() + 1
    crop_dirs = np.stack(
        [
            rx[r0:r1, c0:c1].ravel(),
            ry[r0:r1, c0:c1].ravel(),
            np.ones((r1 - r0) * (c1 - c0), np.float32),
        ],
        1,
    )
    band_obs = valid[bi, bj].astype(np.float32)
    origin = np.zeros((1, 3), np.float32)

    def world_to_camera(c):
        R, t = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
        return (R @ np.asarray(c.base, np.float64) + t).astype(np.float32), (
            R @ np.asarray(c.axis, np.float64)
        ).astype(np.float32)

    def np_residuals(c):
        base_c, axis_c = world_to_camera(c)
        h, r = float(c.height), float(c.radius)
        t = textbook_intersect(base_c, axis_c, h, r, origin, dirs_valid)
        r_depth = np.where(np.isfinite(t), t - z_obs, 0.0).astype(np.float32)
        hit = np.isfinite(textbook_intersect(base_c, axis_c, h, r, origin, crop_dirs)).reshape(
            r1 - r0, c1 - c0
        )
        m = hit.astype(np.uint8)
        sd = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5) - cv2.distanceTransform(m, cv2.DIST_L2, 5)
        soft = 1 / (1 + np.exp(sd[bi - r0, bj - c0]))
        return np.concatenate([r_depth, 5e-5 * (soft - band_obs)])

    def np_jacobian(c, eps=1e-6):
        r_0 = np_residuals(c)
        cols = []
        for k in range(7):  # base (3), axis (2 of 3), height, radius: forward differences
            base, ax, h, r = (np.array(x, np.float64) for x in (c.base, c.axis, c.height, c.radius))
            if k < 3:
                base[k] += eps
            elif k < 5:
                ax[k - 3] += eps
            elif k == 5:
                h = h + eps
            else:
                r = r + eps
            cols.append((np_residuals(conefit.Cone(base, ax, h, r)) - r_0) / eps)
        return np.stack(cols, 1)

    np_res = lambda: np_residuals(cone)
    np_jac = lambda: np_jacobian(cone)

    rows = []
    m_res, b_res = timed(res, args.repeats)
    m_jac, b_jac = timed(jac, args.repeats)
    n_rep = max(3, args.repeats // 5)
    m_nres, b_nres = timed(np_res, n_rep)
    m_njac, b_njac = timed(np_jac, n_rep)
    nd, nb = int(valid.sum()), int(band.sum())
    rows.append(
        [
            "conefit residuals (`_linearise.depth_residuals_at`, float32)",
            f"{1e3 * m_res:.2f}",
            f"{1e3 * b_res:.2f}",
            f"{m_nres / m_res:.1f}x",
        ]
    )
    rows.append(
        [
            "conefit residuals + Jacobian (`_programs.linearise_depth`, jacfwd, 7 columns)",
            f"{1e3 * m_jac:.2f}",
            f"{1e3 * b_jac:.2f}",
            f"{m_njac / m_jac:.1f}x",
        ]
    )
    rows.append(
        ["numpy + OpenCV residuals (float32)", f"{1e3 * m_nres:.2f}", f"{1e3 * b_nres:.2f}", "1.0x"]
    )
    rows.append(
        [
            "numpy + OpenCV residuals + forward-difference Jacobian (8 evaluations)",
            f"{1e3 * m_njac:.2f}",
            f"{1e3 * b_njac:.2f}",
            "1.0x",
        ]
    )
    text = "\n".join(
        [
            "## The fit's residual evaluation against numpy + OpenCV "
            "(`benchmarks/bench_residual.py`)",
            "",
        ]
        + lines
        + [
            "",
            f"640x480 float32, {nd} valid pixels ({len(data.depth_obs)} padded), {nb} band pixels "
            f"({len(data.band_obs)} padded), band crop {r1 - r0}x{c1 - c0}; "
            "conefit compile (residuals and Jacobian) "
            f"{compile_s:.1f} s; medians of {args.repeats} calls (numpy: {n_rep}) "
            "after one warm-up. "
            "\"vs numpy\": the numpy row's median over this row's.",
            "",
        ]
        + [table(["evaluation", "median ms", "best ms", "vs numpy"], rows)]
    )
    print(text)
    if args.results:
        replace_section(args.results, "bench_residual", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
