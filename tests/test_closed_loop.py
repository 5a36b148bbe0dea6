"""The noise-free peel-off run against MODEL.md's closed forms, and the MuJoCo replay check."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import coopctl
from coopctl import quat

F, D, A_F, DEPTH = 100.0, 100.0, 1e5, 0.01


@pytest.fixture(scope="module")
def run20(scenario):
    return jax.tree.map(np.asarray, coopctl.simulate(scenario, duration=20.0, noise=False))


def test_steady_cutting_speed_and_force_error(run20):
    v_ss = F / (D + A_F * DEPTH)
    late = run20.t > 15.0
    vx = run20.tool_twist_c[late, 0]
    np.testing.assert_allclose(vx.mean(), -v_ss, rtol=5e-3)
    err = run20.wrench_des_c[late, 0] - run20.wrench_env_c[late, 0]
    np.testing.assert_allclose(err.mean(), -F * D / (D + A_F * DEPTH), rtol=5e-3)


def test_depth_step_reaches_one_cm_without_overshoot(run20):
    y = run20.tool_pos_c[:, 1]
    i = np.searchsorted(run20.t, 1.5)
    assert abs(y[i] - 9.5e-3) < 0.2e-3
    assert y.max() <= 10.05e-3
    assert abs(y[run20.t > 10].mean() - DEPTH) < 0.1e-3


def test_internal_wrench_at_rounding_level(run20):
    assert run20.internal_force.max() < 1e-3
    assert run20.internal_torque.max() < 1e-3


def test_tool_yields_about_normal_under_cutting_torque(run20):
    # A_tau V d / kappa_t about the surface normal (y of {C}), MODEL.md "What to expect".
    v_ss = F / (D + A_F * DEPTH)
    want = 1e4 * v_ss * DEPTH / 45.0
    late = run20.t > 15.0
    rot = np.asarray(quat.error(jnp.asarray(run20.tool_quat_c[late]), jnp.array([1.0, 0, 0, 0])))
    np.testing.assert_allclose(np.abs(rot[:, 1]).mean(), want, rtol=0.03)


def test_logged_wrenches_replayed_in_mujoco_reproduce_the_object(scenario, run20):
    """Net wrench from the logged arm and environment wrenches, applied to a free body in MuJoCo's
    C engine (its own gravity, gyroscopic term and Euler integrator), tracks the object within 1 mm."""
    m = mujoco.MjModel.from_xml_path(str(coopctl.scenario.SCENE_DIRS[1] / "peel_off.xml"))
    m.opt.timestep = scenario.config.dt
    d = mujoco.MjData(m)
    body = m.body("object").id
    p = scenario.params
    steps = 5000
    d.qpos[:3] = run20.obj_pos[0]
    d.qpos[3:7] = run20.obj_quat[0]
    mujoco.mj_forward(m, d)
    rc = np.asarray(quat.to_matrix(jnp.asarray(p.surface_quat)))
    rot = np.asarray(quat.to_matrix(jnp.asarray(run20.obj_quat[:steps])))
    r = np.einsum("tij,nj->tni", rot, p.plant.grasp_pos)  # (T, N, 3) grasp offsets
    r_t = rot @ p.plant.tool_pos
    h = run20.arm_wrench[:steps].astype(np.float64)
    he = run20.wrench_env_c[:steps].astype(np.float64)
    he_w = np.concatenate([he[:, :3] @ rc.T, he[:, 3:] @ rc.T], 1)
    force = h[..., :3].sum(1) - he_w[:, :3]
    torque = (np.cross(r, h[..., :3]) + h[..., 3:]).sum(1) - (np.cross(r_t, he_w[:, :3]) + he_w[:, 3:])
    err = 0.0
    for k in range(steps):
        d.xfrc_applied[body, :3] = force[k]
        d.xfrc_applied[body, 3:] = torque[k]
        mujoco.mj_step(m, d)
        err = max(err, np.linalg.norm(d.xipos[body] - run20.obj_pos[k + 1]))
    assert err < 1e-3
    # and the object really moved (about 0.45 m in 5 s)
    assert np.linalg.norm(run20.obj_pos[steps] - run20.obj_pos[0]) > 0.3


def test_float64_matches_float32():
    with jax.enable_x64(True):
        sc = coopctl.load_scenario("peel_off")
        t64 = coopctl.simulate(sc, duration=2.0, noise=False)
        assert t64.tool_pos_c.dtype == jnp.float64
        y64 = np.asarray(t64.tool_pos_c)
    t32 = coopctl.simulate(coopctl.load_scenario("peel_off"), duration=2.0, noise=False)
    assert t32.tool_pos_c.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(t32.tool_pos_c), y64, atol=2e-5)


@pytest.mark.parametrize("n", [2, 4])
def test_any_number_of_grasps(tmp_path, n):
    from conftest import scenario_file

    sites = "\n".join(
        f'<site name="grasp{i + 1}" pos="{x} {y} 1" euler="0 0 {10 * i}"/>'
        for i, (x, y) in enumerate([(1, -1), (-2, -1), (1, 2), (-1, 2)][:n])
    )
    xml = f"""<mujoco><worldbody><site name="surface" pos="0 2 0"/>
      <body name="object" pos="2 -2 -2"><freejoint/><inertial pos="0 0 0" mass="10" diaginertia="8 8 8"/>
      {sites}<site name="tool" pos="-2 4 2"/></body></worldbody></mujoco>"""
    path = scenario_file(tmp_path, {"scene": {"grasps": [f"grasp{i + 1}" for i in range(n)]}}, mjcf=xml)
    sc = coopctl.load_scenario(path)
    assert sc.n_arms == n
    tr = coopctl.simulate(sc, duration=1.5, noise=False)
    assert tr.arm_wrench.shape == (1500, n, 6)
    assert float(tr.internal_force.max()) < 1e-3
    assert abs(float(tr.tool_pos_c[-1, 1]) - 9.5e-3) < 0.3e-3  # the same depth response
