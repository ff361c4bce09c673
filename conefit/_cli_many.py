"""`conefit fit` over many depth images: each fitted on its own (in batches of one image size
where this build has `fit_depth_batch`), one JSON and overlay each, one CSV row each, carrying
on past an image that cannot be read or fitted."""

from __future__ import annotations

import csv
import io
import os
import sys
from collections.abc import Sequence

import jax
import numpy as np

from ._cli_fitters import call_fitter, fit_record, load_fit_depth, load_fit_depth_batch
from ._cli_options import FIELDS, UsageError, one_line, plural
from ._cone import Cone
from ._io import InputError, atomic_write, check_outputs, write_all
from ._io_camera import read_cameras
from ._io_cone import read_cone, write_json
from ._io_images import read_depth
from ._overlay import write_overlay
from ._progress import Progress, isatty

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
            for name in FIELDS:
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
            raise UsageError(
                f"{option}: {writer_of[name]} and {path} would both write "
                f"{target}; rename one or fit them in separate runs"
            )
        if name in writer_of:
            raise UsageError(f"{path} is given twice")
        writer_of[name] = path
        outputs[path] = target
    return outputs


# `--batch-size`'s default (`batch_size_for`). On a CPU a batch of 8 640x480 images fits about
# 1.35x the images per second of one-by-one fits once both are compiled (0.16 s an image
# against 0.22 s), but a process spends 10-27 s more compiling the batch's programs, or loading
# them from the cache and tracing them, than the one-image fitter's: 16 images took 27 s in
# batches with a warm cache (67-69 s cold) where one by one took 13-17 s (39-49 s). One by one
# is the faster up to some 200-500 images (benchmarks/RESULTS.md, bench_batch and
# bench_cli_batch). Other backends take the batch, made for them.
AUTO_BATCH_IMAGES = 256
AUTO_BATCH_SIZE = 8


def batch_size_for(n_images: int) -> int:
    """`--batch-size` where none is given: AUTO_BATCH_SIZE for AUTO_BATCH_IMAGES images and more
    or on a backend other than the CPU, else 1 (one by one)."""
    if jax.default_backend() != "cpu" or n_images >= AUTO_BATCH_IMAGES:
        return AUTO_BATCH_SIZE
    return 1


def _make_directory(option: str, directory: str | None) -> None:
    if directory is None or os.path.isdir(directory):
        return
    try:
        os.mkdir(directory)
    except OSError as err:
        raise InputError(directory, f"cannot create {option}: {err.strerror}") from err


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
    """One image's FitResult, or the UsageError with which the fitter refused it."""
    try:
        return fit_one(depth, camera)
    except UsageError as err:
        return err


def _fit_batch(fit_depth_batch, fit_one, group, size: int, fit_options, progress) -> list:
    """A FitResult or UsageError for each image of a run of one size, fitted in one call of
    `fit_depth_batch`, padded to `size` images with copies of the last one so that every batch
    has the same shape (one compilation). Where the batch fitter refuses the batch (an image
    with too few valid pixels, say), the images are fitted one by one, each with its own
    verdict, and a warning says so."""
    depths = [depth for _, _, depth in group]
    cameras = [camera for _, camera, _ in group]
    pad = size - len(group)
    try:
        result = call_fitter(
            fit_depth_batch,
            np.stack(depths + depths[-1:] * pad),
            cameras + cameras[-1:] * pad,
            **fit_options,
        )
    except UsageError as err:
        progress.write(
            f"conefit fit: warning: fitting {plural(len(group), 'image')} together "
            f"failed ({err}); fitting them one by one",
            sys.stderr,
        )
        return [_fit_or_error(fit_one, depth, camera) for _, camera, depth in group]
    return [result[i] for i in range(len(group))]


def _record_outcome(path, outcome, camera, depth, jsons, overlays, counts, progress, quiet):
    """Write an image's JSON and overlay, report it, count it, and return its CSV row.
    `outcome` is its FitResult or the error (InputError, UsageError) that stopped it."""
    record = None
    try:
        if isinstance(outcome, Exception):
            raise outcome
        record = fit_record(outcome)
        writers = []
        if path in jsons:
            writers.append((jsons[path], lambda p: write_json(p, record)))
        if path in overlays:
            writers.append(
                (overlays[path], lambda p: write_overlay(p, depth, camera, outcome.cone))
            )
        write_all(writers)
    except (InputError, UsageError) as err:
        own = isinstance(err, InputError) and err.path == path
        reason = err.reason if own else one_line(err)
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


