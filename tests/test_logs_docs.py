"""Every command docs/logs.md shows runs, as written, and ends as the page says.

The page's commands (indented ``hil <command> ...`` lines and the CI
snippet's ``- run:`` lines) are extracted from the file; each must be in
:data:`EXPECT` with the exit status the page promises, and :data:`EXPECT`
may hold no command the page lacks. They run in a folder laid out as the page
assumes: ``runs/slc/run.mcap`` (a lockstep run of the paper's single lane
change), ``capture.log``/``capture.asc``/``capture.mcap``/``run.mcap`` (other
runs in other formats), ``dbc/hil.dbc``, ``rig/`` (this repository's
scenarios and budgets) and ``runs/slc_cdob_pid_0p1/`` (a synthetic real-time
run with its host probe). Where a command needs what this host lacks, it runs
where CI has it: ``socketcan:`` buses inside ``rig/vm`` (mark ``vm``), ``hil
run`` in the ``rig`` tier; ``embedded:...@127.0.0.1:5000`` gets a broker on a
free port (the port is the one thing changed). The pytest snippet is written
to ``tests/test_controller_budget.py`` there and run with pytest.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import xmlschema

from hil.cli.main import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "logs.md"
XSD = xmlschema.XMLSchema(REPO / "tests" / "data" / "junit-10.xsd")

#: Command -> (exit status, tier): "here" runs in-process, "vm" inside rig/vm, "rig" starts the rig.
EXPECT = {
    "hil decode runs/slc/run.mcap --out signals.csv": (0, "here"),
    "hil decode capture.log --dbc dbc/hil.dbc --jsonl --out signals.jsonl": (0, "here"),
    "hil decode run.mcap --segment plant --message TRACKING_STATE,TRACKING_AUX": (0, "here"),
    "hil decode capture.log --to parquet --out signals.parquet": (0, "here"),
    "hil decode capture.log | head -3": (0, "here"),
    "hil export runs/slc/run.mcap --to candump": (0, "here"),
    "hil export runs/slc/run.mcap --to asc --segment plant --out plant.asc": (0, "here"),
    "hil export run.mcap --to blf --channel ecu=can0,plant=can1": (0, "here"),
    "hil export capture.log --to trc --out capture.trc": (0, "here"),
    "hil replay capture.log --bus socketcan:vcan0": (0, "vm"),
    "hil replay runs/slc/run.mcap --segment plant --id 0x110,0x111 --bus virtual:test": (0, "here"),
    "hil replay runs/slc/run.mcap --bus ecu=embedded:vcan0@127.0.0.1:5000 --bus plant=embedded:vcan1@127.0.0.1:5000":
        (0, "here"),
    "hil replay capture.asc --bus socketcan:vcan0 --rate 2 --loop 3 --priority 80 --cpu 1": (0, "vm"),
    "hil report runs/slc_cdob_pid_0p1": (0, "here"),
    "hil report capture.mcap --out rep --no-sim": (0, "here"),
    "hil check runs/slc_cdob_pid_0p1 --budget rig/budgets/nightly.toml --junit out/hil-check.xml": (0, "here"),
    "hil resim runs/slc/run.mcap": (0, "here"),
    "hil resim runs/slc/run.mcap --gain kp=0.9 --out diff.csv": (1, "here"),
    "hil resim capture.log --controller pid --scenario rig/scenarios/slc_pid_0p1.toml": (0, "here"),
    "hil run rig/scenarios/slc_cdob_pid_0p1.toml --out runs": (0, "rig"),
    "pytest tests/test_controller_budget.py --junitxml=out/pytest.xml": (0, "here"),
}
#: CI snippet lines that are not the project's commands.
NOT_OURS = ("pip install",)


def documented_commands() -> list[str]:
    """The page's commands, comments cut, in page order."""
    out = []
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^    (hil \S+.*)$", line) or re.match(r"^- run: (.*)$", line.strip())
        if not m:
            continue
        cmd = re.sub(r"\s+#.*$", "", m.group(1)).strip()
        words = cmd.split()
        if words[0] == "hil" and words[1] not in COMMANDS:
            continue  # output shown in a code block, e.g. "hil budget 'tight' not met by ..."
        if cmd.startswith(NOT_OURS):
            continue
        out.append(cmd)
    return list(dict.fromkeys(out))


def test_every_documented_command_is_tested_and_no_stale_one():
    docs = documented_commands()
    assert len(docs) >= 15
    assert sorted(set(docs) - set(EXPECT)) == [], "commands on the page without a test"
    assert sorted(set(EXPECT) - set(docs)) == [], "tested commands the page no longer shows"


