"""Replay: exact absolute deadlines in simulated time, frames unchanged, live pacing within a probe-derived tolerance.

Only one test here touches real time (the live pacing); its tolerance comes
from a host probe taken right before, so a noisy host widens it instead of
failing it (derivation in the test).
"""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from hil.cli.main import main
from hil.cli.replay import parse_bus_args
from hil.errors import ConfigError
from hil.logs.readers import open_log
from hil.logs.replay import REPLAY_SPIN_S, Replayer, frames_for_replay
from hil.rt.clock import MonotonicClock, SimulatedClock
from hil.rt.probe import probe_host

CANDUMP = """(1699999999.123456) vcan0 123#DEADBEEF
(1699999999.124456) vcan0 110#00
(1699999999.125000) vcan0 1ABCDEF0#0102030405060708
(1699999999.125000) vcan0 123#R
(1699999999.130000) vcan0 7FF#
(1699999999.200001) vcan0 321##1AABBCCDDEEFF0011
"""


class RecordingBus(can.BusABC):
    """A bus that records (clock time, frame) of every send."""

    def __init__(self, clock, **kw):
        self.clock = clock
        self.sent = []
        super().__init__(channel="rec", **kw)

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.now_ns(), msg))

    def _recv_internal(self, timeout):
        return None, False


def _log(tmp_path, text=CANDUMP):
    p = tmp_path / "c.log"
    p.write_text(text)
    return p


def test_deadlines_are_absolute_and_exact_in_simulated_time(tmp_path):
    # Claim: frame i of pass L goes out at T0 + L P + (t_i - t_0) / rate exactly, with
    # P = (span + median gap) / rate; the recorded error is 0 for every frame.
    with open_log(_log(tmp_path)) as r:
        frames = frames_for_replay(r)
    clock = SimulatedClock(3.0)
    bus = RecordingBus(clock)
    rep = Replayer(frames, bus, rate=2.0, clock=clock)
    t_start = clock.now_ns()
    report = rep.run(loops=3)
    t = np.array([f.time_ns for f in frames])
    rel = t - t[0]
    period = round((rel.max() + np.median(np.diff(t))) / 2.0)
    t0 = t_start + 10_000_000  # LEAD_S
    expect = [t0 + L * period + round(r_ / 2.0) for L in range(3) for r_ in rel]
    assert [s for s, _ in bus.sent] == expect
    assert report.frames_sent == 3 * len(frames) and report.loops == 3
    assert report.error.max_s == 0.0 and report.late_frames == 0


def test_candump_replays_unchanged_count_and_order_exact(tmp_path):
    # Claim: every frame of a candump -L file reaches the bus as recorded: ID, ID type, remote,
    # FD, DLC and payload; same count, same order. Channel cleared (else SocketCAN would send
    # to the recorded interface).
    with open_log(_log(tmp_path)) as r:
        recorded = [m for _, m in r]
    name = f"replay-{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=name)
    try:
        assert main(["replay", str(tmp_path / "c.log"), "--bus", f"virtual:{name}", "--rate", "50"]) == 0
        got = []
        while (m := rx.recv(0)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    assert len(got) == len(recorded)
    for a, b in zip(recorded, got):
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_fd, b.dlc, bytes(b.data or b"")) == \
               (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_fd, a.dlc, bytes(a.data or b""))