def _check_many_outputs(args, paths: Sequence[str], camera_paths: Sequence[str]):
    """The per-image outputs, `({image: its JSON}, {image: its overlay})`, after refusing, before
    any work, options for one image's outputs and outputs that cannot be written."""
    for option, value, instead in (
        ("--json", args.json, "--json-dir DIR"),
        ("--overlay", args.overlay, "--overlay-dir DIR"),
    ):
        if value is not None:
            raise UsageError(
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
    check_outputs(outputs, inputs)
    return jsons, overlays


def _read_chunk(chunk, cameras: dict, scale: float):
    """The images of `chunk` ((path, camera path) pairs) read: `(outcomes, images)`, where
    `outcomes[k]` is the InputError of image k if it could not be read (else None), and
    `images` holds `(k, camera, depth)` for each image that could."""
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
    return outcomes, images


def fit_many(args, paths: Sequence[str], camera_paths: Sequence[str], scale, fixed) -> int:
    """Fit each depth image on its own (in batches of --batch-size images of one size with
    `fit_depth_batch` where this build has it and the batch size is above 1, else one by one
    with `fit_depth`; `batch_size_for` where --batch-size is not given); one JSON
    (and overlay) each, one CSV row each; an image that cannot be read or fitted is recorded
    in its row and the run goes on. With --track, one by one, each image from the last
    converged fit where there is one (benchmarks/bench_track.py: what it buys), again from
    --init or no guess where that fit does not converge; an image that does not converge
    either way hands the next one no start, one that fails (unreadable, no valid pixels)
    leaves it as it was."""
    jsons, overlays = _check_many_outputs(args, paths, camera_paths)
    fit_depth = load_fit_depth()
    if fit_depth is None:
        print("conefit fit: not available in this build", file=sys.stderr)
        return 2
    cameras = read_cameras(camera_paths)
    init = None if args.init is None else read_cone(args.init)
    _make_directory("--json-dir", args.json_dir)
    _make_directory("--overlay-dir", args.overlay_dir)

    fit_depth_batch = load_fit_depth_batch()
    batch_size = batch_size_for(len(paths)) if args.batch_size is None else args.batch_size
    batched = (
        fit_depth_batch is not None
        and batch_size > 1
        and args.robust is None
        and args.max_pixels is None
        and not args.track
        and not args.verbose
    )
    size = min(batch_size, len(paths)) if batched else 1
    fit_options = dict(init=init, fixed=fixed, capped=not args.open, noise=args.noise)

    def fit_from(depth, camera, init):
        return call_fitter(
            fit_depth, depth, camera, **{**fit_options, "init": init}, robust=args.robust,
            max_pixels=args.max_pixels, verbose=args.verbose,
        )  # fmt: skip

    # --track: the last converged fit, which the next image starts from.
    track = {"cone": None, "again": 0}

    def fit_tracked(depth, camera):
        previous, result = track["cone"], None
        if previous is not None:
            # The fixed fields stay --init's, not the previous fit's rounding of them.
            start = Cone(**{f: getattr(init if f in fixed else previous, f) for f in FIELDS})
            try:
                result = fit_from(depth, camera, start)
            except UsageError:
                pass  # the fit from --init or no guess says what is wrong
        again = previous is not None and (result is None or not bool(result.converged))
        if result is None or again:
            # An image no fit can take (no valid pixels: a dropped frame) raises here and, like
            # one that cannot be read, leaves the start to the next image as it was.
            result = fit_from(depth, camera, init)
            track["again"] += again
        track["cone"] = result.cone if bool(result.converged) else None
        return result

    fit_one = fit_tracked if args.track else lambda depth, camera: fit_from(depth, camera, init)

    rows, counts = [], {"converged": 0, "not converged": 0, "failed": 0}
    progress = Progress(len(paths), sys.stderr, enabled=not args.quiet and isatty(sys.stderr))
    try:
        for first in range(0, len(paths), size):
            chunk = list(zip(paths[first : first + size], camera_paths[first : first + size]))
            # Read the chunk; fit each run of images of one size together.
            outcomes, images = _read_chunk(chunk, cameras, scale)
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
            write_all([(args.csv, lambda p: _write_csv(p, rows))])
        raise
    finally:
        progress.close()
    if args.csv is not None:
        write_all([(args.csv, lambda p: _write_csv(p, rows))])
    if not args.quiet:
        note = f"; summary -> {args.csv}" if args.csv is not None else ""
        if args.track and track["again"]:
            start = "--init" if init is not None else "no guess"
            note = (
                f"; {plural(track['again'], 'image')} fitted again from {start} "
                f"(the previous fit's start did not converge){note}"
            )
        print(
            f"{plural(len(paths), 'image')}: {counts['converged']} converged, "
            f"{counts['not converged']} did not converge, {counts['failed']} failed{note}"
        )
    return 0 if counts["converged"] == len(paths) else 1
