"""Scenario loading: geometry from the MJCF, and one clear message per bad input."""

import numpy as np
import pytest

import coopctl
from conftest import DELETE, scenario_file
from coopctl import ConfigError

XML = """<mujoco><worldbody><site name="surface" pos="0 2 0"/>
  <body name="object" pos="2 -2 -2"><freejoint/>{inertial}
  <site name="grasp1" pos="1 -1 1"/><site name="grasp2" pos="{g2}"/><site name="grasp3" pos="-2 -1 1"/>
  <site name="tool" pos="-2 4 2"/></body></worldbody></mujoco>"""


def xml(inertial='<inertial pos="0 0 0" mass="10" diaginertia="8 8 8"/>', g2="1 2 1"):
    return XML.format(inertial=inertial, g2=g2)


def test_geometry_comes_from_the_mjcf(scenario):
    p = scenario.params
    np.testing.assert_allclose(p.plant.grasp_pos, [[1, -1, 1], [1, 2, 1], [-2, -1, 1]])
    np.testing.assert_allclose(p.plant.tool_pos, [-2, 4, 2])
    np.testing.assert_allclose(p.init.pos, [2, -2, -2])
    np.testing.assert_allclose(p.surface_pos, [0, 2, 0])
    assert float(p.plant.mass) == 10.0
    np.testing.assert_allclose(p.plant.inertia, 8 * np.eye(3))
    # grasp 2: 40 degrees about z
    np.testing.assert_allclose(p.plant.grasp_quat[1], [np.cos(np.radians(20)), 0, 0, np.sin(np.radians(20))], atol=1e-12)
    # the tool starts at the origin of {C}
    np.testing.assert_allclose(p.plan.pos, [0, 0.01, 0], atol=1e-12)
    assert scenario.grasps == ("grasp1", "grasp2", "grasp3")


def test_com_offset_moves_frames_to_the_com(tmp_path):
    path = scenario_file(tmp_path, mjcf=xml('<inertial pos="0.5 0 0" mass="10" diaginertia="8 8 8"/>'))
    sc = coopctl.load_scenario(path)
    np.testing.assert_allclose(sc.params.plant.grasp_pos[0], [0.5, -1, 1])
    np.testing.assert_allclose(sc.params.init.pos, [2.5, -2, -2])


def problems(path):
    with pytest.raises(ConfigError) as e:
        coopctl.load_scenario(path)
    return e.value.problems


@pytest.mark.parametrize(
    "edits, field, words",
    [
        ({"gains": {"M": [20, 0, 20, 5, 5, 5]}}, "gains.M", "> 0"),
        ({"gains": {"D": [100, 126, -1, 30, 30, 30]}}, "gains.D", "> 0"),
        ({"gains": {"K": [0, 200, 0, 45, 45]}}, "gains.K", "list of 6"),
        ({"gains": {"Q": [1, 1, 1, 1, 1, 1]}}, "gains.Q", "unknown field"),
        ({"gains": DELETE}, "gains", "missing section"),
        ({"arms": {"kappa": DELETE}}, "arms.kappa", "missing field"),
        ({"arms": {"m": -1.0}}, "arms.m", "positive"),
        ({"arms": {"k": [[1, 1, 1], [1, 1, 1]]}}, "arms.k", "one entry per arm"),
        ({"schedule": {"selection": [0, 1, 0, 1, 1, 2]}}, "schedule.selection", "0/1"),
        ({"schedule": {"selection": [0, 1, 0, 1, 1]}}, "schedule.selection", "0/1"),
        ({"schedule": {"tau_h": 0.0}}, "schedule.tau_h", "positive"),
        ({"sim": {"dt": "fast"}}, "sim.dt", "number"),
        ({"sim": {"feedback": "open"}}, "sim.feedback", "one of"),
        ({"environment": {"model": "glue"}}, "environment.model", "one of"),
        ({"environment": {"model": "wall", "k_w": -1.0}}, "environment.k_w", ">= 0"),
        ({"environment": {"model": "wall", "v_s": 0.0}}, "environment.v_s", "positive"),
        ({"environment": {"model": "wall", "v_s": 1e-20}}, "environment.v_s", ">= 1e-06"),
        ({"noise": {"sample_time": 0.0015}}, "noise.sample_time", "multiple of sim.dt"),
        ({"bogus": {"x": 1}}, "bogus", "unknown section"),
        ({"scene": {"grasps": ["grasp1"]}}, "scene.grasps", "at least 2"),
        ({"scene": {"grasps": ["grasp1", "grasp9"]}}, "scene.grasps", "grasp9"),
        ({"scene": {"tool": "nozzle"}}, "scene.tool", "nozzle"),
        ({"scene": {"mjcf": "missing.xml"}}, "scene.mjcf", "no such file"),
        ({"model": {"mass": -3.0}}, "model.mass", "positive"),
    ],
)
def test_bad_scenario_names_file_and_field(tmp_path, edits, field, words):
    path = scenario_file(tmp_path, edits)
    got = problems(path)
    assert any(f == str(path) and k == field and words in m for f, k, m in got), got


def test_every_problem_is_reported_at_once(tmp_path):
    path = scenario_file(tmp_path, {"gains": {"M": [0] * 6}, "sim": {"dt": -1.0}, "extra": {"a": 1}})
    fields = {k for _, k, _ in problems(path)}
    assert {"sim.dt", "extra"} <= fields


