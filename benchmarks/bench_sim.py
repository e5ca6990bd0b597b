"""Benchmark: the simulator's engines and the commands' start-up, side by side in one run.

    python3 benchmarks/bench_sim.py [--repeat 5] [--skip-per-step] [--skip-robustness] [--json out/bench_sim.json]

All on the paper matrix (30 runs, 445,960 steps at 1 kHz) unless said:

* ``kernel``: :func:`hil.sim.closed_loop.simulate` on the compiled kernel (whole call:
  packing, C loop, metrics) and the C loop alone (``c_s``);
* ``objects``: the same call stepping the batched controller objects (``engine="objects"``);
* ``per-step``: a plain Python loop over runs and steps, one scalar controller and plant per
  run, as the ECU and plant processes step them;
* ``C reference``: the plainest single-threaded C loop of one controller (benchmarks/c_reference.c,
  compiled here with the kernel's flags) against the kernel's C loop on the same 200 runs of the
  SLC, modified CDOB + PID, 0.1 s input delay, interleaved, best of ``--repeat``: the kernel
  recording what the metrics need (``record="metrics"``, as ``hil sweep``) and the full states
  (``record="states"``, the default);
* the robustness matrix (issue 8: 9 controller rows x 7 faults, 20 s each, 1.26 M steps) on the
  kernel and on the objects, and what the delay estimator's redesigns cost (the kernel's callback
  against designing every delay up front, and against leaving those runs to the objects);
* the kernel's first-run build (``cc`` into a fresh cache) and the commands' wall time in fresh
  processes: ``hil --help``, ``hil sim --paper --no-plots``, ``hil sim --paper``,
  ``hil sim --robustness --no-plots`` (kernel and ``--engine objects``).

Goals (issue 10): ``hil sim --paper --no-plots`` <= 0.5 s and >= 20x the per-step loop; with
figures <= 2 s; kernel >= 20 M plant steps/s on one core; ``hil --help`` <= 0.3 s.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.control.factory import ControllerConfig, make_controller
from hil.delay import DelayLine, delay_to_steps
from hil.model import PathTrackingModel
from hil.paths import get_path
from hil.sim import kernel_lib
from hil.sim.closed_loop import RunSpec, simulate
from hil.sim.kernel import simulate_kernel
from hil.sim.paper import paper_runs

HERE = Path(__file__).resolve().parent


def per_step_loop(specs, config: ControllerConfig, settle_s: float = 3.0) -> int:
    """Run every spec one at a time, step by step, with scalar objects; returns the steps taken."""
    dt = config.dt_s
    total = 0
    for spec in specs:
        n = math.ceil(round((spec.duration_s + settle_s) / dt, 6))
        fwd = delay_to_steps(spec.delay_fwd_s, dt)
        back = delay_to_steps(spec.delay_back_s, dt)
        ctrl = make_controller(spec.controller, speed_mps=spec.speed_mps, config=config, known_delay_steps=fwd + back)
        plant = PathTrackingModel.at_speed(spec.speed_mps, config.params).discretize(dt)
        rho = spec.path.curvature_at(spec.speed_mps * dt * np.arange(n))
        fl, bl = DelayLine((), fwd), DelayLine((), back)
        x = np.zeros(4)
        for k in range(n):
            y = bl.push_and_read(x[3], back)
            u = ctrl.update(y, rho[k])
            x = plant.step(x, fl.push_and_read(u, fwd), rho[k])
        total += n
    return total


def c_reference(n_runs: int = 200, repeat: int = 5) -> dict:
    """The plain C reference and the kernel's C loop (both records) on the same runs, interleaved, best of N."""
    lib_path = Path(tempfile.mkdtemp()) / "c_reference.so"
    subprocess.run(["cc", *kernel_lib.COMPILE_FLAGS, "-shared", "-fPIC", str(HERE / "c_reference.c"), "-o",
                    str(lib_path)], check=True)
    ref = ctypes.CDLL(str(lib_path))
    ref.ref_run.restype = ctypes.c_double
    ref.ref_run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p]
    spec = RunSpec(get_path("single_lane_change"), "cdob_pid", 0.1, 0.0)
    config = ControllerConfig()
    one = simulate_kernel([spec], config=config)
    n = one.e_y_m.shape[1]
    ctrl = make_controller("cdob_pid", speed_mps=10.0, config=config)
    plant = PathTrackingModel.at_speed(10.0).discretize(config.dt_s)
    pid, m, q = ctrl.feedback, ctrl.model, ctrl.q_filter
    p = np.concatenate([plant.a_d.ravel(), plant.b_u_d, plant.b_rho_d, m.a_d.ravel(), m.b_u_d, m.b_rho_d,
                        [float(pid.kp), float(pid.ki_dt), float(pid.kd_gain), pid.d_pole, pid.limits.max_angle_rad,
                         pid.limits.max_rate_rad_s * pid.dt_s], q.b, q.a])
    rho = np.ascontiguousarray(spec.path.curvature_at(10.0 * config.dt_s * np.arange(n)))
    e_y = np.empty(n)
    times: dict[str, list[float]] = {"reference": [], "metrics": [], "states": []}
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n_runs):
            ref.ref_run(p.ctypes.data, rho.ctypes.data, n, 100, e_y.ctypes.data)
        times["reference"].append(time.perf_counter() - t0)
        for record in ("metrics", "states"):
            tim: dict = {}
            simulate_kernel([spec] * n_runs, config=config, timings=tim, record=record)
            times[record].append(tim["c_s"])
    steps = n_runs * n
    best = {k: min(v) for k, v in times.items()}
    return {
        "steps": steps,
        "reference_steps_per_s": steps / best["reference"],
        "kernel_steps_per_s": steps / best["metrics"],
        "kernel_over_reference": best["reference"] / best["metrics"],
        "kernel_states_steps_per_s": steps / best["states"],
        "kernel_states_over_reference": best["reference"] / best["states"],
        "reference_vs_kernel_max_abs_e_y_m": float(np.abs(e_y - one.e_y_m[0]).max()),
    }


