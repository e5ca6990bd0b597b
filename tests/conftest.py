"""Suite-wide pytest hooks.

``socketcan``-marked tests need real SocketCAN interfaces ``vcan0`` and ``vcan1``. This
project's machines have no CAN in their kernel, so there they run inside the throwaway VM:
``tests/test_vm_tier.py`` (marked ``vm``) boots ``rig/vm`` once and runs the whole tier in it,
and fails if the tier did not really run. Outside the VM, and on hosts without ``vcan0``/``vcan1``
up, the ``socketcan`` tests are skipped with a reason naming where they run; inside the VM
(``HIL_VM=1``, set by ``rig/vm``) or on a Linux host where ``rig/vcan-up`` created the
interfaces, they run.

Shared by the tests: the short lane change the log tests run (:func:`scenario_toml`, also a
fixture), and the check that ``hil check`` and ``summary.json`` agree on every metric of a run
folder (:func:`assert_hil_check_agrees_with_summary`; every ``hil run`` the suite makes calls it).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

#: The short single lane change (14 m, settle 0.2 s) of the log tests; ``{controller}`` and the rest appended.
_SHORT_LANE_CHANGE = """settle_s = 0.2
[path]
maneuver = "single_lane_change"
lead_in_m = 2.0
change_length_m = 8.0
run_out_m = 4.0
blend_m = 2.0
lane_offset_m = 0.5
[controller]
name = "{controller}"
"""


def scenario_toml(name: str, *, controller: str = "cdob_pid", tables: str = "") -> str:
    """The text of the log tests' short lane change named ``name``, with ``tables`` (TOML) appended."""
    return f'name = "{name}"\n' + _SHORT_LANE_CHANGE.format(controller=controller) + tables


@pytest.fixture(name="scenario_toml", scope="session")
def scenario_toml_fixture():
    """:func:`scenario_toml` as a fixture: ``scenario_toml(name, controller=..., tables=...)`` -> TOML text."""
    return scenario_toml


#: Run folders whose ``hil check`` metrics were compared with their ``summary.json``.
CHECKED_RUNS: list[Path] = []


def assert_hil_check_agrees_with_summary(run_dir: Path) -> None:
    """``hil check`` of ``run_dir`` measures every metric exactly as its ``summary.json`` states it.

    Both read the run's one :class:`hil.logs.metrics.RunMetrics`; this proves it for the folder: the
    same metric names, and equal values (``null`` for the same unmeasured ones).
    """
    from hil.cli.main import main

    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    work = run_dir.parent / f"{run_dir.name}.check"
    work.mkdir(exist_ok=True)
    budget = work / "budget.toml"
    budget.write_text("[limits]\nframes_total = { min = 0 }\n", encoding="utf-8")
    code = main(["check", str(run_dir), "--budget", str(budget), "--metrics-out", str(work / "metrics.json")])
    if not summary["metrics"]:  # a log nothing could be read from: hil check says so too (bad input)
        assert code == 2, f"hil check {run_dir} exited {code}, but summary.json has no metrics"
        CHECKED_RUNS.append(run_dir)
        return
    assert code in (0, 1, 3), f"hil check {run_dir} exited {code}"
    checked = json.loads((work / "metrics.json").read_text(encoding="utf-8"))
    stated = summary["metrics"]
    assert set(checked) == set(stated), sorted(set(checked) ^ set(stated))[:10]
    differ = {k: (checked[k], stated[k]) for k in checked if checked[k] != stated[k]
              and not (isinstance(checked[k], float) and isinstance(stated[k], float)
                       and math.isnan(checked[k]) and math.isnan(stated[k]))}
    assert not differ, f"hil check and summary.json disagree on {run_dir}: {differ}"
    CHECKED_RUNS.append(run_dir)


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if CHECKED_RUNS:
        terminalreporter.write_line(f"hil check == summary.json on every metric of {len(CHECKED_RUNS)} run folder(s)")

#: Why a ``socketcan`` test is skipped on a host without vcan0/vcan1.
SOCKETCAN_SKIP_REASON = "runs inside rig/vm (tests/test_vm_tier.py)"


def socketcan_here() -> bool:
    """Whether this process may run the ``socketcan`` tier: inside rig/vm, or vcan0 and vcan1 are up here."""
    if os.environ.get("HIL_VM") == "1":
        return True
    from hil.can.bus import DEFAULT_CHANNELS, socketcan_available

    return all(socketcan_available(ch) for ch in DEFAULT_CHANNELS)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip ``socketcan`` tests where there is no SocketCAN (never inside rig/vm)."""
    tier = [item for item in items if item.get_closest_marker("socketcan") is not None]
    if not tier or socketcan_here():
        return
    skip = pytest.mark.skip(reason=SOCKETCAN_SKIP_REASON)
    for item in tier:
        item.add_marker(skip)
