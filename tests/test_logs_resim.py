"""``hil resim``: the run's own controller reproduces the recorded commands; a changed gain does not.

Both runs are deterministic (lockstep, and the nodes in simulated real time).
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.can.codec import load_dbc, quantization_step
from hil.cli.main import main
from hil.errors import ConfigError
from hil.logs.resim import parse_gains, resimulate
from hil.logs.synth import lockstep_run_mcap, simulate_realtime_run

DELAY = "[delay]\nfwd_s = 0.02\n"
# Half a DELTA_F step: the recorded command is the controller's output rounded to the DBC's
# 1e-5 rad per bit, so |recorded - resim| <= q / 2 for the same controller.
Q_HALF = quantization_step(load_dbc().get_message_by_name("STEERING_CMD"), "DELTA_F") / 2


@pytest.fixture(scope="module", params=["cdob_pid", "pid"])
def lockstep_log(request, tmp_path_factory, scenario_toml):
    d = tmp_path_factory.mktemp("resim")
    (d / "s.toml").write_text(scenario_toml("resim_run", controller=request.param, tables=DELAY))
    res, path = lockstep_run_mcap(d / "s.toml", d / "run.mcap", n_steps=900)
    return res, path


def test_same_controller_reproduces_every_command(lockstep_log):
    res, path = lockstep_log
    r = resimulate(path)
    assert r.commands == res.n_steps and r.reconstructed_steps == 0 and r.duplicates == 0
    assert r.max_abs_diff_rad <= Q_HALF + 1e-12
    assert r.quantized_mismatches == 0 and not r.diverged
    # the commands re-simulated are the ECU's own (before the bus), float for float
    assert np.array_equal(r.resim_rad, res.steer_rad)


def test_a_changed_gain_diverges_and_says_where(lockstep_log):
    res, path = lockstep_log
    base = resimulate(path).gains
    r = resimulate(path, gains={"kp": base["kp"] * 1.5})
    assert r.diverged and r.max_abs_diff_rad > 100 * Q_HALF
    d = r.first_divergence
    assert d["ecu_step"] == int(np.flatnonzero(np.abs(r.recorded_rad - r.resim_rad) > r.tolerance_rad)[0])
    assert abs(d["recorded_rad"] - d["resim_rad"]) > r.tolerance_rad


def test_another_controller_diverges(tmp_path, scenario_toml):
    (tmp_path / "s.toml").write_text(scenario_toml("resim_run", tables=DELAY))
    _, path = lockstep_run_mcap(tmp_path / "s.toml", tmp_path / "run.mcap", n_steps=700)
    assert resimulate(path, controller="pid").diverged


def test_resim_of_a_realtime_run_with_jittered_inputs(tmp_path, scenario_toml):
    # Inputs arrive at jittered times and the ECU holds e_y between them; matching by STEP
    # still gives every command its input, so the same controller reproduces the run.
    (tmp_path / "s.toml").write_text(scenario_toml("resim_run", tables=DELAY).replace(
        "[delay]\nfwd_s = 0.02", '[gateway]\nseed = 4\nback = { kind = "uniform", min_s = 0.0002, max_s = 0.0015 }'))
    simulate_realtime_run(tmp_path / "s.toml", tmp_path / "run.mcap", n_steps=800, ecu_wake_max_s=300e-6)
    r = resimulate(tmp_path / "run.mcap")
    assert r.commands == 800 and not r.diverged and r.quantized_mismatches == 0


def test_cli_resim_exit_codes(lockstep_log, capsys, tmp_path):
    _, path = lockstep_log
    assert main(["resim", str(path)]) == 0
    assert "no divergence" in capsys.readouterr().out
    assert main(["resim", str(path), "--gain", "kp=0.05,kd=0.01", "--out", str(tmp_path / "d.csv")]) == 1
    assert "first divergence" in capsys.readouterr().out
    assert (tmp_path / "d.csv").read_text().startswith("ecu_step,t_s,e_y_m,rho_1pm,recorded_rad,resim_rad,diff_rad")
    assert main(["resim", str(path), "--controller", "nope"]) == 2
    assert main(["resim", str(path), "--segment", "nope"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err


def test_gain_parsing():
    assert parse_gains("kp=1.5, KI=0.2") == {"kp": 1.5, "ki": 0.2}
    for bad in ("kp", "kq=1", "kp=-1", "kp=1,kp=2", "kd=x"):
        with pytest.raises(ConfigError):
            parse_gains(bad)
