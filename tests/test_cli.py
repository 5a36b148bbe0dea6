"""`coopctl simulate` end to end on a short horizon, and its bad-input errors."""

import subprocess
import sys

import numpy as np
from click.testing import CliRunner

from conftest import scenario_file
from coopctl.cli import main

FIELDS = {
    "t", "tool_pos_c", "tool_quat_c", "tool_twist_c", "wrench_env_c", "wrench_env_meas_c",
    "wrench_des_c", "arm_wrench", "internal_force", "internal_torque", "obj_pos", "obj_quat",
    "obj_twist", "phase", "arm_error", "joint_pos", "joint_torque", "tool_pos_des_c", "tool_quat_des_c",
    "selection",
}


def test_simulate_writes_npz_figures_and_summary(tmp_path):
    out = tmp_path / "run.npz"
    res = CliRunner().invoke(main, ["simulate", "--duration", "0.3", "--seed", "2", "--out", str(out),
                                    "--plots", str(tmp_path / "figs")])
    assert res.exit_code == 0, res.output
    with np.load(out) as z:
        assert set(z.files) == FIELDS
        assert z["arm_wrench"].shape == (300, 3, 6)
        assert z["t"][1] == np.float32(0.001)
    figs = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert figs[:2] == ["fig07_depth.png", "fig08_depth_error.png"] and "fig14_path_xz.png" in figs
    assert (tmp_path / "figs" / "summary.json").is_file()
    assert "rms_force_error" in res.output and "max_internal_force" in res.output
    assert not list(tmp_path.glob(".*.tmp"))


def test_bad_scenario_exits_2_with_message_and_no_output(tmp_path):
    path = scenario_file(tmp_path, {"gains": {"D": [100, 0, 100, 30, 30, 30]}})
    out = tmp_path / "run.npz"
    res = CliRunner().invoke(main, ["simulate", str(path), "--duration", "0.1", "--out", str(out)])
    assert res.exit_code == 2
    assert "gains.D" in res.output and str(path) in res.output
    assert "Traceback" not in res.output
    assert not out.exists()


def test_bad_options_exit_2(tmp_path):
    r = CliRunner().invoke(main, ["simulate", "--duration", "-1"])
    assert r.exit_code == 2 and "--duration" in r.output
    r = CliRunner().invoke(main, ["simulate", "no_such_scene"])
    assert r.exit_code == 2 and "no_such_scene" in r.output


def test_console_script_runs(tmp_path):
    exe = [sys.executable, "-m", "coopctl", "simulate", "--no-noise", "--duration", "0.05",
           "--out", str(tmp_path / "r.npz"), "--no-plots"]
    res = subprocess.run(exe, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "r.npz").is_file()
