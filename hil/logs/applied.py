"""What a rig run really did at every step, read back from its log — and the same objects replayed through it.

A real-time run is not a constant-delay run: host pauses bunch frames, the
gateway's models jitter them, the ECU and the plant catch up missed slots, the
ECU may start a few steps after the plant and fall further behind in a pause.
But the log says exactly which input each step used, because every frame
names its inputs:

* ``STEERING_CMD.STEP`` (ECU segment, one per ECU step ``m``) is the plant step
  ``echo(m)`` whose ``e_y`` ECU step ``m`` used;
* the ``STEERING_CMD`` frames on the plant segment are the commands that
  reached the plant, in order (per-ID order), each matched to the ECU step
  that sent it (the first ECU command after the previous match with its
  ``STEP`` and alive counter);
* ``TRACKING_AUX`` of plant step ``n`` names the command the plant applied
  over ``[n-1, n]`` by its position among the commands the plant accepted,
  ``CMD_SEQ`` (mod 128), and its loop delay ``CMD_AGE = (n - 1) -
  STEERING_CMD.STEP``: the plant applies commands in order, so the position
  is the previous one plus the few read since (fewer than 128); it names the
  arrival, hence the ECU step ``applied(n - 1)`` of the command, and
  ``CMD_AGE`` must agree with that command's ``STEP`` (a check). Positions,
  not alive counters: after a stall the ECU sends dozens of commands computed
  from one ``e_y``, whose counters repeat every 15.

:func:`replay` then steps the very objects the rig's processes step — the
plan's :class:`~hil.rig.ecu.EcuNode` controller (its curvature table, its
estimator) and :class:`~hil.rig.plant.PlantNode` plant (its model, curvature,
disturbances, sensor noise) — through exactly these inputs, with the bus's
quantization, each ECU step as soon as its input exists (the order of
independent steps changes nothing). So it must reproduce the rig's ``e_y`` to
the last bit under *any* host load: the oracle for "the rig is right"
(:func:`compare_applied`). Where the log cannot say (a frame missing from the
log, a loop delay ``CMD_AGE`` cannot express, a fail-safe), the comparison
stops there and says why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hil.can.enums import CMD_AGE_NONE, CMD_SEQ_MODULO

__all__ = ["AppliedInputs", "applied_inputs", "AppliedComparison", "replay", "replay_with_steering", "compare_applied"]

_WRAP = 1 << 16


def _unwrap(step16: np.ndarray) -> np.ndarray:
    s = np.asarray(step16, dtype=np.int64)
    if s.size == 0:
        return s
    d = np.diff(s)
    return s + np.concatenate(([0], np.cumsum(d < -(_WRAP // 2)) - np.cumsum(d > _WRAP // 2))) * _WRAP


@dataclass(frozen=True)
class AppliedInputs:
    """Which input every step of a run used, as its log shows.

    Attributes
    ----------
    echo
        For ECU step ``m``: the plant step whose ``e_y`` it used (``STEERING_CMD.STEP``, unwrapped).
    applied
        For plant interval ``k`` (``[k, k+1]``): the ECU step of the command the plant applied
        (``-1``: none yet).
    exact_steps
        Plant intervals from the start whose inputs the log names: ``e_y`` of steps
        ``0 .. exact_steps`` is determined by them (the comparison's length).
    notes
        Why the reconstruction stops before the run's end, one line each.
    """

    echo: np.ndarray
    applied: np.ndarray
    exact_steps: int
    notes: tuple[str, ...] = field(default_factory=tuple)

    def fwd_steps(self) -> np.ndarray:
        """Per plant interval, the age in steps of the command in force (``k + 1``: none yet)."""
        k = np.arange(self.applied.size)
        return np.where(self.applied >= 0, k - self.applied, k + 1)

    def back_steps(self) -> np.ndarray:
        """Per ECU step, how many plant steps old its ``e_y`` was (negative: the ECU ran behind the plant)."""
        return np.arange(self.echo.size) - self.echo


def _ecu_commands(decoded):
    _, echo16 = decoded.signal("STEERING_CMD", "STEP", "ecu")
    _, ctr = decoded.signal("STEERING_CMD", "COUNTER", "ecu")
    ctr = np.asarray(ctr, dtype=np.int64)
    if ctr.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), ctr
    step = np.mod(np.diff(ctr), 15)
    step[step == 0] = 15  # a full counter cycle missing from the log cannot be told from none
    return np.concatenate(([0], np.cumsum(step))), np.asarray(echo16, dtype=np.int64), ctr


def _arrivals(decoded, m_e, echo16, ctr_e) -> tuple[np.ndarray, np.ndarray, bool]:
    """The commands that reached the plant segment, in order: ``(STEP, ECU step)`` each, and whether all matched."""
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


def _echo(m_e: np.ndarray, echo16: np.ndarray, notes: list) -> tuple[np.ndarray, int]:
    """``echo(m)`` unwrapped for every ECU step the log shows without a gap, and how many that is."""
    n = int(m_e[-1]) + 1
    gaps = np.flatnonzero(np.diff(m_e) != 1)
    if gaps.size:
        n = int(m_e[gaps[0]]) + 1
        notes.append(f"STEERING_CMD frames missing from the ECU segment's log after ECU step {n - 1}")
    m = m_e[:n]
    back = np.mod(m - echo16[:n], _WRAP)
    back = np.where(back > _WRAP // 2, back - _WRAP, back)  # an ECU behind the plant: a negative age
    return m - back, n


def applied_inputs(decoded, n_steps: int, *, link_loss: bool = False) -> AppliedInputs:
    """Reconstruct which input every step of the run used from its decoded log (see the module docstring).

    ``link_loss``: the gateway may drop commands (a loss model). Without one, a command that
    reached the plant is in the plant segment's log unless the logger dropped it, and positions
    past such a gap cannot be named: the reconstruction stops there.
    """
    notes: list[str] = []
    m_e, echo16, ctr_e = _ecu_commands(decoded)
    if m_e.size == 0:
        return AppliedInputs(np.zeros(0, np.int64), np.full(n_steps, -1), 0, ("no STEERING_CMD on the ECU segment",))
    echo, n_ecu = _echo(m_e, echo16, notes)
    arr_step, arr_m, complete = _arrivals(decoded, m_e[:n_ecu], echo16[:n_ecu], ctr_e[:n_ecu])
    if not complete:
        notes.append(f"a STEERING_CMD that reached the plant segment is missing from the ECU segment's log "
                     f"(after arrival {arr_m.size})")
    if not link_loss and arr_m.size > 1 and np.any(np.diff(arr_m) != 1):
        cut = int(np.argmax(np.diff(arr_m) != 1)) + 1
        notes.append(f"STEERING_CMD frames missing from the plant segment's log after arrival {cut}")
        arr_step, arr_m = arr_step[:cut], arr_m[:cut]
    applied, exact = _applied(decoded, n_steps, arr_step, arr_m, notes)
    return AppliedInputs(echo=echo, applied=applied, exact_steps=exact, notes=tuple(notes))


def _applied(decoded, n_steps: int, arr_step: np.ndarray, arr_m: np.ndarray, notes: list) -> tuple[np.ndarray, int]:
    """Per plant interval, the ECU step of the command applied (``TRACKING_AUX``), and how far the log names it."""
    _, step16 = decoded.signal("TRACKING_AUX", "STEP", "plant")
    _, seq_p = decoded.signal("TRACKING_AUX", "CMD_SEQ", "plant")
    _, age_p = decoded.signal("TRACKING_AUX", "CMD_AGE", "plant")
    applied = np.full(n_steps, -1, dtype=np.int64)
    last_k, pos = -1, None
    for n, seq, a in zip(_unwrap(step16).tolist(), np.asarray(seq_p).tolist(), np.asarray(age_p).tolist()):
        k = n - 1
        if k < 0 or k >= n_steps:
            continue
        if k != last_k + 1:
            notes.append(f"TRACKING_AUX of plant step {last_k + 2} missing from the plant segment's log")
            return applied, last_k + 1
        last_k = k
        if int(a) >= CMD_AGE_NONE:
            if pos is not None:  # a command was applied before: fail-safe, or a delay too long to say
                notes.append(f"plant step {n}: the plant applied no named command (fail-safe, or a loop delay "
                             f">= {CMD_AGE_NONE} steps)")
                return applied, k
            continue
        base = 0 if pos is None else pos
        pos = base + (int(seq) - base) % CMD_SEQ_MODULO
        if pos >= arr_m.size or arr_step[pos] != (k - int(a)) % _WRAP:
            notes.append(f"plant step {n}: its command (position {pos}, STEP {(k - int(a)) % _WRAP}) is not the "
                         f"plant segment log's" + (" (log incomplete)" if pos >= arr_m.size else ""))
            return applied, k
        applied[k] = int(arr_m[pos])
    return applied, last_k + 1


@dataclass(frozen=True)
class AppliedComparison:
    """The rig's ``e_y`` against the replay of its objects through the inputs the log shows.

    Attributes
    ----------
    steps
        Plant steps compared (from 0).
    max_abs_ey_m
        Of the replay over those steps.
    ey_diff_max_m
        ``max |e_y(rig) - e_y(replay)|`` over them (both as the plant sends them, quantized).
    ecu_lag_steps
        The most plant steps the ECU ran behind (``max(echo(m) - m, 0)``).
    applied
        The reconstructed inputs.
    e_y_sim_m
        The replay's ``E_Y`` per plant step (quantized, noise included).
    steer_sim_rad
        The replay's ``DELTA_F`` per ECU step it ran (quantized).
    """

    steps: int
    max_abs_ey_m: float
    ey_diff_max_m: float
    ecu_lag_steps: int
    applied: AppliedInputs
    e_y_sim_m: np.ndarray = field(repr=False)
    steer_sim_rad: np.ndarray = field(default=None, repr=False)


def replay(plan, inputs: AppliedInputs) -> np.ndarray:
    """The plant's sent ``E_Y`` per step when the plan's own node objects are stepped through ``inputs``.

    (:func:`replay_with_steering` also returns the ECU's commands.)
    """
    return replay_with_steering(plan, inputs)[0]


def replay_with_steering(plan, inputs: AppliedInputs) -> tuple[np.ndarray, np.ndarray]:
    """``(E_Y per plant step, DELTA_F per ECU step run)`` of the plan's node objects stepped through ``inputs``.

    Plant step ``k`` integrates ``[k, k+1]`` with the (quantized) command of ECU step
    ``applied[k]`` (0 before any); each ECU step ``m`` runs once plant step ``echo(m)`` exists,
    in order, on that step's quantized ``E_Y`` and its own curvature (``curvature_source = "path"``;
    the measured curvature and a delay estimator's ``CMD_AGE`` are taken from plant step
    ``echo(m)``: they travel in ``TRACKING_AUX`` right behind its ``E_Y``).
    """
    from hil.can.codec import dbc_quantizer
    from hil.rig.ecu import EcuNode
    from hil.rig.plant import PlantNode

    q_y, q_u = dbc_quantizer("TRACKING_STATE", "E_Y"), dbc_quantizer("STEERING_CMD", "DELTA_F")
    plant, ecu = PlantNode.from_plan(plan), EcuNode.from_plan(plan)
    ctrl, sc = ecu.controller, plan.scenario
    n = min(inputs.exact_steps, plan.n_steps - 1) + 1
    x = np.zeros(plant.model.n_states)
    y = np.zeros(n)
    ages = np.full(n, -1, dtype=np.int64)
    u = np.zeros(inputs.echo.size)
    m, observed = 0, -1
    for k in range(n):
        y[k] = float(q_y(float(x[3]) + plant.sensor_noise_m(k)))
        while m < inputs.echo.size and 0 <= inputs.echo[m] <= k:
            e = int(inputs.echo[m])
            if ecu.estimate_delay:
                ctrl.observe_loop_delay(int(ages[e]) if e > observed else -1)
                observed = max(observed, e)
            rho = ecu.curvature_at_step(m) if sc.curvature_source == "path" else plant.curvature_at_step(e)
            u[m] = float(q_u(float(ctrl.update(y[e], rho))))
            m += 1
        j = int(inputs.applied[k]) if k < inputs.applied.size else -1
        if j >= m:  # a command the ECU had not computed yet in the log's own order: the log is inconsistent
            return y[: k + 1], u[:m]
        if k + 1 < n and j >= 0:
            ages[k + 1] = k - int(inputs.echo[j]) if k - int(inputs.echo[j]) < CMD_AGE_NONE else -1
        x = plant.model.step(x, u[j] if j >= 0 else 0.0, plant.curvature_at_step(k), plant.disturbance_at(k))
    return y, u[:m]


def compare_applied(plan, decoded, rig_steps: np.ndarray, rig_ey: np.ndarray) -> AppliedComparison:
    """Replay ``plan``'s objects through the inputs its log shows and compare with the rig's ``e_y``.

    ``rig_steps``, ``rig_ey``: the plant's logged ``TRACKING_STATE`` (unwrapped steps, one per step).
    """
    inputs = applied_inputs(decoded, plan.n_steps, link_loss=plan.gateway.fwd_loss.kind != "none")
    y, u = replay_with_steering(plan, inputs)
    lag = int(max(0, np.max(inputs.echo - np.arange(inputs.echo.size), initial=0)))
    keep = (rig_steps >= 0) & (rig_steps < y.size)
    s = rig_steps[keep]
    if s.size == 0:
        return AppliedComparison(0, float("nan"), float("nan"), lag, inputs, y, u)
    diff = np.asarray(rig_ey, dtype=float)[keep] - y[s]
    return AppliedComparison(steps=int(s.size), max_abs_ey_m=float(np.max(np.abs(y[: int(s.max()) + 1]))),
                             ey_diff_max_m=float(np.max(np.abs(diff))), ecu_lag_steps=lag, applied=inputs,
                             e_y_sim_m=y, steer_sim_rad=u)
