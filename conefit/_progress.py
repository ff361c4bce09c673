"""The progress bar of `conefit fit` over many images."""

from __future__ import annotations

import math
import time


def isatty(stream) -> bool:
    """Whether `stream` is a terminal (False for a stream without `isatty`, or closed)."""
    method = getattr(stream, "isatty", None)
    try:
        return bool(method and method())
    except ValueError:  # a closed stream
        return False


def duration(seconds: float) -> str:
    """`m:ss`, or `h:mm:ss` from an hour on; `?` where the time is not finite."""
    if not math.isfinite(seconds):
        return "?"
    minutes, seconds = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


class Progress:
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
            line += f" {rate:.2f} images/s, {duration((self.total - self.done) / rate)} left"
        else:
            line += f" {duration(now - self.start)} elapsed"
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
        """Take the bar off the terminal."""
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
