import jax.numpy as jnp
import numpy as np
import pytest

from coopctl import environment

MAT = environment.Material(*(jnp.asarray(x) for x in (1e5, 1e4, 0.0, 1e5, 1e3, 0.3)))


@pytest.mark.parametrize("model", environment.MODELS)
def test_passive_and_zero_outside_material(model):
    rng = np.random.default_rng(3)
    for _ in range(50):
        pos = jnp.asarray(rng.normal(size=3) * [1, 0.01, 1])
        vel = jnp.asarray(rng.normal(size=3) * 0.1)
        h = environment.wrench(model, MAT, pos, vel)
        if pos[1] <= 0:
            np.testing.assert_allclose(h, 0.0)
        # Tangential power taken by the material is never negative.
        v_tau = vel.at[1].set(0.0)
        assert float(h[:3] @ v_tau) >= -1e-6


def test_cutting_closed_form():
    h = environment.wrench("cutting", MAT, jnp.array([0.0, 0.01, 0.0]), jnp.array([-0.09, 0.3, 0.0]))
    np.testing.assert_allclose(h[:3], [1e5 * 0.01 * -0.09, 0.0, 0.0], rtol=1e-5)
    np.testing.assert_allclose(h[3:], [0.0, 1e4 * 0.01 * 0.09, 0.0], rtol=1e-4)


def test_wall_normal_force_and_friction():
    h = environment.wrench("wall", MAT, jnp.array([0.0, 0.002, 0.0]), jnp.array([0.1, 0.0, 0.0]))
    fn = 1e5 * 0.002
    np.testing.assert_allclose(h[1], fn, rtol=1e-5)
    np.testing.assert_allclose(h[0], 0.3 * fn, rtol=1e-4)  # along the motion: the object feels -h_e
    # leaving the wall fast: the spring-damper never pulls
    h = environment.wrench("wall", MAT, jnp.array([0.0, 0.001, 0.0]), jnp.array([0.0, -1.0, 0.0]))
    np.testing.assert_allclose(h, 0.0)
