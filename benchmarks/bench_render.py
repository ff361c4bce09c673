"""Benchmark conefit's renderers against Open3D's RaycastingScene on meshed cones.

The scene of `bench_intersect.py` (f = 500 px, cone ~1 m away, lateral surface and cap in
view). Reported, all in the same run:

- `conefit.render_depth` at 640x480 and 1280x960, float32 and float64; `render_mask` and
  `render_soft_mask` at 640x480: compile time, then rays/s (pixels/s) at the median and best
  of `--repeats` calls after two warm-ups, `block_until_ready`;
- each render at 640x480 also called directly, as a user calls it without a `jax.jit` of their
  own (the first call's time, compile included, in the compile column);
- the seed's textbook intersection in vectorised numpy float32 (`numpy_reference.py`) on the
  same rays, and the same intersection written in the cone's local frame, structure of arrays
  (`local_frame_intersect`): the baselines of the "render_depth float32 >= 8x numpy" target;
- a cone filling the frame (5x the size, its base 0.3 m lower) at 640x480 float32 with its own
  local-frame numpy baseline: the renders skip the row blocks outside the cone's image, and
  here there are none;
- Open3D (optional: skipped with a note if it does not import): `TriangleMesh.create_cone`
  at resolution 16 (split 1), 1024 (split 1 and 8) and 4096 (split 8), moved to the same
  pose, cast with `RaycastingScene.cast_rays` on the same rays ((N, 6) float32, direction
  (x, y, 1), so depth = t_hit); setup time (mesh, scene, BVH build on the first cast) then
  rays/s, and the depth error against conefit float64 on pixels both hit, plus the number of
  pixels whose hit/miss differs (the polygonal silhouette).

Targets: conefit float32 render_depth at 640x480 more rays/s than Open3D's best
configuration at 1024 segments, with lower depth error than Open3D at 4096 segments;
render_depth float32 >= 8x the numpy float32 path; render_soft_mask float32 >= 8x the
numpy + OpenCV soft mask.

Run: `python benchmarks/bench_render.py [--repeats 20] [--no-open3d]`.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import cv2  # noqa: E402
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
    unit,
)
from numpy_reference import local_frame_intersect, textbook_intersect  # noqa: E402

import conefit  # noqa: E402


def make_scene(W, H, dtype):
    f = FOCAL * W / 640  # the same field of view at every resolution
    cone = conefit.Cone(
        jnp.asarray(BASE, dtype),
        jnp.asarray(AXIS, dtype),
        jnp.asarray(HEIGHT, dtype),
        jnp.asarray(RADIUS, dtype),
    )
    camera = conefit.Camera(
        jnp.asarray(f, dtype),
        jnp.asarray(f, dtype),
        jnp.asarray((W - 1) / 2, dtype),
        jnp.asarray((H - 1) / 2, dtype),
        W,
        H,
    )
    return cone, camera, f


def depth_errors(z, z_ref):
    """(RMS m, max m, RMS relative to depth, pixels whose hit/miss differs); z = 0 or inf is a
    miss."""
    hit = np.isfinite(z) & (z > 0)
    hit_ref = np.isfinite(z_ref) & (z_ref > 0)
    both = hit & hit_ref
    e = z[both].astype(np.float64) - z_ref[both]
    rel = e / z_ref[both]
    return (
        float(np.sqrt(np.mean(e * e))),
        float(np.abs(e).max()),
        float(np.sqrt(np.mean(rel * rel))),
        int(np.sum(hit != hit_ref)),
    )


def rotation_from_z(axis):
    """A rotation taking +z to the unit `axis` (Rodrigues about z x axis)."""
    a = unit(axis)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, a), float(z @ a)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def open3d_rows(directions, z_ref, repeats):
    """Time Open3D's RaycastingScene on the meshed cone; returns (rows, note)."""
    try:
        import open3d as o3d
    except Exception as e:  # ImportError, or OSError for a missing system library
        return [], f"Open3D skipped: `import open3d` failed ({type(e).__name__}: {e})."
    rays = np.concatenate([np.zeros_like(directions), directions], axis=1).astype(np.float32)
    rays_t = o3d.core.Tensor(rays)
    rows = []
    for resolution, split in ((16, 1), (1024, 1), (1024, 8), (4096, 8)):
        t0 = time.perf_counter()
        mesh = o3d.geometry.TriangleMesh.create_cone(RADIUS, HEIGHT, resolution, split)
        # create_cone: base disc centred at the origin in z = 0, apex at (0, 0, height).
        mesh.rotate(rotation_from_z(AXIS), center=(0.0, 0.0, 0.0))
        mesh.translate(np.asarray(BASE, np.float64))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        z = scene.cast_rays(rays_t)["t_hit"].numpy()  # builds the BVH
        setup = time.perf_counter() - t0
        times = run_times(
            lambda scene=scene: scene.cast_rays(rays_t)["t_hit"].numpy(), repeats=repeats, warmup=1
        )
        rms, mx, rel, flips = depth_errors(z, z_ref)
        label = (
            f"Open3D cast_rays, resolution {resolution}, split {split} "
            f"({np.asarray(mesh.triangles).shape[0]} triangles)"
        )
        extra = dict(rms=rms, max=mx, rel=rel, flips=flips)
        rows.append(timing_row(label, "float32", setup, times, rays.shape[0], **extra))
    return (
        rows,
        f"Open3D {o3d.__version__} (its own thread pool; "
        f"all {len(__import__('os').sched_getaffinity(0))} cores).",
    )


