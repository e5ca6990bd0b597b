"""What a reader skipped, and why: damaged records counted per reason, text made safe to print.

Every format reader (:mod:`hil.logs.formats`) reports what it could not use
in one :class:`ReadStats`: a record (text line, BLF object, MCAP record) that
is not a frame is counted under a short fixed *reason* (``"not a frame
line"``, ``"timestamp out of range"``, ...), and the first
:data:`KEEP_EXAMPLES` of them are kept with their position and text for the
message. Damage a reader recovered from by skipping a whole region (a cut
BLF, a damaged MCAP chunk, a reader that stopped advancing) is a *problem*:
one line each.

Sanity checks (:func:`frame_damage`, :func:`table_damage`), the same for
every format, on what the format's parser produced:

==============================  ===============================================================
reason                          the record
==============================  ===============================================================
``timestamp out of range``      not finite, < 0 s or >= :data:`MAX_TIMESTAMP_S` (int64 ns overflow)
``id out of range``             > 0x1FFFFFFF, or a standard ID > 0x7FF
``bad payload length``          > 8 bytes without the CAN FD flag, or not a CAN FD length (0..8, 12, .., 64)
``dlc does not fit payload``    a classic data frame whose DLC is not its byte count (DLC 9..15 with 8 bytes is CAN's own)
==============================  ===============================================================

Text from a damaged file is never echoed raw: :func:`clean` escapes control
and non-printable characters and caps the length, so one line of a message
stays one short line on a terminal.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MAX_TIMESTAMP_S", "KEEP_EXAMPLES", "MAX_SHOWN", "ReadStats", "clean", "one_line", "frame_damage",
           "table_damage"]

#: Timestamps at or beyond this [s] do not fit int64 nanoseconds (2**63 ns = 9.22e9 s, year 2262).
MAX_TIMESTAMP_S = 9.2e9
#: Damaged records kept with their text for the message (the counts are always exact).
KEEP_EXAMPLES = 5
#: Longest text of a record or an error shown in a message [characters].
MAX_SHOWN = 120

_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


def clean(text, limit: int = MAX_SHOWN) -> str:
    """``text`` safe for one terminal line: control/non-printable characters escaped, at most ``limit`` characters.

    >>> clean("a\\x1b[2Jb\\n")
    'a\\\\x1b[2Jb\\\\n'
    """
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("utf-8", "replace")
    text = str(text)
    cut = len(text) > 4 * limit
    if cut:
        text = text[: 4 * limit]
    out = []
    for ch in text:
        if ch.isprintable() and ch != "\\":
            out.append(ch)
        elif ch == "\\":
            out.append("\\\\")
        elif ch in "\n\r\t":
            out.append({"\n": "\\n", "\r": "\\r", "\t": "\\t"}[ch])
        else:
            code = ord(ch)
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")
    s = "".join(out)
    if len(s) > limit or cut:
        s = s[: max(limit - 1, 0)] + "…"
    return s


def one_line(exc: BaseException, limit: int = 160) -> str:
    """The first line of an exception's message, :func:`clean` (its type name if it has none)."""
    lines = str(exc).strip().splitlines()
    return clean(lines[0] if lines and lines[0].strip() else type(exc).__name__, limit)


