"""The command line: `conefit render`, `conefit fit` and `conefit demo`.

This module holds no maths. It parses options, reads files through `conefit._io`, calls the
library, and writes results back through `conefit._io`. Every expected failure (a bad file, a
bad option value, an output that would overwrite an input or cannot be written) becomes one line
on stderr, `conefit <command>: error: <what>`, and exit code 2, with nothing written: all of a
command's outputs are first written to temporaries beside their targets and renamed into place
only once every one of them has been written. Unexpected exceptions, which are bugs, keep their
traceback.

Exit codes: 0 success; 1 a fit that did not converge (its outputs are still written);
2 a usage or input error (argparse's own usage errors included); 130 interrupted.

The process keeps JAX's persistent compilation cache in `$XDG_CACHE_HOME/conefit` (default
`~/.cache/conefit`), set up here rather than on `import conefit` so that the library never
changes a user's JAX configuration.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import sys
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import conefit

from ._io import (
    InputError,
    atomic_write,
    cone_to_dict,
    ensure_not_input,
    read_camera,
    read_cone,
    read_depth,
    write_depth,
    write_json,
    write_mask,
)


_FIELDS = ("base", "axis", "height", "radius")

_EPILOG = """\
exit codes: 0 success, 1 fit did not converge (outputs still written),
2 usage or input error (one line on stderr, nothing written), 130 interrupted.
JAX's compilation cache lives in $XDG_CACHE_HOME/conefit (default ~/.cache/conefit)."""


class _UsageError(ValueError):
    """A bad option value: reported as one line, exit code 2."""


# ---------------------------------------------------------------------- compilation cache