def pytest_snippet() -> str:
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"```python\n(# tests/test_controller_budget.py\n.*?)```", text, re.S)
    assert m, "the pytest plugin snippet is gone from docs/logs.md"
    return m.group(1)


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    from hil.logs.export import export_log
    from hil.logs.synth import lockstep_run_mcap, simulate_realtime_run

    d = tmp_path_factory.mktemp("docs")
    (d / "runs" / "slc").mkdir(parents=True)
    (d / "dbc").mkdir()
    shutil.copy(REPO / "hil" / "data" / "hil.dbc", d / "dbc" / "hil.dbc")
    (d / "rig").symlink_to(REPO / "rig")
    scen = REPO / "rig" / "scenarios"
    # long enough for the lane change (it starts after the lead-in): a changed gain then shows
    lockstep_run_mcap(scen / "slc_cdob_pid_0p1.toml", d / "runs" / "slc" / "run.mcap", n_steps=5000, t0_s=1.7e9)
    shutil.copy(d / "runs" / "slc" / "run.mcap", d / "run.mcap")
    shutil.copy(d / "runs" / "slc" / "run.mcap", d / "capture.mcap")
    lockstep_run_mcap(scen / "slc_pid_0p1.toml", d / "pid.mcap", n_steps=1500, t0_s=1.7e9)
    export_log(d / "pid.mcap", "candump", d / "capture.log")
    export_log(d / "capture.log", "asc", d / "capture.asc")
    folder = d / "runs" / "slc_cdob_pid_0p1"
    folder.mkdir()
    simulate_realtime_run(scen / "slc_cdob_pid_0p1.toml", folder / "run.mcap", n_steps=3000, t0_s=1.7e9,
                          plant_wake_max_s=100e-6, ecu_wake_max_s=150e-6,
                          host_probe={"wake_latency_p99_s": "0.0003", "wake_latency_max_s": "0.001"})
    (d / "tests").mkdir()
    (d / "tests" / "test_controller_budget.py").write_text(pytest_snippet(), encoding="utf-8")
    return d


def _run_here(cmd: str, cwd: Path) -> tuple[int, str]:
    if cmd.startswith("pytest "):
        r = subprocess.run([sys.executable, "-m", *shlex.split(cmd)], cwd=cwd, capture_output=True, text=True,
                           timeout=1800)
        return r.returncode, r.stdout + r.stderr
    if "|" in cmd:
        r = subprocess.run(cmd.replace("hil ", f"{sys.executable} -m hil.cli.main ", 1) + "; exit ${PIPESTATUS[0]}",
                           shell=True, executable="/bin/bash", cwd=cwd, capture_output=True, text=True, timeout=600)
        assert r.stdout.count("\n") == 3
        # head either drained the output (hil ends normally, its summary on stderr) or went away
        # first (hil stops quietly, exit 141): never an error
        assert "error" not in r.stderr and "Traceback" not in r.stderr, r.stderr
        return (0 if r.returncode == 141 and r.stderr == "" else r.returncode), r.stdout
    args = shlex.split(cmd)[1:]
    server = None
    if "127.0.0.1:5000" in cmd:
        from hil.can.embedded import EmbeddedBusServer

        server = EmbeddedBusServer(in_process=True).start()
        args = [a.replace("127.0.0.1:5000", server.address) for a in args]
    old = os.getcwd()
    os.chdir(cwd)
    try:
        return main(args), ""
    finally:
        os.chdir(old)
        if server is not None:
            server.stop()


HERE = [pytest.param(c, id=re.sub(r"\W+", "_", c)[:60], marks=[pytest.mark.slow] if c.startswith("pytest ") else [])
        for c, (_, tier) in EXPECT.items() if tier == "here"]


@pytest.mark.parametrize("cmd", HERE)
def test_documented_command_runs_as_the_page_says(sandbox, cmd, capsys):
    if cmd.startswith("pytest "):
        pytest.importorskip("hil.pytest_plugin")
    status, out = _run_here(cmd, sandbox)
    text = out + capsys.readouterr().err
    assert status == EXPECT[cmd][0], text[-3000:]
    assert "Traceback" not in text
    if "--junit" in cmd:
        XSD.validate(str(sandbox / "out" / "hil-check.xml"))
    if cmd.startswith("pytest "):
        assert (sandbox / "out" / "hil-budget.xml").exists()  # assert_budget made the folder
        XSD.validate(str(sandbox / "out" / "hil-budget.xml"))


@pytest.mark.vm
def test_documented_socketcan_commands_run_inside_rig_vm(sandbox):
    from test_vm_tier import GUEST_NUMPY_ENV, _rig_vm

    check = _rig_vm("--check", timeout=120)
    if check.returncode != 0:
        setup = _rig_vm("--setup", timeout=1200)
        assert setup.returncode == 0, setup.stderr
    cmds = [c for c, (_, tier) in EXPECT.items() if tier == "vm"]
    script = " && ".join(f"{shlex.quote(sys.executable)} -m hil.cli.main {shlex.join(shlex.split(c)[1:])}"
                         for c in cmds)
    r = _rig_vm("--timeout", "1500", "--env", GUEST_NUMPY_ENV, "--", "sh", "-c", f"cd {shlex.quote(str(sandbox))} && {script}",
                timeout=1800)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert "Traceback" not in r.stdout + r.stderr


@pytest.mark.rig
def test_documented_ci_snippet_runs_on_the_rig(tmp_path, monkeypatch):
    # The CI job of the page: a real-time run, then hil check of it with the nightly budget.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "rig").symlink_to(REPO / "rig")
    run = next(c for c, (_, tier) in EXPECT.items() if tier == "rig")
    assert main(shlex.split(run)[1:]) == EXPECT[run][0]
    check = "hil check runs/slc_cdob_pid_0p1 --budget rig/budgets/nightly.toml --junit out/hil-check.xml"
    assert main(shlex.split(check)[1:]) in (0, 1, 3)  # 1 fails the job, 3 (host too noisy) may be allowed; never 2
    XSD.validate(str(tmp_path / "out" / "hil-check.xml"))