@dataclass
class ReadStats:
    """What reading a log yielded and skipped.

    Attributes
    ----------
    frames : int
        Frames yielded so far.
    damaged : Counter
        Reason -> records skipped for it.
    examples : list of (str, str, str)
        The first :data:`KEEP_EXAMPLES` damaged records: where (``"line 12"``, ``"byte 4096"``),
        their text (:func:`clean`), reason.
    problems : list of str
        Regions skipped whole (a cut file, a damaged chunk, a reader stopped for not advancing).
    """

    frames: int = 0
    damaged: Counter = field(default_factory=Counter)
    examples: list = field(default_factory=list)
    problems: list = field(default_factory=list)

    @property
    def skipped_lines(self) -> int:
        """Damaged records of every reason (for text formats: lines)."""
        return sum(self.damaged.values())

    @property
    def skipped(self) -> list:
        """The kept examples as ``(line number or position, text, reason)``."""
        return [(_line_no(where), text, reason) for where, text, reason in self.examples]

    def damage(self, where: str, text, reason: str, count: int = 1) -> None:
        """Count ``count`` damaged records of ``reason``; keep the first few with position and text."""
        if count <= 0:
            return
        self.damaged[reason] += count
        if len(self.examples) < KEEP_EXAMPLES:
            if isinstance(text, (bytes, bytearray)):
                text = bytes(text).decode("utf-8", "replace")
            self.examples.append((where, clean(str(text).rstrip("\r\n")), reason))

    def skip(self, line_no: int, text, reason: str) -> None:
        """One damaged text line (``line_no`` counts from 1)."""
        self.damage(f"line {line_no}", text, reason)

    def problem(self, text: str) -> None:
        """A region skipped whole (one line, cleaned)."""
        self.problems.append(clean(text, 300))

    def merge(self, counts: Counter) -> None:
        """Add damage counted elsewhere (e.g. vectorized checks) without examples."""
        self.damaged.update(counts)

    def to_dict(self) -> dict:
        """JSON-ready: frames, damaged per reason, problems (for ``--jsonl`` metadata and scripts)."""
        return {"frames": self.frames, "damaged": dict(sorted(self.damaged.items())),
                "damaged_total": self.skipped_lines, "problems": list(self.problems)}

    def notes(self, path) -> list[str]:
        """Human-readable lines about what was skipped (empty if nothing)."""
        out = list(self.problems)
        if self.damaged:
            per = ", ".join(f"{reason} {n}" for reason, n in sorted(self.damaged.items(), key=lambda kv: -kv[1]))
            first = "; ".join(f"{where}: {reason} ('{text}')" for where, text, reason in self.examples)
            out.append(f"{clean(path, 200)}: skipped {self.skipped_lines} damaged record(s) ({per})"
                       + (f"; first: {first}" if first else ""))
        return out


def _line_no(where: str):
    head, _, num = where.partition(" ")
    return int(num) if head == "line" and num.isdigit() else where


def frame_damage(timestamp, arbitration_id: int, is_extended_id: bool, is_fd: bool, is_remote: bool,
                 is_error: bool, dlc, length: int) -> str | None:
    """The reason a decoded record is not a usable frame (see the module table), or None."""
    ts = timestamp
    if ts is None or not isinstance(ts, (int, float)) or not math.isfinite(ts) or not 0 <= ts < MAX_TIMESTAMP_S:
        return "timestamp out of range"
    if not 0 <= arbitration_id <= (0x1FFFFFFF if is_extended_id or is_error else 0x7FF):
        return "id out of range"
    if length > 64 or (length > 8 and not is_fd) or (is_fd and length not in _FD_LENGTHS):
        return "bad payload length"
    if not (is_fd or is_remote or is_error) and (dlc is None or not (int(dlc) == length or length == 8 < int(dlc) <= 15)):
        return "dlc does not fit payload"
    return None


def table_damage(table) -> tuple[np.ndarray, Counter]:
    """Vectorized :func:`frame_damage` over a :class:`~hil.logs.frames.FrameTable`: ``(good rows mask, reasons)``."""
    n = len(table)
    counts: Counter = Counter()
    if n == 0:
        return np.ones(0, dtype=bool), counts
    ts = table.timestamp_s
    bad_ts = ~(np.isfinite(ts) & (ts >= 0) & (ts < MAX_TIMESTAMP_S))
    limit = np.where(table.is_extended_id | table.is_error_frame, 0x1FFFFFFF, 0x7FF)
    bad_id = ~bad_ts & (table.arbitration_id.astype(np.int64) > limit)
    length = table.length.astype(np.int64)
    fd = table.is_fd
    fd_ok = np.isin(length, np.fromiter(_FD_LENGTHS, dtype=np.int64))
    bad_len = ~bad_ts & ~bad_id & ((length > 64) | ((length > 8) & ~fd) | (fd & ~fd_ok))
    classic_data = ~(fd | table.is_remote_frame | table.is_error_frame)
    dlc = table.dlc.astype(np.int64)
    dlc_ok = (dlc == length) | ((length == 8) & (dlc > 8) & (dlc <= 15))
    bad_dlc = ~bad_ts & ~bad_id & ~bad_len & classic_data & ~dlc_ok
    for reason, mask in (("timestamp out of range", bad_ts), ("id out of range", bad_id),
                         ("bad payload length", bad_len), ("dlc does not fit payload", bad_dlc)):
        k = int(np.count_nonzero(mask))
        if k:
            counts[reason] = k
    return ~(bad_ts | bad_id | bad_len | bad_dlc), counts