def _cache_dir() -> str:
    """`$XDG_CACHE_HOME/conefit`, or `~/.cache/conefit` where it is unset, empty or relative
    (the XDG spec says to ignore a relative one)."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "conefit")


def _enable_compilation_cache() -> str | None:
    """Point JAX's persistent compilation cache at `_cache_dir()` for this process.

    Every compilation is cached (no minimum compile time or size): the CLI's programs are few
    and small, and a second run then starts without compiling. A cache directory the user chose
    already (`JAX_COMPILATION_CACHE_DIR`) is kept. If the directory cannot be created or written,
    the run goes on without a cache. Returns the directory in use, or None.
    """
    chosen = jax.config.jax_compilation_cache_dir
    if chosen:
        return chosen
    directory = _cache_dir()
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError:
        return None
    if not os.access(directory, os.W_OK | os.X_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return directory


# ---------------------------------------------------------------------- small helpers


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def _positive(name: str, value: float) -> float:
    if not (np.isfinite(value) and value > 0):
        raise _UsageError(f"{name} must be a finite number > 0, got {value:g}")
    return value


def _non_negative(name: str, value: float) -> float:
    if not (np.isfinite(value) and value >= 0):
        raise _UsageError(f"{name} must be a finite number >= 0, got {value:g}")
    return value


def _check_outputs(outputs: dict[str, str | None], inputs: Sequence[str | None]) -> None:
    """Refuse, before any work, outputs that overwrite an input or each other, that are
    directories, or whose directory does not exist."""
    given = [(option, path) for option, path in outputs.items() if path is not None]
    for option, path in given:
        ensure_not_input(path, inputs)
        if os.path.isdir(path):
            raise InputError(path, f"cannot write {option}: is a directory")
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise InputError(path, f"cannot write: directory {directory!r} does not exist")
    for i, (option, path) in enumerate(given):
        for other_option, other in given[i + 1:]:
            if os.path.realpath(path) == os.path.realpath(other):
                raise _UsageError(f"{option} and {other_option} are the same file {path}")


def _write_all(writers: Sequence[tuple[str, Callable[[str], None]]]) -> None:
    """Write several outputs all or nothing: each `write(temp)` to a temporary beside its target
    (same extension, so the format is still told by name), then every temporary renamed into
    place. An error naming a temporary is re-raised naming the target."""
    staged: list[tuple[str, str]] = []
    try:
        for path, write in writers:
            directory, name = os.path.split(os.path.abspath(path))
            temp = os.path.join(
                directory, f".{name}.conefit-{secrets.token_hex(4)}{os.path.splitext(name)[1]}"
            )
            try:
                write(temp)
            except InputError as err:
                if err.path == temp:
                    raise InputError(path, err.reason) from None
                raise
            staged.append((temp, path))
        for temp, path in staged:
            try:
                os.replace(temp, path)
            except OSError as err:
                raise InputError(path, f"cannot write: {err.strerror}") from err
    finally:
        for temp, _ in staged:
            with contextlib.suppress(OSError):
                os.unlink(temp)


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
        raise _UsageError(
            f"--noise {sigma:g} m pushes {int(bad.sum())} valid depths to <= 0; "
            "use a smaller --noise"
        )
    return noisy


def _render(cone, camera, capped: bool):
    """Depth (metres, 0 on a miss) and mask as NumPy arrays, rendered in one compiled call."""
    depth, mask = _render_jit(cone, camera, capped)
    return np.asarray(depth), np.asarray(mask)


def _render_both(cone, camera, capped):
    return (
        conefit.render_depth(cone, camera, capped=capped),
        conefit.render_mask(cone, camera, capped=capped),
    )


def _axis_ends(cone, camera):
    """Camera-frame z and pixel coordinates of the base centre and the apex, shapes (2,), (2, 2)."""
    ends = jnp.stack([cone.base, cone.apex])
    return camera.world_to_camera(ends)[:, 2], camera.project(ends)


# One compiled program each (per image size), instead of one per operation run eagerly.
_render_jit = jax.jit(_render_both, static_argnums=2)
_axis_jit = jax.jit(_axis_ends)


def _depth_summary(depth: np.ndarray) -> tuple[int, str]:
    valid = depth > 0
    count = int(valid.sum())
    if count == 0:
        return 0, "no depth"
    return count, f"depth {depth[valid].min():.4f}..{depth[valid].max():.4f} m"


# ---------------------------------------------------------------------- render


def _cmd_render(args) -> int:
    scale = _positive("--depth-scale", args.depth_scale)
    sigma = _non_negative("--noise", args.noise)
    if args.seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {args.seed}")
    _check_outputs({"--depth": args.depth, "--mask": args.mask}, [args.camera, args.cone])
    camera = read_camera(args.camera)
    cone = read_cone(args.cone)

    depth, mask = _render(cone, camera, capped=not args.open)
    depth = _add_noise(depth, sigma, args.seed)

    writers = [(args.depth, lambda p: write_depth(p, depth, depth_scale=scale))]
    if args.mask is not None:
        writers.append((args.mask, lambda p: write_mask(p, mask)))
    _write_all(writers)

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


# ---------------------------------------------------------------------- fit


def _load_fit_depth():
    """`conefit._fit.fit_depth`, or None where this build has no fitter."""
    try:
        from ._fit import fit_depth
    except ImportError as err:
        # Only the fitter's own absence; an import failing inside it is a bug to show.
        if err.name != f"{__package__}._fit":
            raise
        return None
    return fit_depth


def _parse_fix(text: str | None) -> tuple[str, ...]:
    if text is None:
        return ()
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in _FIELDS]
    if unknown:
        raise _UsageError(
            f"--fix: unknown field{'s' * (len(unknown) > 1)} {', '.join(map(repr, unknown))}; "
            f"choose from {', '.join(_FIELDS)}"
        )
    if not names:
        raise _UsageError(f"--fix needs at least one of {', '.join(_FIELDS)}")
    return tuple(dict.fromkeys(names))


def _fit_record(result) -> dict:
    """A FitResult as the JSON the API names (readable back by `read_cone` as a guess)."""
    record = cone_to_dict(result.cone)
    record["std"] = {
        name: np.asarray(getattr(result.std, name), dtype=np.float64).tolist() for name in _FIELDS
    }
    record["converged"] = bool(result.converged)
    record["message"] = str(result.message)
    record["steps"] = int(result.steps)
    record["rms"] = float(result.rms)
    record["unidentified"] = [str(name) for name in result.unidentified]
    return record


def _format_vector(v) -> str:
    return "[" + ", ".join(f"{x:+.5f}" for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def _format_value(v) -> str:
    v = np.asarray(v, dtype=np.float64)
    return _format_vector(v) if v.ndim else f"{float(v):.5f}"


def _fit_summary(record: dict) -> list[str]:
    std = record["std"]
    units = {"base": " m", "axis": "", "height": " m", "radius": " m"}
    lines = [
        f"{name:<7}{_format_value(record[name])} ± {_format_value(std[name])}{units[name]}"
        for name in _FIELDS
    ]
    lines.append(f"{'apex':<7}{_format_value(record['apex'])} m")
    lines.append(
        f"rms {record['rms'] * 1e3:.3f} mm, {record['steps']} steps, "
        f"converged: {'yes' if record['converged'] else 'no'} ({record['message']})"
    )
    if record["unidentified"]:
        lines.append(f"unidentified: {', '.join(record['unidentified'])}")
    return lines


def _cmd_fit(args) -> int:
    scale = _positive("--depth-scale", args.depth_scale)
    fixed = _parse_fix(args.fix)
    if fixed and args.init is None:
        raise _UsageError("--fix needs --init: fixed fields are held at the guess's values")
    _check_outputs(
        {"--json": args.json, "--overlay": args.overlay}, [args.depth, args.camera, args.init]
    )
    fit_depth = _load_fit_depth()
    if fit_depth is None:
        print("conefit fit: not available in this build", file=sys.stderr)
        return 2
    camera = read_camera(args.camera)
    depth = read_depth(
        args.depth, depth_scale=scale, expected_shape=(camera.height, camera.width)
    )
    init = None if args.init is None else read_cone(args.init)
    try:
        result = fit_depth(
            depth, camera, init=init, fixed=fixed, capped=not args.open,
            robust=args.robust, verbose=args.verbose,
        )
    except (InputError, np.linalg.LinAlgError):
        # LinAlgError is a ValueError too, but a failure inside the fitter: a bug to show.
        raise
    except ValueError as err:
        # The fitter's refusal of these inputs (too few valid pixels, every field fixed):
        # an expected failure.
        raise _UsageError(_one_line(err)) from err

    record = _fit_record(result)
    writers = []
    if args.json is not None:
        writers.append((args.json, lambda p: write_json(p, record)))
    if args.overlay is not None:
        writers.append((args.overlay, lambda p: _write_overlay(p, depth, camera, result.cone)))
    _write_all(writers)
    if not args.quiet:
        print("\n".join(_fit_summary(record)))
    if not record["converged"]:
        print(f"conefit fit: did not converge: {record['message']}", file=sys.stderr)
        return 1
    return 0


def _write_overlay(path, depth, camera, cone) -> None:
    """Write a PNG picture of a fit, atomically: the depth colour-mapped (near blue, far red,
    invalid black), the fitted cone's silhouette outlined in white, and its axis drawn from the
    projected base centre to the projected apex (a circle marks the apex).

    `depth` is `(height, width)` metres with 0 invalid; `camera` and `cone` as for rendering.
    """
    import cv2

    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    grey = np.zeros(depth.shape, np.uint8)
    if np.any(valid):
        lo, hi = depth[valid].min(), depth[valid].max()
        spread = hi - lo if hi > lo else 1.0
        grey[valid] = np.clip(np.rint((depth[valid] - lo) / spread * 255), 0, 255).astype(np.uint8)
    image = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    image[~valid] = 0

    _, mask = _render(cone, camera, capped=True)
    mask = mask.astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, (255, 255, 255), 1)

    ends_z, pixels = (np.asarray(a, dtype=np.float64) for a in _axis_jit(cone, camera))
    in_front = ends_z > 0
    if np.all(in_front) and np.all(np.isfinite(pixels)):
        # cv2 needs ints; far off-image ends are clipped, which keeps the visible part of the line.
        limit = 8 * max(camera.width, camera.height)
        (u0, v0), (u1, v1) = np.clip(np.rint(pixels), -limit, limit).astype(int)
        cv2.line(image, (u0, v0), (u1, v1), (255, 255, 255), 1, cv2.LINE_AA)
        cv2.circle(image, (u1, v1), 2, (255, 255, 255), 1, cv2.LINE_AA)

    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError(path, "OpenCV failed to encode the overlay PNG")
    with atomic_write(path) as file:
        file.write(encoded.tobytes())


# ---------------------------------------------------------------------- demo


def _demo_scene():
    """The built-in scene: a 160x120 camera 0.85 m from a cone standing on the floor."""
    camera = conefit.Camera.look_at(
        eye=[0.4, -0.6, 0.5], target=[0.0, 0.0, 0.12], up=[0.0, 0.0, 1.0],
        fx=160.0, fy=160.0, cx=79.5, cy=59.5, width=160, height=120,
    )
    cone = conefit.Cone(base=[0.02, -0.01, 0.0], axis=[0.1, 0.05, 1.0], height=0.3, radius=0.1)
    return camera, cone


def _cmd_demo(args) -> int:
    sigma = _non_negative("--noise", args.noise)
    if args.seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {args.seed}")
    _check_outputs({"--overlay": args.overlay}, [])
    fit_depth = _load_fit_depth()
    if fit_depth is None:
        print("conefit demo: not available in this build", file=sys.stderr)
        return 2
    camera, truth = _demo_scene()
    depth, _ = _render(truth, camera, capped=True)
    depth = _add_noise(depth, sigma, args.seed)
    result = fit_depth(depth.astype(np.float32), camera)
    record = _fit_record(result)
    if args.overlay is not None:
        _write_all([(args.overlay, lambda p: _write_overlay(p, depth, camera, result.cone))])
    if not args.quiet:
        true = cone_to_dict(truth)
        print(f"{camera.width}x{camera.height} depth, noise {sigma * 1e3:g} mm, no initial guess")
        print(f"{'':<7}{'truth':<30}fit ± one standard deviation")
        for name in (*_FIELDS, "apex"):
            std = f" ± {_format_value(record['std'][name])}" if name in record["std"] else ""
            print(f"{name:<7}{_format_value(true[name]):<30}{_format_value(record[name])}{std}")
        print(_fit_summary(record)[-1])
        if args.overlay is not None:
            print(f"overlay -> {args.overlay}")
    if not record["converged"]:
        print(f"conefit demo: did not converge: {record['message']}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------- parser


def _parser() -> argparse.ArgumentParser:
    formatter = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="conefit",
        description="Differentiable ray-cone intersection, rendering and cone fitting in JAX. "
        "Units: metres for lengths and depths, pixels for images.",
        epilog=_EPILOG,
        formatter_class=formatter,
    )
    parser.add_argument("--version", action="version", version=f"conefit {conefit.__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    render = commands.add_parser(
        "render",
        help="render a cone's depth image (and mask) as a camera sees it",
        description="Render the camera-frame depth z (metres) of a cone, optionally with "
        "Gaussian noise, and its silhouette mask. Pixels whose ray misses the cone are 0 "
        "(invalid) in the depth image.",
        epilog=_EPILOG,
        formatter_class=formatter,
    )
    render.add_argument("--camera", required=True, metavar="CAM",
                        help="calibration: OpenCV YAML/JSON or plain JSON {fx, fy, cx, cy, width, "
                        "height} (focal lengths and principal point in pixels, size in pixels)")
    render.add_argument("--cone", required=True, metavar="CONE.json",
                        help='cone as JSON {"base": [x, y, z], "axis": [x, y, z], "height": h, '
                        '"radius": r}, world frame, metres')
    render.add_argument("--depth", required=True, metavar="OUT",
                        help="depth output; format by extension: .png 16-bit integer units "
                        "(see --depth-scale), .tif/.tiff/.exr float32 metres, .npy float32 metres")
    render.add_argument("--mask", metavar="OUT_MASK.png",
                        help="silhouette output: 8-bit PNG, 255 inside, 0 outside (.npy: bool)")
    render.add_argument("--depth-scale", type=float, default=1000.0, metavar="S",
                        help="PNG depth units per metre: stored value = depth in metres * S "
                        "(default 1000: millimetres); must fit 16 bits (<= 65535)")
    render.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                        help="standard deviation of Gaussian noise added to each valid depth, "
                        "metres (default 0)")
    render.add_argument("--seed", type=int, default=0, metavar="N",
                        help="seed of the noise's random generator, integer >= 0 (default 0)")
    render.add_argument("--open", action="store_true",
                        help="render the cone without its base disc (default: capped)")
    render.add_argument("--quiet", action="store_true", help="print no summary")
    render.set_defaults(handler=_cmd_render)

    fit = commands.add_parser(
        "fit",
        help="fit a cone to a depth image",
        description="Fit a cone to a depth image; print the fit with standard deviations.",
        epilog=_EPILOG,
        formatter_class=formatter,
    )
    fit.add_argument("depth", metavar="DEPTH",
                     help="depth image: 16-bit PNG (see --depth-scale), float32 TIFF/EXR in "
                     "metres, or .npy; 0, NaN and inf are invalid pixels")
    fit.add_argument("--camera", required=True, metavar="CAM",
                     help="calibration of the depth image's camera (pixels), as for render")
    fit.add_argument("--depth-scale", type=float, default=1000.0, metavar="S",
                     help="PNG and integer depth units per metre (default 1000: millimetres)")
    fit.add_argument("--fix", metavar="FIELDS",
                     help="comma-separated cone fields held at --init's values: "
                     "base, axis, height, radius (needs --init)")
    fit.add_argument("--init", metavar="CONE.json",
                     help="initial guess, cone JSON in metres (a previous fit's --json works); "
                     "default: found from the depth image")
    fit.add_argument("--robust", choices=("huber", "cauchy"),
                     help="robust loss against outlying depths (default: least squares)")
    fit.add_argument("--open", action="store_true",
                     help="the cone has no base disc (default: capped)")
    fit.add_argument("--json", metavar="OUT.json",
                     help="write the fit as JSON: base, axis, height, radius, apex (metres), std "
                     "per field, converged, message, steps, rms (metres), unidentified")
    fit.add_argument("--overlay", metavar="OUT.png",
                     help="write a PNG of the colour-mapped depth with the fitted silhouette "
                     "and axis drawn on it")
    fit.add_argument("--verbose", action="store_true", help="print the solver's progress")
    fit.add_argument("--quiet", action="store_true", help="print no summary")
    fit.set_defaults(handler=_cmd_fit)

    demo = commands.add_parser(
        "demo",
        help="render a built-in scene with noise, fit it with no guess, compare",
        description="Render a built-in 160x120 scene with depth noise, fit it with no initial "
        "guess, print the truth beside the fit, and write an overlay.",
        epilog=_EPILOG,
        formatter_class=formatter,
    )
    demo.add_argument("--noise", type=float, default=0.002, metavar="SIGMA",
                      help="depth noise standard deviation, metres (default 0.002)")
    demo.add_argument("--seed", type=int, default=0, metavar="N",
                      help="seed of the noise, integer >= 0 (default 0)")
    demo.add_argument("--overlay", default="conefit-demo.png", metavar="OUT.png",
                      help="overlay PNG to write (default conefit-demo.png)")
    demo.add_argument("--quiet", action="store_true", help="print no comparison")
    demo.set_defaults(handler=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with `argv` (default `sys.argv[1:]`); returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        # --help, --version and argparse's usage errors (already printed).
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    prefix = f"conefit {args.command}"
    try:
        _enable_compilation_cache()
        return args.handler(args)
    except (InputError, _UsageError) as err:
        print(f"{prefix}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
