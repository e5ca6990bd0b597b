"""A dependency-free progress display on stderr for long commands.

On a terminal it redraws one line; elsewhere (CI logs) it prints a line at
every quarter so logs stay short.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress", "CountProgress"]


class Progress:
    """Callable progress reporter: ``progress(fraction)`` with 0 <= fraction <= 1."""

    def __init__(self, label: str, *, stream: TextIO | None = None, width: int = 30) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.monotonic()
        self._last_quarter = -1

    def __call__(self, fraction: float) -> None:
        f = min(max(float(fraction), 0.0), 1.0)
        elapsed = time.monotonic() - self._t0
        if self.tty:
            filled = int(round(f * self.width))
            bar = "#" * filled + "." * (self.width - filled)
            end = "\n" if f >= 1.0 else ""
            self.stream.write(f"\r{self.label} [{bar}] {100 * f:5.1f}% {elapsed:6.1f} s{end}")
            self.stream.flush()
        else:
            quarter = int(f * 4)
            if quarter > self._last_quarter:
                self._last_quarter = quarter
                self.stream.write(f"{self.label}: {100 * quarter / 4:.0f}% ({elapsed:.1f} s)\n")
                self.stream.flush()


class CountProgress:
    """Progress of countable work with rate and ETA: ``progress(done, total)``.

    The rate counts only the work done since this object was created (a resumed
    sweep's finished runs do not inflate it). On a terminal it redraws one line;
    elsewhere it prints a line at every tenth.
    """

    def __init__(self, label: str, unit: str = "runs", *, stream: TextIO | None = None, width: int = 30) -> None:
        self.label = label
        self.unit = unit
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.monotonic()
        self._start: int | None = None
        self._last_tenth = -1

    def line(self, done: int, total: int) -> str:
        if self._start is None:
            self._start = done
        elapsed = time.monotonic() - self._t0
        new = done - self._start
        rate = new / elapsed if elapsed > 0 and new > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        f = done / total if total else 1.0
        filled = int(round(f * self.width))
        eta_s = "--" if eta != eta else f"{eta:.0f} s"
        return (f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} {self.unit} "
                f"{100 * f:5.1f}%  {rate:,.0f} {self.unit}/s  elapsed {elapsed:.1f} s  ETA {eta_s}")

    def __call__(self, done: int, total: int) -> None:
        text = self.line(done, total)
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= total else ""))
            self.stream.flush()
            return
        tenth = int(10 * done / total) if total else 10
        if tenth > self._last_tenth:
            self._last_tenth = tenth
            self.stream.write(text + "\n")
            self.stream.flush()
