"""A python-can text reader (ASC, TRC) wrapped so that no line can stop it, hang it or go uncounted.

python-can's text readers take any iterable of lines (their public
interface: "a path-like object or a file-like object"). :class:`TextFeed` is
that iterable: it numbers the lines, drops lines over :data:`MAX_LINE`
characters, and asks the format's *classifier* about each one:

``PASS``    a frame line or a header line: handed to python-can;
``SKIP``    a known non-frame line (comment, status event): not handed over, not counted;
a reason    a damaged line: counted under that reason, not handed over.

After each frame python-can yields, the frame lines handed over since the
previous one are checked: the last made the frame, any other made none and is
counted (``"not read by python-can"``). If python-can raises on a line, the
line is counted (``"python-can could not parse it"``) and a new reader is made
on the same feed, which first replays the header lines (what the old reader
knew of the file) and then goes on after the bad line; a reader that raises
again without having read a line, or yields more frames than it was handed
lines (:class:`~hil.logs.formats.base.ProgressGuard`), is stopped and the
stop is a problem.
"""

from __future__ import annotations

import gzip
import zlib
from collections.abc import Callable, Iterator

import can

from hil.errors import LogError
from hil.logs.damage import one_line
from hil.logs.formats.base import LogReader, ProgressGuard, quiet_logger

__all__ = ["PASS", "SKIP", "MAX_LINE", "TextFeed", "PythonCanTextReader"]

PASS, SKIP = "pass", "skip"
#: Longer lines are damaged without being parsed [characters] (a 64-byte CAN FD ASC line is ~400).
MAX_LINE = 2048


class TextFeed:
    """The line iterator handed to a python-can text reader (see the module docstring).

    Parameters
    ----------
    fh : text file
    classify : callable
        ``classify(line) -> (PASS | SKIP | reason, is_header)``.
    stats : ReadStats
    """

    def __init__(self, fh, classify: Callable[[str], tuple[str, bool]], stats) -> None:
        self._fh = fh
        self._classify = classify
        self._stats = stats
        self.line_no = 0
        self.frame_lines = 0  # frame lines handed over (the progress guard's count)
        self.header: list[str] = []
        self._replay: list[str] = []
        self._pending: list[tuple[int, str]] = []  # frame lines handed over since the last yielded frame
        self.current: tuple[int, str] = (0, "")

    def __iter__(self):
        return self

    def __next__(self) -> str:
        if self._replay:
            return self._replay.pop(0)
        while True:
            line = self._fh.readline(MAX_LINE + 1)
            if not line:
                raise StopIteration
            if len(line) > MAX_LINE and not line.endswith("\n"):
                self.line_no += 1
                self._stats.skip(self.line_no, line[:200], "line too long")
                while line and not line.endswith("\n"):
                    line = self._fh.readline(1 << 16)
                continue
            self.line_no += 1
            self.current = (self.line_no, line)
            verdict, is_header = self._classify(line)
            if verdict == SKIP:
                continue
            if verdict != PASS:
                self._stats.skip(self.line_no, line, verdict)
                continue
            if is_header:
                self.header.append(line)
            else:
                self.frame_lines += 1
                self._pending.append(self.current)
            return line

    # python-can calls these on its "file"
    def readline(self) -> str:
        try:
            return next(self)
        except StopIteration:
            return ""

    def close(self) -> None:  # python-can's stop(); the real file is closed by the reader that opened it
        pass

    def settle(self, produced: bool) -> None:
        """After python-can yielded a frame (``produced``) or finished: count the frame lines that made none."""
        lines = self._pending[:-1] if produced else self._pending
        for n, text in lines:
            self._stats.skip(n, text, "not read by python-can")
        self._pending = []

    def current_pending(self) -> bool:
        """Whether the line read last is a frame line not yet accounted for."""
        return bool(self._pending) and self._pending[-1] is self.current

    def resume(self, replay: list[str]) -> None:
        """The next reader first reads ``replay`` (the header as the old reader knew it)."""
        self._pending = []
        self._replay = list(replay)


class PythonCanTextReader(LogReader):
    """A text format read by a python-can reader class behind a :class:`TextFeed` (subclasses set the class)."""

    reader_class: type = can.ASCReader
    reader_kwargs: dict = {}

    def _open(self):
        try:
            if self.path.suffix.lower() == ".gz":
                return gzip.open(self.path, "rt", encoding="utf-8", errors="replace", newline="")
            return open(self.path, encoding="utf-8", errors="replace", newline="")
        except OSError as exc:
            raise LogError(f"cannot open {self.path}: {exc.strerror or exc}") from None

    def classify(self, line: str) -> tuple[str, bool]:  # pragma: no cover - per format
        """``(PASS | SKIP | damage reason, is_header)`` of one line."""
        raise NotImplementedError

    def replay_header(self, feed: TextFeed) -> list[str]:
        """Header lines a resumed reader reads first (default: every header line seen)."""
        return list(feed.header)

    def fix(self, msg: can.Message) -> can.Message:
        """Normalize what python-can made of a line (per format; default unchanged)."""
        return msg

    def _new_reader(self, feed: TextFeed):
        try:
            return self.reader_class(feed, **self.reader_kwargs)
        except Exception as exc:  # python-can validates its arguments and the file
            raise LogError(f"{self.path}: not a {self.format} file ({one_line(exc)})") from None

    def messages_of_file(self) -> Iterator[can.Message]:
        with self._open() as fh, quiet_logger(self.reader_class.__module__):
            feed = TextFeed(fh, self.classify, self.stats)
            guard = ProgressGuard(lambda: feed.frame_lines, f"python-can's {self.reader_class.__name__}")
            it = iter(self._new_reader(feed))
            failed_at = -1
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    feed.settle(False)
                    return
                except (OSError, EOFError, zlib.error) as exc:
                    self.stats.problem(f"{self.path}: read error after line {feed.line_no}: {one_line(exc)}; "
                                       "read up to there")
                    return
                except Exception as exc:  # python-can raised on a line: count it, resume after it
                    if feed.line_no == failed_at or (self.stats.frames == 0 and not feed.frame_lines):
                        if self.stats.frames == 0:
                            raise LogError(f"{self.path}: not a {self.format} file (line {feed.line_no}: "
                                           f"{one_line(exc)})") from None
                        self.stats.problem(f"{self.path}: python-can stopped at line {feed.line_no} "
                                           f"({one_line(exc)}); read up to there")
                        return
                    failed_at = feed.line_no
                    feed.settle(feed.current_pending())
                    n, text = feed.current
                    self.stats.skip(n, f"{text.rstrip()}  <- {one_line(exc, 80)}", "python-can could not parse it")
                    feed.resume(self.replay_header(feed))
                    it = iter(self._new_reader(feed))
                    continue
                feed.settle(True)
                if not guard.advanced():
                    self.stats.problem(guard.message(self.path))
                    return
                yield self.fix(msg)
