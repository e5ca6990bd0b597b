"""The rig's run logs in MCAP: layout, writer, reader.

Modules
-------
layout
    The contract: topics, JSON schemas, record encodings, attachments, metadata
    (described in docs/mcap.md).
writer
    :class:`RunLogWriter`: chunked, compressed, time-based flushes.
recorder
    :class:`FrameLogger`: python-can buses (and timing datagrams) -> writer, used by ``hil log``.
timing
    :class:`TimingBatch`, :class:`TimingSink` (a node sends its loop timing)
    and :class:`TimingReceiver` (the logger's datagram socket).
reader
    :func:`read_run` -> :class:`RunLog`: frames, decoded records, timing,
    attachments, metadata; recovers files cut short by a crash.
"""

__all__ = ["RunLogWriter", "FrameLogger", "LogStats", "TimingBatch", "TimingSink", "TimingReceiver",
           "RunLog", "read_run"]


def __getattr__(name: str):
    # Lazy: a node importing TimingSink should not pay for cantools/mcap.
    if name == "RunLogWriter":
        from hil.mcaplog.writer import RunLogWriter

        return RunLogWriter
    if name == "LogStats":
        from hil.mcaplog.log_stats import LogStats

        return LogStats
    if name == "FrameLogger":
        from hil.mcaplog.recorder import FrameLogger

        return FrameLogger
    if name in ("TimingBatch", "TimingSink", "TimingReceiver"):
        from hil.mcaplog import timing

        return getattr(timing, name)
    if name in ("RunLog", "read_run"):
        from hil.mcaplog import reader

        return getattr(reader, name)
    raise AttributeError(f"module 'hil.mcaplog' has no attribute {name!r}")
