"""docker-compose.yml and docker/Dockerfile: the rig as one container per process on the host's vcan.

Docker does not run on this project's machines, so the file is checked statically: it parses,
every rig process (logger, gateway, plant, ECU) is a service on the host's network sharing the
runs/ volume and the scenario files, every service's command is a valid ``hil`` invocation (the
argument parser ``hil`` itself uses accepts it, and it names the subcommand the service is for),
the buses are the rig's SocketCAN segments, the referenced scenario exists and validates, and the
start frames the ``start`` service plays are frames the plant and the ECU accept. The same
commands run for real inside rig/vm in the SocketCAN tier (tests/test_socketcan_tier.py), there
started by ``hil run``.
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path, PurePosixPath

import pytest
import yaml

from hil.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
#: The rig's processes and the ``hil`` subcommand each service must run.
RIG_SERVICES = {"logger": "log", "gateway": "gateway", "plant": "plant", "ecu": "ecu"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))


def interpolate(text: str, env: dict[str, str] | None = None) -> str:
    """Compose's ``${NAME}`` / ``${NAME:-default}`` substitution (``$$`` is a literal ``$``).

    Every variable the file uses must have a default, so ``docker compose up`` works with an empty
    environment; a variable without one is an error here.
    """
    env = {} if env is None else env

    def sub(m: re.Match) -> str:
        name, default = m.group(1), m.group(2)
        if name in env:
            return env[name]
        assert default is not None, f"${{{name}}} has no default in {COMPOSE.name}"
        return default

    return _VAR.sub(sub, text).replace("$$", "$")


def argv_of(service: dict, env: dict[str, str] | None = None) -> list[str]:
    cmd = service["command"]
    words = shlex.split(cmd) if isinstance(cmd, str) else [str(w) for w in cmd]
    return [interpolate(w, env) for w in words]


def host_path(service: dict, container_path: str) -> Path:
    """The host file behind a container path, through the service's bind mounts (``./x:/y[:ro]``)."""
    target = PurePosixPath(container_path)
    best = None
    for vol in service.get("volumes", []):
        src, dst = vol.split(":")[:2]
        dst = PurePosixPath(dst)
        if src.startswith(".") and (target == dst or dst in target.parents):
            if best is None or len(dst.parts) > len(best[1].parts):
                best = (src, dst)
    assert best is not None, f"{container_path} is on no bind mount of the service"
    return (ROOT / best[0] / target.relative_to(best[1])).resolve()


def parse(argv: list[str]):
    assert argv[0] == "hil", f"not a hil invocation: {argv}"
    try:
        return build_parser().parse_args(argv[1:])
    except SystemExit as exc:  # argparse's way of rejecting a command line
        pytest.fail(f"hil rejects {shlex.join(argv)} (exit {exc.code})")


def test_the_file_has_one_service_per_rig_process_on_the_host_network(compose):
    services = compose["services"]
    assert set(RIG_SERVICES) <= set(services)
    for name, svc in services.items():
        assert svc["network_mode"] == "host", name  # the host's vcan0/vcan1
        assert svc["image"] == "hil-rig:latest" and svc["build"]["dockerfile"] == "docker/Dockerfile", name
        assert (ROOT / svc["build"]["context"] / svc["build"]["dockerfile"]).is_file()
        mounts = {v.split(":")[1]: v.split(":")[0] for v in svc["volumes"]}
        assert mounts["/runs"] == "./runs" and mounts["/scenarios"] == "./rig/scenarios", name
        assert svc["stop_signal"] in ("SIGINT", "SIGTERM")  # both end every hil process cleanly
    # the extra service is a one-shot outside `docker compose up`
    assert services["start"]["profiles"] == ["control"]


@pytest.mark.parametrize("env", [{}, {"HIL_SCENARIO": "slc_cdob_pid_0p1.toml", "HIL_RUN": "slc"}],
                         ids=["defaults", "chosen"])
