"""The paper's simulation matrix (Section 3.1, Figs. 12-17) and its outputs.

Three paths x delays {0, 0.01, 0.05, 0.1, 0.3} s x {modified CDOB + PID, PID},
all simulated in one batch. Where the delay sits is a choice
(:data:`DELAY_PLACEMENTS`): the paper's Fig. 5a delays the plant input, which
is the default.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path as FsPath

from hil.control.factory import ControllerConfig
from hil.errors import ConfigError
from hil.sim.closed_loop import ProgressFn, RunSpec, SimResult, simulate
from hil.sim.metrics import METRIC_COLUMNS

__all__ = [
    "PAPER_PATHS",
    "PAPER_DELAYS_S",
    "PAPER_CONTROLLERS",
    "DELAY_PLACEMENTS",
    "PaperMatrix",
    "paper_runs",
    "run_paper_matrix",
    "write_results_csv",
    "summary_table",
]

PAPER_PATHS = ("single_lane_change", "double_lane_change", "elastic_band")
PAPER_DELAYS_S = (0.0, 0.01, 0.05, 0.1, 0.3)
PAPER_CONTROLLERS = ("cdob_pid", "pid")
#: ``input``: ECU->plant (Fig. 5a); ``output``: plant->ECU; ``both``: the delay on each path.
DELAY_PLACEMENTS = ("input", "output", "both")
CSV_COLUMNS = ("path", "controller", "delay_s") + METRIC_COLUMNS

#: Speed of the paper matrix (m/s); the paper does not state one (see docs/reproduction.md).
PAPER_SPEED_MPS = 10.0


def split_delay(delay_s: float, delay_at: str) -> tuple[float, float]:
    """``(fwd, back)`` delays for a placement name."""
    if delay_at == "input":
        return delay_s, 0.0
    if delay_at == "output":
        return 0.0, delay_s
    if delay_at == "both":
        return delay_s, delay_s
    raise ConfigError(f"unknown delay placement {delay_at!r}; choose one of {', '.join(DELAY_PLACEMENTS)}")


def paper_runs(
    *,
    delay_at: str = "input",
    paths: Sequence[str] = PAPER_PATHS,
    delays_s: Sequence[float] = PAPER_DELAYS_S,
    controllers: Sequence[str] = PAPER_CONTROLLERS,
    speed_mps: float = PAPER_SPEED_MPS,
) -> list[tuple[str, float, RunSpec]]:
    """The matrix as ``(path name, delay, RunSpec)`` triples."""
    from hil.paths import get_path

    built = {name: get_path(name) for name in paths}
    out = []
    for name in paths:
        for controller in controllers:
            for d in delays_s:
                fwd, back = split_delay(d, delay_at)
                spec = RunSpec(
                    path=built[name], controller=controller, delay_fwd_s=fwd, delay_back_s=back, speed_mps=speed_mps
                )
                out.append((name, float(d), spec))
    return out


@dataclass
class PaperMatrix:
    """The runs of the matrix with their results."""

    labels: list[tuple[str, float]]  # (path name, delay) per run
    result: SimResult
    delay_at: str

    def rows(self) -> list[dict]:
        rows = []
        for (path, delay), spec, m in zip(self.labels, self.result.runs, self.result.metrics):
            rows.append({"path": path, "controller": spec.controller, "delay_s": delay, **m.as_dict()})
        return rows


def run_paper_matrix(
    *,
    delay_at: str = "input",
    config: ControllerConfig = ControllerConfig(),
    progress: ProgressFn | None = None,
    engine: str = "auto",
    **matrix_kw,
) -> PaperMatrix:
    """Simulate the whole matrix in one batch (``engine`` as in :func:`~hil.sim.closed_loop.simulate`)."""
    triples = paper_runs(delay_at=delay_at, **matrix_kw)
    result = simulate([t[2] for t in triples], config=config, progress=progress, engine=engine)
    return PaperMatrix(labels=[(t[0], t[1]) for t in triples], result=result, delay_at=delay_at)


def write_results_csv(rows: list[dict], file: FsPath) -> None:
    """Write ``results.csv`` with :data:`CSV_COLUMNS`."""
    with open(file, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def summary_table(rows: list[dict]) -> str:
    """A fixed-width table of the rows for the terminal."""
    head = f"{'path':<20} {'controller':<10} {'delay_s':>7} {'max|e_y| m':>11} {'rms e_y m':>10} " \
           f"{'e_y end m':>10} {'max|d| rad':>10} {'max rate':>9} {'verdict':>11}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['path']:<20} {r['controller']:<10} {r['delay_s']:>7.3f} {r['max_abs_ey_m']:>11.4g} "
            f"{r['rms_ey_m']:>10.4g} {r['e_y_end_m']:>10.3g} {r['max_abs_steer_rad']:>10.4g} "
            f"{r['max_steer_rate_rad_s']:>9.3g} {r['verdict']:>11}"
        )
    return "\n".join(lines)
