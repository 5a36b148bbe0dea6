import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coopctl import environment

MAT = environment.Material(*(jnp.asarray(x) for x in (1e5, 1e4, 0.0, 1e5, 1e3, 0.3, 0.01)))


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
    np.testing.assert_allclose(h[0], 0.3 * fn * 0.1 / np.hypot(0.1, 0.01), rtol=1e-5)  # along the motion: the object feels -h_e
    # leaving the wall fast: the spring-damper never pulls
    h = environment.wrench("wall", MAT, jnp.array([0.0, 0.001, 0.0]), jnp.array([0.0, -1.0, 0.0]))
    np.testing.assert_allclose(h, 0.0)


def test_none_is_free_space():
    h = environment.wrench("none", MAT, jnp.array([0.0, 0.3, 0.0]), jnp.array([0.2, 1.0, -0.1]))
    np.testing.assert_array_equal(h, 0.0)


def test_wall_derivative_matches_central_differences():
    """In contact and sliding, d h_e / d(pos, vel) against central differences in float64."""
    with jax.enable_x64(True):
        mat = environment.Material(*(jnp.asarray(x, jnp.float64) for x in (1e5, 1e4, 0.0, 2e4, 300.0, 0.3, 0.01)))
        f = lambda x: environment.wrench("wall", mat, x[:3], x[3:])
        x0 = jnp.array([0.1, 0.002, -0.2, 0.004, 0.01, -0.007])
        jac = np.asarray(jax.jacfwd(f)(x0))
        eps = 1e-7
        fd = np.stack([(f(x0.at[i].add(eps)) - f(x0.at[i].add(-eps))) / (2 * eps) for i in range(6)], 1)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-6)
        assert np.abs(jac[[0, 2]][:, [3, 5]]).max() > 10  # the friction's slope in the slip speed is exercised


def test_compliant_contact_closed_forms_on_a_tilted_plane():
    """The closed loop at rest on the `wall` (benchmarks/contact.py): the normal force equals its
    setpoint, the penetration F / k_w, and the sliding speed solves the friction's balance (the
    targets are 0.5 %, 1 % and 1 %; met here to 1e-4). Sliding, which also presses."""
    spec = importlib.util.spec_from_file_location("contact", Path(__file__).parents[1] / "benchmarks" / "contact.py")
    contact = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(contact)
    out = contact.run(0.4, True, 6.0)
    assert len(out) == 3
    for name, (sim, exact) in out.items():
        assert abs(sim / exact - 1) < 1e-4, (name, sim, exact)
