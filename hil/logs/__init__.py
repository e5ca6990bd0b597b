"""What users do after a run: read, decode, export, replay, analyse, report, check, re-simulate.

Modules
-------
readers
    :func:`open_log`: one reader per format behind one interface (MCAP of
    the rig via :mod:`hil.mcaplog.reader`; candump ``-L`` ``.log`` read by
    hil, Vector ``.asc``, ``.blf``, PEAK ``.trc`` via python-can), safe on any
    file; damaged files a one-line :class:`~hil.errors.LogError`.
formats
    One module per format: its reader (and writer), the reader interface and
    its progress guard.
damage
    What a reader skipped, per reason; the sanity checks; text made safe to print.
frames
    :class:`FrameTable`: the frames of a log as numpy columns (the fast path
    of every analysis), also as a stream of chunks.
mcap_columns
    The rig's MCAP raw frames parsed in bulk into those columns (two processes for big runs).
decode, signalspec
    :class:`Decoder`: DBC decoding, vectorized per message (no per-frame
    cantools call).
stream, sinks, textcols
    ``hil decode``: streaming decode to CSV, JSON lines, Parquet; text made column-wise.
export
    Any log -> candump / ASC / BLF / TRC, streaming, with exact counts.
units
    A metric's value in the unit its name ends in.
replay
    :class:`Replayer`: a log back on a bus on absolute deadlines.
jitter
    Period jitter, wake latency, injected delay (frames matched across segments).
analysis
    :func:`analyse_run`: a run from its MCAP, plus its folder's counters and outcome when there is one.
metrics
    :class:`RunMetrics`: every metric a budget can limit, defined once (summary.json, report, check, plugin).
loss
    Every frame that did not arrive, by cause (loss model, bus, logger, unknown); rejects apart.
offline
    The one offline comparison: the run's plan simulated, unquantized and quantized, against the rig.
applied
    The per-step delays a run applied, read back from its log, and the offline run they drive.
counters
    The processes' own counters read back (``nodes/<node>.json``, the logger's drops).
summary
    ``summary.json`` of a run folder (:func:`summarize_run`, called by ``hil run`` after the run).
run_report
    ``trajectory.png`` and ``report.md`` of a run folder.
report
    ``report.html`` with inline PNG plots (opens without a server).
budget
    Budget TOML, pass/fail per metric, JUnit XML.
resim
    Closed-loop re-simulation of recorded tracking inputs through a controller.
synth
    Deterministic synthetic runs (simulated time) for tests and benchmarks.

See docs/logs.md.
"""

__all__ = ["open_log", "FrameTable"]


def __getattr__(name: str):
    # Lazy: importing hil.logs (e.g. by the pytest plugin) must not pay for numpy/cantools.
    if name == "open_log":
        from hil.logs.readers import open_log

        return open_log
    if name == "FrameTable":
        from hil.logs.frames import FrameTable

        return FrameTable
    raise AttributeError(f"module 'hil.logs' has no attribute {name!r}")
