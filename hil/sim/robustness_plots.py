"""Figures of the robustness matrix: a heat table of max |e_y| and the e_y traces per fault."""

from __future__ import annotations

from pathlib import Path as FsPath

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from hil.sim.robustness import GOALS, RobustnessMatrix, row_label  # noqa: E402

__all__ = ["plot_robustness_table", "plot_robustness_traces"]

_MARK = {"stable": "", "limit_cycle": "\nlimit cycle", "unstable": "\nunstable"}
#: Rows drawn in the trace figure (when present): the paper's controller, the baseline, the robust ones.
TRACE_ROWS = (("cdob_pid", False), ("smith", False), ("rcdob_pid", False), ("fsp_pid", False), ("fsp_pid", True))


def plot_robustness_table(matrix: RobustnessMatrix, out_dir: FsPath) -> FsPath:
    """``robustness_table.png``: max |e_y| per controller (rows) and fault (columns), log colour scale."""
    rows = matrix.rows()
    faults = list(dict.fromkeys(r["fault"] for r in rows))
    keys = list(dict.fromkeys((r["controller"], r["estimate_delay"]) for r in rows))
    cell = {(r["controller"], r["estimate_delay"], r["fault"]): r for r in rows}
    grid = np.array([[cell[k + (f,)]["max_abs_ey_m"] for f in faults] for k in keys])
    fig, ax = plt.subplots(figsize=(1.6 * len(faults) + 2.5, 0.62 * len(keys) + 1.8))
    im = ax.imshow(np.clip(grid, 1e-2, 1e2), cmap="RdYlGn_r", norm=LogNorm(1e-2, 1e2), aspect="auto")
    for i, k in enumerate(keys):
        for j, f in enumerate(faults):
            r = cell[k + (f,)]
            ok = (r["max_abs_ey_m"] <= GOALS["max_abs_ey_m"] and abs(r["e_y_end_m"]) <= GOALS["abs_e_y_end_m"]
                  and r["verdict"] == "stable")
            txt = f"{r['max_abs_ey_m']:.3g} m\nend {1e3 * r['e_y_end_m']:.2g} mm{_MARK[r['verdict']]}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=6.5, fontweight="bold" if ok else "normal")
    ax.set_xticks(range(len(faults)), [f.replace("_", " ") for f in faults], rotation=20, ha="right", fontsize=8)
    ax.set_yticks(range(len(keys)), [row_label(*k) for k in keys], fontsize=8)
    fig.colorbar(im, ax=ax, label="max |e_y| (m)")
    ax.set_title("SLC, 10 m/s, 0.1 s configured input delay, 20 s: max |e_y|, e_y at the end "
                 f"(bold: stable, max <= {GOALS['max_abs_ey_m']:g} m, |end| <= {1e3 * GOALS['abs_e_y_end_m']:g} mm)",
                 fontsize=9)
    fig.tight_layout()
    file = FsPath(out_dir) / "robustness_table.png"
    fig.savefig(file, dpi=120)
    plt.close(fig)
    return file


def plot_robustness_traces(matrix: RobustnessMatrix, out_dir: FsPath, *, ylim_m: float = 0.3) -> FsPath:
    """``robustness_traces.png``: e_y over time, one panel per fault, a few controllers."""
    res = matrix.result
    faults = list(dict.fromkeys(f.name for _, _, f in matrix.cells))
    labels = {f.name: f.label for _, _, f in matrix.cells}
    ncol = 2
    nrow = -(-len(faults) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(12, 2.6 * nrow), sharex=True, squeeze=False)
    for ax, fault in zip(axes.flat, faults):
        for i, (ctrl, est, f) in enumerate(matrix.cells):
            if f.name != fault or (ctrl, est) not in TRACE_ROWS:
                continue
            t, e, _ = res.trace(i)
            ax.plot(t, np.clip(e, -10 * ylim_m, 10 * ylim_m), lw=1.0, label=row_label(ctrl, est))
        ax.set_title(labels[fault], fontsize=9)
        ax.set_ylim(-ylim_m, ylim_m)
        ax.grid(True, alpha=0.3)
        ax.set_ylabel("e_y (m)")
    for ax in axes.flat[len(faults):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes.flat[0].legend(fontsize=7, ncol=2)
    fig.suptitle("Path-tracking error under each fault (clipped to the axes)", fontsize=10)
    fig.tight_layout()
    file = FsPath(out_dir) / "robustness_traces.png"
    fig.savefig(file, dpi=110)
    plt.close(fig)
    return file
