"""The delay gateway: delay and loss models match their configuration, per-ID order, table validation."""

import math

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst
from scipy import stats

from hil.can.codec import E2EEncoder
from hil.errors import ConfigError
from hil.scenario import (
    DelaySpec,
    GatewayConfig,
    LossSpec,
    parse_delay_spec,
    parse_gateway_table,
    parse_loss_spec,
    plan_run,
)
from hil.delay_models import GilbertElliottLoss, TraceFrameDelay, load_delay_trace
from hil.rig.gateway import Gateway, delay_summary
from hil.scenario import parse_scenario

DT = 1e-3


def frame(fid=0x100, i=0):
    return can.Message(arbitration_id=fid, is_extended_id=False, data=bytes([i & 0xFF] * 8), dlc=8)


def run_real_time(gw, arrivals, direction="fwd"):
    """Drive a real-time gateway exactly as a shell would: between arrivals, sleep until next_release_s()."""
    out = []
    for t, msg in arrivals:
        nxt = gw.next_release_s(direction)
        while nxt is not None and nxt <= t:
            out += [(nxt, m) for _, m in gw.due(nxt, direction)]
            nxt = gw.next_release_s(direction)
        gw.on_frame(msg, direction, t)
        out += [(t, m) for _, m in gw.due(t, direction)]
    while (nxt := gw.next_release_s(direction)) is not None:
        out += [(nxt, m) for _, m in gw.due(nxt, direction)]
    return out


# -- constant delay --------------------------------------------------------------------------


def test_constant_delay_is_exact_to_the_step_in_simulated_time():
    # 0.1 s at 1 ms is 100 steps: every frame received at step k leaves at exactly k + 100.
    gw = Gateway(GatewayConfig.constant(fwd_s=0.1), step_s=DT)
    released = {}
    for k in range(400):
        gw.on_frame(frame(0x100, k), "fwd", k * DT)
        for _, m in gw.due(k * DT, "fwd"):
            released[m.data[0]] = k
    assert all(released[i & 0xFF] == i + 100 for i in range(256, 300))
    applied = np.asarray(gw.stats.fwd.applied_s)
    assert np.all(applied == 100 * DT)


def test_constant_delay_on_a_one_ms_tick_is_the_delay_rounded_up_to_the_tick():
    # A shell polling due() on a 1 ms tick releases a frame at the first tick at or after
    # receive + delay: the applied delay is in [d, d + tick), exact when receive + d is on a tick.
    d = 0.0123
    gw = Gateway(GatewayConfig.constant(fwd_s=d))
    rng = np.random.default_rng(1)
    arrivals = np.sort(rng.uniform(0, 1.0, 500))
    pending = list(arrivals)
    applied = []
    for tick in range(1200):
        now = tick * DT
        while pending and pending[0] <= now:
            t = pending.pop(0)
            gw.on_frame(frame(0x100 + len(pending) % 7, 0), "fwd", t)
        gw.due(now)
    applied = np.asarray(gw.stats.fwd.applied_s)
    assert len(applied) == 500
    assert applied.min() >= d - 1e-12 and applied.max() < d + DT
    late = np.asarray(gw.stats.fwd.applied_s) - np.asarray(gw.stats.fwd.scheduled_s)
    assert late.min() >= -1e-12 and late.max() < DT


def test_real_time_release_at_next_release_applies_the_drawn_delay_exactly():
    gw = Gateway(GatewayConfig(fwd=DelaySpec(kind="uniform", min_s=0.0, max_s=0.01), seed=3))
    arrivals = [(i * 0.02, frame(0x100, i)) for i in range(200)]  # spacing > jitter: order never binds
    run_real_time(gw, arrivals)
    st = gw.stats.fwd
    assert st.forwarded == 200 and st.held_by_order == 0
    # applied = (t + d) - t: exact up to one rounding of t + d, i.e. ulp(4 s) = 8.9e-16 s here.
    assert np.allclose(np.asarray(st.applied_s), np.asarray(st.sampled_s), rtol=0, atol=1e-15)


# -- random delays: distribution tests with fixed seeds ---------------------------------------


