"""The rig's MCAP (``hil log``) behind the reader interface: :class:`McapLogReader`.

Reading is :func:`hil.mcaplog.reader.read_run`'s (summary, chunk index,
recovery of a file cut short); the frames are checked like every other
format's (:func:`~hil.logs.damage.table_damage`). Whatever the MCAP library
raises on a damaged file that is not already a
:class:`~hil.errors.LogError` becomes one line "cannot read".
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator

from hil.errors import LogError
from hil.logs.damage import one_line
from hil.logs.formats.base import CHUNK_ROWS, LogFrame, LogReader, as_set
from hil.logs.frames import FrameTable

__all__ = ["McapLogReader"]

#: What the MCAP reading stack may raise on a damaged file (besides LogError).
_DAMAGE = (ValueError, KeyError, IndexError, TypeError, struct.error, zlib.error, OverflowError, UnicodeError,
           EOFError, OSError, AttributeError, RecursionError, MemoryError)


class McapLogReader(LogReader):
    """The rig's MCAP, through :func:`hil.mcaplog.reader.read_run`.

    Parameters
    ----------
    path : str or Path
    strict : bool
        Raise on any damage instead of recovering.
    channel_map
        Ignored (the MCAP names its segments).
    """

    format = "mcap"

    def __init__(self, path, *, strict: bool = False, channel_map=None) -> None:
        super().__init__(path, channel_map=channel_map)
        from hil.mcaplog.reader import read_run

        try:
            self.run = read_run(self.path, strict=strict)
        except _DAMAGE as exc:
            raise LogError(f"{self.path}: cannot read the MCAP ({type(exc).__name__}: {one_line(exc)})") from None
        self.stats.problems = self.run.problems

    @property
    def dbc_text(self):
        return self.run.dbc_text

    @property
    def scenario_text(self):
        return self.run.scenario_text

    @property
    def metadata(self) -> dict:
        return self.run.metadata

    @property
    def segments(self) -> list[str]:
        return self.run.segments

    def frames(self, segments=None, ids=None) -> Iterator[LogFrame]:
        """Frames in receive-time order (segments merged), as :class:`LogFrame`."""
        for table in self.chunks(segments=segments, ids=ids):
            names = table.segments
            for i, code in enumerate(table.segment.tolist()):
                yield LogFrame(names[code], table.message(i))

    def _check_segments(self, segs) -> None:
        known = {c.segment for c in self.run.channels.values() if c.kind == "raw"}
        if segs is not None and segs - known:
            raise LogError(f"{self.path}: no segment {', '.join(sorted(segs - known))} in the log "
                           f"(has {', '.join(sorted(known)) or 'none'})")

    def chunks(self, *, segments=None, ids=None, rows: int = CHUNK_ROWS) -> Iterator[FrameTable]:
        """The frames as consecutive tables (receive-time order, one batch in memory)."""
        from hil.logs.mcap_columns import iter_tables

        segs = as_set(segments)
        self._check_segments(segs)
        try:
            for table in iter_tables(self.run, self.path, segments=segs, ids=ids, rows=rows):
                yield self.sane(table)
        except _DAMAGE as exc:
            self.stats.problem(f"{self.path}: cannot read further ({type(exc).__name__}: {one_line(exc)}); "
                               "read up to there")

    def table(self, *, segments=None, ids=None, parallel: bool | None = None,
              exact_timestamps: bool = True) -> FrameTable:
        """Fast path: the raw-frame records parsed in bulk (:mod:`hil.logs.mcap_columns`), in receive-time order.

        ``exact_timestamps=False`` skips parsing the float timestamps (``timestamp_s`` is
        then the log time in seconds, within 0.25 us); ``parallel`` forces or forbids
        the two-process read (default: by size).
        """
        from hil.logs.mcap_columns import read_table

        segs = as_set(segments)
        self._check_segments(segs)
        try:
            table, problems = read_table(self.run, self.path, segments=segs, ids=ids, parallel=parallel,
                                         exact_timestamps=exact_timestamps)
        except _DAMAGE as exc:
            raise LogError(f"{self.path}: cannot read the MCAP ({type(exc).__name__}: {one_line(exc)})") from None
        self.stats.problems = problems
        return self.sane(table)

    def close(self) -> None:
        self.run.close()
