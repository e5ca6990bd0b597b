"""PEAK TRC: python-can's ``TRCReader`` behind a line check, and a TRC 2.1 writer for every frame it can hold.

Reading
-------
Versions 1.0 to 2.1, as python-can reads them. Header lines (``;$...``) go
to python-can and are replayed to a resumed reader; other ``;`` lines are
comments. A record line is checked before python-can sees it
(:func:`classify_line`): its tokens must be plain (letters, digits, ``.``,
``+``, ``-``, a message number's ``)``); status records (TRC 2.x ``ST``,
``EC``, ``EV``; 1.x ``Warng``, bus-info lines) are skipped, error frames
(``ER``, ``Error``) are counted under ``"error frame (python-can does not read
TRC error frames)"``.

Writing (:class:`TrcWriter`)
----------------------------
python-can's ``TRCWriter`` writes data frames only: CAN FD, remote and error
frames are dropped with a log warning (so an export said it wrote frames the
file does not hold). This subclass (through its public ``on_message_received``,
``write_header``, ``log_event``, ``first_timestamp``, ``msgnr``) writes CAN FD
(``FD``, ``FB``, ``FE``, ``BI`` by the BRS/ESI flags) and remote frames
(``RR``) as TRC 2.1 has them, and starts the file on the whole second at or
before the first frame: ``$STARTTIME`` is then exact (python-can reads the day
fraction back to the microsecond) and offsets of ``%.3f`` ms are within 0.5 us.
Error frames it does not write; :data:`CANNOT_WRITE` says so and
``hil export`` counts them.
"""

from __future__ import annotations

import math
import re

import can

from hil.logs.formats.text import PASS, SKIP, PythonCanTextReader

__all__ = ["TrcLogReader", "TrcWriter", "classify_line", "CANNOT_WRITE"]

#: Frames the writer leaves out, and why (the export's count).
CANNOT_WRITE = "error frames (python-can's TRC reader does not read TRC error frames)"

_TOKEN = re.compile(r"^[0-9A-Za-z.+\-]+\)?$")
_SKIP_TYPES = {"ST", "EC", "EV", "Warng", "Info"}
_ERROR_TYPES = {"ER", "Error"}


def classify_line(line: str, columns: dict | None = None, version: str = "") -> tuple[str, bool]:
    """``(PASS | SKIP | reason, is_header)`` of one TRC line (see the module docstring)."""
    text = line.strip()
    if not text:
        return SKIP, False
    if text.startswith(";$"):
        return PASS, True
    if text.startswith(";"):
        return SKIP, False
    tok = text.split()
    if len(tok) < 3 or not all(_TOKEN.match(t) for t in tok):
        return "not a frame line", False
    kind = None
    if columns and "T" in columns and columns["T"] < len(tok):
        kind = tok[columns["T"]]
    elif version in ("1.1",):
        kind = tok[2]
    elif version in ("1.3",) and len(tok) > 3:
        kind = tok[3]
    if kind in _ERROR_TYPES:
        return "error frame (python-can does not read TRC error frames)", False
    if kind in _SKIP_TYPES or (not version and len(tok) > 2 and tok[2] == "FFFFFFFF"):
        return SKIP, False
    return PASS, False


class TrcLogReader(PythonCanTextReader):
    """PEAK TRC files (versions 1.0 to 2.1, python-can's :class:`can.TRCReader`)."""

    format = "trc"
    reader_class = can.TRCReader

    def __init__(self, path, *, channel_map=None) -> None:
        super().__init__(path, channel_map=channel_map)
        self._columns: dict | None = None
        self._version = ""

    def classify(self, line: str) -> tuple[str, bool]:
        text = line.strip()
        if text.startswith(";$FILEVERSION"):
            self._version = text.partition("=")[2].strip()
        elif text.startswith(";$COLUMNS"):
            cols = text.partition("=")[2].strip().split(",")
            self._columns = {c: i for i, c in enumerate(cols)}
        return classify_line(line, self._columns, self._version)

    def fix(self, msg: can.Message) -> can.Message:
        if msg.is_fd:
            msg.dlc = len(msg.data or b"")  # python-can keeps the DLC code of a CAN FD frame
        return msg


class TrcWriter(can.TRCWriter):
    """TRC 2.1 with CAN FD and remote frames, the start on a whole second (see the module docstring)."""

    FORMAT = "{n:>7} {t:13.3f} {kind} {bus:>2} {ident:>8} Rx -  {dlc:<4} {data}"

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return  # CANNOT_WRITE: the caller leaves them out and counts them
        if self.first_timestamp is None:
            self.first_timestamp = math.floor(msg.timestamp)
            self.write_header(self.first_timestamp)
        bus = can.util.channel2int(msg.channel)
        bus = self.channel if bus is None else bus + 1
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:04X}"
        data = bytes(msg.data or b"")
        if msg.is_remote_frame:
            kind, dlc, body = "RR", int(msg.dlc or 0), ""
        elif msg.is_fd:
            kind = {(False, False): "FD", (True, False): "FB", (True, True): "FE", (False, True): "BI"}[
                (bool(msg.bitrate_switch), bool(msg.error_state_indicator))]
            dlc, body = can.util.len2dlc(len(data)), " ".join(f"{b:02X}" for b in data)
        else:
            kind, dlc, body = "DT", len(data), " ".join(f"{b:02X}" for b in data)
        self.msgnr += 1
        line = self.FORMAT.format(n=self.msgnr, t=(msg.timestamp - self.first_timestamp) * 1000, kind=kind, bus=bus,
                                  ident=ident, dlc=dlc, data=body)
        self.log_event(line.rstrip(), msg.timestamp)
