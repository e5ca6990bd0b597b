"""``hil check``: budgets pass and fail as they say, exit codes 0/1/2/3, JUnit XML valid against the JUnit XSD."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import xmlschema

from hil.cli.main import main
from hil.errors import ConfigError
from hil.logs.budget import (EXIT_FAIL, EXIT_NOT_JUDGED, EXIT_PASS, Limit, check_budget, format_table, junit_xml,
                             load_budget, parse_budget)
from hil.rt.hostprobe import HostProbe
from hil.logs.synth import simulate_realtime_run

XSD = xmlschema.XMLSchema(Path(__file__).parent / "data" / "junit-10.xsd")

GATEWAY = """[gateway]
seed = 2
fwd = { kind = "uniform", min_s = 0.008, max_s = 0.012 }
"""


def _probe(p99: float) -> HostProbe:
    return HostProbe(1e-5, p99, p99, p99, 1000.0, 1.0, 0, "test")


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, scenario_toml):
    d = tmp_path_factory.mktemp("check")
    (d / "s.toml").write_text(scenario_toml("check_run", tables=GATEWAY))
    folder = d / "runs" / "check_run"
    folder.mkdir(parents=True)
    simulate_realtime_run(d / "s.toml", folder / "run.mcap", n_steps=800, plant_wake_max_s=100e-6,
                          host_probe={"wake_latency_p99_s": "0.0003", "wake_latency_max_s": "0.001"})
    return folder


def _budget(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_budget_file_forms_and_mistakes():
    b = parse_budget({"name": "x", "max_host_noise_p99_s": 0.002,
                      "limits": {"frames_lost": 0, "delay_fwd_p99_s": {"min": 0.009, "max": 0.013},
                                 "period_jitter_p99_s": {"TRACKING_STATE@plant": 1e-4}}})
    assert b.limits == {"frames_lost": Limit(max=0.0), "delay_fwd_p99_s": Limit(0.009, 0.013),
                        "period_jitter_p99_s.TRACKING_STATE@plant": Limit(max=1e-4)}
    for bad, msg in (({"limits": {}}, "at least one"), ({"limits": {"frames_lots": 0}}, "did you mean frames_lost"),
                     ({"limits": {"frames_lost": "0"}}, "must be a number"), ({"frames_lost": 0}, "unknown key"),
                     ({"limits": {"delay_fwd_p99_s": {"min": 2, "max": 1}}}, "min 2 > max 1"),
                     ({"max_host_noise_p99_s": -1, "limits": {"frames_lost": 0}}, "> 0")):
        with pytest.raises(ConfigError, match=msg):
            parse_budget(bad)


def test_checks_pass_fail_and_missing_as_the_limits_say():
    metrics = {"frames_lost": 0.0, "period_jitter_p99_s": 2e-4, "delay_fwd_p99_s": 0.0125, "deadline_misses": math.nan}
    r = check_budget(metrics, {"limits": {"frames_lost": 0, "period_jitter_p99_s": 1e-4,
                                          "delay_fwd_p99_s": {"min": 0.009, "max": 0.013}, "deadline_misses": 0}})
    status = {c.name: c.status for c in r.checks}
    assert status == {"frames_lost": "pass", "period_jitter_p99_s": "fail", "delay_fwd_p99_s": "pass",
                      "deadline_misses": "missing"}
    assert r.exit_code == EXIT_FAIL
    fail = next(c for c in r.checks if c.name == "period_jitter_p99_s")
    assert fail.message == "measured 200.0 µs > limit 100.0 µs"
    table = format_table(r)
    assert "period_jitter_p99_s" in table and "FAIL" in table and "MISSING" in table
    ok = check_budget(metrics, {"limits": {"frames_lost": 0, "delay_fwd_p99_s": {"min": 0.0125}}})
    assert ok.exit_code == EXIT_PASS  # bounds are inclusive


def test_a_noisier_host_than_the_budget_allows_is_not_judged():
    budget = {"max_host_noise_p99_s": 1e-3, "limits": {"frames_lost": 0}}
    assert check_budget({"frames_lost": 5.0}, budget, host_probe=_probe(2e-3)).exit_code == EXIT_NOT_JUDGED
    assert check_budget({"frames_lost": 5.0}, budget, host_probe=None).exit_code == EXIT_NOT_JUDGED
    assert check_budget({"frames_lost": 5.0}, budget, host_probe=_probe(5e-4)).exit_code == EXIT_FAIL
    r = check_budget({"frames_lost": 0.0}, budget, host_probe=_probe(2e-3))
    assert all(c.status == "skipped" for c in r.checks) and "host too noisy" in r.verdict()


def test_junit_xml_validates_and_carries_measured_vs_limit():
    metrics = {"frames_lost": 3.0, "max_abs_ey_m": 0.1}
    for r in (check_budget(metrics, {"limits": {"frames_lost": 0, "max_abs_ey_m": 0.2, "deadline_misses": 0}}),
              check_budget(metrics, {"max_host_noise_p99_s": 1e-3, "limits": {"frames_lost": 0}},
                           host_probe=_probe(1.0))):
        xml = junit_xml(r)
        XSD.validate(xml)
        tree = XSD.to_dict(xml)
        suite = tree["testsuite"][0]
        assert len(suite["testcase"]) == len(r.checks)
    bad = junit_xml(check_budget(metrics, {"limits": {"frames_lost": 0}}))
    assert "measured 3 &gt; limit 0" in bad and 'type="BudgetExceeded"' in bad
    assert not XSD.is_valid(bad.replace("<testcase name=", "<testcase nam="))  # the XSD does check


def test_cli_check_exit_codes_and_junit(run_folder, tmp_path, capsys):
    ok = _budget(tmp_path / "ok.toml", 'name = "ok"\n[limits]\nframes_lost = 0\ndelay_fwd_p99_s = { min = 0.008, max = 0.0121 }\n'
                 'wake_latency_max_s = 0.0002\ndeadline_misses = 0\nmax_abs_ey_m = 0.5\n')
    junit = tmp_path / "out" / "j.xml"
    assert main(["check", str(run_folder), "--budget", str(ok), "--junit", str(junit)]) == EXIT_PASS
    XSD.validate(str(junit))
    tight = _budget(tmp_path / "tight.toml", "[limits]\nwake_latency_max_s = 5e-5\nmax_abs_ey_diff_sim_m = 0.05\n")
    assert main(["check", str(run_folder / "run.mcap"), "--budget", str(tight), "--junit", str(junit)]) == EXIT_FAIL
    XSD.validate(str(junit))
    assert "wake_latency_max_s" in junit.read_text() and "&gt; limit 50.0 µs" in junit.read_text()
    noisy = _budget(tmp_path / "noisy.toml", "max_host_noise_p99_s = 0.0001\n[limits]\nframes_lost = 0\n")
    assert main(["check", str(run_folder), "--budget", str(noisy)]) == EXIT_NOT_JUDGED
    quiet = _budget(tmp_path / "quiet.toml", "max_host_noise_p99_s = 0.001\n[limits]\nframes_lost = 0\n")
    assert main(["check", str(run_folder), "--budget", str(quiet)]) == EXIT_PASS
    out = capsys.readouterr().out
    assert "NOT JUDGED: host too noisy" in out and "PASS: all 1 limits met" in out


def test_cli_check_bad_input_exit_2_one_line(run_folder, tmp_path, capsys):
    typo = _budget(tmp_path / "typo.toml", "[limits]\nframes_lots = 0\n")
    assert main(["check", str(run_folder), "--budget", str(typo)]) == 2
    assert main(["check", str(run_folder), "--budget", str(tmp_path / "none.toml")]) == 2
    broken = _budget(tmp_path / "broken.toml", "[limits\n")
    assert main(["check", str(run_folder), "--budget", str(broken)]) == 2
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((run_folder / "run.mcap").read_bytes()[:200])
    ok = _budget(tmp_path / "ok.toml", "[limits]\nframes_lost = 0\n")
    junit = tmp_path / "j.xml"
    assert main(["check", str(cut), "--budget", str(ok), "--junit", str(junit)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all("Traceback" not in e for e in err)
    assert "did you mean frames_lost" in err[0]
    XSD.validate(str(junit))  # CI still gets a report: one testcase with the reason as an <error>
    assert 'type="BadInput"' in junit.read_text() and 'errors="1"' in junit.read_text()


def test_load_budget_from_file(tmp_path):
    p = _budget(tmp_path / "b.toml", 'name = "nightly"\nmax_host_noise_p99_s = 0.002\n[limits]\n'
                '"period_jitter_p99_s.TRACKING_STATE@plant" = 2e-4\n')
    b = load_budget(p)
    assert b.name == "nightly" and b.max_host_noise_p99_s == 0.002 and b.source == str(p)
    assert list(b.limits) == ["period_jitter_p99_s.TRACKING_STATE@plant"]


# ------------------------------------------------------------------ budget mistakes are budget errors (exit 2, one line)

@pytest.mark.parametrize("limits,msg", [
    ("frames_lost = {}", "[limits].frames_lost: a range needs min, max or both"),
    ("delay_fwd_p99_s = { min = 0.095, mx = 0.106 }", "[limits].delay_fwd_p99_s: unknown key(s) mx; allowed: max, min"),
    ("delay_fwd_p99_s = { mn = 0.095, mx = 0.106 }", "unknown key(s) mn, mx; allowed: max, min"),
    ("frames_lost = { fwrd = 0 }", "does not name an item of frames_lost (fwd or back)"),
    ('"frames_lost.fwrd" = 0', "does not name an item of frames_lost"),
    ('"max_abs_ey_m.plant" = 0.2', "max_abs_ey_m has no per-item values"),
    ("frames = 3", "frames is per item only"),
    ('period_jitter_p99_s = { "TRACKING_STATE" = 1e-4 }', "MESSAGE@segment"),
    ("max_abs_ey_m = nan", "[limits].max_abs_ey_m must be finite, got nan"),
    ("max_abs_ey_m = true", "[limits].max_abs_ey_m must be a number, got True"),
    ("max_abs_ey_m = [0.1]", "[limits].max_abs_ey_m must be a number, got [0.1]"),
    ('max_abs_ey_m = { max = 1, min = 2 }', "min 2 > max 1"),
])
def test_budget_mistakes_exit_2_with_one_line(run_folder, tmp_path, capsys, limits, msg):
    b = _budget(tmp_path / "b.toml", f"[limits]\n{limits}\n")
    with pytest.raises(ConfigError, match=re.escape(msg)):
        load_budget(b)
    assert main(["check", str(run_folder), "--budget", str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0] and "MISSING" not in err[0]


def test_per_item_metrics_are_those_run_metrics_describes():
    # One definition: which metrics have items (and of what kind) comes from RunMetrics' fields.
    from hil.logs.budget import PER_ITEM

    assert PER_ITEM["frames_lost"] == "direction" and PER_ITEM["deadline_misses"] == "node"
    assert PER_ITEM["period_jitter_p99_s"] == "message@segment" and "period_jitter_p99_9_s" not in PER_ITEM
    assert PER_ITEM["frames_rejected"] == "node[.reason]" and PER_ITEM["frames"] == "segment"
    b = parse_budget({"limits": {"frames_rejected.ecu.bad_crc": 0, "frames_dropped_by_logger.plant": 0}})
    assert set(b.limits) == {"frames_rejected.ecu.bad_crc", "frames_dropped_by_logger.plant"}


def test_per_item_limits_in_every_form_parse_alike():
    a = parse_budget({"limits": {"frames_lost": {"fwd": 0, "back": {"max": 1}}, "deadline_misses.ecu": 0,
                                 "period_jitter_p99_s": {"TRACKING_STATE@plant": {"min": 0, "max": 1e-4}}}})
    assert a.limits == {"frames_lost.fwd": Limit(max=0.0), "frames_lost.back": Limit(max=1.0),
                        "deadline_misses.ecu": Limit(max=0.0),
                        "period_jitter_p99_s.TRACKING_STATE@plant": Limit(0.0, 1e-4)}


def test_junit_escapes_names_and_control_characters_and_validates():
    # A control character in a budget name made the XML not well-formed; XML specials must be escaped.
    budget = parse_budget({"name": "slc <nightly> & \"co\" \x1b[1m\x07", "limits": {"frames_lost": 0}})
    r = check_budget({"frames_lost": 2.0}, budget, run="run\x00<1>")
    xml = junit_xml(r)
    XSD.validate(xml)
    suite = XSD.to_dict(xml)["testsuite"][0]
    assert suite["@name"] == 'slc <nightly> & "co" \\x1b[1m\\x07'
    assert "\x1b" not in xml and "\x07" not in xml and "\x00" not in xml


def test_junit_files_validate_against_jenkins_junit10_xsd_and_testsuites_has_no_skipped(run_folder, tmp_path):
    noisy = _budget(tmp_path / "noisy.toml", "max_host_noise_p99_s = 0.0001\n[limits]\nframes_lost = 0\n")
    junit = tmp_path / "deep" / "er" / "j.xml"  # folders that do not exist yet
    assert main(["check", str(run_folder), "--budget", str(noisy), "--junit", str(junit)]) == EXIT_NOT_JUDGED
    XSD.validate(str(junit))
    text = junit.read_text()
    assert "<testsuites " in text and 'skipped="' not in text.split("<testsuite ")[0]
    assert 'skipped="1"' in text.split("<testsuite ")[1].split(">")[0]


def test_units_are_formatted_by_the_longest_suffix_everywhere():
    from hil.logs.report import format_value as report_format
    from hil.logs.units import format_value

    assert format_value("max_steer_rate_rad_s", 1.0) == "1.0000 rad/s" == report_format("max_steer_rate_rad_s", 1.0)
    assert format_value("delay_fwd_p99_s", 0.5) == "500.000 ms" and format_value("max_abs_ey_m", 0.1537) == "153.700 mm"
    assert format_value("max_abs_steer_rad", 0.012) == "12.000 mrad" and format_value("frames_lost", 3.0) == "3"
    r = check_budget({"max_steer_rate_rad_s": 1.0}, {"limits": {"max_steer_rate_rad_s": 0.5}})
    assert r.checks[0].message == "measured 1.0000 rad/s > limit 0.5000 rad/s"
    assert "1.0000 rad/s" in format_table(r) and "limit 0.5000 rad/s" in junit_xml(r)


def test_assert_budget_creates_the_junit_folders(tmp_path, monkeypatch):
    from hil.pytest_plugin import HilRun, assert_budget

    monkeypatch.chdir(tmp_path)
    run = HilRun(name="r", mode="lockstep", metrics={"frames_lost": 0.0})
    assert_budget(run, {"limits": {"frames_lost": 0}}, junit="out/hil-budget.xml")
    XSD.validate(str(tmp_path / "out" / "hil-budget.xml"))
