"""Speed and accuracy of `conefit.fit_depth` against the Cramer-Rao bound, beside scipy.

The scene: a camera at the world origin looking down +z (R = I), the cone of
`benchmarks/_common.py` (base (0, 0.12, 1.0) m, height 0.4 m, radius 0.15 m) with its axis
(0.2, -0.9, -0.4) tilted towards the camera so that the cap is hidden (`--cap visible`: axis
(0.2, -0.9, 0.4), the cap in view). The same field of view at every resolution: 320x240
f = 250, 640x480 f = 500, 1280x960 f = 1000. Depth is rendered in float64, 1 mm Gaussian noise
is added to the cone's pixels (draw k seeded `default_rng([seed, k])`, the same draws for every
configuration at one resolution), and it is handed to the fitter as float32 or float64.

For every configuration, in one run (x64 on; float32 depth arrays stay float32, and the
fitter then evaluates its residuals in float32):

- compile time: the first call's wall time minus the median of the later calls (a fresh
  problem size, dtype, solver or tolerance compiles anew; no persistent cache);
- fit time: median wall time of `fit_depth(depth, camera)` from no guess over the draws
  (everything: the initialisation, the solve, the covariance);
- each parameter's RMS error over the draws against its Cramer-Rao bound: apex (3-D error
  norm vs sqrt(trace CRB)), axis angle, opening angle, and height and radius when the cap is
  seen. The bound is J^T J / sigma^2 inverted, J the Jacobian of `render_depth` (float64,
  `jax.jacfwd`) with respect to (apex, axis tangent (2), opening angle, height), over the
  pixels whose part (miss, lateral, cap: `conefit.intersect`) stays the same under +-1e-4
  perturbations of every parameter (m or rad; about 0.05 pixel), grazing limb pixels
  included. With the cap hidden no such pixel sees the height (the silhouette alone fixes
  it), so height and radius errors are reported in units of the pixel footprint at the base
  centre's depth (z / f) instead.

Variants at 640x480 float32: solver "lm" (default), "gauss-newton", "dogleg"; rtol = atol =
1e-2, 1e-3 (the float32 default), 1e-5; `max_pixels` 6000, 4000 and 2000 (the fit on a uniform
subsample of the pixels: the fast end of the trade, whose bound is the whole image's). Baseline
in the same run: a hand-written `scipy.optimize.least_squares` fit of an infinite cone (apex,
axis as two angles, half-angle) to the back-projected points by orthogonal point-to-surface
distance, analytic Jacobian, started from the truth perturbed by 2 cm (apex), 5 degrees (axis)
and 2 degrees (half-angle), or from conefit's own initialisation; it has no height or radius.

Also: peak memory (max RSS of a separate process doing one fit, compile included) at
640x480 and 1280x960, a breakdown of where a 640x480 float32 fit spends its time, and a
Pareto plot (`benchmarks/pareto.png`, matplotlib optional) of time against apex error / CRB
with its data as CSV.

Run: `python benchmarks/bench_fit.py [--draws 20] [--draws-large 6] [--cap hidden]
[--results benchmarks/RESULTS.md]`.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import csv  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import conefit  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_init import machine_lines, replace_section, table  # noqa: E402

NOISE = 1e-3
BASE = np.array([0.0, 0.12, 1.0])
HEIGHT, RADIUS = 0.4, 0.15
AXES = {"hidden": np.array([0.2, -0.9, -0.4]), "visible": np.array([0.2, -0.9, 0.4])}
RESOLUTIONS = {
    "320x240": (320, 240, 250.0),
    "640x480": (640, 480, 500.0),
    "1280x960": (1280, 960, 1000.0),
}


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def truth(cap):
    return conefit.Cone(
        jnp.asarray(BASE), jnp.asarray(unit(AXES[cap])), jnp.asarray(HEIGHT), jnp.asarray(RADIUS)
    )


def camera(res):
    W, H, f = RESOLUTIONS[res]
    return conefit.Camera(
        jnp.float64(f), jnp.float64(f), jnp.float64((W - 1) / 2), jnp.float64((H - 1) / 2), W, H
    )


def noisy_depths(cone, cam, draws, seed):
    clean = np.asarray(jax.jit(conefit.render_depth)(cone, cam))
    hit = clean > 0
    out = []
    for k in range(draws):
        rng = np.random.default_rng([seed, k])
        out.append(np.where(hit, clean + rng.normal(0, NOISE, clean.shape), 0.0))
    return clean, out


# ----------------------------------------------------------------------------- Cramer-Rao


def _tangent(u):
    helper = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = unit(np.cross(u, helper))
    return np.stack([e1, np.cross(u, e1)], axis=1)


def crb(cone, cam, eps=1e-4):
    """Cramer-Rao bounds (1-sigma) for 1 mm depth noise: dict of apex (sqrt trace), axis,
    alpha, height, radius (None where depth does not determine it), and the pixel count.

    Pixels kept: those whose part (`conefit.intersect`: miss, lateral, cap) is the same at
    the truth and at +-`eps` on every parameter (m or rad; ~0.05 px here). Grazing pixels at
    the limb stay in: they are on one part, and they carry much of the information."""
    u0 = np.asarray(cone.direction)
    B = jnp.asarray(_tangent(u0))
    apex0 = np.asarray(cone.apex)
    alpha0 = math.atan(float(cone.radius) / float(cone.height))
    theta0 = jnp.asarray(np.concatenate([apex0, [0, 0], [alpha0], [float(cone.height)]]))

    def make(theta):
        u = jnp.asarray(u0) + B @ theta[3:5]
        u = u / jnp.linalg.norm(u)
        h = theta[6]
        return conefit.Cone(theta[0:3] - h * u, u, h, h * jnp.tan(theta[5]))

    def depth(theta):
        return conefit.render_depth(make(theta), cam).reshape(-1)

    x, y = cam.pixel_rays()
    dirs = jnp.stack([x, y, jnp.ones_like(x)], -1).reshape(-1, 3)
    R, t = np.asarray(cam.R), np.asarray(cam.t)
    origins = jnp.asarray(-R.T @ t)  # the camera centre, world frame
    dirs_w = dirs @ jnp.asarray(R)  # R^T d for each row
    part = jax.jit(lambda th: conefit.intersect(make(th), origins, dirs_w).part)
    p0 = np.asarray(part(theta0))
    J = np.asarray(jax.jit(jax.jacfwd(depth))(theta0))
    keep = p0 > 0
    for k in range(7):
        for s in (1, -1):
            step = np.zeros(7)
            step[k] = s * eps
            keep &= np.asarray(part(theta0 + step)) == p0
    d0 = np.asarray(depth(theta0))
    keep &= d0 > 0
    Js = J[keep] / NOISE
    F = Js.T @ Js
    seen = np.sqrt(np.diag(F)) > 1e-6 * np.sqrt(np.max(np.diag(F)))
    C = np.full((7, 7), np.nan)
    idx = np.nonzero(seen)[0]
    C[np.ix_(idx, idx)] = np.linalg.inv(F[np.ix_(idx, idx)])
    out = dict(
        apex=math.sqrt(np.trace(C[0:3, 0:3])),
        axis=math.sqrt(np.trace(C[3:5, 3:5])),
        alpha=math.sqrt(C[5, 5]),
        height=None,
        radius=None,
        pixels=int(keep.sum()),
        hits=int((p0 > 0).sum()),
    )
    if seen[6]:
        g = np.zeros(7)
        h = float(cone.height)
        g[5] = h / math.cos(alpha0) ** 2
        g[6] = math.tan(alpha0)
        out["height"] = math.sqrt(C[6, 6])
        out["radius"] = math.sqrt(g @ C @ g)
    return out


# ----------------------------------------------------------------------------- errors


def param_errors(fit_cone, cone):
    """Signed/absolute errors: apex norm (m), axis angle (rad), alpha (rad), height, radius (m)."""
    fa = np.asarray(fit_cone.apex, np.float64)
    fu = np.asarray(fit_cone.direction, np.float64)
    fh, fr = float(fit_cone.height), float(fit_cone.radius)
    h, r = float(cone.height), float(cone.radius)
    return dict(
        apex=float(np.linalg.norm(fa - np.asarray(cone.apex))),
        axis=math.acos(float(np.clip(fu @ np.asarray(cone.direction), -1, 1))),
        alpha=math.atan(fr / fh) - math.atan(r / h),
        height=fh - h,
        radius=fr - r,
    )


def rms(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return math.sqrt(sum(x * x for x in xs) / len(xs)) if xs else float("nan")


def bound_ratios(fit_cone, cone, bound, footprint):
    """A fit's errors over `crb`'s bound: the apex, the axis and the opening, and the height
    over its bound, or in pixel footprints (`footprint` metres) where no depth pixel sees it."""
    e = param_errors(fit_cone, cone)
    return dict(
        apex=e["apex"] / bound["apex"],
        axis=e["axis"] / bound["axis"],
        alpha=e["alpha"] / bound["alpha"],
        height=e["height"] / (bound["height"] or footprint),
    )


def ratio_cells(records, cap):
    """Table cells: the RMS over `records` (`bound_ratios`' dicts) of each ratio, the height in
    pixel footprints (" px") with the cap hidden, over its bound ("x") with it in view."""
    cells = [f"{rms([r[k] for r in records]):.2f}" for k in ("apex", "axis", "alpha")]
    height = f"{rms([r['height'] for r in records]):.3f}"
    return cells + [height + (" px" if cap == "hidden" else "x")]


# ----------------------------------------------------------------------------- conefit runs


def run_config(name, depths, cam, cone, bound, footprint, **kw):
    times, errs, steps, conv, messages = [], [], [], 0, set()
    first = None
    for k, d in enumerate([depths[0]] + depths):
        t0 = time.perf_counter()
        fit = conefit.fit_depth(d, cam, **kw)
        jax.block_until_ready(fit.cone)
        dt = time.perf_counter() - t0
        if k == 0:
            first = dt  # compiles; the same draw is fitted again below
            continue
        times.append(dt)
        errs.append(param_errors(fit.cone, cone))
        steps.append(int(fit.steps))
        conv += bool(fit.converged)
        messages.add(fit.message)
    med = statistics.median(times)
    row = dict(
        config=name,
        compile_s=first - med,
        time_ms=1e3 * med,
        time_min_ms=1e3 * min(times),
        steps=statistics.median(steps),
        converged=f"{conv}/{len(times)}",
        draws=len(times),
        messages="; ".join(sorted(messages)),
    )
    row["ms_per_step"] = row["time_ms"] / max(row["steps"], 1)
    for p in ("apex", "axis", "alpha"):
        row[f"{p}_rms"] = rms([e[p] for e in errs])
        row[f"{p}_ratio"] = row[f"{p}_rms"] / bound[p]
    for p in ("height", "radius"):
        row[f"{p}_rms"] = rms([e[p] for e in errs])
        row[f"{p}_ratio"] = row[f"{p}_rms"] / bound[p] if bound[p] else float("nan")
        row[f"{p}_px"] = row[f"{p}_rms"] / footprint
    print(
        f"  {name}: compile {row['compile_s']:.1f} s, fit {row['time_ms']:.0f} ms, "
        f"steps {row['steps']}, "
        f"apex {row['apex_ratio']:.2f}x CRB, h {row['height_px']:.3f} px, "
        f"{row['converged']} converged",
        flush=True,
    )
    return row


# ----------------------------------------------------------------------------- scipy baseline


def _axis_from_angles(th, ph):
    return np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])


def scipy_cone_fit(points, apex0, axis0, alpha0, loss="linear"):
    """Infinite-cone point fit: parameters (apex 3, polar and azimuth of the axis, half-angle);
    residual rho cos(alpha) - s sin(alpha) (the orthogonal distance to the nappe), with
    s = (V - p) . u the distance below the apex along the axis and rho the distance from it."""
    axis0 = unit(axis0)
    x0 = np.concatenate(
        [apex0, [math.acos(np.clip(axis0[2], -1, 1)), math.atan2(axis0[1], axis0[0]), alpha0]]
    )

    def parts(x):
        V, th, ph, al = x[:3], x[3], x[4], x[5]
        u = _axis_from_angles(th, ph)
        w = points - V
        a = w @ u
        q = w - a[:, None] * u
        rho = np.sqrt(np.maximum(np.einsum("ij,ij->i", q, q), 1e-300))
        return V, th, ph, al, u, w, a, q, rho

    def fun(x):
        *_, al, u, w, a, q, rho = parts(x)
        return rho * math.cos(al) + a * math.sin(al)

    def jac(x):
        V, th, ph, al, u, w, a, q, rho = parts(x)
        c, s = math.cos(al), math.sin(al)
        qn = q / rho[:, None]
        dV = -c * qn - s * u[None, :]
        du = -c * a[:, None] * qn + s * w  # d residual / d u
        u_th = np.array([math.cos(th) * math.cos(ph), math.cos(th) * math.sin(ph), -math.sin(th)])
        u_ph = np.array([-math.sin(th) * math.sin(ph), math.sin(th) * math.cos(ph), 0.0])
        dal = -rho * s + a * c
        return np.column_stack([dV, du @ u_th, du @ u_ph, dal])

    sol = scipy.optimize.least_squares(
        fun,
        x0,
        jac=jac,
        method="trf",
        loss=loss,
        f_scale=3 * NOISE,
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
    )
    return sol.x[:3], _axis_from_angles(sol.x[3], sol.x[4]), sol.x[5], sol.nfev


def back_project(depth, cam):
    x, y = (np.asarray(a) for a in jax.jit(lambda c: c.pixel_rays())(cam))
    ok = depth > 0
    z = depth[ok]
    return np.stack([z * x[ok], z * y[ok], z], axis=1)


def run_scipy(name, depths, cam, cone, bound, start, loss="linear", seed=0):
    times, errs, nfevs = [], [], []
    u_true = np.asarray(cone.direction)
    alpha_true = math.atan(float(cone.radius) / float(cone.height))
    for k, d in enumerate(depths):
        pts = back_project(d, cam)
        t0 = time.perf_counter()
        if start == "perturbed":
            rng = np.random.default_rng([seed, 1000 + k])
            dv = unit(rng.normal(size=3)) * 0.02
            perp = unit(np.cross(u_true, rng.normal(size=3)))
            ang = math.radians(5)
            u0 = math.cos(ang) * u_true + math.sin(ang) * perp
            V0, a0 = np.asarray(cone.apex) + dv, alpha_true + math.radians(2)
        else:  # conefit's initialisation, timed with the fit
            start_cone = conefit_start(d, cam)
            V0, u0 = np.asarray(start_cone.apex), np.asarray(start_cone.direction)
            a0 = math.atan(float(start_cone.radius) / float(start_cone.height))
        V, u, al, nfev = scipy_cone_fit(pts, V0, u0, a0, loss=loss)
        times.append(time.perf_counter() - t0)
        errs.append(
            dict(
                apex=float(np.linalg.norm(V - np.asarray(cone.apex))),
                axis=math.acos(float(np.clip(u @ u_true, -1, 1))),
                alpha=al - alpha_true,
            )
        )
        nfevs.append(nfev)
    med = statistics.median(times)
    row = dict(
        config=name,
        compile_s=0.0,
        time_ms=1e3 * med,
        time_min_ms=1e3 * min(times),
        steps=statistics.median(nfevs),
        converged="-",
        draws=len(times),
        messages=f"{len(pts)} points",
    )
    row["ms_per_step"] = row["time_ms"] / row["steps"]
    for p in ("apex", "axis", "alpha"):
        row[f"{p}_rms"] = rms([e[p] for e in errs])
        row[f"{p}_ratio"] = row[f"{p}_rms"] / bound[p]
    for p in ("height", "radius"):
        row[f"{p}_rms"] = row[f"{p}_ratio"] = row[f"{p}_px"] = float("nan")
    print(
        f"  {name}: fit {row['time_ms']:.0f} ms, {row['steps']} evaluations, "
        f"apex {row['apex_ratio']:.2f}x CRB",
        flush=True,
    )
    return row


# ----------------------------------------------------------------------------- breakdown


def conefit_start(depth, cam, dtype=jnp.float64, _timings=None):
    """The starting cone `fit_depth(depth, cam)` would use (a copy of its candidate ranking,
    through private helpers of conefit: a diagnostic that breaks loudly if they move)."""
    from conefit import _depth_data, _model, _observation, _programs, _ranking, _starts

    t0 = time.perf_counter()
    obs = _observation.observe_depth(depth, cam, 1.0)
    t1 = time.perf_counter()
    data = _depth_data.make_depth_data(obs, cam, dtype, None, True, 5e-5, 1.0)
    # fit_depth ranks on the coarse subsample of the pixels (its first round's data).
    stride = max(1, int(obs.valid.sum()) // _depth_data.COARSE_PIXELS)
    coarse = _depth_data.make_depth_data(obs, cam, dtype, None, True, 5e-5, 1.0, stride)
    t2 = time.perf_counter()
    stages, every = _starts.staged_candidates(obs, np.random.default_rng(0))
    stages[0]()
    t_first = time.perf_counter()
    stages[1]()
    t_cap = time.perf_counter()
    cands = every()
    t3 = time.perf_counter()
    best, best_cost = None, np.inf
    for base_c, u_c, h, r in cands:
        base_w, u_w = _ranking.to_world(cam, base_c, u_c)
        cand = _model.make_cone(*(jnp.asarray(x, jnp.float64) for x in (base_w, u_w, h, r)))
        model = _model.Model(
            cand, _model.tangent_basis(cand.direction), _model.Free(True, True, True, True)
        )
        res = np.asarray(
            _programs.linearise_depth(model, coarse, _programs.initial_at(model, jnp.float64))[1],
            np.float64,
        )
        cost = float(np.sum(res**2))
        if cost < best_cost:
            best, best_cost = cand, cost
    t4 = time.perf_counter()
    if _timings is not None:
        _timings.append(
            dict(
                observe=t1 - t0,
                make_data=t2 - t1,
                candidates=t3 - t2,
                first_stage=t_first - t2,
                cap_stage=t_cap - t_first,
                ranking=t4 - t3,
                n_candidates=len(cands),
                obs=obs,
                data=data,
                start=best,
            )
        )
    return best


def breakdown(depth, cam, repeats=5):
    """Where a float32 fit's time goes (private helpers of conefit; diagnostics only)."""
    from conefit import _depth_residuals, _model

    d = depth.astype(np.float32)
    tims = []
    for _ in range(repeats + 1):
        conefit_start(d, cam, jnp.float32, tims)
    tims = tims[1:]
    med = lambda k: statistics.median(t[k] for t in tims)
    data, start, obs = tims[0]["data"], tims[0]["start"], tims[0]["obs"]
    model = _model.Model(
        start, _model.tangent_basis(start.direction), _model.Free(True, True, True, True)
    )
    theta = model.initial(jnp.float64)
    res_j = jax.jit(_depth_residuals.depth_residuals)
    jac_j = jax.jit(jax.jacfwd(_depth_residuals.depth_residuals))
    jax.block_until_ready(res_j(theta, (model, data)))
    jax.block_until_ready(jac_j(theta, (model, data)))
    tm = lambda f: statistics.median([_t(f) for _ in range(repeats)])
    t_res = tm(lambda: jax.block_until_ready(res_j(theta, (model, data))))
    t_jac = tm(lambda: jax.block_until_ready(jac_j(theta, (model, data))))
    rays_cached = jax.jit(lambda c: c.pixel_rays())
    jax.block_until_ready(rays_cached(cam))
    t_rays_cached = tm(lambda: jax.block_until_ready(rays_cached(cam)))
    # A fresh `jax.jit(lambda ...)` on every call: traced, lowered and compiled anew each time.
    t_rays_fresh = tm(lambda: jax.block_until_ready(jax.jit(lambda c: c.pixel_rays())(cam)))
    fit = conefit.fit_depth(d, cam)
    t_fit = tm(lambda: jax.block_until_ready(conefit.fit_depth(d, cam).cone))
    fit_from = conefit.fit_depth(d, cam, init=start)
    t_from = tm(lambda: jax.block_until_ready(conefit.fit_depth(d, cam, init=start).cone))
    return dict(
        observe=med("observe"),
        make_data=med("make_data"),
        candidates=med("candidates"),
        first_stage=med("first_stage"),
        cap_stage=med("cap_stage"),
        ranking=med("ranking"),
        rays_cached=t_rays_cached,
        rays_fresh=t_rays_fresh,
        n_candidates=tims[0]["n_candidates"],
        residual=t_res,
        jacobian=t_jac,
        fit=t_fit,
        steps=int(fit.steps),
        fit_from_start=t_from,
        steps_from_start=int(fit_from.steps),
        n_depth=len(data.depth_obs),
        n_band=len(data.band_obs),
        n_valid=int(obs.valid.sum()),
        n_band_real=int(obs.band.sum()),
    )


def _t(f):
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


# ----------------------------------------------------------------------------- memory


def probe_memory(res, cap):
    """Child-process body: one float32 fit at `res` (compile included), print max RSS."""
    cone, cam = truth(cap), camera(res if res in RESOLUTIONS else "640x480")
    jax.block_until_ready(jax.jit(conefit.render_depth)(cone, cam))
    if res in RESOLUTIONS:
        _, ds = noisy_depths(cone, cam, 1, 0)
        fit = conefit.fit_depth(ds[0].astype(np.float32), cam)
        jax.block_until_ready(fit.cone)
    # VmHWM: this process's own peak resident set. ru_maxrss is not: Linux carries the high-water
    # mark across fork + exec, so a child of a large parent reports the parent's size.
    with open("/proc/self/status") as f:
        hwm = next(int(l.split()[1]) for l in f if l.startswith("VmHWM"))
    print("MAXRSS_KB", hwm, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def measure_memory(res, cap):
    arg = res if res in RESOLUTIONS else "none"
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--probe-memory", arg, "--cap", cap],
        capture_output=True,
        text=True,
        check=True,
    )
    line = [l for l in out.stdout.splitlines() if l.startswith("MAXRSS_KB")][-1]
    return int(line.split()[1]) / 1024


# ----------------------------------------------------------------------------- report


def fmt(x, spec=".2f"):
    return (
        "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)
    )


def rows_table(rows, cap):
    hdr = [
        "configuration",
        "compile s",
        "fit ms (median)",
        "min ms",
        "steps",
        "ms/step",
        "apex/CRB",
        "axis/CRB",
        "opening/CRB",
    ]
    hdr += ["height/CRB", "radius/CRB"] if cap == "visible" else []
    hdr += ["height err px", "radius err px", "converged"]
    out = []
    for r in rows:
        line = [
            r["config"],
            fmt(r["compile_s"], ".1f"),
            fmt(r["time_ms"], ".0f"),
            fmt(r["time_min_ms"], ".0f"),
            fmt(r["steps"], ".0f"),
            fmt(r["ms_per_step"], ".1f"),
            fmt(r["apex_ratio"]),
            fmt(r["axis_ratio"]),
            fmt(r["alpha_ratio"]),
        ]
        line += [fmt(r["height_ratio"]), fmt(r["radius_ratio"])] if cap == "visible" else []
        line += [fmt(r["height_px"], ".3f"), fmt(r["radius_px"], ".3f"), r["converged"]]
        out.append(line)
    return table(hdr, out)


def pareto(rows, png, csv_path):
    keys = [
        "config",
        "time_ms",
        "apex_ratio",
        "axis_ratio",
        "alpha_ratio",
        "height_px",
        "radius_px",
        "compile_s",
        "steps",
    ]
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow([r[k] if isinstance(r[k], str) else f"{r[k]:.6g}" for k in keys])
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: skipping the plot (pip install matplotlib)")
        return False
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    cmap = plt.get_cmap("tab20")
    for k, r in enumerate(rows):
        sc = r["config"].startswith("scipy")
        style = dict(
            marker="s" if sc else "o", color=cmap(k % 20), s=45, label=f"{k + 1}: {r['config']}"
        )
        ax.scatter(r["time_ms"], r["apex_ratio"], **style)
        ax.annotate(
            str(k + 1),
            (r["time_ms"], r["apex_ratio"]),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )
        if math.isfinite(r["height_px"]):
            ax2.scatter(r["time_ms"], r["height_px"], **style)
            ax2.annotate(
                str(k + 1),
                (r["time_ms"], r["height_px"]),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
    for a in (ax, ax2):
        a.set_xscale("log")
        a.set_yscale("log")
        a.axvline(50, color="grey", lw=0.8, ls=":")
        a.set_xlabel("fit time after compile, ms (median; log); dotted: the 50 ms target")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.axhline(1.5, color="grey", lw=0.8, ls=":")
    ax.set_ylabel("apex RMS error / Cramer-Rao bound (dashed 1, dotted 1.5)")
    ax.set_title("apex error vs time (squares: scipy infinite-cone point fit)", fontsize=10)
    ax2.axhline(0.25, color="grey", lw=0.8, ls=":")
    ax2.set_ylabel("height RMS error, pixel footprints (dotted: 0.25 px)")
    ax2.set_title("height (silhouette-determined; conefit only)", fontsize=10)
    handles, labels = ax.get_legend_handles_labels()
    ax2.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    return True


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="See the module docstring for the scene, the bound and the baseline.",
    )
    ap.add_argument(
        "--draws",
        type=int,
        default=20,
        help="noise draws per configuration up to 640x480 (default 20)",
    )
    ap.add_argument(
        "--draws-large", type=int, default=6, help="noise draws at 1280x960 (default 6)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--cap",
        choices=("hidden", "visible"),
        default="hidden",
        help="scene: cap hidden (default) or visible",
    )
    ap.add_argument(
        "--only", nargs="*", help="run only these configuration names (for quick checks)"
    )
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    ap.add_argument(
        "--results",
        default=None,
        help="markdown file to write the section into (e.g. benchmarks/RESULTS.md)",
    )
    ap.add_argument(
        "--plot", default=os.path.join(HERE, "pareto.png"), help="Pareto plot path (CSV beside it)"
    )
    ap.add_argument(
        "--from-raw",
        default=None,
        help="rebuild the report (plot, memory probes) from the raw JSON a run leaves in the "
        "temp dir",
    )
    ap.add_argument("--probe-memory", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe_memory:
        probe_memory(args.probe_memory, args.cap)
        return
    argv_s = [os.path.relpath(sys.argv[0])] + sys.argv[1:]
    lines = machine_lines(argv_s)
    t_start = time.perf_counter()
    if args.from_raw:
        import json

        raw = json.load(open(args.from_raw))
        rows, bounds, bd = raw["rows"], raw["bounds"], raw["breakdown"]
        lines = raw["lines"] + [
            f"- report (and memory probes) completed with `python {' '.join(argv_s)}`, "
            f"load average then {'{:.2f} {:.2f} {:.2f}'.format(*os.getloadavg())}"
        ]
        mem = raw.get("memory") or (
            {}
            if args.no_memory
            else {res: measure_memory(res, args.cap) for res in ("none", "640x480", "1280x960")}
        )
        have_plot = pareto(rows, args.plot, os.path.splitext(args.plot)[0] + ".csv")
        text = report(rows, bounds, bd, mem, lines, args, raw.get("wall", float("nan")), have_plot)
        print(text)
        if args.results:
            replace_section(args.results, "bench_fit", text)
        return
    cone = truth(args.cap)
    want = lambda n: not args.only or n in args.only
    rows, bounds = [], {}
    for res in RESOLUTIONS:
        cam = camera(res)
        draws = args.draws_large if res == "1280x960" else args.draws
        clean, depths = noisy_depths(cone, cam, draws, args.seed)
        bound = crb(cone, cam)
        bounds[res] = bound
        footprint = float(np.asarray(cam.world_to_camera(cone.base))[2]) / float(cam.fx)
        bound["footprint"] = footprint
        print(
            f"{res}: {bound['hits']} cone pixels, {bound['pixels']} stable; "
            f"CRB apex {1e3 * bound['apex']:.4f} mm, "
            f"axis {math.degrees(bound['axis']):.5f} deg, "
            f"opening {math.degrees(bound['alpha']):.5f} deg; "
            f"footprint {1e3 * footprint:.2f} mm",
            flush=True,
        )
        configs = [(f"{res} float32 lm", np.float32, {}), (f"{res} float64 lm", np.float64, {})]
        if res == "640x480":
            configs += [
                ("640x480 float32 gauss-newton", np.float32, dict(solver="gauss-newton")),
                ("640x480 float32 dogleg", np.float32, dict(solver="dogleg")),
                ("640x480 float32 tol 1e-2", np.float32, dict(rtol=1e-2, atol=1e-2)),
                ("640x480 float32 tol 1e-5", np.float32, dict(rtol=1e-5, atol=1e-5)),
                ("640x480 float32 max_pixels 6000", np.float32, dict(max_pixels=6000)),
                ("640x480 float32 max_pixels 2000", np.float32, dict(max_pixels=2000)),
                ("640x480 float32 max_pixels 4000", np.float32, dict(max_pixels=4000)),
            ]
        for name, dt, kw in configs:
            if want(name):
                rows.append(
                    run_config(
                        name, [d.astype(dt) for d in depths], cam, cone, bound, footprint, **kw
                    )
                )
        if res == "640x480":
            for name, start, loss in [
                ("scipy point fit, perturbed start", "perturbed", "linear"),
                ("scipy point fit, conefit init", "init", "linear"),
                ("scipy point fit soft_l1, perturbed start", "perturbed", "soft_l1"),
            ]:
                if want(name):
                    rows.append(run_scipy(name, depths, cam, cone, bound, start, loss, args.seed))
            if want("breakdown"):
                bd = breakdown(depths[0], cam)
                print("  breakdown", {k: v for k, v in bd.items()}, flush=True)
            else:
                bd = None
    import json

    raw = os.path.join(tempfile.gettempdir(), "bench_fit_raw.json")
    with open(raw, "w") as f:  # before the memory probes: a failure there loses nothing
        json.dump(
            dict(
                rows=rows,
                bounds=bounds,
                breakdown=bd,
                lines=lines,
                wall=time.perf_counter() - t_start,
            ),
            f,
            default=str,
        )
    mem = {}
    if not args.no_memory:
        for res in ("none", "640x480", "1280x960"):
            try:
                mem[res] = measure_memory(res, args.cap)
            except (subprocess.CalledProcessError, IndexError, ValueError) as e:
                mem[res] = float("nan")
                print(f"  memory probe {res} failed: {e}", flush=True)
            print(f"  peak RSS {res}: {mem[res]:.0f} MiB", flush=True)
    wall = time.perf_counter() - t_start
    have_plot = pareto(rows, args.plot, os.path.splitext(args.plot)[0] + ".csv")
    text = report(rows, bounds, bd, mem, lines, args, wall, have_plot)
    print(text)
    if args.results:
        replace_section(args.results, "bench_fit", text)


def report(rows, bounds, bd, mem, lines, args, wall, have_plot):
    cap = args.cap
    out = [f"## Fit speed and accuracy (cap {cap}), `benchmarks/bench_fit.py`", ""]
    out += lines + [
        f"- total wall time {wall / 60:.1f} min; draws {args.draws} "
        f"(1280x960: {args.draws_large}), seed {args.seed}",
        "",
    ]
    out += [
        "Scene: base (0, 0.12, 1.0) m, height 0.4 m, radius 0.15 m, axis "
        f"{tuple(AXES[cap].tolist())} (normalised), camera at the origin, "
        "same field of view at every resolution, "
        "1 mm noise. Fit time: median wall time of `fit_depth(depth, camera)` from no guess, "
        "after a first "
        "(compiling) call on the same data. Compile = first call - median. "
        "Errors: RMS over the draws, divided "
        "by the Cramer-Rao bound from the depth Jacobian (stable pixels only); "
        "height and radius also in pixel "
        "footprints (z_base / f) at each resolution.",
        "",
    ]
    bl = [
        [
            res,
            b["hits"],
            b["pixels"],
            f"{1e3 * b['apex']:.4f}",
            f"{math.degrees(b['axis']):.5f}",
            f"{math.degrees(b['alpha']):.5f}",
            fmt(b["height"] and 1e3 * b["height"], ".4f"),
            f"{1e3 * b['footprint']:.3f}",
        ]
        for res, b in bounds.items()
    ]
    out += [
        table(
            [
                "resolution",
                "cone pixels",
                "stable pixels",
                "CRB apex mm",
                "CRB axis deg",
                "CRB opening deg",
                "CRB height mm",
                "footprint mm/px",
            ],
            bl,
        ),
        "",
    ]
    out += [rows_table(rows, cap), ""]
    if cap == "hidden":
        out += [
            "With the cap hidden the depth Jacobian has no height column on stable pixels: "
            "height and radius are "
            "fixed by the silhouette alone, so they are given in pixel footprints "
            "(target: <= 0.25 px).",
            "",
        ]
    if bd:
        out += [
            "### Where a 640x480 float32 fit's time goes (first draw; medians of 5)",
            "",
            table(
                ["piece", "ms"],
                [
                    [
                        "`_observation.observe_depth` (validity, distance transforms for the "
                        "silhouette band, pixel rays)",
                        f"{1e3 * bd['observe']:.1f}",
                    ],
                    [
                        "`pixel_rays` through a fresh `jax.jit(lambda ...)` each call "
                        "(retraced and recompiled on every call)",
                        f"{1e3 * bd['rays_fresh']:.1f}",
                    ],
                    [
                        "`pixel_rays` through a jit compiled once (`_programs.pixel_rays_at`)",
                        f"{1e3 * bd['rays_cached']:.1f}",
                    ],
                    [
                        "`_depth_data.make_depth_data` (gather, pad, to device)",
                        f"{1e3 * bd['make_data']:.1f}",
                    ],
                    [
                        "initial candidates (`_starts.initial_candidates`, numpy/OpenCV)",
                        f"{1e3 * bd['candidates']:.1f}",
                    ],
                    [
                        "of which the tangent-plane cones (`_starts.staged_candidates`' first "
                        "stage: `fit_depth` refines one within `EARLY_COST` of the noise "
                        "before deriving the rest)",
                        f"{1e3 * bd['first_stage']:.1f}",
                    ],
                    [
                        "and the cap's cone (its second stage, tried next the same way)",
                        f"{1e3 * bd['cap_stage']:.1f}",
                    ],
                    [
                        f"ranking {bd['n_candidates']} candidates by the fit's cost on the "
                        "coarse pixels (one coarse `_programs.linearise_depth` each, "
                        "for its residuals)",
                        f"{1e3 * bd['ranking']:.1f}",
                    ],
                    [
                        f"one residual evaluation ({bd['n_depth']} padded depth pixels "
                        f"for {bd['n_valid']}, "
                        f"{bd['n_band']} band for {bd['n_band_real']})",
                        f"{1e3 * bd['residual']:.1f}",
                    ],
                    ["one Jacobian (`jax.jacfwd`, 7 columns)", f"{1e3 * bd['jacobian']:.1f}"],
                    [
                        f"whole `fit_depth` ({bd['steps']} solver steps over all rounds)",
                        f"{1e3 * bd['fit']:.1f}",
                    ],
                    [
                        f"`fit_depth` from that start as `init` ({bd['steps_from_start']} steps): "
                        "solve + covariance",
                        f"{1e3 * bd['fit_from_start']:.1f}",
                    ],
                ],
            ),
            "",
        ]
    if mem:
        out += [
            table(
                ["process", "peak RSS MiB"],
                [
                    ["python + jax + conefit imported, scene built, no fit", f"{mem['none']:.0f}"],
                    ["one 640x480 float32 fit (compile included)", f"{mem['640x480']:.0f}"],
                    ["one 1280x960 float32 fit (compile included)", f"{mem['1280x960']:.0f}"],
                ],
            ),
            "",
            "Peak memory: `VmHWM` (peak resident set) from `/proc/self/status` "
            "at the end of a separate process "
            "(not `ru_maxrss`, which Linux carries over from the forking parent).",
            "",
        ]
    if have_plot:
        out += [
            "Pareto plot: `benchmarks/pareto.png` (time against apex error / CRB), "
            "data in `benchmarks/pareto.csv`.",
            "",
        ]
    base = next((r for r in rows if r["config"] == "640x480 float32 lm"), None)
    if base:
        t_ok = base["time_ms"] <= 50
        c_ok = base["compile_s"] <= 10
        depth_ok = max(base["apex_ratio"], base["axis_ratio"], base["alpha_ratio"]) <= 1.5
        out += [
            "### Targets",
            "",
            "- 640x480 float32 fit from no guess <= 50 ms after compile: "
            f"**{'met' if t_ok else 'not met'}** "
            f"({base['time_ms']:.0f} ms median, {base['time_min_ms']:.0f} ms best, "
            f"{base['steps']:.0f} steps).",
            f"- compile <= 10 s: **{'met' if c_ok else 'not met'}** ({base['compile_s']:.1f} s).",
            "- depth-determined parameters within 1.5x CRB (640x480): "
            f"apex {base['apex_ratio']:.2f}x, axis "
            f"{base['axis_ratio']:.2f}x, opening {base['alpha_ratio']:.2f}x "
            f"(**{'met' if depth_ok else 'not met'}**, "
            f"{base['draws']} draws).",
            "",
        ]
        if cap == "hidden":
            out += [
                f"- height within 0.25 px footprint (640x480): {base['height_px']:.3f} px "
                f"(**{'met' if base['height_px'] <= 0.25 else 'not met'}**).",
                "",
            ]
    return "\n".join(out)


if __name__ == "__main__":
    main()