@pytest.mark.parametrize(
    "inertial, words",
    [
        ('<inertial pos="0 0 0" mass="0" diaginertia="8 8 8"/>', "mass"),
        ('<inertial pos="0 0 0" mass="10" diaginertia="8 -8 8"/>', "inertia"),
        ('<inertial pos="0 0 0" mass="10" fullinertia="1 1 1 2 0 0"/>', "inertia"),
    ],
)
def test_bad_mass_or_inertia(tmp_path, inertial, words):
    path = scenario_file(tmp_path, mjcf=xml(inertial))
    got = problems(path)
    assert any(k in ("scene.mjcf", "scene.object") and words in m.lower() for _, k, m in got), got


def test_coincident_grasps_are_singular(tmp_path):
    path = scenario_file(tmp_path, mjcf=xml(g2="1 -1 1"))
    assert any(k == "scene.grasps" and "coincide" in m for _, k, m in problems(path))


def test_unreadable_files(tmp_path):
    bad = tmp_path / "bytes.toml"
    bad.write_bytes(b"\xff\xfe[scene]\n")
    assert "UTF-8" in problems(bad)[0][2]
    bad.write_text("[scene\nmjcf = 1")
    assert "TOML" in problems(bad)[0][2]
    bad.write_text("")
    assert {"scene", "arms", "gains"} <= {k for _, k, _ in problems(bad)}
    assert "bundled" in problems(tmp_path / "nope.toml")[0][2]


def test_extends_merges_tables_and_keeps_the_base_scene(tmp_path):
    child = tmp_path / "child.toml"
    child.write_text('extends = "peel_off"\n[schedule]\nforce = 50.0\n')
    sc = coopctl.load_scenario(child)
    assert float(sc.params.plan.force) == 50.0
    assert float(sc.params.plan.pass_length) == 2.0  # the base's
    np.testing.assert_allclose(sc.params.plan.selection, [0, 1, 0, 1, 1, 1])
    assert sc.n_arms == 3
    loop = tmp_path / "loop.toml"
    loop.write_text('extends = "loop.toml"\n')
    assert "extends itself" in problems(loop)[0][2]
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "peel_off"\n[schedule]\nforce = -1.0\n')
    assert any(k == "schedule.force" for _, k, _ in problems(bad))


# ------------------------------------------------------------- values checked as a study's are (issue 36, defect 3)


@pytest.mark.parametrize("settle", [200.0, 250.0, 199.9999])
def test_metrics_settle_must_leave_a_step_to_measure(tmp_path, settle):
    """A settle that rounds to the whole duration left study metrics of exactly 0; now refused."""
    got = problems(scenario_file(tmp_path, {"metrics": {"settle": settle}}))
    assert any(k == "metrics.settle" and "[0, 200) s" in m for _, k, m in got), got


def test_metrics_settle_below_the_duration_loads(tmp_path):
    sc = coopctl.load_scenario(scenario_file(tmp_path, {"metrics": {"settle": 199.0}}))
    assert sc.metrics == (199.0, 1e3)


@pytest.mark.parametrize(
    "inertial, words",
    [
        ('<inertial pos="0 0 0" mass="1e308" diaginertia="8 8 8"/>', "mass"),
        ('<inertial pos="0 0 0" mass="2e6" diaginertia="8 8 8"/>', "mass"),
        ('<inertial pos="0 0 0" mass="10" diaginertia="1e308 1e308 1e308"/>', "inertia"),
    ],
)
def test_huge_mass_or_inertia_in_the_mjcf_is_refused(tmp_path, inertial, words):
    got = problems(scenario_file(tmp_path, mjcf=xml(inertial)))
    assert any(k == "scene.object" and words in m and "1e+06" in m for _, k, m in got), got


def test_huge_arm_or_model_mass_is_refused(tmp_path):
    got = problems(scenario_file(tmp_path, {"arms": {"m": 1e7}, "model": {"mass": 1e7, "inertia": [1e7, 1, 1]}}))
    assert {"arms.m", "model.mass", "model.inertia"} <= {k for _, k, _ in got}, got


@pytest.mark.parametrize("x64", [False, True])
@pytest.mark.parametrize("name, value", [("mass_scale", 1e308), ("inertia_scale", 1e308), ("arm_M_scale", 1e300),
                                         ("arm_D_scale", 1e308), ("A_f_scale", 1e308)])
def test_huge_perturb_scale_is_refused(tmp_path, x64, name, value):
    """What falsify's worst.toml carries: 1e308 loaded and diverged at t = 0; now refused by name,
    in float32 (outside its range) and float64 (an overflow or a body beyond the bounds)."""
    import jax

    path = scenario_file(tmp_path, {"perturb": {name: value}})
    with jax.enable_x64(x64):
        got = problems(path)
    assert any(k == f"perturb.{name}" for _, k, _ in got), got


def test_a_moderate_perturbation_still_loads(tmp_path):
    sc = coopctl.load_scenario(scenario_file(tmp_path, {"perturb": {"mass_scale": 1.5, "arm_M_scale": 2.0}}))
    assert float(sc.params.plant.mass) == 15.0 and float(sc.params.model.mass) == 10.0