def test_every_service_command_is_a_valid_hil_invocation_on_the_rigs_segments(compose, env):
    from hil.scenario import load_scenario, plan_run

    services = compose["services"]
    args = {name: parse(argv_of(svc, env)) for name, svc in services.items()}
    for name, command in RIG_SERVICES.items():
        assert args[name].command == command, name
    # the topology: ECU segment vcan0, plant segment vcan1, all SocketCAN
    assert args["logger"].bus == ["ecu=socketcan:vcan0", "plant=socketcan:vcan1"]
    assert (args["gateway"].bus, args["gateway"].bus_plant) == ("socketcan:vcan0", "socketcan:vcan1")
    assert args["plant"].bus == "socketcan:vcan1" and args["ecu"].bus == "socketcan:vcan0"
    assert args["start"].command == "replay" and sorted(args["start"].bus) == ["ecu=socketcan:vcan0",
                                                                               "plant=socketcan:vcan1"]
    # one scenario file for all, existing on the host and valid; one run folder on the shared volume
    files = {str(args[n].scenario) for n in ("logger", "gateway", "plant", "ecu")}
    assert len(files) == 1
    scenario_file = host_path(services["plant"], files.pop())
    assert scenario_file.parent == ROOT / "rig" / "scenarios" and scenario_file.is_file()
    assert scenario_file.name == env.get("HIL_SCENARIO", "smoke.toml")
    sc = load_scenario(scenario_file)
    assert plan_run(sc).warnings == ()
    run = f"/runs/{env.get('HIL_RUN', 'compose')}"
    assert str(args["logger"].out) == f"{run}/run.mcap"
    for n in ("gateway", "plant", "ecu"):
        assert str(args[n].stats_out) == f"{run}/nodes/{n}.json"
    # the nodes send their loop timing to the logger's fixed address
    assert {args[n].timing_to for n in ("gateway", "plant", "ecu")} == {args["logger"].timing}


def test_the_start_service_plays_a_start_the_plant_and_the_ecu_accept(compose):
    # The frames the start service replays, read by hil's own candump reader, handed to a plant and
    # an ECU without a run id (as compose starts them): both go from READY to RUNNING.
    from hil.logs.readers import open_log
    from hil.rig import EcuNode, PlantNode
    from hil.scenario import load_scenario, plan_run

    svc = compose["services"]["start"]
    log = host_path(svc, argv_of(svc)[2])
    with open_log(log) as reader:
        frames = list(reader)
        assert reader.stats.notes(log) == []  # every line a frame
    by_segment = {f.segment: f.message for f in frames}
    assert set(by_segment) == {"ecu", "plant"} and len(frames) == 2
    sc = load_scenario(ROOT / "rig" / "scenarios" / "smoke.toml")
    for node, segment in ((PlantNode.from_plan(plan_run(sc)), "plant"), (EcuNode.from_plan(plan_run(sc)), "ecu")):
        assert not node.running
        node.on_frame(by_segment[segment], 0.0)
        assert node.running and node.stats.frames_rejected == 0, segment


def test_the_image_is_python_3_11_slim_with_the_project_pip_installed():
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text(encoding="utf-8")
    steps = [ln.strip() for ln in dockerfile.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert steps[0] == "FROM python:3.11-slim"
    assert any(s.startswith("RUN pip install --no-cache-dir .") for s in steps)
    # what pip install . needs is copied: the metadata, the package (with its DBC data) and the readme
    copied = {w for s in steps if s.startswith("COPY") for w in s.split()[1:-1]}
    assert {"pyproject.toml", "README.md", "hil"} <= copied
    for path in copied:
        assert (ROOT / path).exists(), path
    # the build context filter excludes everything but what is copied
    rules = [ln.strip() for ln in (ROOT / "docker" / "Dockerfile.dockerignore").read_text(encoding="utf-8").splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    assert rules[0] == "*"
    kept = {r[1:].rstrip("/") for r in rules if r.startswith("!")}
    assert kept == copied


def test_the_documented_prerequisites_are_in_the_file_and_in_docs():
    text = COMPOSE.read_text(encoding="utf-8")
    assert "rig/vcan-up" in text and "docs/compose.md" in text
    doc = (ROOT / "docs" / "compose.md").read_text(encoding="utf-8")
    for needed in ("rig/vcan-up", "network_mode: host", "docker compose run --rm start", "vcan"):
        assert needed in doc, needed
    assert os.path.exists(ROOT / "rig" / "vcan-up")
