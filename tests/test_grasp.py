import jax.numpy as jnp
import numpy as np

from coopctl import allocation, grasp

rng = np.random.default_rng(1)


def offsets(n):
    return jnp.asarray(rng.normal(size=(n, 3)) * 2.0)


def test_twist_map_and_its_transpose():
    r = offsets(1)[0]
    nu = jnp.asarray(rng.normal(size=6))
    h = jnp.asarray(rng.normal(size=6))
    t = grasp.twist_map(r)
    np.testing.assert_allclose(grasp.twist_at(r, nu), t @ nu, atol=1e-5)
    np.testing.assert_allclose(grasp.wrench_to_origin(r, h), t.T @ h, atol=1e-5)
    # Power is the same at either point: h_P . nu_P = (T^T h_P) . nu_O
    np.testing.assert_allclose(h @ (t @ nu), grasp.wrench_to_origin(r, h) @ nu, rtol=1e-5)


def test_gram_closed_form_and_pseudo_inverse():
    for n in (2, 3, 5):
        r = offsets(n)
        g = grasp.matrix(r)
        assert g.shape == (6, 6 * n)
        np.testing.assert_allclose(grasp.gram(r), g @ g.T, rtol=1e-5, atol=1e-4)
        g_pinv = jnp.linalg.pinv(g)
        np.testing.assert_allclose(g @ g_pinv, np.eye(6), atol=1e-4)  # G G+ = I
        h_o = jnp.asarray(rng.normal(size=6))
        h = allocation.split(r, h_o)
        np.testing.assert_allclose(h.reshape(-1), g_pinv @ h_o, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(allocation.net(r, h), h_o, rtol=1e-4, atol=1e-4)


def test_internal_wrench():
    r = offsets(3)
    h = allocation.split(r, jnp.asarray(rng.normal(size=6)))
    np.testing.assert_allclose(allocation.internal(r, h), 0.0, atol=1e-4)  # G+ h_o squeezes nothing
    # Two arms pulling apart along the line joining them: all internal, no net wrench.
    r2 = jnp.array([[1.0, 0, 0], [-1.0, 0, 0]])
    squeeze = jnp.array([[5.0, 0, 0, 0, 0, 0], [-5.0, 0, 0, 0, 0, 0]])
    np.testing.assert_allclose(allocation.net(r2, squeeze), 0.0, atol=1e-6)
    np.testing.assert_allclose(allocation.internal(r2, squeeze), squeeze, atol=1e-5)
    f, t = allocation.internal_norms(r2, squeeze)
    np.testing.assert_allclose([f, t], [np.sqrt(50.0), 0.0], atol=1e-5)


def test_fused_linear_algebra_matches_lapack():
    from coopctl import linalg

    for n in (2, 3, 6):
        r = offsets(n)
        h = jnp.asarray(rng.normal(size=(4, 6)))
        gram = grasp.gram(r)
        solve6 = linalg.lift("mv->v")(linalg.solve6)
        np.testing.assert_allclose(solve6(gram, h), jnp.linalg.solve(gram, h.T).T, rtol=2e-4, atol=1e-5)
    a = jnp.asarray(rng.normal(size=(5, 3, 3)))
    inv3, mm = linalg.lift("m->m")(linalg.inv3), linalg.lift("mm->m")(linalg.mm)
    np.testing.assert_allclose(inv3(a) @ a, np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-4)
    b = jnp.asarray(rng.normal(size=(5, 3, 3)))
    np.testing.assert_allclose(mm(a, b), a @ b, rtol=1e-5, atol=1e-5)
    # known zeros and ones fold while tracing: R(identity) v is v itself, no arithmetic
    v = (jnp.float32(1.0), jnp.float32(2.0), jnp.float32(3.0))
    from coopctl import quat
    assert all(x is y for x, y in zip(quat.rotate((1.0, 0.0, 0.0, 0.0), v), v))
