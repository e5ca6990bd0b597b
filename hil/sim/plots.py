"""Figures like the paper's Figs. 12-17: trajectories and tracking errors, CDOB + PID beside PID."""

from __future__ import annotations

from pathlib import Path as FsPath

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.control.registry import CONTROLLER_LABELS  # noqa: E402

__all__ = ["vehicle_xy", "plot_matrix_path"]


def vehicle_xy(path, states: np.ndarray, speed_mps: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Global position of the centre of gravity from the linear model's states.

    The linear model tracks the path at station ``s = V t``; the CG's lateral
    offset is ``e_y - l_s dpsi`` (the preview point is ``l_s`` ahead along the
    heading), placed along the path normal (left positive).
    """
    n = states.shape[0]
    s = speed_mps * dt_s * np.arange(n)
    x_p, y_p, heading = path.pose_at(s)
    from hil.model import TABLE1

    offset = states[:, 3] - TABLE1.preview_distance_m(speed_mps) * states[:, 2]
    return x_p - offset * np.sin(heading), y_p + offset * np.cos(heading)


def plot_matrix_path(matrix, path_name: str, out_dir: FsPath, *, figure_numbers: tuple[int, int] | None = None) -> list[FsPath]:
    """Write ``<path>_trajectory.png`` and ``<path>_error.png`` for one path of the matrix."""
    res = matrix.result
    idx = [i for i, (p, _d) in enumerate(matrix.labels) if p == path_name]
    controllers = list(dict.fromkeys(res.runs[i].controller for i in idx))
    path = res.runs[idx[0]].path
    out = []
    for kind in ("trajectory", "error"):
        fig, axes = plt.subplots(1, len(controllers), figsize=(6.2 * len(controllers), 4.2), squeeze=False)
        for ax, ctrl in zip(axes[0], controllers):
            if kind == "trajectory":
                s = np.linspace(0, path.length_m, 600)
                xr, yr, _ = path.pose_at(s)
                ax.plot(xr, yr, "k--", lw=1.5, label="reference")
            for i in idx:
                spec = res.runs[i]
                if spec.controller != ctrl:
                    continue
                n = res.n_steps[i]
                delay = matrix.labels[i][1]
                m = res.metrics[i]
                label = f"{delay:g} s" + ("" if m.stable else " (unstable)")
                if kind == "trajectory":
                    x, y = vehicle_xy(path, res.states[i, :n], spec.speed_mps, res.dt_s)
                    ax.plot(x, y, lw=1.0, label=label)
                else:
                    ax.plot(res.t_s[:n], res.e_y_m[i, :n], lw=1.0, label=label)
            ax.set_title(f"({'ab'[controllers.index(ctrl)]}) {CONTROLLER_LABELS.get(ctrl, ctrl)}")
            if kind == "trajectory":
                ax.set_xlabel("x (m)")
                ax.set_ylabel("y (m)")
                _, yr, _ = path.pose_at(np.linspace(0, path.length_m, 200))
                span = max(1.0, float(np.ptp(yr)))
                ax.set_ylim(float(yr.min()) - span, float(yr.max()) + span)
            else:
                ax.set_xlabel("time (s)")
                ax.set_ylabel("path-tracking error e_y (m)")
                stable = [i for i in idx if res.runs[i].controller == ctrl and res.metrics[i].stable]
                if len(stable) < len([i for i in idx if res.runs[i].controller == ctrl]):
                    lim = max([res.metrics[i].max_abs_ey_m for i in stable] + [0.05]) * 3
                    ax.set_ylim(-lim, lim)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8, title="delay", title_fontsize=8)
        nums = ""
        if figure_numbers:
            nums = f" (cf. paper Fig. {figure_numbers[0] if kind == 'trajectory' else figure_numbers[1]})"
        fig.suptitle(f"{path_name.replace('_', ' ')}: {kind}, delay at {matrix.delay_at}{nums}")
        fig.tight_layout()
        file = FsPath(out_dir) / f"{path_name}_{kind}.png"
        fig.savefig(file, dpi=110)
        plt.close(fig)
        out.append(file)
    return out
