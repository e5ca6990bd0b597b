"""Robustness maps of a sweep: a metric over two axes, one panel per controller (or any axis), side by side.

Cells aggregate the runs that share the two axis values (over every other axis):
the mean for numbers, the fraction for booleans (``stable``: the fraction of
runs that stayed stable), the most frequent value for names (a ``verdict``).
Panels share one colour scale; ``max_abs_ey_m`` spanning decades is drawn on a
log scale. On grids the 50 % contour of ``stable`` is drawn over every other
metric: the border of the stable region.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

__all__ = ["plot_sweep", "cell_table"]


def _number(v) -> float:
    return float(v) if isinstance(v, (bool, int, float, np.bool_, np.number)) else float("nan")


def _bins(values, max_cells: int = 30):
    """Cell centres and a value -> cell index map: the distinct values, or equal bins past ``max_cells`` (random sweeps)."""
    u = sorted(set(values), key=lambda v: (str(type(v)), v))
    if len(u) <= max_cells or not _numeric(u):
        return u, {v: i for i, v in enumerate(u)}
    edges = np.linspace(min(u), max(u), max_cells + 1)
    index = {v: min(int(np.searchsorted(edges, v, side="right")) - 1, max_cells - 1) for v in u}
    return [float(c) for c in (edges[1:] + edges[:-1]) / 2], index


def cell_table(rows: list[dict], x: str, y: str, metric: str):
    """``(xs, ys, grid, categories)``: the metric per (y, x) cell; categories is None for numeric metrics."""
    xs, ix = _bins([r[x] for r in rows])
    ys, iy = _bins([r[y] for r in rows])
    cells: dict = defaultdict(list)
    for r in rows:
        cells[(ix[r[x]], iy[r[y]])].append(r[metric])
    categories = sorted({r[metric] for r in rows}) if isinstance(rows[0][metric], str) else None
    grid = np.full((len(ys), len(xs)), np.nan)
    for (cx, cy), vals in cells.items():
        if categories is None:
            grid[cy, cx] = np.nanmean([_number(v) for v in vals])
        else:
            grid[cy, cx] = categories.index(Counter(vals).most_common(1)[0][0])
    return xs, ys, grid, categories


def _edges(v: list) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.size == 1:
        return np.array([a[0] - 0.5, a[0] + 0.5])
    mid = (a[1:] + a[:-1]) / 2
    return np.concatenate([[a[0] - (mid[0] - a[0])], mid, [a[-1] + (a[-1] - mid[-1])]])


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def plot_sweep(rows: list[dict], figures, out: Path, *, title: str = "") -> list[Path]:
    """Write one PNG per (figure spec, metric) into ``out``; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    files = []
    for fs in figures:
        panel_values = sorted({r[fs.panels] for r in rows}, key=str) if fs.panels else [None]
        groups = {p: [r for r in rows if fs.panels is None or r[fs.panels] == p] for p in panel_values}
        for metric in fs.metrics:
            if not rows or metric not in rows[0]:
                continue
            tables = {p: cell_table(g, fs.x, fs.y, metric) for p, g in groups.items()}
            categories = next(iter(tables.values()))[3]
            finite = np.concatenate([t[2][np.isfinite(t[2])].ravel() for t in tables.values()] + [np.array([])])
            if categories is not None:
                norm, cmap = Normalize(-0.5, len(categories) - 0.5), plt.get_cmap("viridis", len(categories))
            elif finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
                norm, cmap = LogNorm(finite.min(), finite.max()), plt.get_cmap("magma")
            else:
                lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
                norm, cmap = Normalize(lo, hi if hi > lo else lo + 1), plt.get_cmap("RdYlGn" if metric == "stable"
                                                                                      else "viridis")
            n = len(panel_values)
            fig, axes = plt.subplots(1, n, figsize=(4.4 * n + 1.2, 3.9), squeeze=False, sharey=True)
            mesh = None
            for ax, p in zip(axes[0], panel_values):
                xs, ys, grid, _ = tables[p]
                gx = np.arange(len(xs)) if not _numeric(xs) else np.asarray(xs, dtype=float)
                gy = np.arange(len(ys)) if not _numeric(ys) else np.asarray(ys, dtype=float)
                mesh = ax.pcolormesh(_edges(list(gx)), _edges(list(gy)), grid, norm=norm, cmap=cmap, shading="flat")
                if metric != "stable" and "stable" in rows[0] and grid.shape[0] > 1 and grid.shape[1] > 1:
                    st = cell_table(groups[p], fs.x, fs.y, "stable")[2]
                    if np.nanmin(st) < 0.5 < np.nanmax(st):
                        ax.contour(gx, gy, st, levels=[0.5], colors="white", linewidths=1.2)
                if not _numeric(xs):
                    ax.set_xticks(gx, [str(v) for v in xs], rotation=30)
                if not _numeric(ys):
                    ax.set_yticks(gy, [str(v) for v in ys])
                ax.set_title(str(p) if p is not None else metric)
                ax.set_xlabel(fs.x)
            axes[0][0].set_ylabel(fs.y)
            cbar = fig.colorbar(mesh, ax=list(axes[0]), shrink=0.9)
            label = {"stable": "fraction of runs stable"}.get(metric, metric)
            cbar.set_label(label)
            if categories is not None:
                cbar.set_ticks(range(len(categories)), labels=categories)
            fig.suptitle(f"{title}: {label} over {fs.x} x {fs.y}" if title else f"{label} over {fs.x} x {fs.y}")
            file = Path(out) / f"{metric}__{fs.x}__{fs.y}.png"
            fig.savefig(file, dpi=100)
            plt.close(fig)
            files.append(file)
    return files
