import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coopctl import quat

rng = np.random.default_rng(0)


def rand_quat(n):
    q = rng.normal(size=(n, 4))
    return jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True))


def test_rotation_matrix_is_orthonormal_and_matches_rotate():
    q = rand_quat(16)
    r = quat.to_matrix(q)
    v = jnp.asarray(rng.normal(size=(16, 3)))
    np.testing.assert_allclose(r @ jnp.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), (16, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    np.testing.assert_allclose(quat.rotate(q, v), jnp.einsum("nij,nj->ni", r, v), atol=1e-5)


def test_hamilton_product_composes_rotations():
    a, b = rand_quat(8), rand_quat(8)
    np.testing.assert_allclose(quat.to_matrix(quat.mul(a, b)), quat.to_matrix(a) @ quat.to_matrix(b), atol=1e-5)
    np.testing.assert_allclose(quat.mul(a, quat.conj(a)), np.tile([1.0, 0, 0, 0], (8, 1)), atol=1e-6)


def test_exp_is_rotation_about_axis():
    phi = jnp.array([0.0, 0.0, 0.7])
    q = quat.exp(phi)
    np.testing.assert_allclose(q, [np.cos(0.35), 0, 0, np.sin(0.35)], atol=1e-7)
    np.testing.assert_allclose(quat.exp(jnp.zeros(3)), [1.0, 0, 0, 0])


def test_exp_gradient_finite_at_zero():
    g = jax.jacfwd(quat.exp)(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g[1:], 0.5 * np.eye(3), atol=1e-7)


def test_error_is_rotation_vector_and_takes_short_way():
    qd = rand_quat(1)[0]
    phi = jnp.array([0.01, -0.02, 0.015])
    q = quat.mul(quat.exp(phi), qd)
    np.testing.assert_allclose(quat.error(q, qd), phi, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(quat.error(-q, qd), phi, rtol=1e-3, atol=1e-6)  # same rotation, other sign


def test_safe_norm_zero_gradient():
    g = jax.grad(lambda v: quat.safe_norm(v))(jnp.zeros(3))
    assert np.all(g == 0)
    assert float(quat.eps_norm(jnp.zeros(3))) == pytest.approx(1e-6)