def robustness_matrix(repeat: int = 3) -> dict:
    """The robustness matrix on the kernel (best of ``repeat``) and on the objects, side by side."""
    from hil.sim.robustness import robustness_runs

    cells, specs, kw = robustness_runs()
    out: dict = {"runs": len(specs)}
    kern = []
    for _ in range(repeat):
        tim: dict = {}
        t0 = time.perf_counter()
        res = simulate_kernel(specs, timings=tim, **kw)
        kern.append((time.perf_counter() - t0, tim))
    wall_s, tim = min(kern, key=lambda x: x[0])
    steps = int(res.n_steps.sum())
    t0 = time.perf_counter()
    obj = simulate(specs, engine="objects", **kw)
    objects_s = time.perf_counter() - t0
    out.update(steps=steps, kernel_wall_s=wall_s, kernel_pack_s=tim["pack_s"], kernel_c_s=tim["c_s"],
               kernel_designs=tim["designs"], kernel_design_s=tim["design_s"], objects_wall_s=objects_s,
               kernel_over_objects=objects_s / wall_s,
               verdicts_differ=[f"{c[0]}{' + est.' if c[1] else ''} / {c[2].name}"
                                for c, a, b in zip(cells, res.metrics, obj.metrics) if a.verdict != b.verdict])
    return out


