"""Benchmark `conefit.intersect` and `conefit.render_depth` against the seed's textbook numpy.

A 640x480 grid of pinhole rays (f = 500 px, camera at the origin looking down +z) against a
cone about 1 m away (base (0, 0.12, 1), axis (0.2, -0.9, 0.4) normalised, height 0.4, radius
0.15), both its lateral surface and its cap in view. Reported, all in the same run:

- rays/s of `conefit.intersect` (jitted, the full `Hit`, and `.t` alone), float32 and float64,
  after compilation (two warm-up calls, `block_until_ready`, median and best of `--repeats`),
  with the compile time separately;
- rays/s of `conefit.render_depth` on the same scene (rays made inside jit from pixel indices);
- rays/s of the seed's textbook intersection in vectorised numpy (`numpy_reference.py`),
  float32 and float64;
- the depth error of each float32 path against conefit float64 (max and RMS of
  |z - z_64| / z_64 over the pixels both hit), and the number of pixels whose hit/miss differs;
- a far-camera row: the same cone 300 cone-sizes (h + r) further down the optical axis, the
  focal length scaled so that it fills the image the same way, float32 RMS and max depth
  error relative to the cone's size.

Targets: intersect float32 >= 5x the numpy float32 path's rays/s; float32 RMS depth
error <= 1e-6 of the distance; at 300 sizes float32 RMS <= 1e-4 of the size.

Run: `python benchmarks/bench_intersect.py [--repeats 20] [--width 640 --height 480]`.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import (  # noqa: E402
    AXIS,
    BASE,
    FOCAL,
    HEIGHT,
    RADIUS,
    fmt_rate,
    machine_lines,
    pixel_directions,
    run_times,
    summary,
    table,
    timed_compile,
)
from numpy_reference import textbook_intersect  # noqa: E402

import conefit  # noqa: E402


def make_cone(base, dtype):
    return conefit.Cone(
        jnp.asarray(base, dtype),
        jnp.asarray(AXIS, dtype),
        jnp.asarray(HEIGHT, dtype),
        jnp.asarray(RADIUS, dtype),
    )


def errors(z, z_ref, scale=None):
    """(max, RMS) of |z - z_ref| / scale (scale = z_ref by default) where both hit, and the
    number of rays where exactly one of them hits."""
    hit, hit_ref = np.isfinite(z) & (z > 0), np.isfinite(z_ref) & (z_ref > 0)
    both = hit & hit_ref
    denom = z_ref[both] if scale is None else scale
    e = np.abs(z[both].astype(np.float64) - z_ref[both]) / denom
    if e.size == 0:
        return float("nan"), float("nan"), int(np.sum(hit != hit_ref))
    return float(e.max()), float(np.sqrt(np.mean(e * e))), int(np.sum(hit != hit_ref))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument(
        "--repeats", type=int, default=20, help="timed calls per row (median and best reported)"
    )
    parser.add_argument(
        "--far", type=float, default=300.0, help="far-camera distance in cone sizes (h + r)"
    )
    args = parser.parse_args(argv)
    W, H, n = args.width, args.height, args.width * args.height

    rows, depth = [], {}
    numpy_rate = {}
    for dtype in (np.float32, np.float64):
        name = np.dtype(dtype).name
        d = pixel_directions(W, H, FOCAL, dtype)
        o = np.zeros_like(d)
        cone = make_cone(BASE, dtype)
        dj, oj = jnp.asarray(d), jnp.asarray(o)

        f_hit, c_hit = timed_compile(lambda c, o, d: conefit.intersect(c, o, d), cone, oj, dj)
        f_t, c_t = timed_compile(lambda c, o, d: conefit.intersect(c, o, d).t, cone, oj, dj)
        camera = conefit.Camera(
            jnp.asarray(FOCAL, dtype),
            jnp.asarray(FOCAL, dtype),
            jnp.asarray((W - 1) / 2, dtype),
            jnp.asarray((H - 1) / 2, dtype),
            W,
            H,
        )
        f_r, c_r = timed_compile(lambda c, cam: conefit.render_depth(c, cam), cone, camera)
        t0 = time.perf_counter()
        jax.block_until_ready(conefit.intersect(cone, oj, dj))
        c_direct = time.perf_counter() - t0

        for label, fn, fargs, ct in (
            ("conefit.intersect (Hit)", f_hit, (cone, oj, dj), c_hit),
            (
                "conefit.intersect (Hit), called directly",
                conefit.intersect,
                (cone, oj, dj),
                c_direct,
            ),
            ("conefit.intersect (.t only)", f_t, (cone, oj, dj), c_t),
            ("conefit.render_depth", f_r, (cone, camera), c_r),
        ):
            med, rate, best = summary(run_times(fn, *fargs, repeats=args.repeats), n)
            rows.append(
                [label, name, f"{ct:.2f}", f"{med * 1e3:.2f}", fmt_rate(rate), fmt_rate(best)]
            )
            rows[-1].append(label)  # placeholder for the ratio, filled below
        depth[("intersect", name)] = np.asarray(f_t(cone, oj, dj))
        depth[("render", name)] = np.asarray(f_r(cone, camera)).reshape(-1)

        np_fn = lambda o=o, d=d: textbook_intersect(BASE, AXIS, HEIGHT, RADIUS, o, d)  # noqa: E731
        med, rate, best = summary(run_times(np_fn, repeats=max(3, args.repeats // 4), warmup=1), n)
        numpy_rate[name] = rate
        rows.append(
            [
                "numpy textbook (numpy_reference.py)",
                name,
                "-",
                f"{med * 1e3:.2f}",
                fmt_rate(rate),
                fmt_rate(best),
                None,
            ]
        )
        depth[("numpy", name)] = np_fn()

    # Ratio column: rays/s at the median over the numpy path of the same dtype.
    for row in rows:
        rate = n / (float(row[3]) * 1e-3)
        row[6] = f"{rate / numpy_rate[row[1]]:.1f}x"

    ref = depth[("intersect", "float64")]
    acc = []
    for label, key in (
        ("conefit.intersect float32", ("intersect", "float32")),
        ("conefit.render_depth float32", ("render", "float32")),
        ("numpy textbook float32", ("numpy", "float32")),
        ("numpy textbook float64", ("numpy", "float64")),
        ("conefit.render_depth float64", ("render", "float64")),
    ):
        mx, rms, flips = errors(depth[key], ref)
        acc.append([label, f"{mx:.2e}", f"{rms:.2e}", str(flips)])
    n_hit = int(np.sum(np.isfinite(ref)))

    # Far camera: the same cone and image, `far` sizes away.
    size = HEIGHT + RADIUS
    dist = args.far * size
    # Lateral offsets kept, depth pushed out, focal length scaled: the same image, nearly
    # orthographic.
    scale = dist / BASE[2]
    far_base = (BASE[0], BASE[1], dist)
    far = {}
    for dtype in (np.float32, np.float64):
        name = np.dtype(dtype).name
        d = pixel_directions(W, H, FOCAL * scale, dtype)
        o = np.zeros_like(d)
        cone = make_cone(far_base, dtype)
        f_t = jax.jit(lambda c, o, d: conefit.intersect(c, o, d).t)
        far[("conefit", name)] = np.asarray(f_t(cone, jnp.asarray(o), jnp.asarray(d)))
        far[("numpy", name)] = textbook_intersect(far_base, AXIS, HEIGHT, RADIUS, o, d)
    far_ref = far[("conefit", "float64")]
    far_rows = []
    for label, key in (
        ("conefit.intersect float32", ("conefit", "float32")),
        ("numpy textbook float32", ("numpy", "float32")),
        ("numpy textbook float64", ("numpy", "float64")),
    ):
        mx, rms, flips = errors(far[key], far_ref, scale=size)
        far_rows.append([label, f"{mx:.2e}", f"{rms:.2e}", str(flips)])
    far_hit = int(np.sum(np.isfinite(far_ref)))

    out = [f"## bench_intersect: {W}x{H} rays ({n} rays), cone ~1 m away, {n_hit} rays hit", ""]
    out += machine_lines() + [
        f"- repeats: {args.repeats} (numpy: {max(3, args.repeats // 4)}), after 2 warm-up calls",
        "",
    ]
    out.append(
        table(
            (
                "path",
                "dtype",
                "compile s",
                "median ms",
                "rays/s (median)",
                "rays/s (best)",
                "vs numpy same dtype",
            ),
            rows,
        )
    )
    out += [
        "",
        "Depth error against conefit.intersect float64, |z - z64| / z64 over rays both hit:",
        "",
    ]
    out.append(table(("path", "max rel", "RMS rel", "hit/miss differs"), acc))
    out += [
        "",
        f"Far camera: the cone {args.far:g} sizes ({dist:.1f} m) away, f = {FOCAL * scale:.0f} px, "
        f"{far_hit} rays hit; |z - z64| / (h + r) against conefit float64:",
        "",
    ]
    out.append(table(("path", "max / size", "RMS / size", "hit/miss differs"), far_rows))

    f32 = {r[0]: r for r in rows if r[1] == "float32"}
    ratio = float(f32["conefit.intersect (Hit)"][6][:-1])
    rms32 = float(acc[0][2])
    far32 = float(far_rows[0][2])
    ratio_t = float(f32["conefit.intersect (.t only)"][6][:-1])
    ratio_r = float(f32["conefit.render_depth"][6][:-1])
    out += [
        "",
        "Targets:",
        f"- intersect float32 >= 5x numpy float32 rays/s: full Hit {ratio:.1f}x -> "
        f"{'met' if ratio >= 5 else 'NOT met'}; "
        f"t only (what numpy computes) {ratio_t:.1f}x -> {'met' if ratio_t >= 5 else 'NOT met'}; "
        f"render_depth {ratio_r:.1f}x -> {'met' if ratio_r >= 5 else 'NOT met'}",
        f"- float32 RMS depth error <= 1e-6 of the distance: {rms32:.2e} -> "
        f"{'met' if rms32 <= 1e-6 else 'NOT met'}",
        f"- far camera float32 RMS <= 1e-4 of the size: {far32:.2e} -> "
        f"{'met' if far32 <= 1e-4 else 'NOT met'}",
    ]
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
