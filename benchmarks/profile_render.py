"""Where the time of `render_depth` and `intersect` goes: measured experiments, not library code.

Every function below whose name starts with `experiment_` is a modified local copy of a piece
of conefit's render or intersect path, written here only to measure what a change to the
library would gain. None of it is used by conefit; the library is imported and timed as it is.

Sections (640x480, the scene of `bench_intersect.py`, float32 unless said):

1. render_depth against the same algebra with the pixel grid made inline (no
   `Camera.pixel_rays` / `_undistort`), and against a pixel grid whose no-distortion branch
   skips the implicit-function correction term; XLA's cost analysis (flops, bytes per pixel).
2. intersect: the full `Hit`, `.t` only, `(t, part)`, the three normal components unstacked,
   the parts materialised by a run-time `lax.cond` before stacking, and the same work split
   into two executables (t and part packed into one signed array by the first, normals from
   the hit point by the second).
3. render_soft_mask with its direction-search loop unrolled (over `_render._N_DIRECTIONS`
   sampled directions and the two tangents; it leaves out the ellipse normals and Newton
   steps of `_render.signed_distance`).
4. Threads and XLA flags: section 1's two main rows re-run in subprocesses pinned to one core
   (`taskset -c 0`) and with `XLA_FLAGS` variants.

Run: `python benchmarks/profile_render.py [--repeats 30]`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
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
    machine_lines,
    pixel_directions,
    run_times,
    table,
)

import conefit  # noqa: E402
from conefit._camera import _undistort  # noqa: E402
from conefit._intersect import (  # noqa: E402
    CAP,
    LATERAL,
    MISS,
    _add,
    _normalise,
    _scale,
    _split,
    _sub,
)
from conefit._intersect import cone_frame as _cone_frame  # noqa: E402
from conefit._intersect import dot as _dot  # noqa: E402
from conefit._intersect import intersect_soa as _intersect_soa  # noqa: E402
from conefit._render import _N_DIRECTIONS, _hits_along, _support  # noqa: E402
from conefit._render import camera_frame as _camera_frame  # noqa: E402
from conefit._render import silhouette as _silhouette  # noqa: E402

W, H = 640, 480


def scene(dtype):
    cone = conefit.Cone(
        jnp.asarray(BASE, dtype),
        jnp.asarray(AXIS, dtype),
        jnp.asarray(HEIGHT, dtype),
        jnp.asarray(RADIUS, dtype),
    )
    camera = conefit.Camera(
        jnp.asarray(FOCAL, dtype),
        jnp.asarray(FOCAL, dtype),
        jnp.asarray((W - 1) / 2, dtype),
        jnp.asarray((H - 1) / 2, dtype),
        W,
        H,
    )
    return cone, camera


# --- EXPERIMENTS: modified copies of the render path -------------------------------------------


def _grid(camera, dtype):
    u = jnp.arange(camera.width, dtype=dtype)[None, :]
    v = jnp.arange(camera.height, dtype=dtype)[:, None]
    return jnp.broadcast_arrays((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy)


def experiment_render_inline_grid(cone, camera):
    """render_depth with the ideal pixel grid made inline: no `_undistort` at all (valid only
    for a camera without distortion). Everything fuses into one loop over pixels."""
    dtype = camera.fx.dtype
    frame = _camera_frame(cone, camera, dtype)
    x, y = _grid(camera, dtype)
    t, _, part = _hits_along(frame, x, y, True)
    return jnp.where(part > 0, t, 0)


def experiment_render_cond_only(cone, camera):
    """render_depth whose pixel grid keeps the run-time `lax.cond` on `dist != 0` but whose
    no-distortion branch returns the grid as it is, without `_undistort`'s implicit-function
    correction `x - (dx - stop_gradient(dx))` (whose value is x, but which XLA evaluates)."""
    dtype = camera.fx.dtype
    frame = _camera_frame(cone, camera, dtype)
    xd, yd = _grid(camera, dtype)
    x, y = jax.lax.cond(
        jnp.any(camera.dist != 0), lambda a: _undistort(*a), lambda a: a[1:], (camera.dist, xd, yd)
    )
    t, _, part = _hits_along(frame, x, y, True)
    return jnp.where(part > 0, t, 0)


# --- EXPERIMENTS: modified copies of the intersect output ---------------------------------------


def experiment_t_part(cone, o, d):
    frame = _cone_frame(cone.base, cone.axis, cone.height, cone.radius)
    t, _, part = _intersect_soa(frame, _split(o), _split(d), True)
    return t, part


def experiment_unstacked(cone, o, d):
    """The same three outputs as `intersect`, the normal left as three arrays (no jnp.stack)."""
    frame = _cone_frame(cone.base, cone.axis, cone.height, cone.radius)
    return _intersect_soa(frame, _split(o), _split(d), True)


@jax.jit
def _packed(cone, o, d):
    # One output: +t on the lateral surface, -t on the cap, +inf on a miss.
    frame = _cone_frame(cone.base, cone.axis, cone.height, cone.radius)
    t, _, part = _intersect_soa(frame, _split(o), _split(d), True)
    return jnp.where(part == CAP, -t, t)


@jax.jit
def _unpack(cone, o, d, packed):
    # Part and outward normal from the hit point (apex frame), the Hit's layout.
    frame = _cone_frame(cone.base, cone.axis, cone.height, cone.radius)
    o, d = _split(o), _split(d)
    t = jnp.abs(packed)
    part = jnp.where(jnp.isinf(packed), MISS, jnp.where(packed < 0, CAP, LATERAL)).astype(jnp.int32)
    u = frame["u"]
    p = _add(_sub(o, frame["apex"]), _scale(jnp.where(part > 0, t, 0), d))
    radial = _sub(p, _scale(_dot(p, u), u))
    e = _normalise(radial, (0.0, 0.0, 0.0))
    n_lat = _add(_scale(frame["cos"], e), _scale(frame["sin"], u))
    n_lat = tuple(jnp.where(_dot(radial, radial) == 0, ui, ni) for ui, ni in zip(u, n_lat))
    normal = tuple(
        jnp.where(part == LATERAL, ni, jnp.where(part == CAP, -ui, 0)) for ni, ui in zip(n_lat, u)
    )
    return t, jnp.stack(normal, axis=-1), part


def experiment_cond_materialised(cone, o, d):
    """The Hit with its three parts materialised by a run-time `lax.cond` (whose outputs XLA
    cannot fuse into consumers; `optimization_barrier` is expanded away on CPU) before the
    normal is stacked to (N, 3). Traceable inside an outer jit."""
    frame = _cone_frame(cone.base, cone.axis, cone.height, cone.radius)
    out = _intersect_soa(frame, _split(o), _split(d), True)
    t, n, part = jax.lax.cond(
        cone.height > 0, lambda a: a, lambda a: jax.tree.map(jnp.zeros_like, a), out
    )
    return t, jnp.stack(n, axis=-1), part


def experiment_two_executables(cone, o, d):
    """The Hit computed by two separately compiled functions (not traceable as one jit)."""
    return _unpack(cone, o, d, _packed(cone, o, d))


# --- EXPERIMENT: the soft silhouette's search loop, unrolled ------------------------------------


def experiment_soft_mask(unroll):
    """render_soft_mask with a reduced `_signed_distance` (the `_N_DIRECTIONS` sampled
    directions and the two tangents, no ellipse normals or Newton steps) whose search
    `fori_loop` is unrolled `unroll` times: each step reads and writes two image-sized
    arrays, so the rolled loop is memory-bound; unrolled, XLA fuses `unroll` steps per pass."""

    def signed_distance(sil, px, py):
        dtype = px.dtype
        theta = jnp.arange(_N_DIRECTIONS, dtype=dtype) * (2 * jnp.pi / _N_DIRECTIONS)
        sampled = jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)
        tangents = jnp.where(sil["has_tangents"], sil["tangents"], sampled[:2])
        normals = jax.lax.stop_gradient(jnp.concatenate([sampled, tangents]))
        support = jax.lax.stop_gradient(_support(sil, normals))
        nx, ny = normals[:, 0], normals[:, 1]

        def body(k, carry):
            best, arg = carry
            f = nx[k] * px + ny[k] * py - support[k]
            better = f > best
            return jnp.where(better, f, best), jnp.where(better, k, arg)

        init = (jnp.full(px.shape, -jnp.inf, dtype), jnp.zeros(px.shape, jnp.int32))
        _, arg = jax.lax.fori_loop(
            0, normals.shape[0], body, jax.lax.stop_gradient(init), unroll=unroll
        )
        n_sel = jnp.concatenate([sampled, tangents])[arg]
        return n_sel[..., 0] * px + n_sel[..., 1] * py - _support(sil, n_sel)

    def soft_mask(cone, camera, sigma=1.0):
        dtype = camera.fx.dtype
        sil = _silhouette(cone, camera, dtype)
        x, y = camera.pixel_rays(dtype)
        px, py = camera.fx * x + camera.cx, camera.fy * y + camera.cy
        soft = jax.nn.sigmoid(-signed_distance(sil, px, py) / sigma)
        hard = conefit.render_mask(cone, camera).astype(dtype)
        return jnp.where(sil["in_front"], soft, hard)

    return soft_mask


# --- measurement ---------------------------------------------------------------------------------


def ms(fn, *args, repeats):
    times = run_times(fn, *args, repeats=repeats)
    return 1e3 * float(np.median(times)), 1e3 * min(times)


def cost(fn, *args):
    c = jax.jit(fn).lower(*args).compile().cost_analysis()
    c = c[0] if isinstance(c, list) else c
    n = W * H
    return c.get("flops", float("nan")) / n, c.get("bytes accessed", float("nan")) / n


def section_render(repeats):
    rows = []
    for dtype in (np.float32, np.float64):
        cone, camera = scene(dtype)
        ref = np.asarray(jax.jit(conefit.render_depth)(cone, camera))
        for label, fn in (
            ("conefit.render_depth (library)", conefit.render_depth),
            (
                "EXPERIMENT: pixel grid with cond, no implicit correction",
                experiment_render_cond_only,
            ),
            ("EXPERIMENT: pixel grid inline (no undistort)", experiment_render_inline_grid),
        ):
            f = jax.jit(fn)
            same = np.array_equal(np.asarray(f(cone, camera)), ref)
            med, best = ms(f, cone, camera, repeats=repeats)
            flops, nbytes = cost(fn, cone, camera)
            rows.append(
                [
                    label,
                    np.dtype(dtype).name,
                    f"{med:.2f}",
                    f"{best:.2f}",
                    f"{W * H / best / 1e3:.0f} M",
                    f"{flops:.0f}",
                    f"{nbytes:.0f}",
                    "yes" if same else "NO",
                ]
            )
    return table(
        (
            "path",
            "dtype",
            "median ms",
            "best ms",
            "rays/s (best)",
            "XLA flops/px",
            "XLA bytes/px",
            "bit-identical",
        ),
        rows,
    )


def section_intersect(repeats):
    rows = []
    dtype = np.float32
    cone, _ = scene(dtype)
    d = jnp.asarray(pixel_directions(W, H, FOCAL, dtype))
    o = jnp.zeros_like(d)
    ref = jax.jit(conefit.intersect)(cone, o, d)
    for label, fn, jit in (
        ("conefit.intersect -> Hit (t, normal (N, 3), part)", conefit.intersect, True),
        (
            "conefit.intersect(...).t only (XLA drops the rest)",
            lambda c, o, d: conefit.intersect(c, o, d).t,
            True,
        ),
        ("EXPERIMENT: (t, part) only", experiment_t_part, True),
        ("EXPERIMENT: t, normal as 3 arrays, part (no stack)", experiment_unstacked, True),
        (
            "EXPERIMENT: parts materialised by a run-time cond, then stacked",
            experiment_cond_materialised,
            True,
        ),
        ("EXPERIMENT: two executables (packed t, then normal)", experiment_two_executables, False),
    ):
        f = jax.jit(fn) if jit else fn
        out = f(cone, o, d)
        t = (
            out.t
            if isinstance(out, conefit.Hit)
            else (out if not isinstance(out, tuple) else out[0])
        )
        same_t = np.array_equal(np.asarray(t), np.asarray(ref.t))
        med, best = ms(f, cone, o, d, repeats=repeats)
        rows.append(
            [
                label,
                f"{med:.2f}",
                f"{best:.2f}",
                f"{W * H / best / 1e3:.1f} M",
                "yes" if same_t else "NO",
            ]
        )
    hit2 = experiment_two_executables(cone, o, d)
    dn = float(np.abs(np.asarray(hit2[1]) - np.asarray(ref.normal)).max())
    return table(
        (
            "path (float32, 640x480 rays as (N, 3))",
            "median ms",
            "best ms",
            "rays/s (best)",
            "t bit-identical",
        ),
        rows,
    ), dn


def section_soft(repeats):
    rows = []
    for dtype in (np.float32, np.float64):
        cone, camera = scene(dtype)
        ref = np.asarray(jax.jit(conefit.render_soft_mask)(cone, camera))
        for label, fn in (
            ("conefit.render_soft_mask (library)", conefit.render_soft_mask),
            ("EXPERIMENT: search loop unroll=8", experiment_soft_mask(8)),
            (
                f"EXPERIMENT: search loop fully unrolled ({_N_DIRECTIONS + 2})",
                experiment_soft_mask(_N_DIRECTIONS + 2),
            ),
        ):
            t0 = time.perf_counter()
            # A fresh wrapper, so the library's row compiles anew instead of hitting jit's cache.
            f = jax.jit(lambda c, k, fn=fn: fn(c, k)).lower(cone, camera).compile()
            ct = time.perf_counter() - t0
            same = np.array_equal(np.asarray(f(cone, camera)), ref)
            med, best = ms(f, cone, camera, repeats=max(5, repeats // 3))
            rows.append(
                [
                    label,
                    np.dtype(dtype).name,
                    f"{ct:.2f}",
                    f"{med:.2f}",
                    f"{best:.2f}",
                    "yes" if same else "NO",
                ]
            )
    return table(
        ("path (640x480)", "dtype", "compile s", "median ms", "best ms", "bit-identical"), rows
    )


def single(repeats):
    """Subprocess mode: time the two main render rows, print JSON."""
    cone, camera = scene(np.float32)
    out = {}
    for label, fn in (("library", conefit.render_depth), ("inline", experiment_render_inline_grid)):
        out[label] = ms(jax.jit(fn), cone, camera, repeats=repeats)
    print(json.dumps(out))


def section_threads(repeats):
    variants = [
        ("default (2 cores)", [], ""),
        ("taskset -c 0 (1 core)", ["taskset", "-c", "0"], ""),
        ("XLA_FLAGS=--xla_cpu_multi_thread_eigen=false", [], "--xla_cpu_multi_thread_eigen=false"),
        ("XLA_FLAGS=--xla_cpu_enable_fast_math=true", [], "--xla_cpu_enable_fast_math=true"),
        ("XLA_FLAGS=--xla_cpu_prefer_vector_width=256", [], "--xla_cpu_prefer_vector_width=256"),
    ]
    rows = []
    for label, prefix, flags in variants:
        if prefix and shutil.which(prefix[0]) is None:
            continue
        env = dict(os.environ, XLA_FLAGS=flags)
        cmd = prefix + [sys.executable, __file__, "--single", "--repeats", str(repeats)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            rows.append([label, "failed: " + res.stderr.strip().splitlines()[-1][:80], "", "", ""])
            continue
        r = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(
            [
                label,
                f"{r['library'][0]:.2f}",
                f"{r['library'][1]:.2f}",
                f"{r['inline'][0]:.2f}",
                f"{r['inline'][1]:.2f}",
            ]
        )
    return table(
        (
            "variant",
            "render_depth median ms",
            "best ms",
            "inline-grid experiment median ms",
            "best ms",
        ),
        rows,
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.single:
        single(args.repeats)
        return 0
    out = ["## profile_render: experiments on the render and intersect paths (640x480)", ""]
    out += machine_lines() + [
        f"- repeats: {args.repeats} after 2 warm-up calls",
        "",
        "### 1. render_depth and its pixel grid",
        "",
    ]
    out.append(section_render(args.repeats))
    tab, dn = section_intersect(args.repeats)
    out += [
        "",
        "### 2. intersect: the cost of the (N, 3) normal",
        "",
        tab,
        "",
        f"Two-executable normals differ from the library's by at most {dn:.1e} "
        "(float32; from the rounded hit point).",
        "",
    ]
    out += ["### 3. render_soft_mask: the search loop", "", section_soft(args.repeats), ""]
    out += [
        "### 4. threads and XLA flags (float32 render_depth, subprocesses)",
        "",
        section_threads(args.repeats),
    ]
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