def estimator_split() -> dict:
    """What the delay estimator's redesigns cost, three ways, on the matrix's estimator rows.

    ``callback``: the kernel runs the estimator and asks the object's ``set_delay_steps`` for a moved
    estimate's filter (what it does); ``table``: design every delay the estimator may reach
    (0..max_steps) before the run; ``objects``: leave estimator runs to the objects.
    """
    from hil.sim import kernel_pack
    from hil.sim.closed_loop import batch_controllers
    from hil.sim.robustness import CONTROLLERS, robustness_runs

    rows = [r for r in CONTROLLERS if r[1]]
    _, specs, kw = robustness_runs(controllers=rows)
    tim: dict = {}
    t0 = time.perf_counter()
    simulate_kernel(specs, timings=tim, **kw)
    callback_s = time.perf_counter() - t0
    order, groups = batch_controllers(specs, kw["config"])
    t0 = time.perf_counter()
    for g in groups:
        ctrl = g.controller
        if specs[order[g.rows.start]].controller in ("fsp_pid", "rcdob_pid"):
            designs = kernel_pack.Designs()
            lo = getattr(ctrl, "curvature_delay_steps", 0)
            for d in range(lo, ctrl.max_delay_steps + 1):
                designs.design(ctrl, d)
    table_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate(specs, engine="objects", **kw)
    objects_s = time.perf_counter() - t0
    return {"runs": len(specs), "callback_wall_s": callback_s, "callback_designs": tim["designs"],
            "callback_design_s": tim["design_s"], "table_extra_s": table_s, "objects_wall_s": objects_s}


