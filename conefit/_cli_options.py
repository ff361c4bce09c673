"""What the commands share about their options: the usage error, checks of option values,
`--fix`'s fields, and small pieces of their messages."""

from __future__ import annotations

import numpy as np

FIELDS = ("base", "axis", "height", "radius")


class UsageError(ValueError):
    """A bad option value: reported as one line, exit code 2."""


def plural(n: int, noun: str) -> str:
    """ "1 image", "3 images"."""
    return f"{n} {noun}{'s' * (n != 1)}"


def one_line(err: BaseException) -> str:
    """`str(err)` with its whitespace, newlines included, collapsed to single spaces."""
    return " ".join(str(err).split())


def positive(name: str, value: float) -> float:
    """`value` of option `name`, which must be finite and > 0."""
    if not (np.isfinite(value) and value > 0):
        raise UsageError(f"{name} must be a finite number > 0, got {value:g}")
    return value


def non_negative(name: str, value: float) -> float:
    """`value` of option `name`, which must be finite and >= 0."""
    if not (np.isfinite(value) and value >= 0):
        raise UsageError(f"{name} must be a finite number >= 0, got {value:g}")
    return value


def parse_fix(text: str | None) -> tuple[str, ...]:
    """`--fix base,axis` as `("base", "axis")`: known fields, each once, in the order given."""
    if text is None:
        return ()
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in FIELDS]
    if unknown:
        raise UsageError(
            f"--fix: unknown field{'s' * (len(unknown) > 1)} {', '.join(map(repr, unknown))}; "
            f"choose from {', '.join(FIELDS)}"
        )
    if not names:
        raise UsageError(f"--fix needs at least one of {', '.join(FIELDS)}")
    return tuple(dict.fromkeys(names))
