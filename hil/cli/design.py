"""``hil design``: parameter-space PID design (Section 2.3.3) with plots like Figs. 10-11.

Prints the gains, closed-loop poles and delay margin at one speed and the
speed-scheduled gain table; writes ``design_dstability.png`` (Fig. 10: Gamma with
the closed-loop poles), ``design_admissible.png`` (Fig. 11: admissible ``(k_p, k_i)``
region with its real- and complex-root boundaries) and ``design_schedule.png``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from hil.errors import ConfigError

# numpy, scipy (param_space) and the model are imported where a design is computed, not for `hil --help`.



def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("design", help="parameter-space PID design and plots (Figs. 10-11)", description=__doc__)
    p.add_argument("--speed", type=float, default=None, help="design speed V in m/s (default: the design speed of DesignSpec)")
    p.add_argument("--out", type=Path, default=Path("out/design"), help="directory for the PNG plots (default %(default)s)")
    p.set_defaults(func=run)


def _fmt_poles(poles) -> str:
    return ", ".join(f"{p.real:.3f}{p.imag:+.3f}j" if abs(p.imag) > 1e-9 else f"{p.real:.3f}" for p in poles)


def schedule_rows(schedule, spec) -> list[dict[str, float]]:
    """One row per scheduled speed: gains, sigma used, slowest pole, min damping, crossover, PM, DM."""
    import numpy as np

    from hil.control import param_space as ps
    from hil.model import PathTrackingModel

    rows = []
    for v, scale in zip(schedule.speeds_mps, schedule.sigma_scale):
        model = PathTrackingModel.at_speed(v)
        g = schedule.gains_at(v)
        poles = ps.closed_loop_poles(model, g)
        dm = ps.delay_margin_s(model, g, spec.derivative_filter_rad_s)
        rows.append(
            dict(
                speed_mps=v, sigma_rad_s=spec.region.sigma_min_rad_s * scale, kp=g.kp, ki=g.ki, kd=g.kd,
                slowest_re=float(poles.real.max()), zeta_min=float(np.min(-poles.real / np.abs(poles))),
                crossover_rad_s=dm.crossover_rad_s, pm_deg=math.degrees(dm.phase_margin_rad), dm_s=dm.delay_margin_s,
            )
        )
    return rows


def run(args: argparse.Namespace) -> int:
    from hil.control import param_space as ps
    from hil.control.gains import default_schedule
    from hil.model import TABLE1, PathTrackingModel

    spec = ps.DesignSpec()
    if args.speed is None:
        args.speed = spec.design_speed_mps
    if not math.isfinite(args.speed) or args.speed <= 0:
        raise ConfigError(f"--speed must be a finite positive number in m/s, got {args.speed!r}")
    model = PathTrackingModel.at_speed(args.speed, TABLE1)
    choice = ps.choose_gains_relaxed(model, spec)
    g, gamma = choice.gains, choice.region
    poles = ps.closed_loop_poles(model, g)
    poles_f = ps.closed_loop_poles_filtered(model, g, spec.derivative_filter_rad_s)
    dm_i = ps.delay_margin_s(model, g)
    dm_f = ps.delay_margin_s(model, g, spec.derivative_filter_rad_s)

    print(f"parameter-space PID at V = {model.speed_mps:g} m/s (l_s = {model.preview_distance_m:g} m)")
    relaxed = "" if choice.sigma_scale == 1.0 else f"  (sigma relaxed x{choice.sigma_scale:g}: region empty otherwise)"
    print(f"  region   sigma >= {gamma.sigma_min_rad_s:g} rad/s, zeta >= {gamma.zeta_min:g}, |s| <= {gamma.omega_n_max_rad_s:g} rad/s{relaxed}")
    print(f"  gains    kp = {g.kp:.5g} rad/m, ki = {g.ki:.5g} rad/(m s), kd = {g.kd:.5g} rad s/m (kd = {spec.crossover_rad_s:g}/b2)")
    print(f"  poles    {_fmt_poles(poles)}  (in region: {gamma.contains(poles)})")
    print(f"  filtered {_fmt_poles(poles_f)}  (derivative filter {spec.derivative_filter_rad_s:g} rad/s)")
    for name, dm in (("ideal PID", dm_i), ("filtered ", dm_f)):
        print(f"  {name} crossover {dm.crossover_rad_s:.2f} rad/s, PM {math.degrees(dm.phase_margin_rad):.1f} deg, delay margin {dm.delay_margin_s * 1e3:.2f} ms")

    schedule = default_schedule()
    rows = schedule_rows(schedule, spec)
    print("\nspeed schedule (delay margin with the derivative filter):")
    print(f"  {'V m/s':>6} {'sigma':>6} {'kp':>8} {'ki':>8} {'kd':>8} {'max Re':>8} {'min zeta':>8} {'w_c':>7} {'PM deg':>7} {'DM ms':>6}")
    for r in rows:
        print(
            f"  {r['speed_mps']:6.1f} {r['sigma_rad_s']:6.3f} {r['kp']:8.4f} {r['ki']:8.4f} {r['kd']:8.4f} "
            f"{r['slowest_re']:8.3f} {r['zeta_min']:8.3f} {r['crossover_rad_s']:7.2f} {r['pm_deg']:7.1f} {r['dm_s'] * 1e3:6.2f}"
        )

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for path in _plot(model, spec, choice, poles, poles_f, rows, out):
        print(f"wrote {path}")
    return 0


def _plot(model, spec, choice, poles, poles_f, rows, out: Path) -> list[Path]:
    import numpy as np

    from hil.control import param_space as ps
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g, gamma = choice.gains, choice.region
    paths = []

    # Fig. 10: D-stability region with the closed-loop poles (full view and zoom).
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    pieces = gamma.boundary(300)
    outline = np.concatenate([[gamma.real_points()[0]], *[p.s for p in pieces], [gamma.real_points()[1]]])
    closed = np.concatenate([outline, np.conj(outline[::-1])])
    for ax, lim in zip(axes, (1.15 * gamma.omega_n_max_rad_s, 5.0 * max(gamma.sigma_min_rad_s, -poles.real[0]))):
        ax.fill(closed.real, closed.imag, color="tab:green", alpha=0.15, label="D-stability region $\\Gamma$")
        ax.plot(closed.real, closed.imag, color="tab:green", lw=1.2)
        ax.plot(poles.real, poles.imag, "x", color="tab:red", ms=9, mew=2, label="closed-loop poles (ideal PID)")
        fp = poles_f[np.abs(poles_f) <= lim * 1.5]
        ax.plot(fp.real, fp.imag, "+", color="tab:blue", ms=9, label="with derivative filter")
        ax.axhline(0, color="k", lw=0.5)
        ax.axvline(0, color="k", lw=0.5)
        ax.set_xlim(-lim, 0.1 * lim)
        ax.set_ylim(-0.8 * lim, 0.8 * lim)
        ax.set_xlabel("Re s (rad/s)")
        ax.set_ylabel("Im s (rad/s)")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"D-stability region: $\\sigma$={gamma.sigma_min_rad_s:g}, $\\zeta$={gamma.zeta_min:g}, "
                      f"$\\omega_n$$\\leq${gamma.omega_n_max_rad_s:g}")
    axes[1].set_title(f"zoom on the dominant poles, V = {model.speed_mps:g} m/s")
    axes[0].text(0.02, 0.03, f"derivative-filter pole at {poles_f.real.min():.0f} rad/s (off scale, outside $\\Gamma$)",
                 transform=axes[0].transAxes, fontsize=8)
    axes[0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    paths.append(out / "design_dstability.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 11: admissible (kp, ki) region with boundaries.
    kp_s, ki_s = ps.gain_search_grid(g.kd, gamma)
    coarse = ps.admissible_region(model, g.kd, gamma, kp_s, ki_s)
    kp_g, ki_g = np.meshgrid(kp_s, ki_s)
    kp_max, ki_max = 1.25 * kp_g[coarse.mask].max(), 1.25 * ki_g[coarse.mask].max()
    grid = ps.admissible_region(model, g.kd, gamma, np.linspace(0, kp_max, 241), np.linspace(0, ki_max, 241))
    bmap = ps.boundary_map(model, g.kd, gamma, 600)
    fig, ax = plt.subplots(figsize=(7.5, 6))
    ax.contourf(grid.kp, grid.ki, grid.mask.astype(float), levels=[0.5, 1.5], colors=["tab:green"], alpha=0.25)
    colors = {"line": "tab:blue", "sector": "tab:orange", "arc": "tab:purple"}
    for c in bmap.complex_root:
        ax.plot(c.kp, c.ki, color=colors[c.piece], lw=1.5, label=f"complex-root boundary ({c.piece})")
    kp_line = np.linspace(0, kp_max, 2)
    for r, ls in zip(bmap.real_root, ("-", "--")):
        ax.plot(kp_line, r.ki_of_kp(kp_line), color="k", ls=ls, lw=1.2, label=f"real-root boundary s = {r.s0:g}")
    ax.plot([g.kp], [g.ki], "o", color="tab:red", ms=7, label=f"chosen ($k_p$={g.kp:.3g}, $k_i$={g.ki:.3g})")
    # inset: zoom on the chosen point (the "as small as possible" corner)
    ins = ax.inset_axes([0.08, 0.5, 0.36, 0.36])
    zoom = ps.admissible_region(model, g.kd, gamma, np.linspace(0, 2.5 * g.kp, 151), np.linspace(0, 4.0 * g.ki, 151))
    ins.contourf(zoom.kp, zoom.ki, zoom.mask.astype(float), levels=[0.5, 1.5], colors=["tab:green"], alpha=0.25)
    for c in bmap.complex_root:
        ins.plot(c.kp, c.ki, color=colors[c.piece], lw=1.2)
    kp_zoom = np.linspace(0, 2.5 * g.kp, 2)
    for r, ls in zip(bmap.real_root, ("-", "--")):
        ins.plot(kp_zoom, r.ki_of_kp(kp_zoom), color="k", ls=ls, lw=1.0)
    ins.plot([g.kp], [g.ki], "o", color="tab:red", ms=5)
    ins.set_xlim(0, 2.5 * g.kp)
    ins.set_ylim(0, 4.0 * g.ki)
    ins.tick_params(labelsize=7)
    ins.grid(alpha=0.3)
    ax.set_xlim(0, kp_max)
    ax.set_ylim(0, ki_max)
    ax.set_xlabel("$k_p$ (rad/m)")
    ax.set_ylabel("$k_i$ (rad/(m s))")
    ax.set_title(f"admissible region (green), V = {model.speed_mps:g} m/s, $k_d$ = {g.kd:.4g} rad s/m")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "design_admissible.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Gain schedule and delay margin over speed.
    v = np.array([r["speed_mps"] for r in rows])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for key, unit in (("kp", "rad/m"), ("ki", "rad/(m s)"), ("kd", "rad s/m")):
        a1.plot(v, [r[key] for r in rows], "o-", label=f"$k_{key[1]}$ ({unit})")
    a1.set_xlabel("V (m/s)")
    a1.set_title("scheduled gains")
    a1.legend()
    a1.grid(alpha=0.3)
    a2.plot(v, [r["dm_s"] * 1e3 for r in rows], "o-", color="tab:red")
    a2.set_xlabel("V (m/s)")
    a2.set_ylabel("delay margin PM/$\\omega_c$ (ms)")
    a2.set_title("PID-only delay margin (with derivative filter)")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "design_schedule.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
