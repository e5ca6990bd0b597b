"""The per-step delays a rig run really applied, read back from its log — and the offline run they drive.

A real-time run is not a constant-delay run: host pauses bunch frames, the
gateway's models jitter them, the ECU catches up missed slots. But the log
says exactly what happened at every step, because every frame names its
inputs:

* ``STEERING_CMD.STEP`` (ECU segment, one per ECU step ``m``) is the plant step
  whose ``e_y`` the ECU used: the measurement delay of ECU step ``m`` is
  ``b(m) = m - STEP``;
* the ``STEERING_CMD`` frames on the plant segment are the commands that
  reached the plant, in order (per-ID order), each matched to the ECU step
  ``m`` that sent it (the first ECU command after the previous match with its
  ``STEP`` and alive counter);
* ``TRACKING_AUX`` of plant step ``n`` names the command the plant applied over
  ``[n-1, n]`` by its position among the commands the plant accepted,
  ``CMD_SEQ`` (mod 128), and its loop delay ``CMD_AGE = (n - 1) -
  STEERING_CMD.STEP``: the plant applies commands in order, so the position
  is the previous one plus the few read since (fewer than 128), which names
  the arrival, hence its ECU step ``m*`` (``CMD_AGE`` must then agree with its
  ``STEP``: a check), and the command delay of interval ``k = n - 1`` is
  ``f(k) = k - m*``. Positions, not alive counters: after a stall the ECU may
  send dozens of commands computed from one ``e_y``, whose counters repeat
  every 15, and a burst of them may reach the plant between its steps.

Driven by ``f`` and ``b`` (:class:`~hil.delay_stream.StreamDelay` s), the
offline simulator steps the same controller and plant objects through the
same inputs as the rig did, so it must reproduce the rig's ``e_y`` to the
bus's quantization and float noise under *any* host load: the oracle for "the
rig is right" (:func:`compare_applied`).

The ECU's steps need not line up with the plant's: an ECU that started one
period late uses, at its step ``m``, the ``e_y`` of plant step ``m + 1``
(``b(m) = -1``). The simulator's controller step ``k`` then runs ECU step
``m = k - s`` (``s`` the ECU's lag in whole steps, so every delay is
``>= 0``), and is handed the curvature of *its* step, ``rho(V m dt)``, as the
ECU computes it: a constant ``s``-step delay on the controller's curvature
(the run's ``measured`` curvature path). The controller is first stepped at
``k = s``, with the ECU's first input (``controller_start_step``). Where the log cannot say (a frame
missing from the log, a command older than ``CMD_AGE`` can express, a
fail-safe), the comparison stops and says why.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from hil.can.enums import CMD_AGE_NONE, CMD_SEQ_MODULO
from hil.delay_stream import StreamDelay

__all__ = ["AppliedDelays", "applied_delays", "AppliedComparison", "compare_applied"]

_WRAP = 1 << 16


def _unwrap(step16: np.ndarray) -> np.ndarray:
    s = np.asarray(step16, dtype=np.int64)
    if s.size == 0:
        return s
    d = np.diff(s)
    return s + np.concatenate(([0], np.cumsum(d < -(_WRAP // 2)) - np.cumsum(d > _WRAP // 2))) * _WRAP


@dataclass(frozen=True)
class AppliedDelays:
    """Per-step delays of a run as its log shows them.

    Attributes
    ----------
    fwd_steps
        For each plant interval ``k`` (``[k, k+1]``): ``k - m*``, the age in steps of the ECU command the
        plant applied (``k + 1``: no command yet).
    back_steps
        For each ECU step ``m``: ``m - n``, with ``n`` the plant step of the ``e_y`` it used.
    exact_steps
        Plant intervals from the start whose command and ECU input the log names: ``e_y`` of
        steps ``0 .. exact_steps`` is determined by them (the comparison's length).
    ecu_lag_steps
        ``s``: how many plant steps the ECU's step ``m`` runs behind (the controller's step ``k = m + s``).
    notes
        Why the reconstruction stops before the run's end, one line each.
    """

    fwd_steps: np.ndarray
    back_steps: np.ndarray
    exact_steps: int
    notes: tuple[str, ...] = field(default_factory=tuple)
    ecu_lag_steps: int = 0

    def delay_models(self) -> dict:
        """``simulate()`` keyword arguments driving the offline run with these delays."""
        return {"delay_fwd": StreamDelay(self.fwd_steps), "delay_back": StreamDelay(self.back_steps),
                "delay_rho": StreamDelay(np.full(self.fwd_steps.size, self.ecu_lag_steps))}


def _ecu_commands(decoded):
    t, echo16 = decoded.signal("STEERING_CMD", "STEP", "ecu")
    _, ctr = decoded.signal("STEERING_CMD", "COUNTER", "ecu")
    ctr = np.asarray(ctr, dtype=np.int64)
    if ctr.size == 0:
        return t, np.zeros(0, np.int64), np.zeros(0, np.int64), ctr
    step = np.mod(np.diff(ctr), 15)
    step[step == 0] = 15  # a full counter cycle missing from the log cannot be told from none
    m = np.concatenate(([0], np.cumsum(step)))
    return np.asarray(t, dtype=np.int64), m, np.asarray(echo16, dtype=np.int64), ctr


def _arrivals(decoded, m_e, echo16, ctr_e) -> tuple[np.ndarray, np.ndarray, bool]:
    """The commands that reached the plant segment, in order: ``(STEP, ECU step m)`` each, and whether all matched.

    The arrivals are a subsequence of the ECU's commands (per-ID order; the link may lose some), so
    each is the first ECU command after the previous match with its ``STEP`` and alive counter.
    Matching stops at an arrival the ECU segment's log lacks (the logger missed it).
    """
    _, echo_a = decoded.signal("STEERING_CMD", "STEP", "plant")
    _, ctr_a = decoded.signal("STEERING_CMD", "COUNTER", "plant")
    sent = list(zip(echo16.tolist(), ctr_e.tolist()))
    steps, ms = [], []
    i, n = 0, len(sent)
    for key in zip(np.asarray(echo_a).tolist(), np.asarray(ctr_a).tolist()):
        key = (int(key[0]), int(key[1]))
        while i < n and sent[i] != key:
            i += 1
        if i == n:
            return np.asarray(steps, dtype=np.int64), np.asarray(ms, dtype=np.int64), False
        steps.append(key[0])
        ms.append(int(m_e[i]))
        i += 1
    return np.asarray(steps, dtype=np.int64), np.asarray(ms, dtype=np.int64), True


def applied_delays(decoded, n_steps: int, *, link_loss: bool = False) -> AppliedDelays:
    """Reconstruct the run's per-step delays from its decoded log (see the module docstring).

    ``link_loss``: the gateway may drop commands (a loss model). Without one, a command that
    reached the plant is on the plant segment's log unless the logger dropped it, and positions
    past such a gap cannot be named: the comparison stops there.
    """
    notes: list[str] = []
    t_e, m_e, echo16, ctr_e = _ecu_commands(decoded)
    back = np.zeros(max(n_steps, 1), dtype=np.int64)
    m_known = m_e[m_e < back.size]
    back[m_known] = np.mod(m_known - echo16[: m_known.size], _WRAP)
    if m_e.size == 0:
        return AppliedDelays(np.arange(n_steps) + 1, back, 0, ("no STEERING_CMD on the ECU segment",))
    exact_ecu = int(m_e[-1]) + 1  # ECU steps whose input the log names (ECU step index)
    gaps = np.flatnonzero(np.diff(m_e) != 1)
    if gaps.size:
        exact_ecu = int(m_e[gaps[0]]) + 1
        notes.append(f"STEERING_CMD frames missing from the ECU segment's log after ECU step {int(m_e[gaps[0]])}")
    arr_step, arr_m, complete = _arrivals(decoded, m_e, echo16, ctr_e)
    if not complete:
        notes.append(f"a STEERING_CMD that reached the plant segment is missing from the ECU segment's log "
                     f"(after arrival {arr_m.size})")
    if not link_loss and arr_m.size > 1 and np.any(np.diff(arr_m) != 1):
        cut = int(np.argmax(np.diff(arr_m) != 1)) + 1
        notes.append(f"STEERING_CMD frames missing from the plant segment's log after arrival {cut}")
        arr_step, arr_m = arr_step[:cut], arr_m[:cut]
    fwd, exact = _forward(decoded, n_steps, arr_step, arr_m, notes)
    return _aligned(fwd, back[:n_steps], exact, exact_ecu, notes)


def _forward(decoded, n_steps: int, arr_step: np.ndarray, arr_m: np.ndarray, notes: list) -> tuple[np.ndarray, int]:
    """Per plant interval, the age of the command applied (from ``TRACKING_AUX``), and how far the log names it."""
    _, step16 = decoded.signal("TRACKING_AUX", "STEP", "plant")
    _, seq_p = decoded.signal("TRACKING_AUX", "CMD_SEQ", "plant")
    _, age_p = decoded.signal("TRACKING_AUX", "CMD_AGE", "plant")
    fwd = np.arange(n_steps, dtype=np.int64) + 1
    last_k, pos = -1, None
    for n, seq, a in zip(_unwrap(step16).tolist(), np.asarray(seq_p).tolist(), np.asarray(age_p).tolist()):
        k = n - 1
        if k < 0 or k >= n_steps:
            continue
        if k != last_k + 1:
            notes.append(f"TRACKING_AUX of plant step {last_k + 2} missing from the plant segment's log")
            return fwd, last_k + 1
        last_k = k
        if int(a) >= CMD_AGE_NONE:
            if pos is not None:  # a command was applied before: fail-safe, or a delay too long to say
                notes.append(f"plant step {n}: the plant applied no named command (fail-safe, or a loop delay "
                             f">= {CMD_AGE_NONE} steps)")
                return fwd, k
            continue
        base = 0 if pos is None else pos
        pos = base + (int(seq) - base) % CMD_SEQ_MODULO
        if pos >= arr_m.size or arr_step[pos] != (k - int(a)) % _WRAP:
            notes.append(f"plant step {n}: its command (position {pos}, STEP {(k - int(a)) % _WRAP}) is not the "
                         f"plant segment log's" + (" (log incomplete)" if pos >= arr_m.size else ""))
            return fwd, k
        fwd[k] = k - int(arr_m[pos])
    return fwd, last_k + 1


def _aligned(fwd: np.ndarray, back: np.ndarray, exact_plant: int, exact_ecu: int, notes: list[str]) -> AppliedDelays:
    """Shift the ECU's steps by its lag ``s`` so every delay is >= 0 (module docstring)."""
    n = fwd.size
    b = np.where(back > _WRAP // 2, back - _WRAP, back)
    s = int(max(0, -b[: max(min(exact_ecu, n), 1)].min()))
    k = np.arange(n)
    back_k = k + 1  # before the ECU's first step: the signal's initial value
    back_k[s:] = b[: n - s] + s
    fwd_k = np.where(fwd == k + 1, k + 1, fwd - s)
    exact = max(0, min(exact_plant, exact_ecu + s, n))
    if np.any(fwd_k[:exact] < 0) or np.any(back_k[:exact] < 0):
        notes.append("a command applied before the ECU step that computed it: the log's steps do not line up")
        exact = 0
    # beyond what the log determines the delays are not compared: any valid ones (the initial value)
    fwd_k[exact:], back_k[exact:] = k[exact:] + 1, k[exact:] + 1
    return AppliedDelays(fwd_steps=fwd_k, back_steps=back_k, exact_steps=int(exact), notes=tuple(notes),
                         ecu_lag_steps=s)


@dataclass(frozen=True)
class AppliedComparison:
    """The rig's ``e_y`` against the offline run driven by the delays it applied.

    Attributes
    ----------
    steps
        Plant steps compared (from 0).
    max_abs_ey_m
        Of the offline run over those steps.
    ey_diff_max_m
        ``max |e_y(rig) - e_y(offline)|`` over them (the offline state quantized like the plant's ``E_Y``).
    applied
        The reconstructed delays.
    e_y_sim_m
        The offline run's ``e_y``.
    """

    steps: int
    max_abs_ey_m: float
    ey_diff_max_m: float
    applied: AppliedDelays
    e_y_sim_m: np.ndarray = field(repr=False)


def compare_applied(plan, decoded, rig_steps: np.ndarray, rig_ey: np.ndarray) -> AppliedComparison:
    """Simulate ``plan`` with the delays its log shows applied and compare with the rig's ``e_y``.

    ``rig_steps``, ``rig_ey``: the plant's logged ``TRACKING_STATE`` (unwrapped steps, one per step).
    """
    from hil.can.codec import dbc_quantizer
    from hil.sim.scenario_run import run_spec, simulate_scenario

    applied = applied_delays(decoded, plan.n_steps, link_loss=plan.gateway.fwd_loss.kind != "none")
    delays = applied.delay_models()
    if plan.scenario.curvature_source == "measured":
        # RHO_REF travels with E_Y of the same plant step: the ECU's curvature is that step's, as its e_y
        delays["delay_rho"] = delays["delay_back"]
    spec = replace(run_spec(plan), curvature_source="measured")  # the curvature the ECU used, per its step
    sim = simulate_scenario(plan, quantized=True, spec=spec, controller_start_step=applied.ecu_lag_steps, **delays)
    e_sim = sim.e_y_m[0]
    # e_y[j] depends on the intervals before j only: steps 0 .. exact_steps are determined
    keep = (rig_steps >= 0) & (rig_steps <= applied.exact_steps) & (rig_steps < e_sim.size)
    s = rig_steps[keep]
    if s.size == 0:
        return AppliedComparison(0, float("nan"), float("nan"), applied, e_sim)
    q = dbc_quantizer("TRACKING_STATE", "E_Y")
    diff = np.asarray(rig_ey, dtype=float)[keep] - q(e_sim[s])
    return AppliedComparison(steps=int(s.size), max_abs_ey_m=float(np.max(np.abs(e_sim[: int(s.max()) + 1]))),
                             ey_diff_max_m=float(np.max(np.abs(diff))), applied=applied, e_y_sim_m=e_sim)
