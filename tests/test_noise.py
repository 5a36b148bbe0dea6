import jax
import jax.numpy as jnp
import numpy as np

import coopctl
from coopctl import noise

POWER = noise.Power(jnp.asarray(0.2), jnp.asarray(1.0), jnp.asarray(0.5))


def test_band_limited_noise_is_held_and_has_variance_p_over_tn():
    key = jax.random.key(7)
    steps = jnp.arange(0, 200_000, 10)  # one step per held sample
    draw = jax.vmap(lambda k: noise.sample(key, k, 10, 0.01, POWER, 3))
    n_s, h_o, h_a = draw(steps)
    np.testing.assert_allclose(np.var(np.asarray(n_s)), 0.2 / 0.01, rtol=0.03)
    np.testing.assert_allclose(np.var(np.asarray(h_o)), 1.0 / 0.01, rtol=0.03)
    np.testing.assert_allclose(np.var(np.asarray(h_a)), 0.5 / 0.01, rtol=0.03)
    # held for T_n: steps 10..19 share a value, step 20 has a new one
    same = [noise.sample(key, k, 10, 0.01, POWER, 3)[0] for k in (10, 15, 19, 20)]
    np.testing.assert_array_equal(same[0], same[1])
    np.testing.assert_array_equal(same[0], same[2])
    assert not np.allclose(same[0], same[3])


def test_seed_reproduces_run_bit_for_bit(scenario):
    a = coopctl.simulate(scenario, key=jax.random.key(3), duration=0.3)
    b = coopctl.simulate(scenario, key=jax.random.key(3), duration=0.3)
    c = coopctl.simulate(scenario, key=jax.random.key(4), duration=0.3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.wrench_env_meas_c, c.wrench_env_meas_c)
    # the sensor reading differs from the truth by noise of the configured size
    n_s = np.asarray(a.wrench_env_meas_c - a.wrench_env_c)
    assert 2.0 < n_s.std() < 7.0  # sqrt(0.2 / 0.01) = 4.47
    # noise off: reading is the truth
    off = coopctl.simulate(scenario, duration=0.3, noise=False)
    np.testing.assert_array_equal(off.wrench_env_meas_c, off.wrench_env_c)
