"""Closed-loop re-simulation: the recorded tracking inputs through a controller, against the recorded commands.

How a user checks that a controller change keeps the old behaviour: the
inputs the ECU received in a run are fed, in order and step by step, into a
controller built by :func:`hil.control.factory.make_controller`
(``batch_shape=()``, the very class the ECU runs), and its commands are
compared with the ``STEERING_CMD`` frames the ECU sent.

Matching rule (docs/logs.md)
----------------------------
All frames are taken from the ECU's segment (what the ECU received and sent).

* **ECU steps.** The ECU sends exactly one ``STEERING_CMD`` per step, so the
  ``i``-th command is ECU run step ``n_i``: ``n_0 = 0`` and
  ``n_i = n_{i-1} + ((COUNTER_i - COUNTER_{i-1}) mod 15)``, so a command
  missing from the log (counter gap) still advances the step; a repeated
  counter (delta 0) is a duplicate frame and is skipped. The log must
  start before the ECU (``hil run`` starts the logger first).
* **Inputs.** ``STEERING_CMD.STEP`` is the ``TRACKING_STATE.STEP`` of the
  ``e_y`` the command was computed from (the DBC's definition). Command ``i``
  gets ``E_Y`` of the latest ``TRACKING_STATE`` received before it with that
  ``STEP``; if there is none yet, ``e_y = 0`` (the ECU's value before its first
  input). The curvature is the path's at ``s = V n_i dt``
  (``curvature_source = "path"``, exactly :meth:`hil.rig.ecu.EcuNode.curvature_at_step`)
  or ``RHO_REF`` of the ``TRACKING_AUX`` with the same ``STEP``
  (``"measured"``; 0 before the first).
* **Missing steps.** For a step whose command is not in the log the
  controller is stepped with the previous command's inputs (the ECU holds its
  input), counted in :attr:`ResimResult.reconstructed_steps`.
* **End.** The comparison stops at the first ``MODE = FAILSAFE`` command (the
  ECU then ramps to zero without its controller).

Comparison: ``d_i = DELTA_F_i - u_i`` with ``u_i`` the re-simulated command.
The recorded value went through the DBC (1e-5 rad per bit), so against the
very controller of the run ``|d_i| <= q / 2 = 5e-6 rad`` and the re-simulated
command *quantized* like the ECU's encoder is bit-equal
(:attr:`ResimResult.quantized_mismatches` = 0). The first divergence is the
first command with ``|d_i| > tolerance`` (default ``q / 2`` plus 1e-12 rad of
float slack).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.errors import ConfigError, LogError

__all__ = ["ResimResult", "parse_gains", "resimulate"]

_FAILSAFE_MODE = 14  # ControllerMode.FAILSAFE
_COUNTER_MODULO = 15


def parse_gains(text: str | None) -> dict[str, float]:
    """``"kp=0.1,ki=0.02,kd=0.01"`` -> ``{"kp": 0.1, ...}`` (any subset of kp, ki, kd).

    Raises
    ------
    ConfigError
        On another name, a repeated name or a non-positive or non-numeric value.
    """
    out: dict[str, float] = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        k, sep, v = item.partition("=")
        k = k.strip().lower()
        if not sep or k not in ("kp", "ki", "kd") or k in out:
            raise ConfigError(f"--gain item {item!r}: use kp=..,ki=..,kd=.. (each at most once)")
        try:
            x = float(v)
        except ValueError:
            raise ConfigError(f"--gain {k}={v!r} is not a number") from None
        if not (math.isfinite(x) and x > 0):
            raise ConfigError(f"--gain {k} must be a finite positive number, got {v}")
        out[k] = x
    return out


@dataclass
class ResimResult:
    """What :func:`resimulate` found.

    Attributes
    ----------
    controller : str
    gains : dict
        ``kp, ki, kd`` the re-simulated controller used.
    commands : int
        Recorded commands compared.
    reconstructed_steps : int
        ECU steps without a recorded command (stepped with held inputs).
    duplicates : int
        Repeated commands skipped (alive counter unchanged).
    inputs_missing : int
        Commands whose ``STEP`` had no ``TRACKING_STATE`` in the log although one had been seen before.
    max_abs_diff_rad, rms_diff_rad : float
        Of recorded minus re-simulated command.
    quantized_mismatches : int
        Commands whose re-simulated value, quantized as the ECU's encoder does, differs from the recording.
    tolerance_rad : float
    first_divergence : dict or None
        ``{"index", "ecu_step", "time_s", "recorded_rad", "resim_rad", "diff_rad"}`` of the first ``|d| > tolerance``.
    stopped_at_failsafe : bool
    steps, recorded_rad, resim_rad, e_y_m, rho_1pm, t_s : ndarray
        Per compared command.
    """

    controller: str
    gains: dict
    commands: int
    reconstructed_steps: int
    duplicates: int
    inputs_missing: int
    max_abs_diff_rad: float
    rms_diff_rad: float
    quantized_mismatches: int
    tolerance_rad: float
    first_divergence: dict | None
    stopped_at_failsafe: bool
    steps: np.ndarray = field(repr=False)
    recorded_rad: np.ndarray = field(repr=False)
    resim_rad: np.ndarray = field(repr=False)
    e_y_m: np.ndarray = field(repr=False)
    rho_1pm: np.ndarray = field(repr=False)
    t_s: np.ndarray = field(repr=False)

    @property
    def diverged(self) -> bool:
        return self.first_divergence is not None

    def summary_line(self) -> str:
        g = ", ".join(f"{k}={v:.6g}" for k, v in self.gains.items())
        text = (f"{self.controller} ({g}) over {self.commands} recorded commands: max |diff| "
                f"{self.max_abs_diff_rad:.3g} rad, rms {self.rms_diff_rad:.3g} rad, "
                f"{self.quantized_mismatches} differ after DBC quantization")
        if self.first_divergence:
            d = self.first_divergence
            text += (f"; first divergence at command {d['index']} (ECU step {d['ecu_step']}, t = {d['time_s']:.4f} s): "
                     f"recorded {d['recorded_rad']:.6g} rad, resim {d['resim_rad']:.6g} rad")
        else:
            text += f"; no divergence beyond {self.tolerance_rad:.3g} rad"
        if self.reconstructed_steps or self.duplicates or self.inputs_missing:
            text += (f" ({self.reconstructed_steps} steps reconstructed, {self.duplicates} duplicates skipped, "
                     f"{self.inputs_missing} inputs missing)")
        if self.stopped_at_failsafe:
            text += "; stopped at the ECU's fail-safe"
        return text

    def write_csv(self, path) -> None:
        """Per command: step, t_s, e_y_m, rho_1pm, recorded_rad, resim_rad, diff_rad."""
        with open(path, "w", encoding="utf-8") as fh:
            fh.write("ecu_step,t_s,e_y_m,rho_1pm,recorded_rad,resim_rad,diff_rad\n")
            for row in zip(self.steps.tolist(), self.t_s.tolist(), self.e_y_m.tolist(), self.rho_1pm.tolist(),
                           self.recorded_rad.tolist(), self.resim_rad.tolist(),
                           (self.recorded_rad - self.resim_rad).tolist()):
                fh.write(",".join(map(repr, row)) + "\n")


def _scenario_for(reader, scenario_file):
    from hil.scenario import load_scenario, parse_scenario

    if scenario_file is not None:
        return load_scenario(scenario_file)
    text = reader.scenario_text
    if not text:
        raise ConfigError(f"{reader.path} has no scenario attached; give --scenario FILE")
    try:
        return parse_scenario(tomllib.loads(text), source=f"{reader.path} (attached scenario)")
    except tomllib.TOMLDecodeError as exc:
        raise LogError(f"{reader.path}: the attached scenario is not valid TOML ({exc})") from None


def resimulate(log, *, controller: str | None = None, gains: dict | None = None, scenario_file=None,
               segment: str = "ecu", dbc=None, known_delay_steps: int | None = None,
               tolerance_rad: float | None = None, format: str | None = None, channel_map=None) -> ResimResult:
    """Re-simulate a run's controller on its recorded inputs (see the module docstring).

    Parameters
    ----------
    log : str or Path
        The run's MCAP (or another log with the ECU segment's frames).
    controller : str, optional
        Controller name (default: the scenario's).
    gains : dict, optional
        ``kp``/``ki``/``kd`` replacing the scenario's gain schedule at its speed (any subset;
        the others from the schedule).
    scenario_file : str or Path, optional
        Scenario TOML (default: the one attached to the MCAP).
    segment : str
        Segment whose frames the ECU received and sent.
    dbc : path or Database, optional
    known_delay_steps : int, optional
        Smith predictor's round trip (default: the gateway model's midpoints, as ``hil run``).
    tolerance_rad : float, optional
        Divergence threshold (default half a ``DELTA_F`` step plus 1e-12).

    Raises
    ------
    LogError
        No ``STEERING_CMD`` / ``TRACKING_STATE`` frames on the segment.
    ConfigError
        Bad controller name, gains, scenario.
    """
    from dataclasses import replace

    from hil.control.factory import check_controller_name, make_controller
    from hil.control.gains import GainSchedule
    from hil.logs.decode import Decoder, dbc_for
    from hil.logs.jitter import _match_one
    from hil.logs.readers import open_log
    from hil.rig.ecu import EcuNode
    from hil.scenario import plan_run
    from hil.rig.lockstep import dbc_quantizer

    with open_log(log, format=format, channel_map=channel_map) as reader:
        db = dbc_for(reader, dbc)
        scenario = _scenario_for(reader, scenario_file)
        fmt = reader.format
        table = reader.table(segments=[segment]) if fmt == "mcap" else reader.table()
    if fmt != "mcap":
        table = table.take(table.on_segment(segment))
    dec = Decoder(db).decode_table(table, messages=["STEERING_CMD", "TRACKING_STATE", "TRACKING_AUX"])
    if "STEERING_CMD" not in dec.messages:
        raise LogError(f"{log}: no STEERING_CMD frames on segment {segment!r}; nothing to compare")
    if "TRACKING_STATE" not in dec.messages:
        raise LogError(f"{log}: no TRACKING_STATE frames on segment {segment!r}; no inputs to feed")
    name = check_controller_name(controller or scenario.controller)
    V, dt = scenario.speed_mps, scenario.dt_s
    sched = scenario.controller_config().schedule()
    base = sched.gains_at(V)
    use = {"kp": float(base.kp), "ki": float(base.ki), "kd": float(base.kd)}
    config = scenario.controller_config()
    if gains:
        use.update(gains)
        config = replace(config, gains=GainSchedule(speeds_mps=(V,), kp=(use["kp"],), ki=(use["ki"],),
                                                    kd=(use["kd"],)))
    plan = plan_run(scenario)
    if known_delay_steps is None:
        known_delay_steps = plan.round_trip_delay_steps
    ctrl = make_controller(name, speed_mps=V, config=config, known_delay_steps=int(known_delay_steps),
                           batch_shape=())
    ecu = EcuNode.from_plan(plan, known_delay_steps=int(known_delay_steps), db=db)  # its curvature table

    cmd = dec.messages["STEERING_CMD"]
    c_rows = cmd.rows
    c_t = table.time_ns[c_rows]
    c_delta = np.asarray(cmd.values["DELTA_F"], dtype=float)
    c_step = np.asarray(cmd.values["STEP"], dtype=np.int64)
    c_mode = np.asarray(cmd.values["MODE"], dtype=np.int64)
    c_ctr = np.asarray(cmd.values["COUNTER"], dtype=np.int64)
    ts = dec.messages["TRACKING_STATE"]
    t_t = table.time_ns[ts.rows]
    t_step = np.asarray(ts.values["STEP"], dtype=np.int64)
    t_ey = np.asarray(ts.values["E_Y"], dtype=float)
    j = _match_one(t_t, t_step.astype(np.uint64), c_t, c_step.astype(np.uint64))
    e_y = np.where(j >= 0, t_ey[np.maximum(j, 0)], 0.0)
    # No match although an input had arrived: that TRACKING_STATE is not in the log.
    missing = (j < 0) & (c_t > int(t_t.min()))
    if scenario.curvature_source == "measured":
        aux = dec.messages.get("TRACKING_AUX")
        if aux is not None:
            ja = _match_one(table.time_ns[aux.rows], np.asarray(aux.values["STEP"]).astype(np.uint64), c_t,
                            c_step.astype(np.uint64))
            rho_meas = np.where(ja >= 0, np.asarray(aux.values["RHO_REF"], dtype=float)[np.maximum(ja, 0)], 0.0)
        else:
            rho_meas = np.zeros(c_rows.size)
    # ECU steps from the alive counter; duplicates (delta 0) skipped.
    delta = np.diff(c_ctr) % _COUNTER_MODULO
    keep = np.concatenate(([True], delta != 0))
    steps = np.concatenate(([0], np.cumsum(np.where(delta == 0, 0, delta))))
    stop = np.flatnonzero(c_mode == _FAILSAFE_MODE)
    end = int(stop[0]) if stop.size else c_rows.size
    idx = np.flatnonzero(keep[:end])
    u = np.empty(idx.size)
    rho_used = np.empty(idx.size)
    reconstructed = 0
    prev_n, prev_in = -1, (0.0, 0.0)
    update = ctrl.update
    for out_i, i in enumerate(idx.tolist()):
        n = int(steps[i])
        rho = ecu.curvature_at_step(n) if scenario.curvature_source == "path" else float(rho_meas[i])
        for gap_n in range(prev_n + 1, n):  # steps without a recorded command: inputs held
            reconstructed += 1
            held_rho = ecu.curvature_at_step(gap_n) if scenario.curvature_source == "path" else prev_in[1]
            update(prev_in[0], held_rho)
        u[out_i] = float(update(float(e_y[i]), rho))
        rho_used[out_i] = rho
        prev_n, prev_in = n, (float(e_y[i]), rho)
    rec = c_delta[idx]
    diff = rec - u
    q = abs(float(db.get_message_by_name("STEERING_CMD").get_signal_by_name("DELTA_F").scale))
    tol = q / 2 + 1e-12 if tolerance_rad is None else float(tolerance_rad)
    quantize = dbc_quantizer("STEERING_CMD", "DELTA_F", db=db, clip=True)
    mism = int(np.count_nonzero(quantize(u) != rec))
    over = np.flatnonzero(np.abs(diff) > tol)
    t_s = (c_t[idx] - int(table.time_ns.min())) / 1e9
    first = None
    if over.size:
        k = int(over[0])
        first = {"index": k, "ecu_step": int(steps[idx[k]]), "time_s": float(t_s[k]), "recorded_rad": float(rec[k]),
                 "resim_rad": float(u[k]), "diff_rad": float(diff[k])}
    return ResimResult(
        controller=name, gains=use, commands=int(idx.size), reconstructed_steps=reconstructed,
        duplicates=int(np.count_nonzero(~keep[:end])), inputs_missing=int(np.count_nonzero(missing[idx])),
        max_abs_diff_rad=float(np.max(np.abs(diff))) if diff.size else 0.0,
        rms_diff_rad=float(np.sqrt(np.mean(diff ** 2))) if diff.size else 0.0,
        quantized_mismatches=mism, tolerance_rad=tol, first_divergence=first, stopped_at_failsafe=bool(stop.size),
        steps=steps[idx], recorded_rad=rec, resim_rad=u, e_y_m=e_y[idx], rho_1pm=rho_used, t_s=t_s,
    )
