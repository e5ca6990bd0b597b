"""One reader per log format behind one interface (python-can style): :func:`open_log`.

=========  ===============================  ==============================================================
format     files                            reader (:mod:`hil.logs.formats`)
=========  ===============================  ==============================================================
``mcap``   the rig's ``run.mcap``           :class:`McapLogReader` (:func:`hil.mcaplog.reader.read_run`)
``candump``  ``.log`` (``candump -L``)      :class:`CandumpLogReader` (vectorized, exact)
``asc``    Vector ``.asc``                  :class:`AscLogReader` (python-can's ``ASCReader``, absolute times)
``blf``    Vector ``.blf``                  :class:`BlfLogReader` (python-can's ``BLFReader``)
``trc``    PEAK ``.trc``                    :class:`TrcLogReader` (python-can's ``TRCReader``)
=========  ===============================  ==============================================================

The format comes from the suffix (``.gz`` text files are read through gzip),
else from the first bytes. Iterating a reader yields :class:`LogFrame`
``(segment, message)`` in the file's order; :meth:`LogReader.chunks` gives
the same frames as a stream of numpy tables (constant memory), and
:meth:`LogReader.table` as one :class:`~hil.logs.frames.FrameTable`.

Segments
--------
The rig's MCAP names its segments (``ecu``, ``plant``). The other formats
only know bus channels; a channel is mapped to a segment by
:data:`DEFAULT_CHANNEL_SEGMENTS` (what ``hil export`` writes: ``vcan0`` is
the ECU segment, ``vcan1`` the plant's; python-can numbers Vector channels
from 0 and PEAK buses from 1) or a user's map; an unmapped channel is its own
segment, named by the channel.

Robustness
----------
Every reader is safe on any file: no traceback, no hang. A record that is
not a frame, or a frame that fails the sanity checks
(:mod:`hil.logs.damage`: timestamp within 0..9.2e9 s, ID, payload length,
DLC), is *counted per reason and skipped* (:attr:`ReadStats.damaged`, the
first few kept with position and escaped text). A reader built on python-can
is fed only records it can parse, resumed after any it cannot, and stopped
by a progress guard if it yields without advancing. A region skipped whole (a
cut BLF, a damaged MCAP chunk) is a *problem*. A file that is missing, not of
its format, or empty where a header is required raises
:class:`~hil.errors.LogError` with a one-line message.
"""

from __future__ import annotations

import gzip
import io
import os
import zlib
from collections.abc import Iterable
from pathlib import Path

from hil.errors import ConfigError, LogError
from hil.logs.damage import KEEP_EXAMPLES, ReadStats
from hil.logs.formats.asc import AscLogReader
from hil.logs.formats.base import CHUNK_ROWS, DEFAULT_CHANNEL_SEGMENTS, LogFrame, LogReader, parse_channel_map
from hil.logs.formats.blf import BlfLogReader
from hil.logs.formats.candump import CandumpLogReader
from hil.logs.formats.mcap import McapLogReader
from hil.logs.formats.trc import TrcLogReader

__all__ = [
    "FORMATS",
    "SUFFIXES",
    "CHUNK_ROWS",
    "DEFAULT_SEGMENT_CHANNELS",
    "DEFAULT_CHANNEL_SEGMENTS",
    "LogFrame",
    "ReadStats",
    "LogReader",
    "McapLogReader",
    "CandumpLogReader",
    "AscLogReader",
    "BlfLogReader",
    "TrcLogReader",
    "detect_format",
    "open_log",
    "parse_channel_map",
    "parse_ids",
    "no_frames_error",
]

#: Formats :func:`open_log` reads.
FORMATS = ("mcap", "candump", "asc", "blf", "trc")
#: File suffix -> format.
SUFFIXES = {".mcap": "mcap", ".log": "candump", ".candump": "candump", ".asc": "asc", ".blf": "blf", ".trc": "trc"}
#: The rig's segments and the bus channels ``hil export`` writes them as.
DEFAULT_SEGMENT_CHANNELS = {"ecu": "vcan0", "plant": "vcan1"}
#: Damaged records whose text is kept for the message (the counts are always exact).
KEEP_SKIPPED = KEEP_EXAMPLES


