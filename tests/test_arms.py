"""The articulated-arms backend: one arm's operational-space law against eq. 7, the 3-arm scene
against the analytic plant, and the scene checks."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from click.testing import CliRunner

import coopctl
from coopctl import arms, dynamics, scenario as scn
from coopctl.cli import main
from coopctl.errors import ConfigError


@pytest.fixture(scope="module")
def arms_sc():
    return coopctl.load_scenario("peel_off_arms")


def test_one_free_arm_follows_the_commanded_impedance(arms_sc):
    """Welds off: a 1 cm step of arm 1's target along x under law "sensor" (h = 0: the sensor is exact)
    against the semi-implicit Euler solution of m e'' + d e' + k e = 0."""
    rig = arms_sc.plant.rig
    m = rig.model
    rig = dataclasses.replace(rig, model=m.replace(eq_active0=np.zeros_like(np.asarray(m.eq_active0))))
    mass, damp, stiff = 1.2, 12.0, 100.0
    n = len(rig.names)
    imp = dynamics.Arms(*(jnp.tile(jnp.diag(jnp.asarray(v, jnp.float32))[None], (n, 1, 1)) for v in (
        [mass] * 3 + [1.3] * 3, [damp] * 3 + [10.0] * 3, [stiff] * 3 + [50.0] * 3)))
    state = arms.init(rig, jnp.float32)
    from mujoco import mjx

    d = mjx.fwd_position(m, mjx.make_data(m).replace(qpos=state[0]))
    site = jnp.asarray(rig.ee_site)
    p0 = d.site_xpos[site]
    q0 = jax.vmap(lambda b, s: coopctl.quat.mul(d.xquat[b], m.site_quat[s]))(jnp.asarray(rig.ee_body), site)
    step = jnp.zeros((n, 3)).at[0, 0].set(0.01)
    z = jnp.zeros((n, 6))
    targets = dynamics.ArmTargets(p0 + step, q0, z, z, z)
    state = (state[0], state[1], jnp.zeros((n, 6)))

    def one(s, _):
        s2, h, err, _, tau = arms.step(rig, imp, s, targets, jnp.zeros(6), None, law="sensor")
        p = mjx.kinematics(m, mjx.make_data(m).replace(qpos=s2[0])).site_xpos[site[0]]
        return s2, (p, tau)

    steps = 600
    _, (p, tau) = jax.jit(lambda s: jax.lax.scan(one, s, None, length=steps))(state)
    e_sim = np.asarray(p[:, 0] - (p0[0, 0] + 0.01), np.float64)
    e, v, ref, dt = -0.01, 0.0, [], 1e-3
    for _ in range(steps):
        v += dt * (-(damp * v + stiff * e) / mass)
        e += dt * v
        ref.append(e)
    ref = np.asarray(ref)
    limit = np.asarray(m.actuator_ctrlrange)[np.asarray(rig.act), 1]
    assert np.all(np.abs(np.asarray(tau)) < limit)  # no torque clipped
    assert np.abs(e_sim - ref).max() < 0.03 * 0.01  # within 3 % of the step
    assert ref.min() < -0.0095 and ref[-1] > -0.001  # the response moved: not a trivial pass
    off = np.asarray(p[:, 1:] - p0[0, 1:], np.float64)
    assert np.abs(off).max() < 2e-4  # the other axes stay put


def test_arms_track_like_the_analytic_plant(arms_sc):
    """Noise off, 1 s: the tool within 1 mm of the ideal impedances' and h~_i small against h_i."""
    a = coopctl.simulate(scn.with_backend(arms_sc, "analytic"), duration=1.0, noise=False)
    b = coopctl.simulate(arms_sc, duration=1.0, noise=False)
    assert np.all(np.isfinite(np.asarray(b.arm_error)))
    assert np.abs(np.asarray(a.tool_pos_c) - np.asarray(b.tool_pos_c)).max() < 1e-3
    err = np.linalg.norm(np.asarray(b.arm_error)[..., :3], axis=-1)
    h = np.linalg.norm(np.asarray(b.arm_wrench)[..., :3], axis=-1)
    assert np.sqrt(np.mean(err ** 2)) < 0.02 * np.sqrt(np.mean(h ** 2))
    assert b.joint_pos.shape == (1000, 3, 6) and a.joint_pos.shape == (1000, 0)
    limit = np.asarray(arms_sc.plant.rig.model.actuator_ctrlrange)[np.asarray(arms_sc.plant.rig.act), 1]
    tau = np.abs(np.asarray(b.joint_torque))
    assert tau.shape == (1000, 3, 6) and np.all(tau < limit) and tau.max() > 1.0  # loaded, not clipped