def test_live_pacing_matches_the_log_gaps_within_a_probe_derived_tolerance(tmp_path):
    # Claim: on the in-process bus with the real clock, every gap between replayed frames
    # equals the log's gap up to the host's noise during the replay, which the replayer
    # measures itself; count and order exact; and the replay keeps time (median lateness).
    #
    # Tolerance, derived per gap. The receiver's timestamp of frame i (python-can's virtual
    # bus stamps a frame with time.time() as its send begins) is r_i = D_i + e_i + c_i: the
    # deadline D_i, the replayer's lateness e_i (its clock read before bus.send minus D_i,
    # recorded per frame) and 0 <= c_i <= s_i, the time from that read into send, bounded by
    # the send's recorded duration s_i. D_i - D_{i-1} is the log's gap exactly (rate 1), so
    #     |(r_i - r_{i-1} - gap) - (e_i - e_{i-1})| <= max(s_i, s_{i-1}) + 2 us,
    # the 2 us for time.time()'s resolution (0.24 us at today's epoch) and CLOCK_REALTIME's
    # slew against CLOCK_MONOTONIC (<= 500 ppm of a 2 ms gap = 1 us). This holds for every gap
    # however noisy the host (its stalls show in e), so it cannot flake; it fails if a frame
    # goes out off its deadline by more than the replayer reports, or the deadlines are not
    # the log's gaps.
    # Keeping time (the bound above would also pass a replayer that is late by a constant):
    # host noise makes frames late at random, so some go out on time however busy the host;
    # a systematic lateness would make all of them late. So the 10th percentile of the
    # lateness is at most the host's typical wake latency -- the probe's p90 at the
    # replayer's rate, clock and spin right before -- plus 1 ms (half a gap) for the host
    # getting noisier in between.
    n, gap_ns = 300, 2_000_000
    lines = [f"({1000 + i * gap_ns / 1e9:.6f}) vcan0 {0x100 + i % 7:03X}#{i % 256:02X}" for i in range(n)]
    p = _log(tmp_path, "\n".join(lines) + "\n")
    with open_log(p) as r:
        frames = frames_for_replay(r)
    name = f"replay-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=name)
    rx = can.Bus(interface="virtual", channel=name)
    try:
        probe = probe_host(rate_hz=1e9 / gap_ns, duration_s=0.3, clock=MonotonicClock(spin_s=REPLAY_SPIN_S))
        rep = Replayer(frames, tx)
        wall0, mono0 = time.time(), time.monotonic()
        rep.run()
        wall1, mono1 = time.time(), time.monotonic()
        got = []
        while (m := rx.recv(0)) is not None:
            got.append(m)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert [m.data[0] for m in got] == [i % 256 for i in range(n)]
    e = rep.errors_ns() / 1e9
    send = rep.recorder.computes_ns() / 1e9
    gap_err = np.diff([m.timestamp for m in got]) - gap_ns / 1e9
    explained = np.abs(gap_err - np.diff(e))
    # plus however far CLOCK_REALTIME moved against CLOCK_MONOTONIC over the replay, measured (a slew
    # or a step of the host's time service during the run; ~0 on a quiet host)
    drift = abs((wall1 - wall0) - (mono1 - mono0))
    bound = np.maximum(send[1:], send[:-1]) + 2e-6 + drift
    assert np.all(explained <= bound), (np.max(explained - bound), np.argmax(explained - bound))
    assert np.percentile(e, 10) <= probe.wake_latency.p90_s + 1e-3, (np.percentile(e, [10, 50]), probe.wake_latency.p90_s)


def test_bus_arguments_and_multi_segment_logs_are_checked(tmp_path, capsys):
    assert parse_bus_args(["virtual:a"]) == ("virtual:a", {})
    assert parse_bus_args(["ecu=virtual:a", "plant=virtual:b"]) == (None, {"ecu": "virtual:a", "plant": "virtual:b"})
    for bad in (["virtual:a", "virtual:b"], ["virtual:a", "ecu=virtual:b"], ["ecu=virtual:a", "ecu=virtual:b"],
                ["nope:x"]):
        with pytest.raises(ConfigError):
            parse_bus_args(bad)
    assert main(["replay", str(tmp_path / "missing.log"), "--bus", "virtual:x"]) == 2
    empty = tmp_path / "e.log"
    empty.write_text("junk\n")
    assert main(["replay", str(empty), "--bus", "virtual:x"]) == 2
    err = capsys.readouterr().err
    assert "no CAN frames" in err and "Traceback" not in err
    assert main(["replay", str(_log(tmp_path)), "--bus", "virtual:x", "--rate", "0"]) == 2


def test_mcap_with_two_segments_needs_a_segment_choice(tmp_path, capsys):
    from hil.mcaplog.writer import RunLogWriter

    p = tmp_path / "run.mcap"
    with RunLogWriter(p, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1"}) as w:
        for i in range(5):
            w.write_frame("plant", can.Message(timestamp=1000 + i * 1e-3, arbitration_id=0x555, data=b"\x01"))
            w.write_frame("ecu", can.Message(timestamp=1000 + i * 1e-3 + 1e-4, arbitration_id=0x555, data=b"\x01"))
    assert main(["replay", str(p), "--bus", "virtual:x"]) == 2
    assert "choose one with --segment" in capsys.readouterr().err
    name = f"replay-{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=name)
    try:
        assert main(["replay", str(p), "--bus", f"virtual:{name}", "--segment", "plant", "--rate", "10"]) == 0
        n = 0
        while rx.recv(0) is not None:
            n += 1
    finally:
        rx.shutdown()
    assert n == 5
