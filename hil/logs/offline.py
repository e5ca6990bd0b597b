"""The rig's ``e_y`` against the offline simulation of its run, computed once: :func:`offline_comparison`.

The simulation is :func:`hil.sim.scenario_run.simulate_scenario` of the run's
plan (its length, and the gateway's delay and loss models run on the control
streams as the rig's gateway runs them), twice: unquantized, and with the DBC
quantizers of ``E_Y`` and ``DELTA_F`` (what crossing the bus does; a lockstep
run equals it to the last bits). The rig's trace is one ``e_y`` per plant
step (:attr:`hil.logs.analysis.TrackingStats.steps`), compared at equal steps.
``summary.json`` (``offline``), ``hil report`` and the metrics
``sim_max_abs_ey_m``, ``max_abs_ey_diff_sim_m``, ``rms_ey_diff_sim_m`` read
this one object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SimComparison", "offline_comparison"]


@dataclass
class SimComparison:
    """The rig's ``e_y`` against the offline simulation of its run.

    Attributes
    ----------
    delay_fwd_s, delay_back_s : float
        The nominal delays of the run (the plan's, in whole steps) [s].
    steps : int
        Plant steps compared (those the simulation covers).
    sim_max_abs_ey_m, sim_rms_ey_m : float
        Of the simulation over the steps up to the last one compared.
    max_abs_ey_diff_m, rms_ey_diff_m : float
        Of rig minus simulation at equal steps.
    max_abs_ey_diff_quantized_m : float
        Of rig minus the quantized simulation's ``e_y`` encoded as ``E_Y`` (0 in lockstep).
    n_sim_steps : int
        Steps the simulation ran.
    full_max_abs_ey_m, full_rms_ey_m, full_max_abs_ey_quantized_m : float
        Of the whole simulation (unquantized, and quantized).
    stable : bool
        The simulator's verdict on the unquantized run.
    t_s, e_y_sim_m, e_y_quantized_m, states, steer_rad : ndarray
        The simulations' traces.
    """

    delay_fwd_s: float
    delay_back_s: float
    steps: int
    sim_max_abs_ey_m: float
    sim_rms_ey_m: float
    max_abs_ey_diff_m: float
    rms_ey_diff_m: float
    max_abs_ey_diff_quantized_m: float = float("nan")
    n_sim_steps: int = 0
    full_max_abs_ey_m: float = float("nan")
    full_rms_ey_m: float = float("nan")
    full_max_abs_ey_quantized_m: float = float("nan")
    stable: bool = True
    t_s: np.ndarray = field(default=None, repr=False)
    e_y_sim_m: np.ndarray = field(default=None, repr=False)
    e_y_quantized_m: np.ndarray = field(default=None, repr=False)
    states: np.ndarray = field(default=None, repr=False)
    steer_rad: np.ndarray = field(default=None, repr=False)

    def summary_dict(self) -> dict:
        """``summary.json``'s ``offline`` entry."""
        return {"delay_fwd_s": self.delay_fwd_s, "delay_back_s": self.delay_back_s, "steps": self.n_sim_steps,
                "max_abs_ey_m": self.full_max_abs_ey_m, "rms_ey_m": self.full_rms_ey_m,
                "max_abs_ey_quantized_m": self.full_max_abs_ey_quantized_m, "stable": self.stable,
                "steps_compared": self.steps, "ey_diff_max_m": self.max_abs_ey_diff_m,
                "ey_diff_rms_m": self.rms_ey_diff_m, "ey_diff_quantized_max_m": self.max_abs_ey_diff_quantized_m,
                "max_abs_ey_over_compared_m": self.sim_max_abs_ey_m}


def offline_comparison(plan, steps: np.ndarray, e_y: np.ndarray) -> tuple[SimComparison | None, str]:
    """Simulate ``plan`` offline and compare the rig's per-step ``e_y`` with it; ``(comparison, why not)``.

    Raises
    ------
    HilError
        The scenario cannot be simulated.
    """
    from hil.can.codec import dbc_quantizer
    from hil.sim.scenario_run import plan_streams, simulate_scenario

    streams = plan_streams(plan)
    plain = simulate_scenario(plan, streams=streams)
    quant = simulate_scenario(plan, streams=streams, quantized=True)
    n_sim = int(plain.n_steps[0])
    steps = np.asarray(steps, dtype=np.int64)
    e_y = np.asarray(e_y, dtype=float)
    keep = (steps >= 0) & (steps < n_sim)
    if not keep.any():
        return None, "no plant step of the run falls inside the simulation"
    s = steps[keep]
    ey_plain = plain.e_y_m[0, :n_sim]
    ey_quant = quant.e_y_m[0, :n_sim]
    diff = e_y[keep] - ey_plain[s]
    # The log holds E_Y as sent, i.e. quantized: compare with the quantized simulation's state quantized
    # the same way (exactly what its plant would have put on the bus).
    diff_q = e_y[keep] - dbc_quantizer("TRACKING_STATE", "E_Y")(ey_quant[s])
    covered = ey_plain[: int(s.max()) + 1]
    m, mq = plain.metrics[0], quant.metrics[0]
    return SimComparison(
        delay_fwd_s=plan.delay_steps("fwd") * plan.dt_s, delay_back_s=plan.delay_steps("back") * plan.dt_s,
        steps=int(s.size), sim_max_abs_ey_m=float(np.max(np.abs(covered))),
        sim_rms_ey_m=float(np.sqrt(np.mean(covered ** 2))), max_abs_ey_diff_m=float(np.max(np.abs(diff))),
        rms_ey_diff_m=float(np.sqrt(np.mean(diff ** 2))), max_abs_ey_diff_quantized_m=float(np.max(np.abs(diff_q))),
        n_sim_steps=n_sim, full_max_abs_ey_m=float(m.max_abs_ey_m), full_rms_ey_m=float(m.rms_ey_m),
        full_max_abs_ey_quantized_m=float(mq.max_abs_ey_m), stable=bool(m.stable),
        t_s=np.arange(n_sim) * plan.dt_s, e_y_sim_m=ey_plain, e_y_quantized_m=ey_quant,
        states=plain.states[0, :n_sim], steer_rad=plain.steer_rad[0, :n_sim],
    ), ""
