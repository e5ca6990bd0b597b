"""Vector ASC: python-can's ``ASCReader`` behind a strict line check, and a writer whose start time is exact.

Reading
-------
Absolute timestamps: the measurement start (``Begin Triggerblock``, else the
``date`` line; local time, as python-can reads it) plus each line's offset.
Each line is classified before python-can sees it (:func:`classify_line`):
header lines and frame lines of the exact shape below go to python-can;
known events (``Start of measurement``, ``Statistic:``, ``Status:``, ``SV:``,
``J1939TP``, ``Log trigger event``) are skipped; anything else -- also a line
that starts like ``TIME CHANNEL`` but is not a frame -- is counted as damaged::

    TIME CH ID[x] Rx|Tx d DLC BYTE...          data frame (bytes in the header's base)
    TIME CH ID[x] Rx|Tx r [DLC]                 remote frame
    TIME CH ErrorFrame                          error frame
    TIME CANFD CH Rx|Tx ID[x] [NAME] BRS ESI DLC LEN BYTE... ...   CAN FD

Writing (:class:`AscWriter`)
----------------------------
python-can's ``ASCWriter`` dates the file ``now`` and writes the start time's
milliseconds without leading zeros (``.46`` for 46 ms, which readers take as
460 ms: every time +0.414 s); its offsets count from the first frame's exact
time while the header holds it to 1 ms. This writer puts the start on the
whole second at or before the first frame (``date`` and ``Begin
Triggerblock``, ``.000``), and every offset is the frame's time minus that
second, with six decimals: absolute times come back within 0.5 us (+ one
float rounding).
"""

from __future__ import annotations

import datetime as _dt
import math
import re

import can
from can.util import channel2int

from hil.errors import LogError
from hil.logs.formats.text import PASS, SKIP, PythonCanTextReader

__all__ = ["AscLogReader", "AscWriter", "classify_line", "parse_date", "format_date"]

_MONTHS = {m: i + 1 for i, m in enumerate(("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct",
                                           "Nov", "Dec"))}
_MONTHS.update({"Mär": 3, "Mai": 5, "Okt": 10, "Dez": 12})
_DAYS = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
_DATE = re.compile(r"^(?:\w+\s+)?(\w+)\s+(\d{1,2})\s+(\d{1,2}):(\d{2}):(\d{2})(?:\.(\d{1,6}))?\s*(am|pm)?\s+(\d{4})$",
                   re.IGNORECASE)
_HEADER = re.compile(r"^\s*(?:date\s|base\s|//|(?:no\s+)?internal\s+events\s+logged|begin\s+triggerblock|"
                     r"end\s+triggerblock)", re.IGNORECASE)
_EVENTS = ("start of measurement", "log trigger event", "statistic:", "status:", "sv:", "j1939tp")
_TIME = re.compile(r"^\d+\.\d+$")
_HEX_ID = re.compile(r"^[0-9A-Fa-f]{1,8}[xX]?$")
_DEC_ID = re.compile(r"^\d{1,10}[xX]?$")
_HEX_BYTE = re.compile(r"^[0-9A-Fa-f]{1,2}$")


def parse_date(text: str) -> float | None:
    """A ``date`` / ``Begin Triggerblock`` time (``Tue Nov 14 22:13:19.046 2023``, local time) -> Unix time, or None."""
    m = _DATE.match(text.strip())
    if m is None:
        return None
    month, day, hour, minute, sec, frac, ampm, year = m.groups()
    mon = _MONTHS.get(month[:3].title()) or _MONTHS.get(month)
    if mon is None:
        return None
    hour = int(hour)
    if ampm:
        if not 1 <= hour <= 12:
            return None
        hour = hour % 12 + (12 if ampm.lower() == "pm" else 0)
    try:
        t = _dt.datetime(int(year), mon, int(day), hour, int(minute), int(sec), int((frac or "0").ljust(6, "0")))
        return t.timestamp()
    except (ValueError, OverflowError, OSError):
        return None


def format_date(whole_s: int) -> str:
    """``Tue Nov 14 22:13:19.000 2023`` for a whole second (local time; names in English)."""
    t = _dt.datetime.fromtimestamp(whole_s)
    return f"{_DAYS[t.weekday()]} {list(_MONTHS)[t.month - 1]} {t.day:02d} {t:%H:%M:%S}.000 {t.year}"


def classify_line(line: str, base: str = "hex") -> tuple[str, bool]:
    """``(PASS | SKIP | reason, is_header)`` of one ASC line (see the module docstring)."""
    text = line.strip()
    if not text:
        return SKIP, False
    if _HEADER.match(text):
        low = text.lower()
        if low.startswith("date ") or low.startswith("begin triggerblock"):
            when = text.split(None, 1 if low.startswith("date") else 2)[-1]
            if parse_date(when) is None:
                return "bad date", False
        return PASS, True
    tok = text.split()
    if not _TIME.match(tok[0]):
        return "not a frame line", False
    low = text.lower()
    if any(f" {e}" in low for e in _EVENTS):
        return SKIP, False
    if len(tok) >= 3 and tok[1].isdigit() and tok[2].lower() == "errorframe":
        return PASS, False
    if len(tok) >= 2 and tok[1] == "CANFD":
        return _classify_fd(tok), False
    if len(tok) < 5 or not tok[1].isdigit() or tok[3] not in ("Rx", "Tx"):
        return "not a frame line", False
    id_ok = (_HEX_ID if base == "hex" else _DEC_ID).match(tok[2])
    if not id_ok:
        return "bad id", False
    kind = tok[4].lower()
    if kind == "r":
        return (PASS if len(tok) < 6 or re.match(r"^[0-9A-Fa-f]$", tok[5]) else "bad dlc"), False
    if kind != "d" or len(tok) < 6 or not re.match(r"^[0-9A-Fa-f]$", tok[5]):
        return "not a frame line", False
    n = min(can.util.dlc2len(int(tok[5], 16)), 8)
    data = tok[6: 6 + n]
    if len(data) < n:
        return "payload shorter than its dlc", False
    if not all(_byte_ok(b, base) for b in data):
        return "bad payload", False
    return PASS, False


