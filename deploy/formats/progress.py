"""The one progress bar of every console script.

    with Progress(total, "homing-train", unit="samples") as bar:
        for batch in batches:
            ...
            bar.update(len(batch))

On a terminal it redraws one line with carriage returns (at most every `redraw_s`). Anywhere
else (a log file, a pipe, a CI job) it prints a plain line each time another `every_percent`
of the work is done, and one when it closes: at most 100 / every_percent + 2 lines and never a
carriage return, so logs stay readable.

Standard library only, beside `cli` for the same reason: every part, sitl included, uses it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import TextIO

DEFAULT_EVERY_PERCENT = 10.0
DEFAULT_REDRAW_S = 0.5


def is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress_text(label: str, done: int, total: int, unit: str, elapsed_s: float) -> str:
    """'label: 350/1000 frames (35%, 12 s)'."""
    percent = 100.0 * done / total if total > 0 else 100.0
    units = f" {unit}" if unit else ""
    return f"{label}: {done}/{total}{units} ({percent:.0f}%, {elapsed_s:.0f} s)"


class Progress:
    """A progress bar on `stream` (default stderr); `enabled=False` makes every call a no-op."""

    def __init__(self, total: int, label: str, *, unit: str = "", stream: TextIO | None = None,
                 enabled: bool = True, every_percent: float = DEFAULT_EVERY_PERCENT,
                 redraw_s: float = DEFAULT_REDRAW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not every_percent > 0:
            raise ValueError(f"every_percent must be positive, got {every_percent}")
        self.total, self.label, self.unit = max(int(total), 0), label, unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.terminal = enabled and is_terminal(self.stream)
        self.every_percent, self.redraw_s, self._clock = every_percent, redraw_s, clock
        self.done = 0
        self._t0 = clock()
        self._last_draw = -math.inf
        self._last_step = 0           # how many every_percent steps have been printed
        self._printed: int | None = None  # `done` as the last plain line showed it
        self._closed = False

    def update(self, n: int = 1) -> None:
        if not self.enabled or self._closed:
            return
        self.done += int(n)
        if self.terminal:
            now = self._clock()
            if now - self._last_draw >= self.redraw_s:
                self._last_draw = now
                self._write("\r" + self._text(), newline=False)
            return
        step = self._step()
        if step > self._last_step:
            self._last_step = step
            self._line()

    def close(self) -> None:
        """The final state: the last redraw and a newline, or the closing line."""
        if not self.enabled or self._closed:
            return
        self._closed = True
        if self.terminal:
            self._write("\r" + self._text())
        elif self._printed != self.done:  # not when the last line already said it all
            self._line()

    def _step(self) -> int:
        if self.total <= 0:
            return 0
        return int(min(self.done, self.total) * 100 / self.total // self.every_percent)

    def _text(self) -> str:
        return progress_text(self.label, self.done, self.total, self.unit,
                             self._clock() - self._t0)

    def _line(self) -> None:
        self._printed = self.done
        self._write(self._text())

    def _write(self, text: str, newline: bool = True) -> None:
        self.stream.write(text + ("\n" if newline else ""))
        self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
