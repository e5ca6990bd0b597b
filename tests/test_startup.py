"""Start-up imports only what it uses: `hil --help` needs neither scipy, matplotlib nor python-can; no node imports matplotlib."""

import subprocess
import sys
from pathlib import Path

import pytest


def imported(code_or_args, *, module=True, stdout: list | None = None) -> set[str]:
    """Names of every module a fresh interpreter imported (``-X importtime``)."""
    cmd = [sys.executable, "-X", "importtime"] + (["-m", *code_or_args] if module else ["-c", code_or_args])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    if stdout is not None:
        stdout.append(proc.stdout)
    names = set()
    for line in proc.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip())
    assert "hil.errors" in names  # the listing is there
    return names


def test_hil_help_imports_neither_scipy_nor_matplotlib():
    out: list = []
    names = imported(["hil.cli.main", "--help"], stdout=out)
    assert "sweep" in out[0] and "design" in out[0]  # every subcommand's parser was built
    assert not {n for n in names if n.split(".")[0] in ("scipy", "matplotlib")}
    assert "can" not in names  # python-can (0.1-0.2 s) is for the commands that open a bus


@pytest.mark.parametrize("node", ["plant", "ecu", "gateway", "log"])
def test_node_processes_do_not_import_matplotlib(node):
    # What a node shell imports to run: its CLI module, the rig modules it steps and the bus.
    code = ("import sys; from hil.cli import {n} as m; from hil.cli.main import build_parser; build_parser(); "
            "import hil.rig.plant, hil.rig.ecu, hil.rig.gateway, hil.run.process, hil.run.process_lockstep, "
            "hil.can.bus, hil.mcaplog.recorder; "
            "sys.exit(1 if [k for k in sys.modules if k.split('.')[0] == 'matplotlib'] else 0)").format(n=node)
    names = imported(code, module=False)
    assert not {n for n in names if n.split(".")[0] == "matplotlib"}


def test_hil_sim_paper_without_figures_does_not_import_matplotlib_or_scipy_optimize_or_signal(tmp_path):
    names = imported(["hil.cli.main", "sim", "--paper", "--no-plots", "--out", str(tmp_path)])
    assert "hil.sim.kernel" in names
    bad = {n for n in names if n.split(".")[0] == "matplotlib" or n.startswith(("scipy.optimize", "scipy.signal"))}
    assert not bad, sorted(bad)[:5]


def test_planning_a_run_without_normal_jitter_does_not_import_scipy_special():
    # every node process plans its run at start; scipy.special (~0.15-0.2 s) is only for truncated-normal jitter
    smoke = Path(__file__).resolve().parents[1] / "rig" / "scenarios" / "smoke.toml"
    code = ("from hil.scenario import load_scenario; from hil.scenario.plan import plan_run; "
            f"plan_run(load_scenario({str(smoke)!r}), clock='realtime')")
    names = imported(code, module=False)
    assert "hil.delay_models" in names and "scipy.special" not in names