def applied_delays(spec, n=4000, seed=11):
    gw = Gateway(GatewayConfig(fwd=spec, seed=seed))
    # Distinct IDs per frame slot and 1 s spacing per ID: the order rule never binds, so the
    # applied delays are the model's draws.
    arrivals = [(i * 1e-3, frame(0x100 + i % 1000, i)) for i in range(n)]
    run_real_time(gw, arrivals)
    assert gw.stats.fwd.held_by_order == 0
    return np.asarray(gw.stats.fwd.applied_s)


def test_uniform_jitter_passes_a_ks_test_and_a_shifted_model_fails_it():
    # A Kolmogorov-Smirnov test at alpha = 0.01 with a fixed seed. Its power is shown by the same
    # sample failing against U[min + 0.1 (max-min), max + 0.1 (max-min)]: at n = 4000 the KS
    # statistic's 1 % critical value is 1.63 / sqrt(n) = 0.026 < the shift's sup-distance 0.1.
    d = applied_delays(DelaySpec(kind="uniform", min_s=0.002, max_s=0.012))
    assert d.min() >= 0.002 and d.max() <= 0.012
    assert stats.kstest(d, stats.uniform(loc=0.002, scale=0.010).cdf).pvalue > 0.01
    assert stats.kstest(d, stats.uniform(loc=0.003, scale=0.010).cdf).pvalue < 0.01


def test_truncated_normal_jitter_passes_a_ks_test_against_scipy_truncnorm():
    mean, std, lo, hi = 0.02, 0.004, 0.015, 0.03
    d = applied_delays(DelaySpec(kind="normal", mean_s=mean, std_s=std, min_s=lo, max_s=hi))
    assert d.min() >= lo and d.max() <= hi
    ref = stats.truncnorm((lo - mean) / std, (hi - mean) / std, loc=mean, scale=std)
    assert stats.kstest(d, ref.cdf).pvalue > 0.01
    untruncated = stats.norm(loc=mean, scale=std)  # the truncation is visible to the test
    assert stats.kstest(d, untruncated.cdf).pvalue < 0.01


def test_normal_defaults_truncate_at_three_sigma_and_at_zero():
    spec = parse_delay_spec({"kind": "normal", "mean_s": 0.005, "std_s": 0.002}, "x")
    assert spec.min_s == 0.0 and spec.max_s == pytest.approx(0.011)
    spec = parse_delay_spec({"kind": "normal", "mean_s": 0.05, "std_s": 0.002}, "x")
    assert spec.min_s == pytest.approx(0.044) and spec.max_s == pytest.approx(0.056)


