"""Claims about the one scenario validator, the one TOML table dialect, the run plan and the controller registry."""

import math

import pytest

from hil.can.enums import ControllerMode
from hil.cli.main import main
from hil.control.factory import make_controller
from hil.control.registry import CONTROLLER_LABELS, CONTROLLER_NAMES, CONTROLLERS, controller_info
from hil.errors import ConfigError, PathError
from hil.paths import path_from_spec
from hil.scenario import GatewayConfig, load_scenario, parse_scenario, plan_run, run_steps
from hil.scenario.plan import MAX_STEPS
from hil.toml_table import Table, shown

BASE = {"name": "t", "path": {"maneuver": "single_lane_change"}}


def scenario(**tables):
    return parse_scenario({**BASE, **tables})


# -- one validator for every table --------------------------------------------------------------------


@pytest.mark.parametrize("table", ["plant", "ecu", "rig", "gateway", "vehicle", "controller", "delay", "steering"])
def test_an_unknown_key_in_any_table_is_an_error_naming_file_table_and_key(table):
    with pytest.raises(ConfigError, match=rf"^s\.toml: \[{table}\]: unknown key\(s\) typo_key; allowed: "):
        parse_scenario({**BASE, table: {"typo_key": 1}}, source="s.toml")


def test_an_unknown_top_level_table_is_an_error():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) budget"):
        scenario(budget={"x": 1})


def test_hil_sim_and_hil_run_reject_the_same_scenario_with_the_same_line(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text('name = "s"\n[path]\nmaneuver = "single_lane_change"\n[plant]\ncommand_timeout = 0.1\n')
    lines = []
    for argv in (["sim", str(f)], ["run", str(f), "--out", str(tmp_path / "runs")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        lines.append(err.split("error: ", 1)[-1])
    assert lines[0] == lines[1] and "[plant]: unknown key(s) command_timeout" in lines[0]
    assert not (tmp_path / "runs").exists()  # nothing started, nothing written


def test_the_same_mistake_reads_the_same_in_every_dialect():
    # a boolean where a number belongs: scenario table, paths table, bare Table
    msgs = []
    for build in (
        lambda: scenario(vehicle={"speed_mps": True}),
        lambda: path_from_spec({"maneuver": "single_lane_change", "lane_offset_m": True}),
        lambda: Table({"x": True}, "w").number("x"),
    ):
        with pytest.raises((ConfigError, PathError)) as info:
            build()
        msgs.append(str(info.value).rsplit(" must ", 1)[1])
    assert msgs == ["be a number, got True"] * 3


def test_shown_values_are_escaped_and_cut():
    s = shown("a\x1b[2Jb" + "x" * 500)
    assert "\x1b" not in s and len(s) <= 60 and s.endswith("...")


def test_a_name_must_be_a_plain_file_name():
    for bad in ("../victim", "a/b", ".hidden", ""):
        with pytest.raises(ConfigError, match="plain file name"):
            scenario(name=bad)


def test_delay_given_once_is_one_gateway_model_per_direction():
    sc = scenario(delay={"fwd_s": 0.1})
    assert sc.gateway == GatewayConfig.constant(0.1, 0.0) and sc.delay_fwd_s == 0.1
    sc = scenario(gateway={"fwd": {"kind": "uniform", "min_s": 0.05, "max_s": 0.15}})
    assert sc.gateway.fwd.kind == "uniform" and sc.delay_fwd_s == pytest.approx(0.1)


# -- the run plan -------------------------------------------------------------------------------------


def test_the_plan_resolves_duration_steps_and_delay_steps_once():
    sc = scenario(delay={"fwd_s": 0.1, "back_s": 0.02})
    plan = plan_run(sc)
    path = plan.path
    assert plan.duration_s == pytest.approx(path.length_m / sc.speed_mps + sc.settle_s, rel=1e-15)
    assert plan.n_steps == run_steps(plan.duration_s, sc.dt_s) == math.ceil(round(plan.duration_s / sc.dt_s, 6))
    assert (plan.fwd_delay_steps, plan.back_delay_steps, plan.round_trip_delay_steps) == (100, 20, 120)
    assert plan_run(scenario(rig={"duration_s": 2.0})).n_steps == 2000
    assert plan_run(sc, duration_s=1.0).n_steps == 1000  # the command line wins
    jitter = plan_run(scenario(gateway={"fwd": {"kind": "uniform", "min_s": 0.05, "max_s": 0.15}}))
    assert jitter.fwd_delay_steps == 100  # the model's midpoint


@pytest.mark.parametrize(
    "kw, tables, match",
    [
        ({"duration_s": 0.1}, {"delay": {"fwd_s": 0.2}}, "does not fit"),
        ({}, {"vehicle": {"speed_mps": 1e-6}}, "at most 3600 s"),
        ({"duration_s": 3000.0}, {"controller": {"rate_hz": 20000.0}}, f"at most {MAX_STEPS}"),
        ({"duration_s": -1.0}, {}, "duration must be > 0"),
        ({"clock": "wall"}, {}, "clock must be one of realtime, lockstep"),
        ({}, {"controller": {"rate_hz": 1e9}}, r"rate_hz must be <= 20000"),
        ({}, {"delay": {"fwd_s": 1e6}}, r"fwd_s must be <= 60"),
    ],
)
def test_impossible_runs_are_refused_at_the_edge(kw, tables, match):
    with pytest.raises(ConfigError, match=match):
        plan_run(scenario(**tables), **kw)


def test_every_shipped_scenario_plans():
    from pathlib import Path

    for f in sorted((Path(__file__).resolve().parents[1] / "rig" / "scenarios").glob("*.toml")):
        plan = plan_run(load_scenario(f))
        assert plan.n_steps > 0 and plan.warnings == (), f


# -- the controller registry --------------------------------------------------------------------------


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_registered_controller_builds_has_a_label_and_a_can_mode(name):
    info = controller_info(name)
    assert CONTROLLER_LABELS[name] == info.label and info.help
    assert ControllerMode[info.mode] != ControllerMode.FAILSAFE
    ctrl = make_controller(name, speed_mps=10.0, known_delay_steps=5)
    assert float(ctrl.update(0.0, 0.0)) == 0.0  # at rest on the path: no steering


def test_modes_are_distinct_and_names_are_the_table():
    assert len({c.mode for c in CONTROLLERS.values()}) == len(CONTROLLERS)
    assert CONTROLLER_NAMES == tuple(CONTROLLERS)
    with pytest.raises(ConfigError, match="unknown controller 'lqr'; choose one of"):
        controller_info("lqr")