def timing_row(label, dtype, setup, times, n, **extra):
    """A row of the table: median and best rays/s of `times` over `n` rays, and `extra`."""
    med, rate, best = summary(times, n)
    return dict(label=label, dtype=dtype, setup=setup, med=med, rate=rate, best=best, n=n, **extra)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--repeats", type=int, default=20, help="timed calls per row (median and best reported)"
    )
    parser.add_argument("--no-open3d", action="store_true", help="skip the Open3D rows")
    args = parser.parse_args(argv)

    rows, ref, numpy_rate, local_rate = [], {}, {}, {}
    for W, H in ((320, 240), (640, 480), (1280, 960)):
        n = W * H
        depth = {}
        for dtype in (np.float32, np.float64):
            name = np.dtype(dtype).name
            cone, camera, f = make_scene(W, H, dtype)
            fns = [("render_depth", conefit.render_depth)]
            if W == 640:
                fns += [
                    ("render_mask", conefit.render_mask),
                    ("render_soft_mask", conefit.render_soft_mask),
                ]
            for label, fn in fns:
                compiled, ct = timed_compile(fn, cone, camera)
                times = run_times(compiled, cone, camera, repeats=args.repeats)
                rows.append(timing_row(f"conefit.{label} {W}x{H}", name, ct, times, n))
                if label == "render_depth":
                    depth[name] = np.asarray(compiled(cone, camera), np.float64).reshape(-1)
                    rows[-1]["depth"] = depth[name]
                if W == 640:
                    # The public call as a user makes it, without a jax.jit of their own.
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(cone, camera))
                    first = time.perf_counter() - t0
                    times = run_times(fn, cone, camera, repeats=args.repeats)
                    direct = f"conefit.{label} {W}x{H}, called directly"
                    rows.append(timing_row(direct, name, first, times, n))
        # The numpy baseline on the same rays (float32).
        d = pixel_directions(W, H, f, np.float32)
        o = np.zeros_like(d)
        for label, impl, rates in (
            ("numpy textbook", textbook_intersect, numpy_rate),
            ("numpy local frame", local_frame_intersect, local_rate),
        ):
            np_fn = lambda o=o, d=d, impl=impl: impl(BASE, AXIS, HEIGHT, RADIUS, o, d)  # noqa: E731
            times = run_times(np_fn, repeats=max(3, args.repeats // 4), warmup=1)
            rows.append(timing_row(f"{label} {W}x{H}", "float32", None, times, n, depth=np_fn()))
            rates[W] = rows[-1]["rate"]
        if W == 640:
            # The soft mask as numpy + OpenCV code would make it: the textbook hard mask, its
            # signed distance from two distance transforms, a sigmoid (sigma = 1 px).
            def np_soft(o=o, d=d, H=H, W=W):
                hit = (
                    np.isfinite(textbook_intersect(BASE, AXIS, HEIGHT, RADIUS, o, d))
                    .reshape(H, W)
                    .astype(np.uint8)
                )
                sd = cv2.distanceTransform(1 - hit, cv2.DIST_L2, 5) - cv2.distanceTransform(
                    hit, cv2.DIST_L2, 5
                )
                return 1 / (1 + np.exp(np.clip(sd, -80, 80).astype(np.float32)))

            times = run_times(np_soft, repeats=max(3, args.repeats // 4), warmup=1)
            rows.append(timing_row("numpy+OpenCV soft mask 640x480", "float32", None, times, n))
            soft_rate = rows[-1]["rate"]
        ref[W] = depth["float64"]
        for row in rows:
            if "depth" in row and row.get("n") == n:
                row["rms"], row["max"], row["rel"], row["flips"] = depth_errors(
                    row.pop("depth"), ref[W]
                )

    # A cone that fills the frame (the scene's cone 5x the size, its base 0.3 m lower): the
    # renders skip the rows outside the cone's image, here none, so this is the per-ray rate.
    fill_rows = []
    cone, camera, f = make_scene(640, 480, np.float32)
    big = (np.asarray(BASE) + (0.0, 0.3, 0.0), AXIS, 5 * HEIGHT, 5 * RADIUS)
    cone = conefit.Cone(*(jnp.asarray(x, np.float32) for x in big))
    compiled, ct = timed_compile(conefit.render_depth, cone, camera)
    times = run_times(compiled, cone, camera, repeats=args.repeats)
    hits = np.asarray(compiled(cone, camera)) > 0
    rows_hit, pixels_hit = int(hits.any(axis=1).sum()), int(hits.sum())
    fill_rows.append(timing_row("conefit.render_depth 640x480", "float32", ct, times, 640 * 480))
    d = pixel_directions(640, 480, f, np.float32)
    np_fn = lambda d=d: local_frame_intersect(*big, np.zeros_like(d), d)  # noqa: E731
    times = run_times(np_fn, repeats=max(3, args.repeats // 4), warmup=1)
    fill_rows.append(timing_row("numpy local frame 640x480", "float32", None, times, 640 * 480))
    fill_ratio = fill_rows[0]["rate"] / fill_rows[1]["rate"]

    o3d_rows, note = ([], "Open3D skipped (--no-open3d).")
    if not args.no_open3d:
        _, _, f = make_scene(640, 480, np.float32)
        o3d_rows, note = open3d_rows(
            pixel_directions(640, 480, f, np.float32), ref[640], args.repeats
        )

    def fmt(row):
        err = "-" if "rms" not in row else f"{row['rms']:.2e}"
        mx = "-" if "max" not in row else f"{row['max']:.2e}"
        flips = "-" if "flips" not in row else str(row["flips"])
        n = row.get("n", 640 * 480)
        size = {320 * 240: 320, 640 * 480: 640, 1280 * 960: 1280}[n]
        ratio = row["rate"] / numpy_rate[size]
        local = row["rate"] / local_rate[size]
        return [
            row["label"],
            row["dtype"],
            "-" if row["setup"] is None else f"{row['setup']:.2f}",
            f"{row['med'] * 1e3:.2f}",
            fmt_rate(row["rate"]),
            fmt_rate(row["best"]),
            f"{ratio:.1f}x",
            f"{local:.1f}x",
            err,
            mx,
            flips,
        ]

    out = [
        "## bench_render: cone ~1 m away, f = 500 px at 640x480 (same field of view at 1280x960)",
        "",
    ]
    out += machine_lines() + [
        f"- repeats: {args.repeats} (numpy: {max(3, args.repeats // 4)}) after warm-up; {note}",
        "",
    ]
    out.append(
        table(
            (
                "path",
                "dtype",
                "compile / setup s",
                "median ms",
                "rays/s (median)",
                "rays/s (best)",
                "vs numpy textbook f32",
                "vs numpy local frame f32",
                "depth RMS m",
                "depth max m",
                "hit/miss differs",
            ),
            [fmt(r) for r in rows + o3d_rows],
        )
    )
    out += [
        "",
        "Depth errors are against conefit.render_depth float64 at the same size, "
        "on pixels both hit.",
        "",
        f"The cone filling the frame (5x the size, height {5 * HEIGHT:g} m, radius "
        f"{5 * RADIUS:g} m, its base 0.3 m lower): its image on {rows_hit} of the 480 rows and "
        f"{pixels_hit} of the 307200 pixels, so that the renders skip no block of rows.",
        "",
    ]
    out.append(
        table(
            ("path", "dtype", "compile / setup s", "median ms", "rays/s (median)", "vs numpy"),
            [
                [
                    r["label"],
                    r["dtype"],
                    "-" if r["setup"] is None else f"{r['setup']:.2f}",
                    f"{r['med'] * 1e3:.2f}",
                    fmt_rate(r["rate"]),
                    f"{r['rate'] / fill_rows[1]['rate']:.1f}x",
                ]
                for r in fill_rows
            ],
        )
    )
    out.append("")

    r32 = next(
        r for r in rows if r["label"] == "conefit.render_depth 640x480" and r["dtype"] == "float32"
    )
    ratio = r32["rate"] / numpy_rate[640]
    local = r32["rate"] / local_rate[640]
    out.append("Targets:")
    out.append(
        f"- render_depth float32 640x480 >= 8x numpy float32: {ratio:.1f}x the textbook path, "
        f"{local:.1f}x the local-frame one -> {'met' if local >= 8 else 'NOT met'} "
        f"(against the local frame); the cone filling the frame {fill_ratio:.1f}x -> "
        f"{'met' if fill_ratio >= 8 else 'NOT met'}"
    )
    for label in ("render_depth", "render_mask", "render_soft_mask"):
        for dtype in ("float32", "float64"):
            jitted = [
                r for r in rows if r["label"] == f"conefit.{label} 640x480" and r["dtype"] == dtype
            ]
            direct = [
                r
                for r in rows
                if r["label"] == f"conefit.{label} 640x480, called directly" and r["dtype"] == dtype
            ]
            if jitted and direct:
                q = direct[0]["med"] / jitted[0]["med"]
                out.append(
                    f"- {label} {dtype} 640x480 called directly <= 1.5x the time inside a jax.jit: "
                    f"{q:.2f}x -> {'met' if q <= 1.5 else 'NOT met'}"
                )
    s32 = next(
        r
        for r in rows
        if r["label"] == "conefit.render_soft_mask 640x480" and r["dtype"] == "float32"
    )
    sratio = s32["rate"] / soft_rate
    out.append(
        f"- render_soft_mask float32 640x480 >= 8x the numpy+OpenCV soft mask (hard mask, distance "
        f"transforms, sigmoid): {sratio:.1f}x -> {'met' if sratio >= 8 else 'NOT met'}"
    )
    if o3d_rows:
        best1024 = max(
            (r for r in o3d_rows if "resolution 1024" in r["label"]), key=lambda r: r["rate"]
        )
        r4096 = next(r for r in o3d_rows if "resolution 4096" in r["label"])
        faster = r32["rate"] > best1024["rate"]
        out.append(
            "- render_depth float32 rays/s > Open3D's best at 1024 segments "
            f"({fmt_rate(best1024['rate'])}): "
            f"{fmt_rate(r32['rate'])} -> {'met' if faster else 'NOT met'} "
            f"({r32['rate'] / best1024['rate']:.2f}x)"
        )
        better = r32["rms"] < r4096["rms"]
        out.append(
            f"- render_depth float32 depth RMS < Open3D at 4096 segments ({r4096['rms']:.2e} m): "
            f"{r32['rms']:.2e} m -> {'met' if better else 'NOT met'}"
        )
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
