"""`conefit render` and `conefit demo`."""

from __future__ import annotations

import sys

import numpy as np

import conefit

from ._cli_fitters import fit_record, load_fit_depth
from ._cli_options import FIELDS, UsageError, non_negative, positive
from ._cli_report import fit_summary, format_value
from ._io import check_outputs, write_all
from ._io_camera import read_camera
from ._io_cone import cone_to_dict, read_cone
from ._io_images import write_depth, write_mask
from ._overlay import render_images, write_overlay


def _add_noise(depth: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """`depth` (metres, 0 invalid) plus N(0, sigma^2) on the valid pixels only.

    One draw per pixel of the whole image, so a pixel's noise does not depend on which others
    are valid. A noisy depth <= 0 would read back as invalid or negative: an error.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if sigma == 0:
        return depth
    valid = depth > 0
    noise = np.random.default_rng(seed).normal(0.0, sigma, depth.shape)
    noisy = np.where(valid, depth + noise, 0.0)
    bad = valid & (noisy <= 0)
    if np.any(bad):
        raise UsageError(
            f"--noise {sigma:g} m pushes {int(bad.sum())} valid depths to <= 0; "
            "use a smaller --noise"
        )
    return noisy


def _depth_summary(depth: np.ndarray) -> tuple[int, str]:
    """The number of valid pixels, and their depth range as text."""
    valid = depth > 0
    count = int(valid.sum())
    if count == 0:
        return 0, "no depth"
    return count, f"depth {depth[valid].min():.4f}..{depth[valid].max():.4f} m"


def cmd_render(args) -> int:
    """`conefit render`: a cone's depth image (and mask), with noise where asked."""
    scale = positive("--depth-scale", args.depth_scale)
    sigma = non_negative("--noise", args.noise)
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    check_outputs({"--depth": args.depth, "--mask": args.mask}, [args.camera, args.cone])
    camera = read_camera(args.camera)
    cone = read_cone(args.cone)

    depth, mask = render_images(cone, camera, capped=not args.open)
    depth = _add_noise(depth, sigma, args.seed)

    writers = [(args.depth, lambda p: write_depth(p, depth, depth_scale=scale))]
    if args.mask is not None:
        writers.append((args.mask, lambda p: write_mask(p, mask)))
    write_all(writers)

    count, depths = _depth_summary(depth)
    if count == 0:
        print(
            "conefit render: warning: the cone is not visible from this camera (no pixel hits "
            "it); wrote an all-invalid depth image",
            file=sys.stderr,
        )
    if not args.quiet:
        mask_note = f", mask {args.mask}" if args.mask is not None else ""
        print(
            f"{camera.width}x{camera.height} pixels, {count} valid, {depths}"
            f" -> {args.depth}{mask_note}"
        )
    return 0


def _demo_scene():
    """The built-in scene: a 160x120 camera 0.85 m from a cone standing on the floor."""
    camera = conefit.Camera.look_at(
        eye=[0.4, -0.6, 0.5],
        target=[0.0, 0.0, 0.12],
        up=[0.0, 0.0, 1.0],
        fx=160.0,
        fy=160.0,
        cx=79.5,
        cy=59.5,
        width=160,
        height=120,
    )
    cone = conefit.Cone(base=[0.02, -0.01, 0.0], axis=[0.1, 0.05, 1.0], height=0.3, radius=0.1)
    return camera, cone


def cmd_demo(args) -> int:
    """`conefit demo`: the built-in scene rendered with noise, fitted with no guess, and the
    fit printed beside the truth."""
    sigma = non_negative("--noise", args.noise)
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    check_outputs({"--overlay": args.overlay}, [])
    fit_depth = load_fit_depth()
    if fit_depth is None:
        print("conefit demo: not available in this build", file=sys.stderr)
        return 2
    camera, truth = _demo_scene()
    depth, _ = render_images(truth, camera, capped=True)
    depth = _add_noise(depth, sigma, args.seed)
    result = fit_depth(depth.astype(np.float32), camera)
    record = fit_record(result)
    if args.overlay is not None:
        write_all([(args.overlay, lambda p: write_overlay(p, depth, camera, result.cone))])
    if not args.quiet:
        true = cone_to_dict(truth)
        print(f"{camera.width}x{camera.height} depth, noise {sigma * 1e3:g} mm, no initial guess")
        # The truth column as wide as its widest entry and two spaces (a vector fills 30).
        width = max(len(format_value(true[name])) for name in (*FIELDS, "apex")) + 2
        print(f"{'':<7}{'truth':<{width}}fit ± one standard deviation")
        for name in (*FIELDS, "apex"):
            std = f" ± {format_value(record['std'][name])}" if name in record["std"] else ""
            print(f"{name:<7}{format_value(true[name]):<{width}}{format_value(record[name])}{std}")
        print(fit_summary(record)[-1])
        if args.overlay is not None:
            print(f"overlay -> {args.overlay}")
    if not record["converged"]:
        print(f"conefit demo: did not converge: {record['message']}", file=sys.stderr)
        return 1
    return 0
