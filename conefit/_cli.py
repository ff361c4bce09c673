"""The command line: `conefit render`, `conefit fit` and `conefit demo`.

This module holds no maths. It parses options, reads files through `conefit._io`, calls the
library, and writes results back through `conefit._io`. Every expected failure (a bad file, a
bad option value, an output that would overwrite an input or cannot be written) becomes one line
on stderr, `conefit <command>: error: <what>`, and exit code 2, with nothing written: all of a
command's outputs are first written to temporaries beside their targets and renamed into place
only once every one of them has been written. Unexpected exceptions, which are bugs, keep their
traceback.

`conefit fit` has three modes, told by its arguments: one depth image (`--json`, `--overlay`);
many depth images, each fitted on its own (several DEPTH arguments or a glob pattern expanded
here, or any of `--json-dir`, `--overlay-dir`, `--csv`), which carries on past an image that
cannot be read or fitted and records why in its CSV row (each image's outputs are written all
or nothing as it is done, the CSV at the end, also on Ctrl-C); and views with `--mask`, one
fit of one cone to every view with `fit_masks`. A view pairs with the --camera options by
command-line order, which argparse does not keep between positionals and options:
`_views_in_order` recovers it (and its answer is checked against argparse's).

Exit codes: 0 success; 1 a fit that did not converge (its outputs are still written), or, with
many images, some image that failed or did not converge (the others are fitted and written);
2 a usage or input error (argparse's own usage errors included); 130 interrupted.

The process keeps JAX's persistent compilation cache in `$XDG_CACHE_HOME/conefit` (default
`~/.cache/conefit`), set up here rather than on `import conefit` so that the library never
changes a user's JAX configuration.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob
import io
import math
import os
import re
import secrets
import sys
import time
import types
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import conefit

from ._io import (
    InputError,
    atomic_write,
    cone_to_dict,
    read_camera,
    read_cone,
    read_depth,
    read_mask,
    write_depth,
    write_json,
    write_mask,
)

_FIELDS = ("base", "axis", "height", "radius")

_EPILOG = """\
exit codes: 0 success, 1 fit did not converge (outputs still written),
2 usage or input error (one line on stderr, nothing written), 130 interrupted.
JAX's compilation cache lives in $XDG_CACHE_HOME/conefit (default ~/.cache/conefit)."""

