"""The MJX backend: the same closed loop with mujoco.mjx stepping the plant."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import coopctl
from coopctl import lsq, scenario as scn, tune
from coopctl.errors import ConfigError
from conftest import scenario_file


@pytest.fixture(scope="module")
def both():
    sc = coopctl.load_scenario("peel_off")
    return sc, scn.with_backend(sc, "mjx")


def _rms_force(traj):
    e = (np.asarray(traj.wrench_des_c) - np.asarray(traj.wrench_env_c))[:, [0, 2]].astype(np.float64)
    return float(np.sqrt(np.mean(e ** 2)))


def test_mjx_free_body_matches_the_analytic_plant(both):
    """Noise on (same seed): the arm inertias as welded bodies, the rest as body wrenches."""
    sc, sm = both
    a = coopctl.simulate(sc, key=3, duration=1.0)
    b = coopctl.simulate(sm, key=3, duration=1.0)
    assert float(np.abs(np.asarray(a.tool_pos_c) - np.asarray(b.tool_pos_c)).max()) < 1e-4
    assert _rms_force(b) == pytest.approx(_rms_force(a), rel=1e-3)
    np.testing.assert_allclose(b.arm_wrench, a.arm_wrench, atol=0.05 * float(np.abs(a.arm_wrench).max()))
    np.testing.assert_allclose(b.internal_force, a.internal_force, atol=1e-2)


def test_unknown_backend_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="sim.backend"):
        coopctl.load_scenario(scenario_file(tmp_path, {"sim": {"backend": "bullet"}}))


def test_scenario_can_name_the_backend(tmp_path):
    sc = coopctl.load_scenario(scenario_file(tmp_path, {"sim": {"backend": "mjx"}}))
    assert sc.plant.name == "mjx" and not hasattr(sc.config, "backend")  # the plant is the one truth


@pytest.mark.slow
def test_gradient_through_mjx_matches_the_analytic_one(both):
    """Reverse mode through MJX against the analytic plant's; forward mode through MJX against reverse."""
    sc, sm = both
    keys = jax.random.split(jax.random.key(0), 2)
    theta = tune.encode(coopctl.rollout.cast(sc.gains), sc.params.plan.selection)
    st = tune.Settings(duration=0.1, grad="reverse")
    ga = tune.value_and_grad(tune.Problem(sc, keys, settings=st), theta)[1]
    gb = tune.value_and_grad(tune.Problem(sm, keys, settings=st), theta)[1]
    for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(y, x, rtol=1e-2, atol=1e-3 * float(np.abs(x).max()))
    # forward mode (`lsq`, `tune --method lm`) through MJX: its state has array leaves (it crashed on them)
    x0 = tune.flat(theta)
    active = tune.bounds(x0, sc.params.plan.selection, sc.config.dt).active
    gains = tune.decode(tune.unflat(x0[None]), sc.params.plan.selection, coopctl.rollout.cast(sc.gains))
    j, d = lsq.mean(*lsq.derivatives(sm, gains, keys, active, duration=0.1))
    rev = np.asarray(tune.flat(gb))
    np.testing.assert_allclose(d.grad[0], rev, rtol=1e-4, atol=1e-5 * float(np.abs(rev).max()))
    assert np.all(np.linalg.eigvalsh(d.gn[0][np.ix_(active, active)]) > -1e-6 * np.abs(d.gn[0]).max())


def test_cli_backend_option(tmp_path):
    from click.testing import CliRunner

    from coopctl.cli import main

    out = tmp_path / "run.npz"
    r = CliRunner().invoke(main, ["simulate", "--backend", "mjx", "--duration", "0.05", "--no-plots", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.is_file()
    r = CliRunner().invoke(main, ["simulate", "--backend", "bullet", "--duration", "0.05"])
    assert r.exit_code == 2 and "--backend" in r.output


def test_mjx_backend_keeps_the_terminal_clean():
    """mujoco.mjx prints two lines about its optional Warp backend on import; coopctl's import hides them."""
    import subprocess
    import sys

    code = "from coopctl import scenario as s; s.with_backend(s.load_scenario('peel_off'), 'mjx')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "warp" not in (r.stdout + r.stderr).lower(), r.stdout + r.stderr
