"""The robustness matrix: every controller x a set of faults the paper's method does not face.

The setting is the paper's HIL case: single lane change, 10 m/s, 0.1 s input
delay (configured in every controller that takes a delay), 20 s runs (the path
takes 11.02 s, the rest is straight run-out). The faults are data
(:data:`FAULTS`): the plant differs from the nominal model, an unknown
disturbance acts, or the delay is not the configured 0.1 s.

Every fault's input delay is a gateway delay model (:class:`~hil.scenario.DelaySpec`)
run on the command stream exactly as the rig's gateway runs it
(:class:`hil.delay_stream.FrameStream`: same models, same per-stream seeded
generator, per-ID order, E2E sequence check): the command frame sent at step
``i`` draws ``d_i`` and is released at ``r_i = max(i + round(d_i / dt), r_(i-1))``,
and the plant applies the newest frame released. Under that rule a uniform
0.05-0.15 s per-frame delay is held back to 0.109-0.150 s (median 0.139 s):
a frame may not overtake a late one.

``hil sim --robustness --out DIR`` writes ``DIR/robustness.csv`` (one row per
run) and the figures of :mod:`hil.sim.robustness_plots`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath

import numpy as np

from hil.can.codec import load_dbc
from hil.control.factory import ControllerConfig
from hil.delay_stream import FrameStream, StreamDelay
from hil.disturbance import Constant, Disturbance, Step
from hil.model import TABLE1, PlantSpec
from hil.scenario import DelaySpec, LossSpec
from hil.sim.closed_loop import ProgressFn, RunSpec, SimResult, simulate

__all__ = [
    "alternating_delay", "Fault", "FAULTS", "CONTROLLERS", "GOALS",
    "RobustnessMatrix", "robustness_runs", "run_robustness", "run_estimator_study", "write_robustness_csv",
    "goal_report", "table_text", "row_label",
    "ROBUSTNESS_COLUMNS",
]

#: Run length (s), speed (m/s), configured input delay (s) and path of the matrix.
RUN_S, SPEED_MPS, CONFIGURED_DELAY_S, PATH = 20.0, 10.0, 0.1, "single_lane_change"


def alternating_delay(low_s: float, high_s: float, period_s: float, run_s: float = RUN_S) -> DelaySpec:
    """A gateway trace (``hold``): ``low_s`` on ``[0, period)``, ``high_s`` on ``[period, 2 period)``, ..."""
    t = tuple(i * period_s for i in range(math.ceil(run_s / period_s) + 1))
    return DelaySpec(kind="trace", interpolation="hold", trace_t_s=t,
                     trace_delay_s=tuple(low_s if i % 2 == 0 else high_s for i in range(len(t))))


@dataclass(frozen=True)
class Fault:
    """One column of the matrix: what differs from the nominal case.

    ``delay`` is the gateway's ECU -> plant delay model; the controllers are always
    told :data:`CONFIGURED_DELAY_S`.
    """

    name: str
    label: str
    plant: PlantSpec = field(default_factory=PlantSpec)
    disturbance: Disturbance | None = None
    delay: DelaySpec = DelaySpec.constant(CONFIGURED_DELAY_S)

    def delay_steps(self, n_steps: int, dt_s: float, seed: int = 0) -> np.ndarray:
        """The plant's input delay per step: the command stream through the gateway's model."""
        frame_id = load_dbc().get_message_by_name("STEERING_CMD").frame_id
        stream = FrameStream.simulate(self.delay, LossSpec(), seed=seed, direction="fwd", frame_id=frame_id,
                                      n_steps=n_steps, dt_s=dt_s)
        return stream.delay_steps()


_SOFT = replace(TABLE1, c_f_n_per_rad=0.8 * TABLE1.c_f_n_per_rad, c_r_n_per_rad=0.8 * TABLE1.c_r_n_per_rad)

#: The fault set (issue 8).
FAULTS: tuple[Fault, ...] = (
    Fault("none", "none"),
    Fault("steering_bias", "steering bias 0.02 rad from t = 0",
          disturbance=Disturbance(steering_offset_rad=Constant(0.02))),
    Fault("stiffness_0p8", "C_f, C_r x 0.8 in the plant", plant=PlantSpec(params=_SOFT)),
    Fault("delay_alternating", "delay 0.08 <-> 0.12 s every 0.5 s", delay=alternating_delay(0.08, 0.12, 0.5)),
    Fault("delay_uniform", "uniform 0.05-0.15 s per frame", delay=DelaySpec(kind="uniform", min_s=0.05, max_s=0.15)),
    Fault("delay_0p15", "true delay 0.15 s, 0.1 s configured", delay=DelaySpec.constant(0.15)),
    Fault("yaw_moment_step", "500 N m yaw-moment step at 12 s", disturbance=Disturbance(yaw_moment_n_m=Step(12.0, 500.0))),
)

#: (controller, estimate_delay) rows of the matrix.
CONTROLLERS: tuple[tuple[str, bool], ...] = (
    ("pid", False), ("cdob", False), ("cdob_pid", False), ("smith", False), ("smith", True),
    ("fsp_pid", False), ("fsp_pid", True), ("rcdob_pid", False), ("rcdob_pid", True),
)

#: Goals of issue 8 for the best robust controller: max |e_y| and |e_y(end)| under every fault (m),
#: and its no-fault max |e_y| no worse than the modified CDOB's (``reference``) -- to within
#: ``equal_m``, since the robust CDOB equals the modified CDOB without a fault by construction
#: and the two realizations differ by rounding (1e-9 m).
GOALS = {"max_abs_ey_m": 0.20, "abs_e_y_end_m": 0.005, "reference": "cdob_pid", "equal_m": 1e-6}

ROBUSTNESS_COLUMNS = ("controller", "estimate_delay", "fault", "max_abs_ey_m", "e_y_end_m", "rms_ey_m",
                      "max_abs_steer_rad", "verdict")


def row_label(controller: str, estimate_delay: bool) -> str:
    """The display name of a matrix row (``fsp_pid + est.``)."""
    return controller + (" + est." if estimate_delay else "")


@dataclass
class RobustnessMatrix:
    """The runs of the matrix, their faults and results."""

    cells: list[tuple[str, bool, Fault]]
    result: SimResult

    def rows(self) -> list[dict]:
        out = []
        for (ctrl, est, fault), m in zip(self.cells, self.result.metrics):
            out.append({"controller": ctrl, "estimate_delay": est, "fault": fault.name, **m.as_dict()})
        return out


def robustness_runs(
    controllers: Sequence[tuple[str, bool]] = CONTROLLERS,
    faults: Sequence[Fault] = FAULTS,
    config: ControllerConfig = ControllerConfig(),
) -> tuple[list[tuple[str, bool, Fault]], list[RunSpec], dict]:
    """The matrix's cells, their runs and the :func:`simulate` keywords (run-out, the faults' input delays)."""
    from hil.paths import get_path

    path = get_path(PATH)
    dt = config.dt_s
    n = math.ceil(round(RUN_S / dt, 6))
    known = round(CONFIGURED_DELAY_S / dt)
    steps = {f.name: f.delay_steps(n, dt) for f in faults}
    cells, specs, delays = [], [], []
    for ctrl, est in controllers:
        for f in faults:
            cells.append((ctrl, est, f))
            specs.append(RunSpec(path=path, controller=ctrl, delay_fwd_s=f.delay.nominal_s, speed_mps=SPEED_MPS,
                                 plant=f.plant, disturbance=f.disturbance, known_delay_steps=known,
                                 estimate_delay=est))
            delays.append(steps[f.name])
    kw = {"config": config, "settle_s": RUN_S - path.length_m / SPEED_MPS, "delay_fwd": StreamDelay(np.stack(delays))}
    return cells, specs, kw


def run_robustness(
    *,
    controllers: Sequence[tuple[str, bool]] = CONTROLLERS,
    faults: Sequence[Fault] = FAULTS,
    config: ControllerConfig = ControllerConfig(),
    progress: ProgressFn | None = None,
    engine: str = "auto",
) -> RobustnessMatrix:
    """Simulate every controller under every fault in one batch (``engine``: see :func:`simulate`)."""
    cells, specs, kw = robustness_runs(controllers, faults, config)
    return RobustnessMatrix(cells=cells, result=simulate(specs, progress=progress, engine=engine, **kw))


def write_robustness_csv(rows: list[dict], file: FsPath, columns: Sequence[str] = ROBUSTNESS_COLUMNS) -> None:
    """``robustness.csv`` with :data:`ROBUSTNESS_COLUMNS`, one row per run."""
    with open(file, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def goal_report(rows: list[dict]) -> list[dict]:
    """Per matrix row: worst max |e_y|, worst |e_y(end)|, no-fault max |e_y|, and whether it meets :data:`GOALS`."""
    ref = next(r["max_abs_ey_m"] for r in rows if r["controller"] == GOALS["reference"] and r["fault"] == "none"
               and not r["estimate_delay"])
    out = []
    for key in dict.fromkeys((r["controller"], r["estimate_delay"]) for r in rows):
        mine = [r for r in rows if (r["controller"], r["estimate_delay"]) == key]
        worst = max(mine, key=lambda r: r["max_abs_ey_m"])
        worst_end = max(mine, key=lambda r: abs(r["e_y_end_m"]))
        none = next(r["max_abs_ey_m"] for r in mine if r["fault"] == "none")
        met = (worst["max_abs_ey_m"] <= GOALS["max_abs_ey_m"] and abs(worst_end["e_y_end_m"]) <= GOALS["abs_e_y_end_m"]
               and none <= ref + GOALS["equal_m"] and all(r["verdict"] == "stable" for r in mine))
        out.append({"row": row_label(*key), "worst_max_abs_ey_m": worst["max_abs_ey_m"], "worst_fault": worst["fault"],
                    "worst_abs_e_y_end_m": abs(worst_end["e_y_end_m"]), "worst_end_fault": worst_end["fault"],
                    "none_max_abs_ey_m": none, "meets_goals": met})
    return out


def table_text(rows: list[dict]) -> str:
    """max |e_y| (m) / e_y end (mm) / verdict, controllers down, faults across, for the terminal."""
    faults = list(dict.fromkeys(r["fault"] for r in rows))
    keys = list(dict.fromkeys((r["controller"], r["estimate_delay"]) for r in rows))
    cell = {(r["controller"], r["estimate_delay"], r["fault"]): r for r in rows}
    head = f"{'controller':<18}" + "".join(f"{f[:17]:>19}" for f in faults)
    lines = [head, "-" * len(head)]
    mark = {"stable": "", "limit_cycle": " LC", "unstable": " U"}
    for key in keys:
        parts = []
        for f in faults:
            r = cell[key + (f,)]
            parts.append(f"{r['max_abs_ey_m']:.3g}/{1e3 * r['e_y_end_m']:.3g}{mark[r['verdict']]}".rjust(19))
        lines.append(f"{row_label(*key):<18}" + "".join(parts))
    return "\n".join(lines) + "\n(max |e_y| m / e_y end mm; LC limit cycle, U unstable)"


def run_estimator_study(*, config: ControllerConfig = ControllerConfig(), fault: str = "delay_0p15",
                        progress: ProgressFn | None = None, engine: str = "auto") -> list[dict]:
    """What the online delay estimate buys under ``fault`` (true 0.15 s, 0.1 s configured).

    Rows: the Smith predictor with and without the estimate; the filtered Smith
    predictor designed for the configured delay's error (``kappa`` =
    ``delay_uncertainty``, no estimate), designed for the jitter only
    (``estimated_delay_uncertainty``) without and with the estimate.
    """
    f = next(x for x in FAULTS if x.name == fault)
    narrow = replace(config, robust=replace(config.robust, delay_uncertainty=config.robust.estimated_delay_uncertainty))
    cases = [(config, "smith", False, None), (config, "smith", True, None),
             (config, "fsp_pid", False, config.robust.delay_uncertainty),
             (narrow, "fsp_pid", False, config.robust.estimated_delay_uncertainty),
             (config, "fsp_pid", True, config.robust.estimated_delay_uncertainty)]
    out = []
    for cfg, ctrl, est, kappa in cases:
        m = run_robustness(controllers=[(ctrl, est)], faults=[f], config=cfg, engine=engine)
        row = m.rows()[0]
        out.append(row | {"delay_uncertainty": kappa if kappa is not None else ""})
        if progress is not None:
            progress(len(out) / len(cases))
    return out