_EPILOG_FIT = """\
exit codes: 0 success, 1 fit did not converge (outputs still written), or with many
images: some image failed or did not converge (its CSV row says why; the others are
still fitted and written), 2 usage or input error (one line on stderr, nothing
written), 130 interrupted.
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


def _count(n: int, noun: str) -> str:
    """ "1 image", "3 images"."""
    return f"{n} {noun}{'s' * (n != 1)}"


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


def _check_outputs(
    outputs: dict[str, str | None] | Sequence[tuple[str, str | None]],
    inputs: Sequence[str | None],
) -> None:
    """Refuse, before any work, outputs that overwrite an input or each other, that are
    directories, or whose directory does not exist.

    `outputs` maps (or pairs) an option's name to its path, None where not given. An output is
    an input when both resolve to the same path (symlinks, `..`) or are the same existing file
    (hard links), as in `_io.ensure_not_input`; here in time linear in the number of files,
    since a run over many images has thousands of each.
    """
    pairs = outputs.items() if isinstance(outputs, dict) else outputs
    known: dict[object, str] = {}
    for path in inputs:
        if path is None:
            continue
        path = os.fspath(path)
        known.setdefault(os.path.realpath(path), path)
        with contextlib.suppress(OSError):
            status = os.stat(path)
            known.setdefault((status.st_dev, status.st_ino), path)
    seen: dict[str, tuple[str, str]] = {}
    for option, path in pairs:
        if path is None:
            continue
        path = os.fspath(path)
        real = os.path.realpath(path)
        same = known.get(real)
        if same is None:
            with contextlib.suppress(OSError):
                status = os.stat(path)
                same = known.get((status.st_dev, status.st_ino))
        if same is not None:
            raise InputError(
                path, f"output is the input file {same}; refusing to overwrite an input"
            )
        if os.path.isdir(path):
            raise InputError(path, f"cannot write {option}: is a directory")
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise InputError(path, f"cannot write: directory {directory!r} does not exist")
        if real in seen:
            other_option, other = seen[real]
            raise _UsageError(f"{other_option} and {option} are the same file {other}")
        seen[real] = (option, path)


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


# The fitters' advice in their own keywords, and the same advice as options of `conefit fit`.
_CLI_WORDS = (
    (
        "pass `init` with `fixed=('height',)` (or 'radius')",
        "pass --init CONE.json with --fix height (or radius)",
    ),
    ("pass `init` with fixed=('height',)", "pass --init CONE.json with --fix height"),
    ("pass `init`", "pass --init CONE.json"),
    ("try an `init`", "try --init CONE.json"),
    ("robust='huber'", "--robust huber"),
    ("pass `noise`", "pass --noise SIGMA"),
)


def _cli_words(message: str) -> str:
    """A fitter's message with its advice put as `conefit fit`'s options."""
    for library, option in _CLI_WORDS:
        message = message.replace(library, option)
    return message


def _fit_record(result) -> dict:
    """A FitResult as the JSON the API names (readable back by `read_cone` as a guess)."""
    record = cone_to_dict(result.cone)
    record["std"] = {
        name: np.asarray(getattr(result.std, name), dtype=np.float64).tolist() for name in _FIELDS
    }
    record["converged"] = bool(result.converged)
    record["message"] = _cli_words(str(result.message))
    record["steps"] = int(result.steps)
    record["rms"] = float(result.rms)
    record["unidentified"] = [str(name) for name in result.unidentified]
    return record


def _format_vector(v) -> str:
    return "[" + ", ".join(f"{x:+.5f}" for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def _format_value(v) -> str:
    v = np.asarray(v, dtype=np.float64)
    return _format_vector(v) if v.ndim else f"{float(v):.5f}"


def _fit_summary(record: dict, rms_unit: str = "m") -> list[str]:
    """The fit as lines of text; `rms_unit` "m" (a depth residual, printed in mm) or "px"
    (fit_masks' distance from the observed edges to the fitted silhouette)."""
    std = record["std"]
    units = {"base": " m", "axis": "", "height": " m", "radius": " m"}
    lines = [
        f"{name:<7}{_format_value(record[name])} ± {_format_value(std[name])}{units[name]}"
        for name in _FIELDS
    ]
    lines.append(f"{'apex':<7}{_format_value(record['apex'])} m")
    lines.append(
        (
            f"rms {record['rms'] * 1e3:.3f} mm"
            if rms_unit == "m"
            else f"rms {record['rms']:.3f} px (edge distance)"
        )
        + f", {record['steps']} steps, "
        f"converged: {'yes' if record['converged'] else 'no'} ({record['message']})"
    )
    if record["unidentified"]:
        lines.append(f"unidentified: {', '.join(record['unidentified'])}")
    return lines


def _load_fit_depth_batch():
    """`conefit._batch.fit_depth_batch`, or None where this build has no batch fitter."""
    try:
        from ._batch import fit_depth_batch
    except ImportError as err:
        if err.name != f"{__package__}._batch":
            raise
        return None
    return fit_depth_batch


def _load_fit_masks():
    """`conefit._fit_masks.fit_masks`, or None where this build has no mask fitter."""
    try:
        from ._fit_masks import fit_masks
    except ImportError as err:
        if err.name != f"{__package__}._fit_masks":
            raise
        return None
    return fit_masks


def _call_fitter(fitter, *args, **kwargs):
    """`fitter(*args, **kwargs)`, with the fitter's refusal of its inputs (too few valid pixels,
    every field fixed, one view with nothing fixed) turned into an expected failure."""
    try:
        return fitter(*args, **kwargs)
    except (InputError, np.linalg.LinAlgError):
        # LinAlgError is a ValueError too, but a failure inside the fitter: a bug to show.
        raise
    except ValueError as err:
        raise _UsageError(_cli_words(_one_line(err))) from err


# ---------------------------------------------------------------------- fit: the views

# argparse's own test for a negative number: such a token is a value, not an option, in a
# parser that has no option string that looks like one (conefit's have none).
_NEGATIVE_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$")
_GLOB = re.compile(r"[*?[]")


def _views_in_order(fit_parser: argparse.ArgumentParser, tokens: Sequence[str]):
    """`("depth", path)` for each DEPTH argument and `("mask", path)` for each `--mask`, in
    command-line order, from the argument strings of `conefit fit`.

    argparse keeps the values of each option in order, but not the order between positionals
    and options, and it takes only the first run of positionals (later ones come back as
    extras). So this walks the tokens as argparse does: exact option strings, `--opt=value`,
    unique abbreviations, `--` (everything after it is positional), and `-`, negative numbers
    and strings with a space are values. It only sees tokens argparse has accepted, and its
    answer is checked against argparse's.
    """
    takes_value: dict[str, bool] = {}
    for action in fit_parser._actions:  # argparse has no public list of a parser's options
        for option in action.option_strings:
            takes_value[option] = action.nargs != 0
    long_options = [option for option in takes_value if option.startswith("--")]

    def resolve(token: str) -> tuple[str | None, str | None]:
        if token in takes_value:
            return token, None
        name, equals, value = token.partition("=")
        if equals and name in takes_value:
            return name, value
        if fit_parser.allow_abbrev and name.startswith("--"):
            matches = [option for option in long_options if option.startswith(name)]
            if len(matches) == 1:
                return matches[0], value if equals else None
        return None, None

    views = []
    remaining = iter(tokens)
    positional_only = False
    for token in remaining:
        if positional_only or not token.startswith("-") or token == "-":
            views.append(("depth", token))
            continue
        if token == "--":
            positional_only = True
            continue
        option, value = resolve(token)
        if option is None:
            if _NEGATIVE_NUMBER.match(token) or " " in token:
                views.append(("depth", token))
            continue
        if value is None and takes_value[option]:
            value = next(remaining, None)
        if option == "--mask":
            views.append(("mask", value))
    return views


def _expand_patterns(views):
    """Each DEPTH argument with `*`, `?` or `[` that names no existing file replaced by the
    files its glob pattern matches, sorted (`**` spans directories); returns the views and
    whether any pattern was expanded. A pattern that matches nothing is an error."""
    expanded, any_pattern = [], False
    for kind, path in views:
        if kind == "depth" and _GLOB.search(path) and not os.path.exists(path):
            matches = sorted(glob.glob(path, recursive=True))
            if not matches:
                raise InputError(path, "no file matches this pattern")
            expanded += [(kind, match) for match in matches]
            any_pattern = True
        else:
            expanded.append((kind, path))
    return expanded, any_pattern


def _read_cameras(paths: Sequence[str]) -> dict:
    """Each distinct calibration file read once."""
    return {path: read_camera(path) for path in dict.fromkeys(paths)}


def _cmd_fit(args) -> int:
    scale = _positive("--depth-scale", args.depth_scale)
    if args.batch_size < 1:
        raise _UsageError(f"--batch-size must be an integer >= 1, got {args.batch_size}")
    fixed = _parse_fix(args.fix)
    if fixed and args.init is None:
        raise _UsageError("--fix needs --init: fixed fields are held at the guess's values")
    if args.noise is not None:
        _positive("--noise", args.noise)
    views, any_pattern = _expand_patterns(args.views)
    if not views:
        raise _UsageError(
            "nothing to fit: give depth images (DEPTH ...) or --mask MASK views, "
            "each with its --camera"
        )
    cameras = list(args.camera)
    if any(kind == "mask" for kind, _ in views):
        return _fit_views(args, views, cameras, scale, fixed)

    paths = [path for _, path in views]
    if len(cameras) == 1:
        cameras = cameras * len(paths)
    elif len(cameras) != len(paths):
        raise _UsageError(
            f"{_count(len(paths), 'depth image')} but {len(cameras)} --camera: give one "
            "--camera for all of them, or one per image in command-line order"
        )
    many = (
        len(paths) > 1
        or any_pattern
        or any(value is not None for value in (args.json_dir, args.overlay_dir, args.csv))
    )
    if many:
        return _fit_many(args, paths, cameras, scale, fixed)
    return _fit_one(args, paths[0], cameras[0], scale, fixed)


# ---------------------------------------------------------------------- fit: one depth image


def _fit_one(args, path: str, camera_path: str, scale: float, fixed) -> int:
    _check_outputs({"--json": args.json, "--overlay": args.overlay}, [path, camera_path, args.init])
    fit_depth = _load_fit_depth()
    if fit_depth is None:
        print("conefit fit: not available in this build", file=sys.stderr)
        return 2
    camera = read_camera(camera_path)
    depth = read_depth(path, depth_scale=scale, expected_shape=(camera.height, camera.width))
    init = None if args.init is None else read_cone(args.init)
    result = _call_fitter(
        fit_depth,
        depth,
        camera,
        init=init,
        fixed=fixed,
        capped=not args.open,
        robust=args.robust,
        noise=args.noise,
        verbose=args.verbose,
    )

    record = _fit_record(result)
    writers = []
    if args.json is not None:
        writers.append((args.json, lambda p: write_json(p, record)))
    if args.overlay is not None:
        writers.append((args.overlay, lambda p: _write_overlay(p, depth, camera, result.cone)))
    _write_all(writers)
    if not args.quiet:
        print("\n".join(_fit_summary(record)))
        note = None if "height" in record["unidentified"] else _grid_note(result.cone, camera)
        if note is not None:
            print(note)
    if not record["converged"]:
        print(f"conefit fit: did not converge: {record['message']}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------- fit: many depth images

_CSV_COLUMNS = (
    "file",
    "base_x",
    "base_y",
    "base_z",
    "axis_x",
    "axis_y",
    "axis_z",
    "height",
    "radius",
    "std_base_x",
    "std_base_y",
    "std_base_z",
    "std_axis_x",
    "std_axis_y",
    "std_axis_z",
    "std_height",
    "std_radius",
    "rms",
    "steps",
    "converged",
    "message",
)


def _csv_row(path: str, record: dict | None, message: str) -> dict:
    """One CSV row: the fitted fields and their std (metres; empty where the image failed),
    the depth rms (metres), steps, converged (true/false) and the message."""
    row = dict.fromkeys(_CSV_COLUMNS, "")
    row["file"], row["message"] = path, message
    row["converged"] = "true" if record is not None and record["converged"] else "false"
    if record is not None:
        for prefix, values in (("", record), ("std_", record["std"])):
            for name in _FIELDS:
                value = np.asarray(values[name], dtype=np.float64)
                if value.ndim:
                    for axis, component in zip("xyz", value):
                        row[f"{prefix}{name}_{axis}"] = repr(float(component))
                else:
                    row[f"{prefix}{name}"] = repr(float(value))
        row["rms"], row["steps"] = repr(float(record["rms"])), str(record["steps"])
    return row


def _write_csv(path, rows: Sequence[dict]) -> None:
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=_CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_write(path) as file:
        file.write(text.getvalue().encode("utf-8"))


def _per_image_outputs(option: str, directory: str | None, paths: Sequence[str], suffix: str):
    """`{image: directory/<image's name without extension><suffix>}`, or {} without a
    directory. Two images of the same name would write the same file: an error."""
    if directory is None:
        return {}
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise InputError(directory, f"{option} must be a directory, and this is a file")
    outputs, writer_of = {}, {}
    for path in paths:
        name = os.path.splitext(os.path.basename(path))[0] + suffix
        target = os.path.join(directory, name)
        if name in writer_of and writer_of[name] != path:
            raise _UsageError(
                f"{option}: {writer_of[name]} and {path} would both write "
                f"{target}; rename one or fit them in separate runs"
            )
        if name in writer_of:
            raise _UsageError(f"{path} is given twice")
        writer_of[name] = path
        outputs[path] = target
    return outputs


def _make_directory(option: str, directory: str | None) -> None:
    if directory is None or os.path.isdir(directory):
        return
    try:
        os.mkdir(directory)
    except OSError as err:
        raise InputError(directory, f"cannot create {option}: {err.strerror}") from err


def _isatty(stream) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:  # a closed stream
        return False


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    minutes, seconds = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


class _Progress:
    """A one-line progress bar on a terminal: images done of the total, images per second
    and an estimate of the time left, redrawn after each image.

    The rate is measured from the end of the first image (or batch) on: the first fit (of
    each image size) includes compiling the fitter, tens of seconds that say nothing about
    the rest.
    With `enabled` false (stderr not a terminal, or --quiet) nothing is drawn and `write`
    just prints. `clock` is injectable for tests.
    """

    width = 24

    def __init__(self, total: int, stream, *, enabled: bool, clock=time.monotonic):
        self.total, self.stream, self.enabled, self.clock = total, stream, enabled, clock
        self.done, self.start, self.first, self.first_done = 0, clock(), None, 0
        self.drawn = 0
        self._draw()

    def text(self) -> str:
        now = self.clock()
        filled = self.width * self.done // max(self.total, 1)
        bar = "#" * filled + "." * (self.width - filled)
        line = f"{self.done}/{self.total} [{bar}]"
        if self.first is not None and self.done > self.first_done and now > self.first:
            rate = (self.done - self.first_done) / (now - self.first)
            line += f" {rate:.2f} images/s, {_duration((self.total - self.done) / rate)} left"
        else:
            line += f" {_duration(now - self.start)} elapsed"
        return line

    def advance(self, count: int = 1) -> None:
        """`count` more images are done (a batch ends all of its images at once)."""
        self.done += count
        if self.first is None:
            self.first, self.first_done = self.clock(), self.done
        self._draw()

    def write(self, line: str, stream) -> None:
        """Print `line` to `stream` above the bar."""
        self._clear()
        print(line, file=stream)
        stream.flush()
        self._draw()

    def close(self) -> None:
        self._clear()

    def _draw(self) -> None:
        if self.enabled and self.done < self.total:
            text = self.text()
            self.stream.write("\r" + text.ljust(self.drawn))
            self.stream.flush()
            self.drawn = len(text)

    def _clear(self) -> None:
        if self.enabled and self.drawn:
            self.stream.write("\r" + " " * self.drawn + "\r")
            self.stream.flush()
            self.drawn = 0


def _same_size_runs(images):
    """`images` ((index, camera, depth) in order) cut into runs of consecutive images of one
    size: each run stacks into batches."""
    runs = []
    for image in images:
        if runs and runs[-1][-1][2].shape == image[2].shape:
            runs[-1].append(image)
        else:
            runs.append([image])
    return runs


def _fit_or_error(fit_one, depth, camera):
    """One image's FitResult, or the _UsageError with which the fitter refused it."""
    try:
        return fit_one(depth, camera)
    except _UsageError as err:
        return err


def _fit_batch(fit_depth_batch, fit_one, group, size: int, fit_options, progress) -> list:
    """A FitResult or _UsageError for each image of a run of one size, fitted in one call of
    `fit_depth_batch`, padded to `size` images with copies of the last one so that every batch
    has the same shape (one compilation). Where the batch fitter refuses the batch (an image
    with too few valid pixels, say), the images are fitted one by one, each with its own
    verdict, and a warning says so."""
    depths = [depth for _, _, depth in group]
    cameras = [camera for _, camera, _ in group]
    pad = size - len(group)
    try:
        result = _call_fitter(
            fit_depth_batch,
            np.stack(depths + depths[-1:] * pad),
            cameras + cameras[-1:] * pad,
            **fit_options,
        )
    except _UsageError as err:
        progress.write(
            f"conefit fit: warning: fitting {_count(len(group), 'image')} together "
            f"failed ({err}); fitting them one by one",
            sys.stderr,
        )
        return [_fit_or_error(fit_one, depth, camera) for _, camera, depth in group]
    return [_batch_member(result, i) for i in range(len(group))]


def _batch_member(result, i: int):
    """Image `i`'s fit from a batch FitResult (array fields with a leading batch axis, static
    fields as tuples), in the shape of one image's FitResult."""
    member = lambda tree: jax.tree.map(lambda x: x[i], tree)
    return types.SimpleNamespace(
        cone=member(result.cone),
        std=member(result.std),
        converged=result.converged[i],
        message=result.message[i],
        steps=result.steps[i],
        rms=result.rms[i],
        unidentified=result.unidentified[i],
    )


def _record_outcome(path, outcome, camera, depth, jsons, overlays, counts, progress, quiet):
    """Write an image's JSON and overlay, report it, count it, and return its CSV row.
    `outcome` is its FitResult or the error (InputError, _UsageError) that stopped it."""
    record = None
    try:
        if isinstance(outcome, Exception):
            raise outcome
        record = _fit_record(outcome)
        writers = []
        if path in jsons:
            writers.append((jsons[path], lambda p: write_json(p, record)))
        if path in overlays:
            writers.append(
                (overlays[path], lambda p: _write_overlay(p, depth, camera, outcome.cone))
            )
        _write_all(writers)
    except (InputError, _UsageError) as err:
        own = isinstance(err, InputError) and err.path == path
        reason = err.reason if own else _one_line(err)
        counts["failed"] += 1
        progress.write(f"conefit fit: {path}: {reason}", sys.stderr)
        row = _csv_row(path, record, reason)
        row["converged"] = "false"
        return row
    converged = record["converged"]
    counts["converged" if converged else "not converged"] += 1
    if not converged:
        progress.write(f"conefit fit: {path}: did not converge: {record['message']}", sys.stderr)
    if not quiet:
        progress.write(
            f"{path}: height {record['height']:.5f} m, radius {record['radius']:.5f} m, "
            f"rms {record['rms'] * 1e3:.3f} mm, {record['steps']} steps, "
            f"converged: {'yes' if converged else 'no'}",
            sys.stdout,
        )
    return _csv_row(path, record, record["message"])


def _fit_many(args, paths: Sequence[str], camera_paths: Sequence[str], scale, fixed) -> int:
    """Fit each depth image on its own (in batches of --batch-size images of one size with
    `fit_depth_batch` where this build has it, else one by one with `fit_depth`); one JSON
    (and overlay) each, one CSV row each; an image that cannot be read or fitted is recorded
    in its row and the run goes on."""
    for option, value, instead in (
        ("--json", args.json, "--json-dir DIR"),
        ("--overlay", args.overlay, "--overlay-dir DIR"),
    ):
        if value is not None:
            raise _UsageError(
                f"{option} writes one image's fit; for several images or a pattern use "
                f"{instead} (one file per image) and --csv OUT.csv"
            )
    jsons = _per_image_outputs("--json-dir", args.json_dir, paths, ".json")
    overlays = _per_image_outputs("--overlay-dir", args.overlay_dir, paths, "-overlay.png")
    inputs = [*paths, *camera_paths, args.init]
    for option, directory in (("--json-dir", args.json_dir), ("--overlay-dir", args.overlay_dir)):
        if directory is not None and not os.path.isdir(os.path.dirname(os.path.abspath(directory))):
            raise InputError(
                directory, f"cannot create {option}: its parent directory does not exist"
            )
    outputs = [("--csv", args.csv)]
    for option, directory, targets in (
        ("--json-dir", args.json_dir, jsons),
        ("--overlay-dir", args.overlay_dir, overlays),
    ):
        # A directory still to be made holds no file yet, so nothing in it can clash.
        if directory is not None and os.path.isdir(directory):
            outputs += [(f"{option} ({path})", target) for path, target in targets.items()]
    _check_outputs(outputs, inputs)
    fit_depth = _load_fit_depth()
    if fit_depth is None:
        print("conefit fit: not available in this build", file=sys.stderr)
        return 2
    cameras = _read_cameras(camera_paths)
    init = None if args.init is None else read_cone(args.init)
    _make_directory("--json-dir", args.json_dir)
    _make_directory("--overlay-dir", args.overlay_dir)

    fit_depth_batch = _load_fit_depth_batch()
    batched = (
        fit_depth_batch is not None
        and args.batch_size > 1
        and args.robust is None
        and not args.verbose
    )
    size = min(args.batch_size, len(paths)) if batched else 1
    fit_options = dict(init=init, fixed=fixed, capped=not args.open, noise=args.noise)

    def fit_one(depth, camera):
        return _call_fitter(
            fit_depth, depth, camera, **fit_options, robust=args.robust, verbose=args.verbose
        )

    rows, counts = [], {"converged": 0, "not converged": 0, "failed": 0}
    progress = _Progress(len(paths), sys.stderr, enabled=not args.quiet and _isatty(sys.stderr))
    try:
        for first in range(0, len(paths), size):
            chunk = list(zip(paths[first : first + size], camera_paths[first : first + size]))
            # Read the chunk; fit each run of images of one size together.
            outcomes: list[object] = [None] * len(chunk)
            images = []
            for k, (path, camera_path) in enumerate(chunk):
                camera = cameras[camera_path]
                try:
                    depth = read_depth(
                        path, depth_scale=scale, expected_shape=(camera.height, camera.width)
                    )
                except InputError as err:
                    outcomes[k] = err
                else:
                    images.append((k, camera, depth))
            for group in _same_size_runs(images):
                if batched:
                    fitted = _fit_batch(
                        fit_depth_batch, fit_one, group, size, fit_options, progress
                    )
                else:
                    fitted = [_fit_or_error(fit_one, depth, camera) for _, camera, depth in group]
                for (k, _, _), outcome in zip(group, fitted):
                    outcomes[k] = outcome
            read = {k: (camera, depth) for k, camera, depth in images}
            for k, (path, _) in enumerate(chunk):
                camera, depth = read.get(k, (None, None))
                rows.append(
                    _record_outcome(
                        path,
                        outcomes[k],
                        camera,
                        depth,
                        jsons,
                        overlays,
                        counts,
                        progress,
                        args.quiet,
                    )
                )
            progress.advance(len(chunk))
    except KeyboardInterrupt:
        # The summary still tells what was done; the images not fitted say so in their rows.
        progress.close()
        if args.csv is not None:
            rows += [
                _csv_row(path, None, "interrupted before this image was fitted")
                for path in paths[len(rows) :]
            ]
            _write_all([(args.csv, lambda p: _write_csv(p, rows))])
        raise
    finally:
        progress.close()
    if args.csv is not None:
        _write_all([(args.csv, lambda p: _write_csv(p, rows))])
    if not args.quiet:
        note = f"; summary -> {args.csv}" if args.csv is not None else ""
        print(
            f"{_count(len(paths), 'image')}: {counts['converged']} converged, "
            f"{counts['not converged']} did not converge, {counts['failed']} failed{note}"
        )
    return 0 if counts["converged"] == len(paths) else 1


# ---------------------------------------------------------------------- fit: mask views


def _view_overlays(overlay: str | None, count: int) -> list[str | None]:
    """--overlay OUT.png for one view; OUT-view0.png, OUT-view1.png, ... for several."""
    if overlay is None:
        return [None] * count
    if count == 1:
        return [overlay]
    stem, ext = os.path.splitext(overlay)
    return [f"{stem}-view{i}{ext}" for i in range(count)]


def _fit_views(args, views, camera_paths: Sequence[str], scale, fixed) -> int:
    """One fit of one cone to every view (masks, and depth images beside them) with
    `conefit.fit_masks`; one JSON, and one overlay per view."""
    for option, value in (
        ("--json-dir", args.json_dir),
        ("--overlay-dir", args.overlay_dir),
        ("--csv", args.csv),
    ):
        if value is not None:
            raise _UsageError(
                f"{option} is for depth images fitted one by one; views with "
                "--mask make one fit: use --json and --overlay"
            )
    if args.robust is not None:
        raise _UsageError("--robust applies to fits of depth images alone, not with --mask")
    masks = sum(kind == "mask" for kind, _ in views)
    if args.noise is not None and masks == len(views):
        raise _UsageError(
            "--noise is the depth images' noise level, and these views are all --mask views"
        )
    if len(camera_paths) != len(views):
        depths = len(views) - masks
        kinds = f"{masks} --mask" + (f" and {_count(depths, 'depth image')}" if depths else "")
        raise _UsageError(
            f"{_count(len(views), 'view')} ({kinds}) but {len(camera_paths)} "
            "--camera: with --mask, give each view its own --camera, in command-line order"
        )
    overlays = _view_overlays(args.overlay, len(views))
    _check_outputs(
        [("--json", args.json)]
        + [(f"--overlay (view {i})", path) for i, path in enumerate(overlays)],
        [*(path for _, path in views), *camera_paths, args.init],
    )
    if len(views) == 1 and args.init is None:
        raise _UsageError(
            "one mask view does not fix the cone's scale along the camera ray: give --init "
            "CONE.json with --fix height (or radius), a depth image beside it, or a second view"
        )
    fit_masks = _load_fit_masks()
    if fit_masks is None:
        print("conefit fit: fitting masks is not available in this build", file=sys.stderr)
        return 2
    read = _read_cameras(camera_paths)
    cameras = [read[path] for path in camera_paths]
    mask_images, depth_images = [], []
    for (kind, path), camera in zip(views, cameras):
        shape = (camera.height, camera.width)
        if kind == "mask":
            mask_images.append(read_mask(path, expected_shape=shape))
            depth_images.append(None)
        else:
            mask_images.append(None)
            depth_images.append(read_depth(path, depth_scale=scale, expected_shape=shape))
    init = None if args.init is None else read_cone(args.init)
    try:
        result = _call_fitter(
            fit_masks,
            mask_images,
            cameras,
            init=init,
            fixed=fixed,
            capped=not args.open,
            depths=depth_images if masks < len(views) else None,
            noise=args.noise,
            verbose=args.verbose,
        )
    except _UsageError as err:
        # fit_masks names a view by its index (`masks[1]`); name its file too.
        name = lambda match: f"view {match[2]} ({views[int(match[2])][1]})"
        raise _UsageError(re.sub(r"`(masks|depths)\[(\d+)\]`", name, str(err))) from err

    record = _fit_record(result)
    writers = []
    if args.json is not None:
        writers.append((args.json, lambda p: write_json(p, record)))
    for path, mask, depth, camera in zip(overlays, mask_images, depth_images, cameras):
        if path is not None:
            writers.append(
                (
                    path,
                    lambda p, m=mask, d=depth, c=camera: _write_overlay(
                        p, d, c, result.cone, mask=m
                    ),
                )
            )
    _write_all(writers)
    if not args.quiet:
        depths = len(views) - masks
        print(
            f"{_count(len(views), 'view')}: {_count(masks, 'mask')}, "
            f"{_count(depths, 'depth image')}"
        )
        print("\n".join(_fit_summary(record, rms_unit="px")))
    if not record["converged"]:
        print(f"conefit fit: did not converge: {record['message']}", file=sys.stderr)
        return 1
    return 0


def _write_overlay(path, depth, camera, cone, *, mask=None) -> None:
    """Write a PNG picture of a fit, atomically: the depth colour-mapped (near blue, far red,
    invalid black), or, for a mask view (`depth` None), the mask in grey on black; the fitted
    cone's silhouette outlined in white, and its axis drawn from the projected base centre to
    the projected apex (a circle marks the apex).

    `depth` is `(height, width)` metres with 0 invalid, `mask` `(height, width)` bool; `camera`
    and `cone` as for rendering.
    """
    import cv2

    if depth is None:
        image = np.zeros((camera.height, camera.width, 3), np.uint8)
        image[np.asarray(mask, dtype=bool)] = 128
    else:
        depth = np.asarray(depth, dtype=np.float64)
        valid = np.isfinite(depth) & (depth > 0)
        grey = np.zeros(depth.shape, np.uint8)
        if np.any(valid):
            lo, hi = depth[valid].min(), depth[valid].max()
            spread = hi - lo if hi > lo else 1.0
            grey[valid] = np.clip(np.rint((depth[valid] - lo) / spread * 255), 0, 255).astype(
                np.uint8
            )
        image = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
        image[~valid] = 0

    _, silhouette = _render(cone, camera, capped=True)
    contours, _ = cv2.findContours(
        silhouette.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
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


def _grid_note(cone, camera) -> str | None:
    """A line on what the ± leaves out, for a fit whose cap the camera does not see: height,
    radius and the base along the axis then come from the silhouette alone, and where the pixel
    grid cuts the rim is a fixed error (the same in every noise draw) that `FitResult.std` does
    not cover. Up to ~0.1 of a pixel's footprint at the base: tests/test_fit.py's noise-free
    fits, and the demo's own noise-free image (0.05 px, 0.25 mm in base z, ~4 of its std)."""
    base = np.asarray(cone.base, np.float64)
    axis = np.asarray(cone.axis, np.float64)
    centre = np.asarray(camera.center, np.float64)
    if not (centre - base) @ axis > 0:  # the camera is on the base's side: the cap is seen
        return None
    z = float(np.asarray(camera.world_to_camera(jnp.asarray(base)))[2])
    if not z > 0:
        return None
    footprint = z / float(camera.fx)
    return (
        f"(± is the spread the depth noise leaves. The cap is hidden: height, radius and the base "
        f"along the axis come from the silhouette, and where the pixel grid cuts the rim adds a "
        f"fixed error of up to ~0.1 px, {0.1 * footprint * 1e3:.2g} mm here, that ± does not include.)"
    )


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
        # The truth column as wide as its widest entry and two spaces (a vector fills 30).
        width = max(len(_format_value(true[name])) for name in (*_FIELDS, "apex")) + 2
        print(f"{'':<7}{'truth':<{width}}fit ± one standard deviation")
        for name in (*_FIELDS, "apex"):
            std = f" ± {_format_value(record['std'][name])}" if name in record["std"] else ""
            print(
                f"{name:<7}{_format_value(true[name]):<{width}}{_format_value(record[name])}{std}"
            )
        print(_fit_summary(record)[-1])
        note = _grid_note(result.cone, camera)
        if note is not None:
            print(note)
        if args.overlay is not None:
            print(f"overlay -> {args.overlay}")
    if not record["converged"]:
        print(f"conefit demo: did not converge: {record['message']}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------- parser


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error reported as the one line every expected failure is,
    `conefit fit: error: <what> (see conefit fit --help)`, instead of the usage text and then
    the error. Subparsers are of the same class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def _parser() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """The `conefit` parser and its `fit` subparser."""
    formatter = argparse.RawDescriptionHelpFormatter
    parser = _Parser(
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
    render.add_argument(
        "--camera",
        required=True,
        metavar="CAM",
        help="calibration: OpenCV YAML/JSON or plain JSON {fx, fy, cx, cy, width, "
        "height} (focal lengths and principal point in pixels, size in pixels)",
    )
    render.add_argument(
        "--cone",
        required=True,
        metavar="CONE.json",
        help='cone as JSON {"base": [x, y, z], "axis": [x, y, z], "height": h, '
        '"radius": r}, world frame, metres',
    )
    render.add_argument(
        "--depth",
        required=True,
        metavar="OUT",
        help="depth output; format by extension: .png 16-bit integer units "
        "(see --depth-scale), .tif/.tiff/.exr float32 metres, .npy float32 metres",
    )
    render.add_argument(
        "--mask",
        metavar="OUT_MASK.png",
        help="silhouette output: 8-bit PNG, 255 inside, 0 outside (.npy: bool)",
    )
    render.add_argument(
        "--depth-scale",
        type=float,
        default=1000.0,
        metavar="S",
        help="PNG depth units per metre: stored value = depth in metres * S "
        "(default 1000: millimetres); must fit 16 bits (<= 65535)",
    )
    render.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="standard deviation of Gaussian noise added to each valid depth, metres (default 0)",
    )
    render.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the noise's random generator, integer >= 0 (default 0)",
    )
    render.add_argument(
        "--open",
        action="store_true",
        help="render the cone without its base disc (default: capped)",
    )
    render.add_argument("--quiet", action="store_true", help="print no summary")
    render.set_defaults(handler=_cmd_render)

    fit = commands.add_parser(
        "fit",
        help="fit a cone to depth images or masks",
        description="""\
Fit a cone; print the fit with standard deviations.

  conefit fit DEPTH --camera CAM [--json OUT.json] [--overlay OUT.png]
      one depth image
  conefit fit 'scans/*.png' --camera CAM --json-dir DIR --csv OUT.csv
      many depth images, each fitted on its own: one --camera for all, or one per
      image in command-line order; a quoted pattern is expanded here (sorted)
  conefit fit --mask M1.png --camera C1 --mask M2.png --camera C2 --json OUT.json
  conefit fit D1.png --camera C1 --mask M2.png --camera C2
      one cone seen in several views (masks, and depth images beside them),
      fitted together; each view takes its own --camera, in command-line order""",
        epilog=_EPILOG_FIT,
        formatter_class=formatter,
    )
    fit.add_argument(
        "depth",
        nargs="*",
        metavar="DEPTH",
        help="depth image: 16-bit PNG (see --depth-scale), float32 TIFF/EXR in "
        "metres, or .npy; 0, NaN and inf are invalid pixels. Several, or a glob "
        "pattern (*, ?, [...], ** across directories)",
    )
    fit.add_argument(
        "--mask",
        action="append",
        metavar="MASK",
        help="a silhouette view: 8-bit PNG (or .npy), non-zero inside; repeat for "
        "more views, each followed by its --camera",
    )
    fit.add_argument(
        "--camera",
        action="append",
        required=True,
        metavar="CAM",
        help="calibration (pixels), as for render: one for all depth images, or "
        "one per view (DEPTH or --mask) in command-line order",
    )
    fit.add_argument(
        "--depth-scale",
        type=float,
        default=1000.0,
        metavar="S",
        help="PNG and integer depth units per metre (default 1000: millimetres)",
    )
    fit.add_argument(
        "--fix",
        metavar="FIELDS",
        help="comma-separated cone fields held at --init's values: "
        "base, axis, height, radius (needs --init)",
    )
    fit.add_argument(
        "--init",
        metavar="CONE.json",
        help="initial guess, cone JSON in metres (a previous fit's --json works); "
        "default: found from the images",
    )
    fit.add_argument(
        "--robust",
        choices=("huber", "cauchy"),
        help="robust loss against outlying depths, for depth images alone (default: least squares)",
    )
    fit.add_argument(
        "--open", action="store_true", help="the cone has no base disc (default: capped)"
    )
    fit.add_argument(
        "--noise",
        type=float,
        metavar="SIGMA",
        help="the depth's noise level (standard deviation, metres) that the fit "
        "is judged against (default: estimated from each image's pixel-to-pixel "
        "differences, which miss smoothed depth and a rendered mesh's flat facets); "
        "fitting depth images alone it weighs no residual but decides whether a "
        "fit counts as converged (and which starts are tried); beside --mask views "
        "it weighs the depth against the edges",
    )
    fit.add_argument(
        "--json",
        metavar="OUT.json",
        help="write the fit as JSON: base, axis, height, radius, apex (metres), std "
        "per field, converged, message, steps, rms (metres: depth residual; with "
        "--mask: pixels, edge distance), unidentified",
    )
    fit.add_argument(
        "--overlay",
        metavar="OUT.png",
        help="write a PNG of the colour-mapped depth (grey mask for a mask view) "
        "with the fitted silhouette and axis drawn on it; with several views, one "
        "per view: OUT-view0.png, OUT-view1.png, ... in command-line order",
    )
    fit.add_argument(
        "--json-dir",
        metavar="DIR",
        help="many images: write each image's fit JSON to DIR/<name>.json "
        "(DIR is created if missing)",
    )
    fit.add_argument(
        "--overlay-dir",
        metavar="DIR",
        help="many images: write each image's overlay to DIR/<name>-overlay.png",
    )
    fit.add_argument(
        "--csv",
        metavar="OUT.csv",
        help="many images: a summary, one row per image: file, base_x..radius, "
        "std_base_x..std_radius, rms, steps, converged, message (why it failed)",
    )
    fit.add_argument(
        "--batch-size",
        type=int,
        default=8,
        metavar="N",
        help="many images: fit up to N consecutive images of one size together "
        "in one compiled call (default 8; 1: one by one). --robust and --verbose "
        "fit one by one",
    )
    fit.add_argument("--verbose", action="store_true", help="print the solver's progress")
    fit.add_argument("--quiet", action="store_true", help="print no summary and no progress bar")
    fit.set_defaults(handler=_cmd_fit)

    demo = commands.add_parser(
        "demo",
        help="render a built-in scene with noise, fit it with no guess, compare",
        description="Render a built-in 160x120 scene with depth noise, fit it with no initial "
        "guess, print the truth beside the fit, and write an overlay.",
        epilog=_EPILOG,
        formatter_class=formatter,
    )
    demo.add_argument(
        "--noise",
        type=float,
        default=0.002,
        metavar="SIGMA",
        help="depth noise standard deviation, metres (default 0.002)",
    )
    demo.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the noise, integer >= 0 (default 0)",
    )
    demo.add_argument(
        "--overlay",
        default="conefit-demo.png",
        metavar="OUT.png",
        help="overlay PNG to write (default conefit-demo.png)",
    )
    demo.add_argument("--quiet", action="store_true", help="print no comparison")
    demo.set_defaults(handler=_cmd_demo)
    return parser, fit


def _parse_args(parser, fit_parser, argv: list[str]) -> argparse.Namespace:
    """`parser.parse_args(argv)`, except that `conefit fit` takes DEPTH arguments anywhere
    (argparse itself takes only the first run of positionals) and gets `args.views`: its depth
    images and masks in command-line order, which is how they pair with the --camera options.

    Raises SystemExit as argparse does.
    """
    args, extras = parser.parse_known_args(argv)
    if args.command != "fit":
        if extras:
            parser.error(f"unrecognized arguments: {' '.join(extras)}")
        return args
    # Extras are positionals after the first run, unknown options, and a `--` with what
    # follows it (all positionals).
    cut = extras.index("--") if "--" in extras else len(extras)
    unknown = [
        e
        for e in extras[:cut]
        if e.startswith("-") and e != "-" and not _NEGATIVE_NUMBER.match(e) and " " not in e
    ]
    if unknown:
        fit_parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    positionals = list(args.depth) + extras[:cut] + extras[cut + 1 :]
    args.views = _views_in_order(fit_parser, argv[argv.index("fit") + 1 :])
    in_order = (
        [path for kind, path in args.views if kind == "depth"],
        [path for kind, path in args.views if kind == "mask"],
    )
    if in_order != (positionals, list(args.mask or [])):
        raise RuntimeError(
            f"conefit fit: the views in order {args.views} disagree with "
            f"argparse's {positionals}, {args.mask}"
        )
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with `argv` (default `sys.argv[1:]`); returns the exit code."""
    parser, fit_parser = _parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parse_args(parser, fit_parser, argv)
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