def test_a_scene_without_arms_is_refused(tmp_path):
    sc = coopctl.load_scenario("peel_off")
    with pytest.raises(ConfigError, match="no arms"):
        scn.with_backend(sc, "arms")
    r = CliRunner().invoke(main, ["simulate", "peel_off", "--backend", "arms", "--duration", "0.01", "--no-plots",
                                  "--out", str(tmp_path / "r.npz")])
    assert r.exit_code == 2 and "no arms" in r.output and "Traceback" not in r.output


def test_a_weld_on_a_missing_site_names_it(tmp_path):
    from coopctl.scenario import SCENE_DIRS

    src = next(d for d in SCENE_DIRS if (d / "peel_off_arms.xml").is_file())
    (tmp_path / "a.xml").write_text((src / "peel_off_arms.xml").read_text().replace('site2="grasp2"', 'site2="grasp9"'))
    toml = (src / "peel_off_arms.toml").read_text().replace('"peel_off_arms.xml"', f'"{tmp_path / "a.xml"}"')
    toml = toml.replace('extends = "peel_off_short.toml"', f'extends = "{src / "peel_off_short.toml"}"')
    (tmp_path / "a.toml").write_text(toml)
    with pytest.raises(ConfigError, match="grasp9"):
        coopctl.load_scenario(str(tmp_path / "a.toml"))
    r = CliRunner().invoke(main, ["simulate", str(tmp_path / "a.toml"), "--duration", "0.01", "--no-plots",
                                  "--out", str(tmp_path / "r.npz")])
    assert r.exit_code == 2 and "grasp9" in r.output and "Traceback" not in r.output


def test_tune_checks_gains_on_the_arms(arms_sc):
    """`tune.arm_torques`: each gain set's peak joint torque against the motors' limits on the arms,
    and a set that diverges there flagged, its peak taken over the steps before."""
    from coopctl import rollout, tune

    g = jax.tree.map(np.asarray, rollout.cast(arms_sc.gains))
    wild = g._replace(D=g.D * 3000, K=g.K * 3000 ** 2)
    r = tune.arm_torques(arms_sc, g, wild, jax.random.key(0), 0.1)
    s, w = r["start"], r["tuned"]
    assert len(r["limit"]) == len(s["peak"]) == 18 and min(r["limit"]) > 0
    assert not s["diverged"] and s["diverged_at"] is None and 0.1 < s["peak_over_limit"] < 1
    assert s["peak_over_limit"] == pytest.approx(max(p / lim for p, lim in zip(s["peak"], r["limit"])))
    assert s["clipped_fraction"] == 0 and 0 < s["peak_at"] <= 0.1
    assert 0 < w["clipped_fraction"] <= 1
    assert w["peak_at"] == pytest.approx(w["diverged_at"] - arms_sc.config.dt, abs=1e-6)  # growing: the last step before
    assert w["diverged"] and 0 < w["diverged_at"] < 0.1
    assert np.isfinite(w["peak_over_limit"]) and w["peak_over_limit"] > 1


def test_tune_on_a_scene_with_arms_reports_them(tmp_path):
    """`coopctl tune` on the arms scene tunes on the analytic plant and reports both gain sets on the arms."""
    import json

    out = tmp_path / "t"
    res = CliRunner().invoke(main, ["tune", "peel_off_arms", "--backend", "analytic", "--duration", "0.1", "--seeds", "2",
                                    "--eval-seeds", "1", "--starts", "1", "--steps", "1", "--robustness", "none",
                                    "--out", str(out)])  # 2 seeds: a gradient over a batch of one compiles far slower
    assert res.exit_code == 0, res.output
    assert "articulated arms, peak joint torque / limit:" in res.output and "(start)" in res.output
    tq = json.loads((out / "report.json").read_text())["arm_torques"]
    assert len(tq["limit"]) == 18
    for r in (tq["start"], tq["tuned"]):
        assert not r["diverged"] and 0 < r["peak_over_limit"] < 100 and 0 <= r["peak_at"] < 0.1