def _byte_ok(tok: str, base: str) -> bool:
    if base == "hex":
        return bool(_HEX_BYTE.match(tok))
    return tok.isdigit() and int(tok) <= 255


def _classify_fd(tok: list[str]) -> str:
    # TIME CANFD CH DIR ID [NAME] BRS ESI DLC LEN BYTE*LEN ...
    if len(tok) < 9 or not tok[2].isdigit() or tok[3] not in ("Rx", "Tx") or not _HEX_ID.match(tok[4]):
        return "not a frame line"
    rest = tok[5:] if tok[5].isdigit() else tok[6:]
    if len(rest) < 4 or rest[0] not in ("0", "1") or rest[1] not in ("0", "1") or not rest[3].isdigit():
        return "not a frame line"
    if not re.match(r"^[0-9A-Fa-f]$", rest[2]):
        return "bad dlc"
    n = int(rest[3])
    data = rest[4: 4 + n]
    if n > 64 or len(data) < n or not all(_HEX_BYTE.match(b) for b in data):
        return "bad payload"
    return PASS


class AscLogReader(PythonCanTextReader):
    """Vector ASC files with absolute timestamps (python-can's :class:`can.ASCReader`)."""

    format = "asc"
    reader_class = can.ASCReader
    reader_kwargs = {"relative_timestamp": False}

    def __init__(self, path, *, channel_map=None) -> None:
        super().__init__(path, channel_map=channel_map)
        self._base = "hex"
        self._events_seen = False
        self._in_header = True

    def classify(self, line: str) -> tuple[str, bool]:
        verdict, is_header = classify_line(line, self._base)
        low = line.strip().lower()
        if verdict == PASS and is_header and low.startswith("base "):
            self._base = "dec" if low.split()[1:2] == ["dec"] else "hex"
        return verdict, is_header

    def replay_header(self, feed) -> list[str]:
        # python-can's header parser stops at (and consumes) the first line that is not
        # date/base/comment/events: end the replayed header with an events line, then the
        # latest trigger block (it sets the start time).
        head = [h for h in feed.header if not h.strip().lower().startswith(("begin", "end", "//"))]
        events = [h for h in head if "internal events" in h.lower()]
        head = [h for h in head if "internal events" not in h.lower()] + (events[-1:] or ["no internal events logged\n"])
        trigger = [h for h in feed.header if h.strip().lower().startswith("begin triggerblock")]
        return head + trigger[-1:]

    def fix(self, msg: can.Message) -> can.Message:
        if not msg.is_fd and not msg.is_remote_frame and not msg.is_error_frame and msg.dlc and msg.dlc > 8:
            msg.dlc = len(msg.data or b"")  # python-can turns DLC 9..15 into the CAN FD length
        return msg


class AscWriter:
    """Vector ASC with the start on a whole second (see the module docstring); frames as ``Rx``.

    Parameters
    ----------
    path : str or Path
    start_s : float
        The first frame's time [s]; the file starts at ``floor(start_s)``.
    """

    def __init__(self, path, start_s: float) -> None:
        self.start = math.floor(start_s)
        try:
            self.fh = open(path, "w", encoding="ascii", newline="\n")
        except OSError as exc:
            raise LogError(f"cannot create {path}: {exc.strerror or exc}") from None
        date = format_date(self.start)
        self.fh.write(f"date {date}\nbase hex  timestamps absolute\ninternal events logged\n// version 9.0.0\n"
                      f"Begin Triggerblock {date}\n   0.000000 Start of measurement\n")

    def write(self, msg: can.Message, channel: int) -> None:
        """One frame on ASC channel ``channel`` (1-based); its time must be >= the start."""
        self.fh.write(format_frame(msg, msg.timestamp - self.start, channel))

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.write("End TriggerBlock\n")
            self.fh.close()


def format_frame(msg: can.Message, offset_s: float, channel: int) -> str:
    """One ASC frame line (with its newline) at ``offset_s`` from the start."""
    t = f"{offset_s:11.6f}"
    ident = f"{msg.arbitration_id:X}" + ("x" if msg.is_extended_id else "")
    data = bytes(msg.data or b"")
    if msg.is_error_frame:
        return f"{t} {channel}  ErrorFrame\n"
    if msg.is_fd:
        flags = 0x1000 | (0x2000 if msg.bitrate_switch else 0) | (0x4000 if msg.error_state_indicator else 0)
        body = " ".join(f"{b:02X}" for b in data)
        return (f"{t} CANFD {channel:>3} Rx   {ident:>8}  {'':>32} {int(msg.bitrate_switch)} "
                f"{int(msg.error_state_indicator)} {can.util.len2dlc(len(data)):x} {len(data):>2} {body}"
                f"{' ' if body else ''}       0    0 {flags:>8X}        0        0        0        0        0\n")
    if msg.is_remote_frame:
        return f"{t} {channel}  {ident:<15} Rx   r {int(msg.dlc or 0):x}\n"
    body = " ".join(f"{b:02X}" for b in data)
    return f"{t} {channel}  {ident:<15} Rx   d {len(data):x}{' ' if body else ''}{body}\n"


def channel_number(channel) -> int | None:
    """ASC/TRC channel of a bus channel name as python-can numbers it (``vcan0`` -> 1), or None."""
    n = channel2int(channel)
    return None if n is None else n + 1
