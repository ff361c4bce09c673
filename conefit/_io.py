"""Files: the error every reader and writer raises, outputs written atomically.

conefit reads and writes its files in `_io_images` (depth images and masks), `_io_camera`
(calibrations) and `_io_cone` (cones and fits as JSON), on top of this module. Everything is
NumPy and OpenCV; JAX is touched only when a `Camera` or `Cone` is built. Every file that cannot
be read, or holds something inconsistent, raises `InputError`, whose message is one line that
starts with the file's path (as given) and says what is wrong, e.g. `depth.png: 8-bit image; a
depth PNG must be 16-bit (uint16)`. The command line prints exactly that line. Writers go
through `atomic_write`: a temporary file beside the target, then `os.replace`, so a target is
either untouched or complete; `write_all` does the same for several outputs together.
"""

from __future__ import annotations

import contextlib
import difflib
import json
import os
import re
import secrets
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import IO, Any

# OpenCV reads this when its EXR codec is first used; it must be set before that, and setting
# it before the import is the documented way. `setdefault` leaves a user's explicit choice alone.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402


class InputError(ValueError):
    """A file that cannot be read or written, or holds something inconsistent.

    `str(error)` is one line, `"{path}: {reason}"` (just the reason for a bad option that
    belongs to no file). `path` and `reason` are also attributes, `path` being `None` then.
    """

    def __init__(self, path: str | os.PathLike | None, reason: str):
        self.path = None if path is None else os.fspath(path)
        # One line, whatever an underlying library put into its message.
        self.reason = " ".join(str(reason).split())
        message = self.reason if self.path is None else f"{self.path}: {self.reason}"
        super().__init__(message)

    def __reduce__(self):
        return type(self), (self.path, self.reason)


# ---------------------------------------------------------------------- atomic writes


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """Write a file all at once: a binary file object for a temporary beside `path`.

    The temporary is named `.{name}.tmp-{random}{suffix}` in the target's directory (the real
    extension stays last, so format detection by name still works on it). When the block ends
    normally the data is flushed to disk and the temporary replaces `path` with `os.replace`,
    atomic on POSIX and Windows; when it raises, the temporary is removed and `path` is left as
    it was. The file gets the permissions of a newly created file (the umask applies).

    OS errors while opening or replacing (no such directory, permission denied, `path` is a
    directory) become `InputError` naming `path`; exceptions from the block pass through.
    """
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise InputError(path, f"cannot write: directory {directory!r} does not exist")
    _, suffix = os.path.splitext(name)
    while True:
        temp = os.path.join(directory, f".{name}.tmp-{secrets.token_hex(4)}{suffix}")
        try:
            # Exclusive creation with the umask's permissions (mkstemp's would be 0o600).
            file = open(temp, "xb")
            break
        except FileExistsError:
            continue
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror}") from err
    try:
        with file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        try:
            os.replace(temp, path)
        except OSError as err:
            raise InputError(path, f"cannot write: {err.strerror}") from err
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """`data` written to `path` with `atomic_write`."""
    with atomic_write(path) as file:
        file.write(data)


def write_all(writers: Sequence[tuple[str, Callable[[str], None]]]) -> None:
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


def ensure_not_input(
    output_path: str | os.PathLike, input_paths: Iterable[str | os.PathLike | None]
) -> None:
    """Raise `InputError` if `output_path` is the same file as one of `input_paths`.

    Compared by resolved path (symlinks, `..`) and, where both exist, by `os.path.samefile`
    (hard links). `None` entries are skipped, so optional inputs can be passed as they are.
    """
    out = os.fspath(output_path)
    out_real = os.path.realpath(out)
    for input_path in input_paths:
        if input_path is None:
            continue
        inp = os.fspath(input_path)
        same = os.path.realpath(inp) == out_real
        if not same and os.path.exists(out) and os.path.exists(inp):
            same = os.path.samefile(out, inp)
        if same:
            raise InputError(out, f"output is the input file {inp}; refusing to overwrite an input")


def check_outputs(
    outputs: dict[str, str | None] | Sequence[tuple[str, str | None]],
    inputs: Sequence[str | None],
) -> None:
    """Refuse, before any work, outputs that overwrite an input or each other, that are
    directories, or whose directory does not exist.

    `outputs` maps (or pairs) an option's name to its path, None where not given. An output is
    an input when both resolve to the same path (symlinks, `..`) or are the same existing file
    (hard links), as in `ensure_not_input`; here in time linear in the number of files,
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
            raise InputError(None, f"{other_option} and {option} are the same file {other}")
        seen[real] = (option, path)


# ---------------------------------------------------------------------- reading


def read_bytes(path) -> bytes:
    """The whole of a file; a missing, unreadable or empty one is an `InputError`."""
    try:
        with open(path, "rb") as file:
            data = file.read()
    except FileNotFoundError as err:
        raise InputError(path, "no such file") from err
    except IsADirectoryError as err:
        raise InputError(path, "is a directory, not a file") from err
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror or err}") from err
    if not data:
        raise InputError(path, "empty file")
    return data


def parse_json(path, text: str) -> Any:
    """`json.loads` (data only: objects, arrays, strings, numbers), every failure an
    `InputError`: bad syntax, nesting deeper than Python's recursion limit, and integers with
    more digits than Python converts (`sys.get_int_max_str_digits`)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(
            path, f"not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})"
        ) from err
    except RecursionError:
        # Raised and unwound inside the decoder: the interpreter is fine afterwards.
        raise InputError(path, "not valid JSON for conefit: nested too deeply") from None
    except ValueError as err:
        raise InputError(path, f"not valid JSON ({err})") from err


def json_number(path, key: str, value: Any) -> float:
    """A JSON field that must be a number (not a bool), as a float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"`{key}` must be a number, got {value!r}")
    return float(value)


def shape_text(shape: tuple[int, ...]) -> str:
    """`3x3`, `1x5`, or `a scalar`: a shape as messages name it."""
    return "x".join(str(s) for s in shape) if shape else "a scalar"


def unknown_keys(unknown: Iterable[str], known: Iterable[str]) -> str:
    """The reason for keys a file should not hold, each with the known key it is closest to."""
    parts = []
    for key in unknown:
        close = difflib.get_close_matches(str(key), list(known), n=1)
        parts.append(f"{key!r} (did you mean {close[0]!r}?)" if close else repr(key))
    return f"unknown key{'s' * (len(parts) > 1)} {', '.join(parts)}; expected {', '.join(known)}"


# ---------------------------------------------------------------------- OpenCV


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    # OpenCV logs its own warnings to stderr ("PNG input buffer is incomplete"); the reason
    # reaches the user in the InputError instead, as the one line the CLI promises.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def opencv_reason(err: BaseException) -> str:
    """The informative tail of an OpenCV error: 'line 3: Missing , between the elements'."""
    message = str(err)
    match = re.search(r"\((\d+)\): ([^']*)'", message)
    if match:
        return f"line {match[1]}: {match[2].strip()}"
    match = re.search(r"error: \([-\d]+:[^)]*\) (.*)", message)
    return match[1].strip() if match else message.strip()
