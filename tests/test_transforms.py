"""jit, vmap and chunked runs give the numbers of a plain call."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coopctl
from coopctl import linalg as la
from coopctl import rollout


def _split(scenario):
    params = rollout.cast(scenario.params)
    return rollout.split(params), tuple(la.split(x, "v") for x in rollout.cast(scenario.gains))


def test_jit_equals_plain_python(scenario):
    p, gains = _split(scenario)
    cfg = scenario.config
    key = jax.random.key(1)
    s = rollout.init(scenario.plant, p)
    with jax.disable_jit():
        plain = []
        for _ in range(4):
            held = rollout.hold_noise(cfg, p, key, s.step // cfg.noise_hold, s.phase.z_mark.dtype)
            s, row = rollout.step(cfg, scenario.plant, p, gains, s, held)
            plain.append(rollout.join_log(row))
    tr = coopctl.simulate(scenario, key=key, duration=0.004)
    for name in ("obj_pos", "obj_twist", "arm_wrench", "wrench_env_meas_c"):
        np.testing.assert_allclose(np.stack([getattr(r, name) for r in plain]), getattr(tr, name), rtol=1e-5, atol=1e-5)


def test_vmap_over_gains_and_keys(scenario):
    cfg = scenario.config
    p, _ = _split(scenario)
    g0 = rollout.cast(scenario.gains)
    g1 = g0._replace(D=g0.D * 1.5)
    gains = jax.tree.map(lambda a, b: jnp.stack([a, b]), g0, g1)
    keys = jax.random.split(jax.random.key(0), 2)
    state = rollout.init(scenario.plant, p)
    f = lambda g, k: rollout.run(cfg, scenario.plant, p, tuple(la.split(x, "v") for x in g), k, state, 200)[1]
    batched = jax.jit(jax.vmap(f))(gains, keys)
    for i, (g, k) in enumerate(((g0, keys[0]), (g1, keys[1]))):
        single = coopctl.simulate(scenario, g, k, duration=0.2)
        np.testing.assert_allclose(batched.obj_pos[i], single.obj_pos, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(batched.wrench_env_c[i], single.wrench_env_c, rtol=1e-4, atol=1e-4)
    assert not np.allclose(batched.obj_twist[0], batched.obj_twist[1])


def test_chunked_progress_and_log_every(scenario):
    seen = []
    whole = coopctl.simulate(scenario, duration=0.4)
    chunked = coopctl.simulate(scenario, duration=0.4, progress=lambda d, n: seen.append((d, n)))
    assert seen[-1] == (400, 400)
    np.testing.assert_allclose(chunked.obj_pos, whole.obj_pos, rtol=1e-6, atol=1e-6)
    thin = coopctl.simulate(scenario, duration=0.4, log_every=4)
    assert thin.t.shape == (100,)
    np.testing.assert_allclose(thin.obj_pos, whole.obj_pos[::4], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(thin.t, whole.t[::4], atol=1e-6)


def test_simulate_validates_its_arguments(scenario):
    g = scenario.gains
    with pytest.raises(coopctl.ConfigError, match="gains.D"):
        coopctl.simulate(scenario, g._replace(D=-g.D), duration=0.01)
    with pytest.raises(coopctl.ConfigError, match="duration"):
        coopctl.simulate(scenario, duration=-1.0)
    with pytest.raises(coopctl.ConfigError, match="log_every"):
        coopctl.simulate(scenario, duration=0.01, log_every=3)
    a = coopctl.simulate(scenario, key=7, duration=0.01)
    b = coopctl.simulate(scenario, key=jax.random.key(7), duration=0.01)
    np.testing.assert_array_equal(a.wrench_env_meas_c, b.wrench_env_meas_c)
