"""The SocketCAN tier, run for real: boot ``rig/vm`` once and run every ``socketcan`` test inside it.

This machine's kernel has no CAN, so ``tests/test_socketcan_tier.py`` is skipped on the host
(``tests/conftest.py``) and runs here instead, inside the throwaway VM, on real ``vcan0``/``vcan1``.
The test fails unless the inner pytest exits 0 *and* really ran the whole tier: every test the
host collects with ``-m socketcan`` must appear in the inner JUnit report as passed (not skipped),
so a tier that silently skips everything cannot pass.

Before the boot it makes, on the host, the embedded-bus lockstep trace of the tier's lockstep
scenario (``hil run --bus embedded``, seconds here instead of minutes in the guest) and hands
it to the tier in a file (``HIL_SOCKETCAN_EMBEDDED_REFERENCE``): the tier then checks that
SocketCAN in the VM, the embedded bus on the host and the offline simulation give one and the
same ``e_y`` trace. The guest's pytest keeps its temporary files (run folders, MCAPs, candump
logs) in this test's temporary folder (``guest/``), so a failure can be examined on the host. The
timings of the run (boot, whole tier, each test) are printed and written to
``vm_tier_timings.json`` there too; docs/socketcan.md records them.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import test_socketcan_tier

REPO = Path(__file__).resolve().parents[1]
RIG_VM = REPO / "rig" / "vm"
TIER = "tests/test_socketcan_tier.py"
sys.path.insert(0, str(REPO / "rig" / "vm.d"))

#: Outer bound for the whole tier in the VM [s]: it takes 4-7 min here (docs/socketcan.md);
#: 40 min keeps far inside CI's 90 min while a hung guest is still killed (rig/vm exits 124).
VM_TIMEOUT_S = 2400
#: numpy's AVX2 (X86_V3) sort kernels crash (SIGSEGV in argsort) under qemu 7.2's emulation of
#: AVX2; measured in the guest with hil's log analysis. Disabling that dispatch target makes numpy
#: use its baseline (x86-64-v2) loops, which work. See docs/socketcan.md.
GUEST_NUMPY_ENV = "NPY_DISABLE_CPU_FEATURES=X86_V3"


def _rig_vm(*args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(RIG_VM), *args], cwd=REPO, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def vm_ready():
    """The VM's packages and initramfs, installed/built here when root (as CI is); else a skip naming them."""
    from hilvm import prereq

    check = _rig_vm("--check", timeout=120)
    if check.returncode != 0 and not prereq.can_install():
        pytest.skip("VM prerequisites missing and not installable (needs root and apt-get): "
                    + check.stdout.strip().splitlines()[-1])
    setup = _rig_vm("--setup", timeout=1200)
    assert setup.returncode == 0, setup.stderr


def collect_tier() -> list[str]:
    """Node ids of the ``socketcan`` tests, as pytest collects them here (they are skipped here, not deselected)."""
    r = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-m", "socketcan",
                        "-p", "no:cacheprovider", TIER], cwd=REPO, stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return [line.strip() for line in r.stdout.splitlines() if line.startswith(TIER + "::")]


def junit_results(path: Path) -> dict[str, dict]:
    """``{node id: {"outcome": passed|failed|error|skipped, "time_s": float}}`` from a pytest JUnit XML file."""
    out = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        module = case.get("classname", "").replace(".", "/")
        node = f"{module}.py::{case.get('name')}"
        outcome = "passed"
        for child in case:
            if child.tag in ("failure", "error", "skipped"):
                outcome = {"failure": "failed"}.get(child.tag, child.tag)
        out[node] = {"outcome": outcome, "time_s": float(case.get("time", "nan"))}
    return out


def summary_counts(stdout: str) -> dict[str, int]:
    """The counts of pytest's last summary line (``8 passed, 1 skipped in 230.1s``)."""
    lines = [ln for ln in stdout.splitlines() if re.search(r"\d+ (passed|failed|skipped|error)", ln)]
    assert lines, "no pytest summary line in the VM's output"
    return {word: int(n) for n, word in re.findall(r"(\d+) (passed|failed|skipped|errors?|deselected)", lines[-1])}