# --------------------------------------------------------------------------- dispatch

_READERS = {"mcap": McapLogReader, "candump": CandumpLogReader, "asc": AscLogReader, "blf": BlfLogReader,
            "trc": TrcLogReader}


def detect_format(path: str | os.PathLike) -> str:
    """Format of a log file: by suffix (``.gz`` stripped), else by its first bytes.

    Raises
    ------
    LogError
        Missing file, or no format recognised.
    """
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    if suffixes and suffixes[-1] in SUFFIXES:
        return SUFFIXES[suffixes[-1]]
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise LogError(f"cannot open {p}: {exc.strerror or exc}") from None
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if head.startswith(b"LOGG"):
        return "blf"
    if head.startswith(b"\x1f\x8b"):
        try:
            head = gzip.decompress(head) if len(head) < 4096 else gzip.GzipFile(fileobj=io.BytesIO(head)).read(2048)
        except (OSError, EOFError, zlib.error):
            head = b""
    text = head.decode("utf-8", "replace").lstrip()
    if text.startswith("("):
        return "candump"
    if text[:5].lower() in ("date ", "base "):
        return "asc"
    if text.startswith(";"):
        return "trc"
    raise LogError(f"{p}: unknown log format; name it .mcap, .log (candump -L), .asc, .blf or .trc, or pass --format")


def open_log(path: str | os.PathLike, *, format: str | None = None, channel_map=None,
             strict: bool = False) -> LogReader:
    """Open a log of any supported format.

    Parameters
    ----------
    path : str or Path
    format : str, optional
        One of :data:`FORMATS`; default :func:`detect_format`.
    channel_map : str or mapping, optional
        Channel -> segment for the non-MCAP formats (``"vcan0=ecu,vcan1=plant"``).
    strict : bool
        MCAP only: raise on damage instead of recovering.

    Raises
    ------
    LogError
        Missing or unreadable file, unknown or wrong format.
    ConfigError
        Malformed ``channel_map`` or unknown ``format``.
    """
    fmt = detect_format(path) if format is None else format
    if fmt not in _READERS:
        raise ConfigError(f"unknown log format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt == "mcap":
        return McapLogReader(path, strict=strict, channel_map=channel_map)
    return _READERS[fmt](path, channel_map=channel_map)


def parse_ids(text: str | Iterable | None) -> list[int] | None:
    """``"0x110,0x111,272"`` -> ``[272, 273, 272]`` (hex with ``0x``, else decimal); None stays None.

    Raises
    ------
    ConfigError
        On an item that is not an integer in 0..0x1FFFFFFF.
    """
    if text is None:
        return None
    items = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for item in items:
        if isinstance(item, int):
            value = item
        else:
            s = str(item).strip()
            if not s:
                continue
            try:
                value = int(s, 0)
            except ValueError:
                raise ConfigError(f"CAN id {s!r} is not an integer (write 0x110 or 272)") from None
        if not 0 <= value <= 0x1FFFFFFF:
            raise ConfigError(f"CAN id {value:#x} is outside 0..0x1FFFFFFF")
        out.append(value)
    return out


def no_frames_error(path, stats: ReadStats | None = None, *, filtered: bool = False) -> LogError:
    """The one-line :class:`LogError` for a log without (selected) frames, saying what was skipped."""
    text = f"{path}: no CAN frames" + (" after the filters" if filtered else "")
    if stats is not None and (stats.skipped_lines or stats.problems):
        parts = []
        if stats.skipped_lines:
            per = ", ".join(f"{r} {n}" for r, n in stats.damaged.most_common(3))
            first = ""
            if stats.examples:
                where, line, reason = stats.examples[0]
                first = f", first {where}: '{line}' ({reason})"
            parts.append(f"skipped {stats.skipped_lines} damaged record(s): {per}{first}")
        parts += [p.split(": ", 1)[-1] for p in stats.problems[:1]]
        text += " (" + "; ".join(parts) + ")"
    return LogError(text)
