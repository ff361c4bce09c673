"""`conefit.fit_depth` on depth that another renderer drew: the cone as a triangle mesh.

bench_fit's two 640x480 scenes (f = 500, the cone ~1 m away, cap hidden and cap visible) are
rendered as meshes of N = 20 (Open3D's `create_cone` default), 64, 256 and 1024 facets around:
N triangles from the apex to a regular N-gon inscribed in the rim (vertices on the true cone)
and N closing the base. With Open3D importable (`open3d.t.geometry.RaycastingScene`, rays
through pixel centres by OpenCV's convention) it renders them; otherwise the float64 numpy
ray-triangle test of `tests/helpers.py` (`mesh_depth`) does (the renderer is named in the
output). The two build the same kind of mesh but start the polygon at other angles about the
axis, so their images differ where the facets' edges fall (20 facets: 23 and 109 pixels of
the silhouette, depths by up to 12 and 29 mm at grazing pixels; 256 facets: no pixel,
0.3 mm). The facets depart from the cone by up to delta = r (1 - cos(pi / N)) (1.85 mm for
N = 20, r = 0.15 m), smoothly within each facet, so the image's own noise estimate (second
differences) sees none of it.

With Open3D, the 1024-facet meshes are also cast through the rays of Open3D's own
`create_rays_pinhole`, which centres pixel u at u + 0.5, and fitted with the same K and with
cx, cy - 0.5.

Each image is fitted from no guess in float32, noise-free and with 1 mm Gaussian noise
(`numpy.random.default_rng([5, N])`), with `noise=None` (estimated from the image); the
noise-free ones again with `noise=delta`, the facets' own error. Errors are against the true
cone the mesh was built on.

Run: `python benchmarks/bench_mesh.py [--results benchmarks/RESULTS.md]`; about 2 minutes on 2
cores.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import bench_fit  # noqa: E402
import bench_init  # noqa: E402

import conefit  # noqa: E402

FACETS = (20, 64, 256, 1024)
NOISE = 1e-3


def open3d_depth(cone, cam, facets, rays=None):
    """z-depth of `cone` as an Open3D mesh of `facets` facets, or None without Open3D; `rays`:
    Open3D's to cast (default: cam's through pixel centres by OpenCV's convention)."""
    try:
        import open3d as o3d
    except (ImportError, OSError):
        return None
    base, axis = np.asarray(cone.base, np.float64), bench_fit.unit(cone.axis)
    mesh = o3d.geometry.TriangleMesh.create_cone(
        radius=float(cone.radius), height=float(cone.height), resolution=facets, split=1
    )
    # Open3D's cone: base disc about the origin in the z = 0 plane, apex at (0, 0, height).
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, axis), float(z @ axis)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    rot = np.diag([1.0, -1.0, -1.0]) if 1 + c < 1e-12 else np.eye(3) + vx + vx @ vx / (1 + c)
    vertices = np.asarray(mesh.vertices) @ rot.T + base
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)),
        o3d.core.Tensor(np.asarray(mesh.triangles).astype(np.uint32)),
    )
    if rays is not None:
        hit = scene.cast_rays(rays)["t_hit"].numpy()  # directions with camera z = 1: z-depth
        return np.where(np.isfinite(hit), hit, 0.0), f"Open3D {o3d.__version__} RaycastingScene"
    R, t = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
    u, w = np.meshgrid(
        np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64)
    )
    d_cam = np.stack(
        [(u - float(cam.cx)) / float(cam.fx), (w - float(cam.cy)) / float(cam.fy), np.ones_like(u)],
        -1,
    )
    d = d_cam @ R  # R^T d_cam: camera z = 1 along each ray, so t_hit is z-depth
    o = np.broadcast_to(-R.T @ t, d.shape)
    rays = np.concatenate([o, d], -1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(cam.height, cam.width)
    return np.where(np.isfinite(hit), hit, 0.0), f"Open3D {o3d.__version__} RaycastingScene"


def open3d_pinhole_rows(cam):
    """bench_fit's cones as 1024-facet Open3D meshes, noise-free, through the rays of Open3D's
    own `create_rays_pinhole` with cam's K: fitted with that K, and with cx, cy - 0.5 (that
    function centres pixel u at u + 0.5; OpenCV and conefit at u). None without Open3D."""
    try:
        import open3d as o3d
    except (ImportError, OSError):
        return None
    K = np.array(
        [[float(cam.fx), 0, float(cam.cx)], [0, float(cam.fy), float(cam.cy)], [0, 0, 1.0]]
    )
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)), cam.width, cam.height
    )
    rows = []
    for cap in ("hidden", "visible"):
        truth = bench_fit.truth(cap)
        depth = open3d_depth(truth, cam, 1024, rays)[0]
        for label, shift in (("K as given", 0.0), ("cx - 0.5, cy - 0.5", 0.5)):
            c = conefit.Camera(
                cam.fx, cam.fy, float(cam.cx) - shift, float(cam.cy) - shift, cam.width, cam.height
            )
            fit = conefit.fit_depth(depth.astype(np.float32), c)
            apex, axis, dh, dr = errors(fit, truth)
            rows.append(
                (
                    cap,
                    label,
                    "yes" if fit.converged else "no",
                    f"{apex:.3f}",
                    f"{axis:.4f}",
                    f"{dh:+.3f}",
                    f"{dr:+.3f}",
                    f"{1e3 * float(fit.rms):.4f}",
                )
            )
            print(" | ".join(rows[-1]), flush=True)
    return rows


