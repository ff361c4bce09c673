"""The command line: `conefit render`, `conefit fit` and `conefit demo`.

This module parses the command line and runs a command; `_cli_render` (render, demo),
`_cli_fit` (fit) and `_cli_many` (fit over many images) do the work, reading and writing files
through `conefit._io` and its `_io_*` siblings. The CLI holds no maths. Every expected failure
(a bad file, a bad option value, an output that would overwrite an input or cannot be written)
becomes one line on stderr, `conefit <command>: error: <what>`, and exit code 2, with nothing
written: all of a command's outputs are first written to temporaries beside their targets and
renamed into place only once every one of them has been written. Unexpected exceptions, which
are bugs, keep their traceback.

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
import os
import re
import sys
from collections.abc import Sequence

import jax

import conefit

from . import _jit_cache
from ._cli_fit import cmd_fit
from ._cli_options import UsageError, one_line
from ._cli_render import cmd_demo, cmd_render
from ._io import InputError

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


def _configure_jax() -> None:
    """JAX's process-wide settings for a run of the command line, made here and not on
    `import conefit`: the persistent compilation cache, and the fitters' leave to clear JAX's
    caches where a run over images of many sizes would exhaust the process's memory maps (the
    command line holds no compiled programs of its own to lose)."""
    _enable_compilation_cache()
    _jit_cache.clear_when_maps_run_out()


# ---------------------------------------------------------------------- views in order

# argparse's own test for a negative number: such a token is a value, not an option, in a
# parser that has no option string that looks like one (conefit's have none).
_NEGATIVE_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$")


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


# ---------------------------------------------------------------------- parser


_FORMATTER = argparse.RawDescriptionHelpFormatter


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error reported as the one line every expected failure is,
    `conefit fit: error: <what> (see conefit fit --help)`, instead of the usage text and then
    the error. Subparsers are of the same class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def _parser() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """The `conefit` parser and its `fit` subparser."""
    parser = _Parser(
        prog="conefit",
        description="Differentiable ray-cone intersection, rendering and cone fitting in JAX. "
        "Units: metres for lengths and depths, pixels for images.",
        epilog=_EPILOG,
        formatter_class=_FORMATTER,
    )
    parser.add_argument("--version", action="version", version=f"conefit {conefit.__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    _add_render(commands)
    fit = _add_fit(commands)
    _add_demo(commands)
    return parser, fit


def _add_render(commands) -> None:
    """`conefit render`."""
    render = commands.add_parser(
        "render",
        help="render a cone's depth image (and mask) as a camera sees it",
        description="Render the camera-frame depth z (metres) of a cone, optionally with "
        "Gaussian noise, and its silhouette mask. Pixels whose ray misses the cone are 0 "
        "(invalid) in the depth image.",
        epilog=_EPILOG,
        formatter_class=_FORMATTER,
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
    render.set_defaults(handler=cmd_render)


def _add_fit(commands) -> argparse.ArgumentParser:
    """`conefit fit`, the parser `_parse_args` also needs."""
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
        formatter_class=_FORMATTER,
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
        "--max-pixels",
        type=int,
        metavar="N",
        help="depth images alone: fit a uniform subsample of at most N of each image's valid "
        "pixels (N >= 2000), faster, with error bars that grow as the subsample shrinks "
        "(default: every pixel); fits one by one",
    )
    fit.add_argument(
        "--track",
        action="store_true",
        help="many depth images of one cone, in order (frames of a sequence): each image's "
        "fit starts from the previous image's where that one converged (faster: no "
        "starting cones to search; an image that fails, unreadable or with no valid "
        "pixels, is passed over), and an image whose fit from there does not converge "
        "is fitted again from --init or from no guess; fits one by one",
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
    _add_fit_outputs(fit)
    fit.set_defaults(handler=cmd_fit)
    return fit


def _add_fit_outputs(fit: argparse.ArgumentParser) -> None:
    """`conefit fit`'s outputs, batches and verbosity, after its inputs in `--help`."""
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
        default=None,
        metavar="N",
        help="many images: fit up to N consecutive images of one size together "
        "in one compiled call (1: one by one). Default: 8 from 256 images on, or on a "
        "GPU; below that one by one, which on a CPU is faster (the batch's programs take "
        "longer to compile than they save). --robust, --max-pixels, --track and --verbose "
        "fit one by one",
    )
    fit.add_argument("--verbose", action="store_true", help="print the solver's progress")
    fit.add_argument("--quiet", action="store_true", help="print no summary and no progress bar")


def _add_demo(commands) -> None:
    """`conefit demo`."""
    demo = commands.add_parser(
        "demo",
        help="render a built-in scene with noise, fit it with no guess, compare",
        description="Render a built-in 160x120 scene with depth noise, fit it with no initial "
        "guess, print the truth beside the fit, and write an overlay.",
        epilog=_EPILOG,
        formatter_class=_FORMATTER,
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
    demo.set_defaults(handler=cmd_demo)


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
        _configure_jax()
        return args.handler(args)
    except (InputError, UsageError) as err:
        print(f"{prefix}: error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