@pytest.mark.vm
def test_the_socketcan_tier_runs_and_passes_inside_rig_vm(vm_ready, tmp_path):
    tier = test_socketcan_tier
    expected = collect_tier()
    assert len(expected) >= 8, expected  # the tier's tests (one parametrized twice), not an empty file

    t0 = time.monotonic()
    scenarios = tier.write_scenarios(tmp_path / "scenarios")
    reference = tier.lockstep_reference(scenarios["lockstep"], tmp_path / "embedded", bus="embedded")
    ref_file = tmp_path / "embedded_reference.json"
    ref_file.write_text(json.dumps(reference), encoding="utf-8")
    t_ref = time.monotonic() - t0

    junit = tmp_path / "tier.xml"
    t1 = time.monotonic()
    r = _rig_vm("--timeout", str(VM_TIMEOUT_S), "--env", GUEST_NUMPY_ENV,
                "--env", f"{tier.EMBEDDED_REFERENCE_ENV}={ref_file}", "--",
                sys.executable, "-m", "pytest", "-m", "socketcan", "-p", "no:cacheprovider", TIER,
                "-v", "-rA", "--durations=0", f"--junitxml={junit}", f"--basetemp={tmp_path / 'guest'}",
                timeout=VM_TIMEOUT_S + 300)
    t_vm = time.monotonic() - t1
    out = r.stdout + r.stderr
    failures = out[out.find("= FAILURES ="):out.find("slowest durations")] if "= FAILURES =" in out else ""
    tail = (failures[-6000:] + "\n...\n" if failures else "") + "\n".join(out.splitlines()[-25:])
    assert r.returncode == 0, f"rig/vm exited {r.returncode}:\n{tail}"

    counts = summary_counts(r.stdout)
    assert counts.get("passed", 0) == len(expected) and set(counts) == {"passed"}, (counts, tail)
    results = junit_results(junit)
    assert sorted(results) == sorted(expected), (sorted(results), expected)
    assert all(v["outcome"] == "passed" for v in results.values()), results

    timings = {"embedded_reference_host_s": round(t_ref, 1), "rig_vm_total_s": round(t_vm, 1),
               "inner_tests_s": {k.split("::", 1)[1]: round(v["time_s"], 1) for k, v in results.items()},
               "load_average": os.getloadavg()}
    (tmp_path / "vm_tier_timings.json").write_text(json.dumps(timings, indent=1), encoding="utf-8")
    print(f"\nSocketCAN tier in rig/vm: {len(results)} tests passed; boot + tier {t_vm:.0f} s; "
          f"embedded reference on the host {t_ref:.1f} s; load average {os.getloadavg()[0]:.1f}")
    for name, s in timings["inner_tests_s"].items():
        print(f"  {s:7.1f} s  {name}")


@pytest.mark.parametrize("period_s", test_socketcan_tier.REALTIME_PERIODS_S)
def test_the_tiers_realtime_scenario_is_stable_offline_at_each_period_it_may_run_at(period_s, tmp_path):
    # The guest picks its real-time period from REALTIME_PERIODS_S by a step cost measured in the
    # session; whichever it picks, the loop it runs (with the DBC's quantization, as on the bus) must
    # not diverge and stay within a third of the path's 1.5 m lateral offset (offline 0.35-0.40 m;
    # at 0.2 s the quantized loop settles into a small limit cycle; periods of 0.25-0.6 s diverge
    # and so are not on the ladder). Runs here, on the host, where the tier is skipped.
    from hil.scenario import load_scenario
    from hil.sim.scenario_run import simulate_scenario

    tier = test_socketcan_tier
    f = tmp_path / "rt.toml"
    f.write_text(tier.realtime_toml(period_s), encoding="utf-8")
    sc = load_scenario(f)
    assert abs(sc.dt_s - period_s) <= 1e-12 * period_s
    m = simulate_scenario(sc, quantized=True).metrics[0]
    assert m.verdict in ("stable", "limit_cycle") and m.max_abs_ey_m < 1.5 / 3, m