def numpy_depth(cone, cam, facets):
    from tests.helpers import mesh_depth

    depth = mesh_depth(
        np.asarray(cone.base),
        np.asarray(cone.axis),
        float(cone.height),
        float(cone.radius),
        float(cam.fx),
        float(cam.fy),
        float(cam.cx),
        float(cam.cy),
        cam.width,
        cam.height,
        np.asarray(cam.R),
        np.asarray(cam.t),
        facets,
    )
    return depth, "numpy ray-triangle tests (tests/helpers.py `mesh_depth`)"


def errors(fit, truth):
    c = fit.cone
    axis = math.degrees(
        math.acos(min(1.0, abs(float(bench_fit.unit(c.axis) @ bench_fit.unit(truth.axis)))))
    )
    return (
        1e3 * float(np.linalg.norm(np.asarray(c.apex) - np.asarray(truth.apex))),
        axis,
        1e3 * (float(c.height) - float(truth.height)),
        1e3 * (float(c.radius) - float(truth.radius)),
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", help="markdown file to write the section into")
    parser.add_argument(
        "--numpy", action="store_true", help="render with numpy even if Open3D is importable"
    )
    args = parser.parse_args(argv)
    t_start = time.time()
    cam = bench_fit.camera("640x480")
    rows, renderers = [], set()
    for cap in ("hidden", "visible"):
        truth = bench_fit.truth(cap)
        for facets in FACETS:
            out = None if args.numpy else open3d_depth(truth, cam, facets)
            clean, renderer = out if out is not None else numpy_depth(truth, cam, facets)
            renderers.add(renderer)
            delta = float(truth.radius) * (1 - math.cos(math.pi / facets))
            hit = clean > 0
            noisy = np.where(
                hit, clean + np.random.default_rng([5, facets]).normal(0, NOISE, clean.shape), 0.0
            )
            for label, depth, noise in (
                ("none", clean, None),
                ("none", clean, delta),
                ("1 mm", noisy, None),
            ):
                fit = conefit.fit_depth(depth.astype(np.float32), cam, noise=noise)
                apex, axis, dh, dr = errors(fit, truth)
                given = "estimated" if noise is None else f"{1e3 * noise:.3g} mm (delta)"
                msg = fit.message if len(fit.message) < 70 else fit.message[:67] + "..."
                rows.append(
                    (
                        cap,
                        facets,
                        f"{1e3 * delta:.3g}",
                        int(hit.sum()),
                        label,
                        given,
                        "yes" if fit.converged else "no",
                        f"{apex:.3f}",
                        f"{axis:.4f}",
                        f"{dh:+.3f}",
                        f"{dr:+.3f}",
                        f"{1e3 * float(fit.rms):.3f}",
                        msg,
                    )
                )
                print(" | ".join(str(x) for x in rows[-1]), flush=True)
    pinhole = None if args.numpy else open3d_pinhole_rows(cam)
    wall = time.time() - t_start
    lines = [
        "## Depth from another renderer: the cone as a triangle mesh (`benchmarks/bench_mesh.py`)",
        "",
    ]
    command = ["benchmarks/bench_mesh.py"] + (argv if argv is not None else sys.argv[1:])
    lines += bench_init.machine_lines(command) + [
        f"- renderer: {', '.join(sorted(renderers))}",
        f"- wall time {wall / 60:.1f} min",
        "",
    ]
    lines += [
        "Scenes, meshes and noise: the docstring of `benchmarks/bench_mesh.py`. "
        "delta = r (1 - cos(pi / N)), the "
        "facets' largest departure from the cone; `noise` is what the fit is judged against "
        "(estimated: "
        "from the image's second differences). Errors against the true cone, mm (axis: degrees).",
        "",
    ]
    lines.append(
        bench_init.table(
            (
                "cap",
                "facets N",
                "delta mm",
                "pixels",
                "depth noise",
                "`noise`",
                "converged",
                "apex err",
                "axis err deg",
                "h err",
                "r err",
                "rms mm",
                "message",
            ),
            rows,
        )
    )
    if pinhole:
        lines += [
            "",
            "Pixel centres: the 1024-facet meshes, noise-free, through the rays of Open3D's own "
            "`RaycastingScene.create_rays_pinhole(K, I, 640, 480)`, "
            "which centres pixel u at u + 0.5 "
            "(OpenCV and conefit: at u), fitted with that K and with cx, cy - 0.5:",
            "",
        ]
        lines.append(
            bench_init.table(
                (
                    "cap",
                    "camera given to fit_depth",
                    "converged",
                    "apex err",
                    "axis err deg",
                    "h err",
                    "r err",
                    "rms mm",
                ),
                pinhole,
            )
        )
    text = "\n".join(lines)
    print(text)
    if args.results:
        bench_init.replace_section(args.results, "bench_mesh", text)


if __name__ == "__main__":
    main()
