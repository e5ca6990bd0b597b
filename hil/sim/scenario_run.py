"""A scenario in the offline simulator: its :class:`~hil.sim.closed_loop.RunSpec` and the gateway's delay models.

The one place a scenario becomes simulator input, so ``hil sim``, the rig's
offline comparison, the pytest plugin's ``sim`` mode and the lockstep checks
simulate exactly the same run: the plan's length, the nominal delay a
predictor is told, and every ``[gateway]`` delay and loss model run on the
control streams exactly as the rig's gateway runs them
(:mod:`hil.delay_stream`: same models, same seed, same per-ID order and E2E
sequence check). With ``quantized=True`` the bus's DBC quantization of
``E_Y`` and ``DELTA_F`` is applied too, and the result equals a lockstep run
of the scenario (``hil run --clock lockstep``) to the last bits.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.can.codec import dbc_quantizer, load_dbc
from hil.delay_stream import FrameStream, StreamDelay
from hil.scenario import RunPlan, plan_run
from hil.sim.closed_loop import RunSpec, SimResult, simulate

__all__ = ["run_spec", "simulate_scenario", "plan_streams", "PlanStreams", "STREAM_MESSAGES"]

#: The control stream of each simulated signal: (message, gateway direction).
STREAM_MESSAGES = {"command": ("STEERING_CMD", "fwd"), "measurement": ("TRACKING_STATE", "back"),
                   "curvature": ("TRACKING_AUX", "back")}


def _plan(scenario_or_plan, path=None) -> RunPlan:
    if isinstance(scenario_or_plan, RunPlan):
        return scenario_or_plan
    return plan_run(scenario_or_plan, clock="lockstep", path=path)


def run_spec(scenario_or_plan, path=None) -> RunSpec:
    """The simulator's run of a :class:`~hil.scenario.Scenario` (or :class:`~hil.scenario.RunPlan`).

    Its constant delays are the gateway models' nominal ones and a predictor is told the
    plan's round trip; ``path`` is the scenario's path if already built.
    """
    plan = _plan(scenario_or_plan, path)
    sc = plan.scenario
    return RunSpec(path=plan.path, controller=sc.controller, delay_fwd_s=sc.delay_fwd_s,
                   delay_back_s=sc.delay_back_s, speed_mps=sc.speed_mps, curvature_source=sc.curvature_source,
                   known_delay_steps=plan.round_trip_delay_steps, plant=sc.plant_spec, disturbance=sc.disturbance,
                   estimate_delay=sc.estimate_delay)


@dataclass(frozen=True)
class PlanStreams:
    """The control streams of a plan through its gateway models (:class:`~hil.delay_stream.FrameStream` each)."""

    command: FrameStream
    measurement: FrameStream
    curvature: FrameStream

    def delays(self) -> dict:
        """``simulate()`` keyword arguments: the per-step delay of each stream."""
        return {"delay_fwd": StreamDelay(self.command.delay_steps()),
                "delay_back": StreamDelay(self.measurement.delay_steps()),
                "delay_rho": StreamDelay(self.curvature.delay_steps())}

    def notes(self, plan: RunPlan) -> list[str]:
        """Where the rig would latch a fail-safe the simulation does not model (one line each)."""
        out = []
        for name, st in (("STEERING_CMD at the plant", self.command), ("TRACKING_STATE at the ECU", self.measurement)):
            if st.failsafe_step is not None:
                out.append(f"{name}: the rig would latch a fail-safe at step {st.failsafe_step} "
                           f"(t = {st.failsafe_step * plan.dt_s:.3f} s); the simulation goes on without it")
        return out


def plan_streams(plan: RunPlan, *, db=None) -> PlanStreams:
    """Run the plan's control streams through its gateway models (see :mod:`hil.delay_stream`)."""
    db = load_dbc() if db is None else db
    out = {}
    for name, (message, direction) in STREAM_MESSAGES.items():
        node = plan.plant if direction == "fwd" else plan.ecu
        timeout = node.command_timeout_s if direction == "fwd" else node.input_timeout_s
        out[name] = FrameStream.simulate(
            plan.gateway.delay(direction), plan.gateway.loss(direction), seed=plan.gateway.seed, direction=direction,
            frame_id=db.get_message_by_name(message).frame_id, n_steps=plan.n_steps, dt_s=plan.dt_s,
            max_delta_counter=node.max_delta_counter, max_consecutive_rejects=node.max_consecutive_rejects,
            timeout_steps=round(timeout / plan.dt_s), startup_steps=round(node.startup_timeout_s / plan.dt_s))
    return PlanStreams(**out)


def simulate_scenario(scenario_or_plan, *, path=None, quantized: bool = False, streams: PlanStreams | None = None,
                      spec: RunSpec | None = None, **kw) -> SimResult:
    """Simulate one scenario offline with its gateway models (``kw`` go to :func:`~hil.sim.closed_loop.simulate`).

    Parameters
    ----------
    scenario_or_plan
        A :class:`~hil.scenario.Scenario` (planned here, lockstep clock) or a :class:`~hil.scenario.RunPlan`.
    path
        The scenario's path if already built.
    quantized
        Apply the DBC quantization of ``E_Y`` and ``DELTA_F`` (what crosses the bus).
    streams
        The plan's control streams if already computed (:func:`plan_streams`); not needed when
        ``delay_fwd`` and ``delay_back`` are given.
    spec
        The run as :func:`run_spec` makes it, with changes (e.g. another curvature source).
    """
    plan = _plan(scenario_or_plan, path)
    spec = run_spec(plan) if spec is None else spec
    if streams is None and not {"delay_fwd", "delay_back"} <= kw.keys():
        streams = plan_streams(plan)
    kw.setdefault("config", plan.scenario.controller_config())
    kw.setdefault("settle_s", plan.duration_s - spec.duration_s)
    for key, value in (streams.delays() if streams is not None else {}).items():
        kw.setdefault(key, value)
    if quantized:
        kw.setdefault("measurement_quantizer", dbc_quantizer("TRACKING_STATE", "E_Y"))
        kw.setdefault("command_quantizer", dbc_quantizer("STEERING_CMD", "DELTA_F"))
    return simulate([spec], **kw)