def wall(cmd: list[str], repeat: int) -> dict:
    """Wall time of a fresh process running ``cmd`` (start-up included): best and median of ``repeat``."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return {"best_s": min(times), "median_s": statistics.median(times), "all_s": times}


def first_build_s() -> float:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        err = kernel_lib._build(Path(d) / "k.so", kernel_lib._source_hash())
        if err:
            raise SystemExit(f"kernel build failed: {err}")
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5, help="repetitions (best is reported)")
    ap.add_argument("--skip-per-step", action="store_true", help="skip the ~11 s plain per-step loop")
    ap.add_argument("--skip-robustness", action="store_true", help="skip the robustness matrix (~1 min on the objects)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args()

    config = ControllerConfig()
    specs = [t[2] for t in paper_runs()]
    simulate(specs, engine="kernel")  # warm-up: loads the kernel, builds the paths
    fig: dict = {"runs": len(specs), "python": platform.python_version(), "numpy": np.__version__,
                 "machine": platform.machine(), "load_avg_1m": os.getloadavg()[0]}
    kern, kern_c = [], []
    for _ in range(args.repeat):
        tim: dict = {}
        t0 = time.perf_counter()
        res = simulate_kernel(specs, config=config, timings=tim)
        kern.append(time.perf_counter() - t0)
        kern_c.append(tim["c_s"])
    steps = int(res.n_steps.sum())
    computed = res.e_y_m.size  # every run is stepped to the longest run's length
    t0 = time.perf_counter()
    simulate(specs, engine="objects")
    objects_s = time.perf_counter() - t0
    fig.update(steps_total=steps, kernel_wall_s=min(kern), kernel_steps_per_s=steps / min(kern),
               kernel_c_s=min(kern_c), kernel_c_steps_per_s=computed / min(kern_c),
               objects_wall_s=objects_s, objects_steps_per_s=steps / objects_s,
               kernel_over_objects=objects_s / min(kern))
    if not args.skip_per_step:
        t0 = time.perf_counter()
        assert per_step_loop(specs, config) == steps
        fig["per_step_wall_s"] = time.perf_counter() - t0
        fig["per_step_steps_per_s"] = steps / fig["per_step_wall_s"]
        fig["kernel_over_per_step"] = fig["per_step_wall_s"] / min(kern)
    fig["c_reference"] = c_reference(repeat=max(args.repeat, 10))
    if not args.skip_robustness:
        fig["robustness"] = robustness_matrix()
        fig["estimator_split"] = estimator_split()
    fig["kernel_first_build_s"] = first_build_s()
    hil = [sys.executable, "-m", "hil.cli.main"]
    with tempfile.TemporaryDirectory() as d:
        fig["cli_help"] = wall(hil + ["--help"], args.repeat)
        fig["cli_paper_no_plots"] = wall(hil + ["sim", "--paper", "--no-plots", "--out", d], args.repeat)
        fig["cli_paper_plots"] = wall(hil + ["sim", "--paper", "--out", d], max(1, args.repeat // 2))
        if not args.skip_robustness:
            rob = hil + ["sim", "--robustness", "--no-plots", "--out", d]
            fig["cli_robustness"] = wall(rob, max(1, args.repeat // 2))
            fig["cli_robustness_objects"] = wall(rob + ["--engine", "objects"], 1)
    if "per_step_wall_s" in fig:
        fig["paper_no_plots_cli_over_per_step"] = fig["per_step_wall_s"] / fig["cli_paper_no_plots"]["best_s"]

    c = fig["c_reference"]
    print(f"paper matrix: {len(specs)} runs, {steps:,} steps at 1 kHz (load average {fig['load_avg_1m']:.1f})")
    print(f"  kernel   : {min(kern):7.3f} s  ({fig['kernel_steps_per_s'] / 1e6:.1f} M steps/s whole call; "
          f"C loop {fig['kernel_c_steps_per_s'] / 1e6:.1f} M steps/s)")
    print(f"  objects  : {objects_s:7.3f} s  ({fig['objects_steps_per_s']:,.0f} steps/s)  "
          f"kernel {fig['kernel_over_objects']:.0f}x")
    if "per_step_wall_s" in fig:
        print(f"  per-step : {fig['per_step_wall_s']:7.3f} s  ({fig['per_step_steps_per_s']:,.0f} steps/s)  "
              f"kernel {fig['kernel_over_per_step']:.0f}x; `hil sim --paper --no-plots` "
              f"{fig['paper_no_plots_cli_over_per_step']:.1f}x")
    print(f"  C reference (SLC, CDOB+PID, 0.1 s, {c['steps']:,} steps): {c['reference_steps_per_s'] / 1e6:.1f} "
          f"M steps/s; kernel (metrics) {c['kernel_steps_per_s'] / 1e6:.1f} M steps/s = "
          f"{c['kernel_over_reference']:.2f}x, kernel (states) {c['kernel_states_steps_per_s'] / 1e6:.1f} M steps/s = "
          f"{c['kernel_states_over_reference']:.2f}x (traces agree to {c['reference_vs_kernel_max_abs_e_y_m']:.1g} m)")
    if "robustness" in fig:
        r, e = fig["robustness"], fig["estimator_split"]
        print(f"robustness matrix: {r['runs']} runs, {r['steps']:,} steps: kernel {r['kernel_wall_s']:.2f} s "
              f"(pack {r['kernel_pack_s']:.2f} s, C {r['kernel_c_s']:.2f} s, {r['kernel_designs']} redesigns "
              f"{r['kernel_design_s']:.3f} s), objects {r['objects_wall_s']:.1f} s: "
              f"kernel {r['kernel_over_objects']:.0f}x; "
              f"verdicts that differ: {', '.join(r['verdicts_differ']) or 'none'}")
        print(f"  estimator rows ({e['runs']} runs): kernel + design callback {e['callback_wall_s']:.2f} s "
              f"({e['callback_designs']} designs, {e['callback_design_s']:.3f} s); designing every delay up front "
              f"+{e['table_extra_s']:.1f} s; on the objects {e['objects_wall_s']:.1f} s")
    print(f"  kernel first build: {fig['kernel_first_build_s']:.2f} s")
    for key, label in (("cli_help", "hil --help"), ("cli_paper_no_plots", "hil sim --paper --no-plots"),
                       ("cli_paper_plots", "hil sim --paper"), ("cli_robustness", "hil sim --robustness --no-plots"),
                       ("cli_robustness_objects", "  ... --engine objects")):
        if key in fig:
            print(f"  {label:<31}: best {fig[key]['best_s']:.2f} s, median {fig[key]['median_s']:.2f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(fig, indent=2) + "\n")


if __name__ == "__main__":
    main()
