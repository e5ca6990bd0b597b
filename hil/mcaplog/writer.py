"""Writing a run's MCAP: :class:`RunLogWriter` (the file); :class:`hil.mcaplog.recorder.FrameLogger` feeds it from the buses.

Durability
----------
Messages go into MCAP chunks (zstd or lz4). A chunk is closed and written
to the operating system when it reaches ``chunk_size`` bytes *or* when
``flush_interval_s`` has passed since the last flush, whichever comes first
(:meth:`RunLogWriter.maybe_flush`, called on every write and by the
``FrameLogger`` every 5 ms tick, also when the buses are idle). So a crash
of the logger process loses at most the messages of the last
``flush_interval_s``; what was flushed is a sequence of complete chunks that
:func:`hil.mcaplog.reader.read_run` reads from a file without summary and
``hil recover`` turns into an indexed file. Every flush also writes a
``/hil/logger`` status message (frames and drops so far) into the chunk it
closes, so a crashed file still says what the logger had dropped.
With ``fsync=True`` each flush also reaches the disk (a crash of the whole
machine then loses at most the same interval).

:meth:`RunLogWriter.finish` (also on ``with`` exit) closes the last chunk and
writes the summary section and footer; ``hil log`` calls it on SIGINT/SIGTERM.

Threads
-------
:class:`RunLogWriter` is not thread-safe: one thread writes. The
``FrameLogger`` runs one receive thread per bus feeding a bounded queue that
the writing thread drains. The MCAP records are written by
:class:`hil.mcaplog.mcapfile.McapWriter`.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import can
from cantools.database.can import Database

import hil
from hil.can import e2e
from hil.can.codec import default_dbc_path, e2e_layout, load_dbc
from hil.errors import ConfigError, LogError
from hil.mcaplog import layout as L
from hil.mcaplog.log_stats import LogStats
from hil.mcaplog.mcapfile import McapWriter, open_unbuffered
from hil.mcaplog.timing import TimingBatch

__all__ = ["COMPRESSIONS", "LogStats", "RunLogWriter"]

logger = logging.getLogger(__name__)

#: Chunk compressions :class:`RunLogWriter` accepts.
COMPRESSIONS = ("zstd", "lz4", "none")


class _Decoded:
    """One DBC message on one segment: its channel, sequence and counter reference."""

    __slots__ = ("message", "length", "layout", "encoder", "channel_id", "seq", "last_counter", "scene")

    def __init__(self, message, layout, encoder, channel_id: int) -> None:
        self.message = message
        self.length = message.length
        self.layout = layout
        self.encoder = encoder
        self.channel_id = channel_id
        self.seq = 0
        self.last_counter: int | None = None
        #: ``(log_ns, values)`` hook of the foxglove scene (VEHICLE_POSE/VEHICLE_STATE of its segment), else None.
        self.scene = None


class _Segment:
    __slots__ = ("name", "bus", "channel", "raw_id", "seq", "decoded")

    def __init__(self, name: str, bus: str, channel: str, raw_id: int) -> None:
        self.name = name
        self.bus = bus
        self.channel = channel
        self.raw_id = raw_id
        self.seq = 0
        self.decoded: dict[tuple[int, bool], _Decoded] = {}


def _bus_channel(spec: str | None, segment: str) -> str:
    # "embedded:vcan0@127.0.0.1:5000" -> "vcan0"; anything else: the segment name.
    if spec and ":" in spec:
        return spec.split(":", 1)[1].split("@", 1)[0] or segment
    return segment


class RunLogWriter:
    """An MCAP file in the rig's layout (:mod:`hil.mcaplog.layout`).

    Parameters
    ----------
    path : str or Path
        Output file (created or truncated).
    dbc : str, Path, cantools Database or None
        DBC to decode with and attach; ``None`` is the rig's own
        (``hil/data/hil.dbc``). A Database is attached as cantools dumps it.
    segments : mapping of str to str, or sequence of str
        Segment names (topic components, e.g. ``ecu``, ``plant``), mapped
        to their bus spec (``embedded:vcan0@127.0.0.1:5000``) for the
        metadata; the spec's channel is recorded for frames without one.
    chunk_size : int
        Uncompressed chunk size [bytes] at which a chunk is closed.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    flush_interval_s : float
        Longest time [s] a message waits in memory before its chunk is
        closed and written (the data a crash can lose).
    scenario : str or Path, optional
        Scenario TOML to attach; its ``name`` goes to the metadata.
    run_info : mapping of str to str, optional
        Extra ``hil.run`` metadata entries.
    fsync : bool
        Also ``fsync`` on every flush.
    clock : callable
        Monotonic time source [s] for the flush interval (injected for tests).
    scene : bool
        Also write the ``foxglove.*`` channels (:mod:`hil.mcaplog.foxglove`: vehicle pose and reference path)
        from the frames of the ``plant`` segment (or of the only segment).
    live : hil.mcaplog.live.LiveFeed, optional
        Mirror every message but the raw frames to ``hil live`` (:mod:`hil.mcaplog.live`).

    Raises
    ------
    ConfigError
        Bad segment names, compression, sizes, or unreadable scenario.
    DbcError
        If the DBC cannot be loaded.
    LogError
        If the file cannot be created.
    """

    def __init__(self, path: str | os.PathLike, *, dbc: str | os.PathLike | Database | None = None,
                 segments: Mapping[str, str | None] | Sequence[str], chunk_size: int = 1 << 20,
                 compression: str = "zstd", flush_interval_s: float = 1.0,
                 scenario: str | os.PathLike | None = None, run_info: Mapping[str, str] | None = None,
                 fsync: bool = False, clock: Callable[[], float] = time.monotonic, scene: bool = True,
                 live=None) -> None:
        specs = _checked_segments(segments, compression=compression, chunk_size=chunk_size,
                                  flush_interval_s=flush_interval_s)
        self.db, dbc_name, dbc_bytes = _dbc_source(dbc)
        scen_bytes, scen_name = _scenario_source(scenario)
        encoders = {m.name: L.DecodedEncoder(m) for m in self.db.messages}  # may raise: before the file exists
        layouts = {m.name: e2e_layout(m) for m in self.db.messages}
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = bool(fsync)
        self._clock = clock
        self._t_start = time.monotonic()
        try:
            self._fh = open_unbuffered(self.path)
        except OSError as exc:
            raise LogError(f"cannot create {self.path}: {exc.strerror or exc}") from exc
        self._mcap = McapWriter(self._fh, chunk_size=chunk_size, compression=compression,
                                library=f"hil {hil.__version__}")
        self._live = live
        self._add = self._mcap.add_message  # every message goes through this (and to the live feed, if any)
        start_ns = time.time_ns()
        info = self.run_info = _run_metadata(
            start_ns, specs, dbc_name=dbc_name, scenario_name=scen_name,
            scenario_file=Path(scenario).name if scenario is not None else "", compression=compression,
            chunk_size=chunk_size, flush_interval_s=self.flush_interval_s, extra=run_info)
        # Metadata and attachments go first, outside any chunk, so that a
        # file cut short by a crash still has them.
        self._mcap.add_metadata(L.RUN_METADATA, info)
        self._mcap.add_attachment(start_ns, start_ns, dbc_name, L.DBC_MEDIA_TYPE, dbc_bytes)
        if scen_bytes is not None:
            self._mcap.add_attachment(start_ns, start_ns, Path(scenario).name, L.SCENARIO_MEDIA_TYPE, scen_bytes)
        self._segments = self._register_segments(specs, layouts, encoders)
        status_schema = self._mcap.register_schema(L.STATUS_SCHEMA_NAME, L.SCHEMA_ENCODING,
                                                   L.schema_bytes(L.status_schema()))
        self._status_id = self._mcap.register_channel(L.STATUS_TOPIC, L.MESSAGE_ENCODING, status_schema, {})
        self._raw_ids = frozenset(s.raw_id for s in self._segments.values())
        if live is not None:
            self._add = self._feeding_add(live)
            self._define_live()
        #: The foxglove scene channels (None: not written), :mod:`hil.mcaplog.foxglove`.
        self.scene = self._open_scene(start_ns, scen_bytes, scenario) if scene else None
        self.live_flush()  # the scene's static messages go out now
        self._status_seq = 0
        self._frame_enc = L.FrameEncoder()
        self._timing_schema: int | None = None
        self._timing: dict[str, list[int]] = {}  # node -> [channel id, seq]
        self.stats = LogStats(frames={s: 0 for s in specs}, unknown_id={s: 0 for s in specs},
                              undecodable={s: 0 for s in specs}, not_data={s: 0 for s in specs},
                              dropped={s: 0 for s in specs})
        #: Raw frames (all segments) already written to the OS by a flush.
        self.frames_flushed = 0
        self._frames_pending = 0
        self._last_flush = clock()
        self._finished = False

    def _register_segments(self, specs: Mapping[str, str | None], layouts: dict, encoders: dict) -> dict:
        """One raw channel per segment and one decoded channel per segment and DBC message."""
        frame_schema = self._mcap.register_schema(L.FRAME_SCHEMA_NAME, L.SCHEMA_ENCODING,
                                                  L.schema_bytes(L.frame_schema()))
        dec_schemas = {m.name: self._mcap.register_schema(L.decoded_schema_name(m.name), L.SCHEMA_ENCODING,
                                                          L.schema_bytes(L.decoded_schema(m)))
                       for m in self.db.messages}
        segments: dict[str, _Segment] = {}
        for seg, spec in specs.items():
            channel = _bus_channel(spec, seg)
            meta = {"segment": seg, "bus": spec or "", "channel": channel}
            raw_id = self._mcap.register_channel(L.raw_topic(seg), L.MESSAGE_ENCODING, frame_schema, meta)
            s = segments[seg] = _Segment(seg, spec or "", channel, raw_id)
            for m in self.db.messages:
                cid = self._mcap.register_channel(
                    L.decoded_topic(seg, m.name), L.MESSAGE_ENCODING, dec_schemas[m.name],
                    dict(meta, message=m.name, frame_id=str(m.frame_id),
                         is_extended_id="true" if m.is_extended_frame else "false"))
                s.decoded[(m.frame_id, bool(m.is_extended_frame))] = _Decoded(m, layouts[m.name], encoders[m.name], cid)
        return segments

    # ------------------------------------------------------------------ writing
    @property
    def segments(self) -> list[str]:
        """Segment names in topic order."""
        return list(self._segments)

    def write_frame(self, segment: str, msg: can.Message) -> None:
        """Log one received frame: raw, and decoded if its ID is in the DBC.

        A frame whose ID is unknown, whose length differs from the DBC's,
        that cantools cannot decode, or that is a remote/error frame is
        logged raw only and counted in :attr:`stats`; never an exception.

        Raises
        ------
        LogError
            If the writer is finished. ``KeyError`` for an unknown segment.
        """
        if self._finished:
            raise LogError(f"{self.path}: the log is finished; no more frames")
        seg = self._segments[segment]
        ts = msg.timestamp
        if not ts or ts <= 0:
            ts = time.time()
        log_ns = round(ts * 1e9)
        add = self._add
        add(seg.raw_id, log_ns, self._frame_enc.encode(msg, ts, seg.channel if msg.channel is None else msg.channel),
            log_ns, seg.seq & 0xFFFFFFFF)
        seg.seq += 1
        self._frames_pending += 1
        stats = self.stats
        stats.frames[segment] += 1
        try:
            if msg.is_error_frame or msg.is_remote_frame:
                stats.not_data[segment] += 1
                return
            dec = seg.decoded.get((msg.arbitration_id, bool(msg.is_extended_id)))
            if dec is None:
                stats.unknown_id[segment] += 1
                return
            data = bytes(msg.data or b"")
            if len(data) != dec.length:
                stats.undecodable[segment] += 1
                return
            try:
                values = dec.message.decode(data, decode_choices=False, scaling=True)
            except Exception:  # cantools raises assorted errors on bad payloads
                stats.undecodable[segment] += 1
                return
            lay = dec.layout
            crc_ok = cd = None
            if lay is not None:
                crc_ok = lay.check(data)
                ctr = lay.counter(data)
                if ctr > e2e.COUNTER_MAX:
                    dec.last_counter = None
                else:
                    if dec.last_counter is not None:
                        cd = (ctr - dec.last_counter) % e2e.COUNTER_MODULO
                    dec.last_counter = ctr
            add(dec.channel_id, log_ns, dec.encoder.encode(ts, values, crc_ok, cd), log_ns, dec.seq & 0xFFFFFFFF)
            dec.seq += 1
            if dec.scene is not None:
                dec.scene(log_ns, values)
        finally:
            if self._clock() - self._last_flush >= self.flush_interval_s:
                self.flush()

    def write_timing(self, node: str, records: TimingBatch | Sequence[TimingBatch] | Mapping[str, Any]) -> int:
        """Write timing batches of one node to ``/timing/<node>``; returns how many.

        Parameters
        ----------
        node : str
            Node name (overrides the batches' own ``node``).
        records : TimingBatch, sequence of TimingBatch, or a dict
            Batches (see :class:`hil.mcaplog.timing.TimingBatch`); a dict is
            parsed with :meth:`TimingBatch.from_dict`.

        Raises
        ------
        ConfigError
            Bad node name or malformed record.
        """
        if self._finished:
            raise LogError(f"{self.path}: the log is finished; no more timing")
        L.check_name(node, "node")
        if isinstance(records, (TimingBatch, Mapping)):
            records = [records]
        ch = self._timing.get(node)
        if ch is None:
            if self._timing_schema is None:
                self._timing_schema = self._mcap.register_schema(L.TIMING_SCHEMA_NAME, L.SCHEMA_ENCODING,
                                                                 L.schema_bytes(L.timing_schema()))
            cid = self._mcap.register_channel(L.timing_topic(node), L.MESSAGE_ENCODING, self._timing_schema,
                                              {"node": node})
            ch = self._timing[node] = [cid, 0]
            self._define_live()
        n = 0
        for rec in records:
            if isinstance(rec, Mapping):
                try:
                    rec = TimingBatch.from_dict(dict(rec))
                except ValueError as exc:
                    raise ConfigError(f"timing record of {node}: {exc}") from None
            d = rec.to_dict()
            d["node"] = node
            data = L.schema_bytes(d)
            self._add(ch[0], rec.t_ns, data, rec.t_ns, ch[1] & 0xFFFFFFFF)
            ch[1] += 1
            n += 1
        self.stats.timing_batches += n
        self.maybe_flush()
        return n

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Attach a file (e.g. a delay trace) to the log now."""
        t = time.time_ns()
        self._mcap.add_attachment(t, t, name, media_type, bytes(data))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (string to string) now."""
        self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # ------------------------------------------------------------------ durability
    def maybe_flush(self, lead_s: float = 0.0) -> bool:
        """Flush if ``flush_interval_s - lead_s`` has passed since the last flush; returns whether it did.

        ``lead_s``: how much earlier to flush, for a caller whose frames waited
        up to that long before reaching the writer (the ``FrameLogger``'s queue).
        """
        if not self._finished and self._clock() - self._last_flush >= self.flush_interval_s - lead_s:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (and disk with ``fsync``)."""
        if self._finished:
            return
        self.stats.flushes += 1
        self._write_status()
        self._mcap.flush()
        if self._live is not None:
            self._live.announce()
            self._live.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._last_flush = self._clock()
        self.frames_flushed += self._frames_pending
        self._frames_pending = 0
        self.stats.bytes = self._mcap.tell

    def _write_status(self) -> None:
        st = self.stats
        t_ns = time.time_ns()
        data = json.dumps({"timestamp": t_ns / 1e9, "status": st.status, "frames": st.frames, "dropped": st.dropped,
                           "backlog": st.backlog, "max_backlog": st.max_backlog, "flushes": st.flushes},
                          separators=(",", ":")).encode()
        self._add(self._status_id, t_ns, data, t_ns, self._status_seq & 0xFFFFFFFF)
        self._status_seq += 1

    def finish(self, stop_reason: str = "finished") -> LogStats:
        """Write the last chunk, the ``hil.summary`` metadata, summary and footer; close the file.

        Idempotent; returns :attr:`stats`.
        """
        if self._finished:
            return self.stats
        self.stats.duration_s = time.monotonic() - self._t_start
        if not self.stats.stop_reason:
            self.stats.stop_reason = stop_reason
        self._write_status()
        meta = self.stats.to_metadata()
        meta["stop_time_ns"] = str(time.time_ns())
        self._mcap.add_metadata(L.SUMMARY_METADATA, meta)
        self._mcap.finish()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self.stats.bytes = self._mcap.tell
        self._fh.close()
        self._finished = True
        if self._live is not None:
            self._live.end()
        self.frames_flushed += self._frames_pending
        self._frames_pending = 0
        return self.stats

    # ------------------------------------------------------------------ foxglove scene, live feed
    def _open_scene(self, start_ns: int, scen_bytes: bytes | None, scenario):
        """The foxglove channels on the ``plant`` segment (or the only one), hooked to its pose frames; or None."""
        from hil.mcaplog import foxglove as F

        seg = "plant" if "plant" in self._segments else (next(iter(self._segments)) if len(self._segments) == 1
                                                         else None)
        if seg is None:
            return None
        pose = self._segments[seg].decoded.get(_dbc_key(self.db, "VEHICLE_POSE"))
        if pose is None or not {"X", "Y"} <= set(pose.encoder.names):
            return None
        path_xy, shape = _scene_source(scen_bytes, scenario)
        sc = F.SceneChannels(self._mcap.register_schema, self._mcap.register_channel, self._add, t_ns=start_ns,
                             path_xy=path_xy, shape=shape, schema_encoding=L.SCHEMA_ENCODING,
                             message_encoding=L.MESSAGE_ENCODING)
        pose.scene = sc.on_pose
        state = self._segments[seg].decoded.get(_dbc_key(self.db, "VEHICLE_STATE"))
        if state is not None and "PSI" in state.encoder.names:
            state.scene = sc.on_state
        self._define_live()
        return sc

    def _feeding_add(self, feed):
        """``add_message`` that also queues every message but the raw frames on the live feed."""
        mcap_add, feed_add, raw = self._mcap.add_message, feed.add, self._raw_ids

        def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
            mcap_add(channel_id, log_time, data, publish_time, sequence)
            if channel_id not in raw:
                feed_add(channel_id, log_time, data, sequence)

        return add

    def _define_live(self) -> None:
        """Announce the log's schemas and channels (all but the raw frames) on the live feed."""
        if self._live is None:
            return
        m = self._mcap
        chans = [rec for cid, rec in m.channel_records.items() if cid not in self._raw_ids]
        self._live.define(list(m.schema_records.values()) + chans)

    def live_flush(self) -> None:
        """Send what is queued on the live feed (the ``FrameLogger`` calls it every tick)."""
        if self._live is not None:
            self._live.flush()

    @property
    def finished(self) -> bool:
        """Whether :meth:`finish` has run."""
        return self._finished

    def __enter__(self) -> "RunLogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.finish("exception" if exc_type is not None else "finished")


def _checked_segments(segments, *, compression: str, chunk_size: int, flush_interval_s: float) -> dict:
    """The writer's options checked (one ConfigError each); ``{segment: bus spec or None}``."""
    if compression not in COMPRESSIONS:
        raise ConfigError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ConfigError(f"chunk_size must be an integer >= 1 byte, got {chunk_size!r}")
    if not (isinstance(flush_interval_s, (int, float)) and 0 < flush_interval_s < float("inf")):
        raise ConfigError(f"flush_interval_s must be a finite number > 0, got {flush_interval_s!r}")
    specs = dict(segments) if isinstance(segments, Mapping) else {s: None for s in segments}
    if not specs:
        raise ConfigError("a run log needs at least one segment")
    for seg in specs:
        L.check_name(seg, "segment")
    return specs


def _dbc_source(dbc) -> tuple[Database, str, bytes]:
    """``(database, attachment name, attachment bytes)`` of a DBC given as a Database, a path or None."""
    if isinstance(dbc, Database):
        return dbc, "hil.dbc", dbc.as_dbc_string().encode()
    dbc_path = default_dbc_path() if dbc is None else Path(dbc)
    return load_dbc(dbc_path), dbc_path.name, dbc_path.read_bytes()


def _scenario_source(scenario) -> tuple[bytes | None, str]:
    """``(file bytes, scenario name)`` of the scenario file to attach (``(None, "")`` without one)."""
    if scenario is None:
        return None, ""
    scen_path = Path(scenario)
    try:
        data = scen_path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read scenario {scen_path}: {exc}") from exc
    return data, _scenario_name(data, scen_path.stem)


def _run_metadata(start_ns: int, specs: Mapping[str, str | None], *, dbc_name: str, scenario_name: str,
                  scenario_file: str, compression: str, chunk_size: int, flush_interval_s: float,
                  extra: Mapping[str, str] | None) -> dict[str, str]:
    """The ``hil.run`` metadata record (docs/mcap.md); ``extra`` (``run_info``) last, as given."""
    info = {
        "layout_version": str(L.LAYOUT_VERSION),
        "hil_version": hil.__version__,
        "host": socket.gethostname(),
        "pid": str(os.getpid()),
        "start_time_ns": str(start_ns),
        "start_time": datetime.fromtimestamp(start_ns / 1e9, timezone.utc).isoformat(timespec="microseconds"),
        "segments": ",".join(specs),
        "dbc": dbc_name,
        "scenario": scenario_name,
        "scenario_file": scenario_file,
        "compression": compression,
        "chunk_size": str(chunk_size),
        "flush_interval_s": repr(flush_interval_s),
    }
    for seg, spec in specs.items():
        info[f"bus.{seg}"] = spec or ""
    info.update({str(k): str(v) for k, v in (extra or {}).items()})
    return info


def _dbc_key(db: Database, name: str) -> tuple[int, bool] | None:
    try:
        m = db.get_message_by_name(name)
    except KeyError:
        return None
    return m.frame_id, bool(m.is_extended_frame)


def _scene_source(data: bytes | None, scenario):
    """``(path points or None, VehicleShape)`` for the foxglove scene, from the attached scenario."""
    from hil.mcaplog import foxglove as F

    if data is None:
        return None, F.VehicleShape()
    import tomllib

    from hil.errors import HilError
    from hil.scenario import parse_scenario

    try:
        sc = parse_scenario(tomllib.loads(data.decode()), source=str(scenario))
        return F.path_points(sc.build_path()), F.VehicleShape.from_scenario(sc)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, HilError, ValueError) as exc:
        logger.warning("no reference path in the foxglove scene: %s", str(exc).splitlines()[0] if str(exc) else exc)
        return None, F.VehicleShape()


def _scenario_name(data: bytes, default: str) -> str:
    import tomllib

    try:
        name = tomllib.loads(data.decode()).get("name", default)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        logger.warning("scenario file is not valid TOML; attached as is")
        return default
    return str(name)