def test_same_seed_same_delays_and_loss_does_not_change_the_delay_stream():
    jitter = DelaySpec(kind="uniform", min_s=0.0, max_s=0.01)
    a = applied_delays(jitter, n=500, seed=5)
    b = applied_delays(jitter, n=500, seed=5)
    c = applied_delays(jitter, n=500, seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # Independent streams: the back direction's loss model draws from its own generator.
    gw = Gateway(GatewayConfig(fwd=jitter, back_loss=LossSpec(kind="bernoulli", p=0.5), seed=5))
    run_real_time(gw, [(i * 1e-3, frame(0x100 + i % 1000, i)) for i in range(500)])
    assert np.array_equal(np.asarray(gw.stats.fwd.applied_s), a)


# -- per-ID order -------------------------------------------------------------------------------


def test_per_id_order_is_kept_under_jitter_while_other_ids_may_overtake():
    # Two IDs, one frame each per ms, jitter U[0, 10 ms]: without the rule about half of the
    # consecutive pairs of one ID would swap. Release = max(own, previous same-ID release).
    gw = Gateway(GatewayConfig(back=DelaySpec(kind="uniform", min_s=0.0, max_s=0.01), seed=2), step_s=DT)
    order = {0x110: [], 0x111: []}
    mixed = []
    for k in range(3000):
        for fid in (0x110, 0x111):
            m = frame(fid, k)
            m.timestamp = k  # the receive step, to check order after release
            gw.on_frame(m, "back", k * DT)
        for _, m in gw.due(k * DT, "back"):
            order[m.arbitration_id].append(m.timestamp)
            mixed.append((m.arbitration_id, m.timestamp))
    for fid, seq in order.items():
        assert seq == sorted(seq), f"ID {fid:#x} reordered"
    st = gw.stats.back
    assert st.held_by_order > 0  # the rule did bind
    sched = np.asarray(st.scheduled_s)
    assert sched.min() >= 0 and sched.max() <= 0.01 + 1e-12  # holding never exceeds the max delay
    # frames of different IDs did overtake each other
    rank = {x: i for i, x in enumerate(mixed)}
    assert any(rank[(0x111, t)] < rank[(0x110, t)] for t in range(3000) if (0x110, t) in rank and (0x111, t) in rank)


def test_equal_release_times_leave_in_receive_order():
    gw = Gateway(GatewayConfig.constant(fwd_s=0.005), step_s=DT)
    for i in range(10):
        gw.on_frame(frame(0x100 + i, i), "fwd", 0.0)
    assert gw.due(0.004) == []
    assert [m.data[0] for _, m in gw.due(0.005)] == list(range(10))


# -- loss ---------------------------------------------------------------------------------------


def test_bernoulli_loss_rate_within_a_binomial_bound():
    # Lost ~ Binomial(n, p): with n = 20000, p = 0.05 the 99.9 % two-sided band is
    # n p +- 3.29 sqrt(n p (1 - p)) = 1000 +- 101.
    n, p = 20000, 0.05
    gw = Gateway(GatewayConfig(fwd_loss=LossSpec(kind="bernoulli", p=p), seed=9), step_s=DT)
    for k in range(n):
        gw.on_frame(frame(0x100, k), "fwd", k * DT)
    lost = gw.stats.fwd.lost
    assert abs(lost - n * p) <= 3.29 * math.sqrt(n * p * (1 - p))
    assert gw.stats.fwd.lost + gw.pending("fwd") == n


def runs_of(flags, value):
    """Lengths of the maximal runs of ``value`` in a boolean sequence."""
    out, cur = [], 0
    for f in flags:
        if f == value:
            cur += 1
        elif cur:
            out.append(cur)
            cur = 0
    return out[1:]  # drop the first run (it may be cut by the start)


def test_gilbert_elliott_burst_and_gap_lengths_match_one_over_the_exit_probabilities():
    # With loss_bad = 1, loss_good = 0 a burst is a Bad sojourn: geometric with mean 1/p_exit
    # and sd sqrt(1 - p_exit)/p_exit; a gap a Good sojourn, mean 1/p_enter. Bound: 3.29 standard
    # errors of the mean (99.9 %), sd / sqrt(number of runs).
    p_enter, p_exit, n = 0.01, 0.2, 200_000
    model = GilbertElliottLoss(p_enter, p_exit, np.random.default_rng(4))
    flags = [model.lost() for _ in range(n)]
    for runs, p in ((runs_of(flags, True), p_exit), (runs_of(flags, False), p_enter)):
        runs = np.asarray(runs)
        mean, sd = 1 / p, math.sqrt(1 - p) / p
        assert abs(runs.mean() - mean) <= 3.29 * sd / math.sqrt(len(runs)), (runs.mean(), mean)
    assert model.mean_loss_rate == pytest.approx(p_enter / (p_enter + p_exit))


def test_gilbert_elliott_through_the_gateway_counts_its_losses():
    cfg = parse_gateway_table({"seed": 1, "back_loss": {"kind": "gilbert_elliott", "p_enter": 0.02, "p_exit": 0.25}})
    gw = Gateway(cfg, step_s=DT)
    for k in range(5000):
        gw.on_frame(frame(0x110, k), "back", k * DT)
        gw.on_frame(frame(0x100, k), "fwd", k * DT)
        gw.due(k * DT)
    assert gw.stats.fwd.lost == 0 and gw.stats.back.lost > 0
    assert gw.stats.back.lost + gw.stats.back.forwarded == 5000


# -- what is (not) forwarded -----------------------------------------------------------------------


def test_rig_control_and_sync_are_not_forwarded_but_heartbeats_are():
    enc = E2EEncoder()
    gw = Gateway(GatewayConfig(), step_s=DT)
    ctl = enc.encode("RIG_CONTROL", {"COMMAND": "START", "FRESHNESS": 1, "MAC": 7})
    sync = enc.encode("RIG_SYNC", {"STEP": 0, "FRAMES": 0})
    hb = enc.encode("PLANT_STATUS", {"NODE_STATE": "RUNNING", "FAILSAFE_REASON": "NONE", "DEADLINE_MISSES": 0,
                                     "FRAMES_REJECTED": 0, "WAKE_LATENCY_MAX": 0.0})
    unknown = frame(0x5AA)
    assert not gw.on_frame(ctl, "back", 0.0) and not gw.on_frame(sync, "back", 0.0)
    assert gw.on_frame(hb, "back", 0.0) and gw.on_frame(unknown, "back", 0.0)
    assert [m for _, m in gw.due(0.0)] == [hb, unknown]
    assert gw.stats.back.not_forwarded == 2


def test_a_second_sender_of_forwarded_ids_is_counted_latched_in_the_heartbeat_and_still_forwarded():
    from hil.can.codec import decode_payload
    from hil.can.enums import FailsafeReason, NodeState

    enc = E2EEncoder()
    gw = Gateway(GatewayConfig(), step_s=DT)
    cmd = enc.encode("STEERING_CMD", {"MODE": 1, "DELTA_F": 0.01, "DELTA_F_RATE": 0.0, "STEP": 0})
    state = enc.encode("TRACKING_STATE", {"E_Y": 0.0, "DPSI_P": 0.0, "STEP": 0})
    assert gw.on_frame(cmd, "fwd", 0.0) and gw.on_frame(state, "back", 0.0)  # each from its own segment
    status = gw.status_frames()["ecu"]
    v = decode_payload(gw.db.get_message_by_name("GATEWAY_STATUS"), bytes(status.data))
    assert gw.foreign_sender_s is None and v["NODE_STATE"] == NodeState.RUNNING
    # the ECU's command arriving from the plant segment, the plant's state from the ECU segment: not the gateway's
    assert gw.on_frame(cmd, "back", 2 * DT) and gw.on_frame(state, "fwd", 3 * DT)
    assert gw.stats.back.foreign_sender_frames == {"STEERING_CMD": 1}
    assert gw.stats.fwd.foreign_sender_frames == {"TRACKING_STATE": 1}
    assert gw.foreign_sender_s == 2 * DT and gw.stats.back.summary()["foreign_sender_frames"] == {"STEERING_CMD": 1}
    assert [m for d, m in gw.due(3 * DT) if d == "back"] == [state, cmd]  # forwarded, so its owner sees it too
    for seg, msg in gw.status_frames(state=NodeState.RUNNING).items():  # a latch: what the caller says is overridden
        v = decode_payload(gw.db.get_message_by_name("GATEWAY_STATUS"), bytes(msg.data))
        assert (v["NODE_STATE"], v["FAILSAFE_REASON"]) == (NodeState.FAILSAFE, FailsafeReason.FOREIGN_SENDER), seg


def test_sync_frame_counts_what_was_released_on_its_segment():
    from hil.can.parser import CanParser

    gw = Gateway(GatewayConfig(), step_s=DT)
    parser = CanParser(messages=["RIG_SYNC"])
    for k in range(3):
        for i in range(k):
            gw.on_frame(frame(0x110, i), "back", k * DT)
        gw.due(k * DT, "back")
        values = parser.update(gw.sync_frame("back", k), k * DT)
        assert values == {"CRC8": values["CRC8"], "COUNTER": k, "STEP": k, "FRAMES": k}


def test_delay_summary_percentiles():
    s = delay_summary(np.arange(1, 101) * 1e-3)
    assert s["n"] == 100 and s["max"] == pytest.approx(0.1) and s["p50"] == pytest.approx(0.0505)
    assert delay_summary([])["p99"] is None


# -- trace ------------------------------------------------------------------------------------------


def write_trace(tmp_path, text, name="trace.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_trace_interpolates_linearly_or_holds_and_clamps_at_the_ends(tmp_path):
    p = write_trace(tmp_path, "t_s,delay_s\n# ramp then step\n1.0,0.010\n2.0,0.030\n3.0,0.020\n")
    t, d = load_delay_trace(p)
    lin = TraceFrameDelay(t, d, "linear")
    hold = TraceFrameDelay(t, d, "hold")
    assert lin.sample(0.0) == 0.010 and lin.sample(10.0) == 0.020  # clamped, never extrapolated
    assert lin.sample(1.5) == pytest.approx(0.020) and lin.sample(2.25) == pytest.approx(0.0275)
    assert hold.sample(1.5) == 0.010 and hold.sample(2.0) == 0.030 and hold.sample(2.999) == 0.030
    assert lin.bounds_s == (0.010, 0.030)


def test_trace_through_the_gateway_uses_run_time(tmp_path):
    p = write_trace(tmp_path, "t_s,delay_s\n0.0,0.0\n1.0,0.1\n")
    spec = parse_delay_spec({"kind": "trace", "file": p.name}, "[gateway].fwd", base_dir=tmp_path)
    gw = Gateway(GatewayConfig(fwd=spec), start_s=100.0)  # the shell's clock started at 100 s
    gw.on_frame(frame(), "fwd", 100.5)
    assert gw.next_release_s() == pytest.approx(100.55)


@pytest.mark.parametrize(
    "text, match",
    [
        ("time,delay\n0,0\n", "header"),
        ("t_s,delay_s\n", "no data"),
        ("t_s,delay_s\n0,0.1\n0,0.2\n", "increase"),
        ("t_s,delay_s\n0,-0.1\n", "negative"),
        ("t_s,delay_s\n0,abc\n", "not two numbers"),
        ("t_s,delay_s\n0,nan\n", "non-finite"),
        ("t_s,delay_s\n0,0.1,3\n", "2 columns"),
    ],
)
def test_bad_trace_files_are_config_errors_naming_the_problem(tmp_path, text, match):
    p = write_trace(tmp_path, text)
    with pytest.raises(ConfigError, match=match):
        parse_delay_spec({"kind": "trace", "file": str(p)}, "[gateway].fwd")


def test_missing_trace_file_names_the_table(tmp_path):
    with pytest.raises(ConfigError, match=r"\[gateway\].back: delay trace file not found"):
        parse_delay_spec({"kind": "trace", "file": "nope.csv"}, "[gateway].back", base_dir=tmp_path)


# -- [gateway] table validation ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "table, match",
    [
        ({"fwd": {"kind": "gamma"}}, r"\[gateway\].fwd.kind must be one of constant, uniform, normal, trace"),
        ({"fwd": {"delay_s": 0.1}}, r"\[gateway\].fwd needs kind"),
        ({"fwd": {"kind": "constant"}}, r"\[gateway\].fwd needs delay_s"),
        ({"fwd": {"kind": "constant", "delay_s": -1}}, r"delay_s must be >= 0"),
        ({"fwd": {"kind": "constant", "delay_s": "0.1"}}, r"delay_s must be a number"),
        ({"fwd": {"kind": "constant", "delay_s": 0.1, "jitter": 1}}, r"unknown key\(s\) jitter"),
        ({"back": {"kind": "uniform", "min_s": 0.02, "max_s": 0.01}}, "must not exceed max_s"),
        ({"back": {"kind": "normal", "mean_s": 0.02, "std_s": 0}}, r"std_s must be > 0"),
        ({"back": {"kind": "constant", "delay_s": 1e3}}, r"must be <= 60"),
        ({"loss": {"kind": "bernoulli", "p": 1.5}}, r"\[gateway\].loss.p must be <= 1"),
        ({"fwd_loss": {"kind": "gilbert_elliott", "p_enter": 0.1, "p_exit": 0}}, r"p_exit must be > 0"),
        ({"fwd_loss": {"kind": "gilbert_elliott", "p_enter": 0.1}}, r"needs p_exit"),
        ({"seed": -1}, r"seed must be within"),
        ({"seed": 1.5}, r"seed must be an integer"),
        ({"fwd": 0.1}, r"\[gateway\].fwd must be a table"),
        ({"delay": 0.1}, r"unknown key\(s\) delay"),
    ],
)
def test_gateway_table_errors_are_one_line_and_name_the_key(table, match):
    with pytest.raises(ConfigError, match=match):
        parse_gateway_table(table)


def test_gateway_table_defaults_and_per_direction_loss_override():
    cfg = parse_gateway_table(
        {"seed": 3, "back": {"kind": "uniform", "min_s": 0, "max_s": 0.002}, "loss": {"kind": "bernoulli", "p": 0.01},
         "back_loss": {"kind": "none"}},
        delay_fwd_s=0.1,
    )
    assert cfg.fwd == DelaySpec.constant(0.1) and cfg.back.kind == "uniform" and cfg.seed == 3
    assert cfg.fwd_loss == LossSpec(kind="bernoulli", p=0.01) and cfg.back_loss == LossSpec()


def test_delay_given_in_both_places_must_agree():
    with pytest.raises(ConfigError, match=r"both set the fwd delay"):
        parse_gateway_table({"fwd": {"kind": "uniform", "min_s": 0, "max_s": 0.1}}, delay_fwd_s=0.1)
    cfg = parse_gateway_table({"fwd": {"kind": "constant", "delay_s": 0.1}}, delay_fwd_s=0.1)
    assert cfg.fwd.delay_s == 0.1


def test_rig_setup_reads_the_scenario_tables_with_the_file_in_messages(tmp_path):
    (tmp_path / "d.csv").write_text("t_s,delay_s\n0,0.01\n")
    sc = parse_scenario(
        {"name": "x", "path": {"maneuver": "single_lane_change"},
         "gateway": {"fwd": {"kind": "trace", "file": "d.csv"}}},
        source=str(tmp_path / "s.toml"),
    )
    setup = plan_run(sc)
    assert setup.gateway.fwd.kind == "trace" and setup.gateway.fwd.bounds_s == (0.01, 0.01)
    with pytest.raises(ConfigError, match=r"^s.toml: \[gateway\].fwd.kind"):
        parse_scenario({"name": "x", "path": {"maneuver": "single_lane_change"}, "gateway": {"fwd": {"kind": "x"}}},
                       source="s.toml")


def test_parse_loss_spec_kinds():
    assert parse_loss_spec({"kind": "none"}, "x") == LossSpec()
    ge = parse_loss_spec({"kind": "gilbert_elliott", "p_enter": 0.1, "p_exit": 0.5, "loss_good": 0.01}, "x")
    assert (ge.p_enter, ge.p_exit, ge.loss_good, ge.loss_bad) == (0.1, 0.5, 0.01, 1.0)


def test_unknown_direction_is_a_config_error():
    with pytest.raises(ConfigError, match="direction"):
        Gateway().on_frame(frame(), "sideways", 0.0)


# -- invariants for any traffic ------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    lo=hst.integers(0, 20),
    spread=hst.integers(0, 30),
    p=hst.sampled_from([0.0, 0.1, 0.5]),
    seed=hst.integers(0, 2**32),
    traffic=hst.lists(hst.tuples(hst.integers(0, 3), hst.integers(0, 2)), min_size=1, max_size=200),
)
def test_gateway_invariants_for_any_traffic(lo, spread, p, seed, traffic):
    # For any arrivals (per step: an ID out of 4, 0-2 frames), jitter and loss: every frame is either
    # lost or released exactly once; per ID the release order is the receive order; every
    # scheduled delay lies within the model's bounds (the order rule only moves a release up to an
    # earlier frame's release, itself within the bounds).
    cfg = GatewayConfig(fwd=DelaySpec(kind="uniform", min_s=lo * DT, max_s=(lo + spread) * DT),
                        fwd_loss=LossSpec(kind="bernoulli", p=p), seed=seed)
    gw = Gateway(cfg, step_s=DT)
    sent, out = 0, []
    for k, (fid, count) in enumerate(traffic):
        for _ in range(count):
            m = frame(0x100 + fid)
            m.timestamp = sent
            sent += 1
            gw.on_frame(m, "fwd", k * DT)
        out += [m for _, m in gw.due(k * DT)]
    k = len(traffic)
    while gw.pending():
        out += [m for _, m in gw.due(k * DT)]
        k += 1
    st = gw.stats.fwd
    assert st.lost + len(out) == sent == st.received and st.forwarded == len(out)
    assert len({m.timestamp for m in out}) == len(out)
    for fid in range(4):
        seq = [m.timestamp for m in out if m.arbitration_id == 0x100 + fid]
        assert seq == sorted(seq)
    sched = np.asarray(st.scheduled_s) / DT
    assert np.all(sched >= lo - 1e-9) and np.all(sched <= lo + spread + 1e-9)
    assert np.array_equal(np.asarray(st.applied_s), np.asarray(st.scheduled_s))  # due() called every step
