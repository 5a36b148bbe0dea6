import jax
import jax.numpy as jnp
import numpy as np

from coopctl import allocation, dynamics, grasp, quat


def free_body(n=3):
    body = dynamics.Body(
        jnp.asarray(10.0), jnp.diag(jnp.array([1.0, 2.0, 3.0])), jnp.asarray(np.random.default_rng(2).normal(size=(n, 3))),
        jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)), jnp.array([0.5, 0.5, 0.0]), jnp.array([1.0, 0, 0, 0]),
    )
    zero = jnp.zeros((n, 6, 6))
    return body, dynamics.Arms(zero, zero, zero)


def roll_free(body, arms, state, dt, steps):
    n = body.grasp_pos.shape[0]
    targets = dynamics.ArmTargets(jnp.zeros((n, 3)), jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)),
                                  jnp.zeros((n, 6)), jnp.zeros((n, 6)), jnp.zeros((n, 6)))

    def f(s, _):
        a, _ = dynamics.acceleration(body, arms, jnp.zeros(3), s, targets, jnp.zeros(6))
        s = dynamics.integrate(s, a, dt)
        return s, s

    return jax.lax.scan(f, state, None, length=steps)[1]


def test_free_body_conserves_momentum_and_energy():
    with jax.enable_x64(True):
        body, arms = free_body()
        body = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), body)
        arms = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), arms)
        s0 = dynamics.ObjectState(jnp.array([1.0, 2.0, 3.0]), quat.normalize(jnp.array([0.9, 0.1, -0.3, 0.2])),
                                  jnp.array([0.4, -0.2, 0.1, 0.3, 1.0, 0.2]))
        traj = roll_free(body, arms, s0, 1e-4, 20_000)
        v = traj.twist[:, :3]
        np.testing.assert_allclose(v, np.broadcast_to(s0.twist[:3], v.shape), atol=1e-12)  # linear momentum
        r = quat.to_matrix(traj.quat)
        jw = r @ body.inertia @ jnp.swapaxes(r, -1, -2)
        ang = jnp.einsum("tij,tj->ti", jw, traj.twist[:, 3:])
        l0 = np.asarray(ang[0])
        assert np.max(np.linalg.norm(ang - l0, axis=1)) / np.linalg.norm(l0) < 2e-3
        ke = 0.5 * jnp.einsum("ti,ti->t", traj.twist[:, 3:], ang)
        assert np.max(np.abs(ke / ke[0] - 1)) < 2e-3
        # the body really rotated (this is not a trivial case)
        assert float(jnp.abs(quat.error(traj.quat[-1], s0.quat)).max()) > 0.5


def test_springs_against_paper_eq14(scenario):
    """Arms whose targets are displaced by delta in x: H a = sum_i T_i^T (k delta x, 0), with
    H in the paper's block form (eq. 14): [[m_o + sum m_i, sum m_i S_i^T], [sum S_i m_i, J_o + sum S_i m_i S_i^T + sum J_i]]."""
    p = jax.tree.map(jnp.asarray, scenario.params)
    body, arms, s0 = p.plant, p.arms, p.init
    n = body.grasp_pos.shape[0]
    pi, qi, nui, r = grasp.frames(s0.pos, s0.quat, s0.twist, body.grasp_pos, body.grasp_quat)
    delta = 0.1
    targets = dynamics.ArmTargets(pi + jnp.array([delta, 0, 0]), qi, nui, jnp.zeros((n, 6)), jnp.zeros((n, 6)))
    a, h = dynamics.acceleration(body, arms, jnp.zeros(3), s0, targets, jnp.zeros(6))
    k, m, j = 2.3, 1.2, 1.3  # the paper's isotropic arms
    s = [np.asarray(quat.skew(x)) for x in r]
    h_mat = np.block([
        [(10.0 + n * m) * np.eye(3), sum(m * si.T for si in s)],
        [sum(si * m for si in s), 8.0 * np.eye(3) + sum(si @ si.T * m for si in s) + n * j * np.eye(3)],
    ])
    f = np.array([k * delta, 0, 0])
    rhs = np.concatenate([n * f, sum(np.cross(np.asarray(x), f) for x in r)])
    np.testing.assert_allclose(a, np.linalg.solve(h_mat, rhs), rtol=1e-4, atol=1e-7)
    # each arm's wrench: its spring minus what its own inertia takes
    a_i = grasp.twist_at(r, a)
    np.testing.assert_allclose(h[:, :3], f - m * a_i[:, :3], rtol=1e-4, atol=1e-6)


def test_gravity_compensation_holds_object_at_rest(scenario):
    p = jax.tree.map(jnp.asarray, scenario.params)
    body, arms, s0 = p.plant, p.arms, p.init
    n = body.grasp_pos.shape[0]
    pi, qi, nui, r = grasp.frames(s0.pos, s0.quat, s0.twist, body.grasp_pos, body.grasp_quat)
    h_d = allocation.split(r, -dynamics.gravity_wrench(body, p.gravity))
    targets = dynamics.ArmTargets(pi, qi, nui, jnp.zeros((n, 6)), h_d)
    a, h = dynamics.acceleration(body, arms, p.gravity, s0, targets, jnp.zeros(6))
    np.testing.assert_allclose(a, 0.0, atol=1e-5)
    np.testing.assert_allclose(h, h_d, atol=1e-5)
    # and without the compensation it falls at less than g (the arms' inertia shares the load)
    targets = targets._replace(wrench=jnp.zeros((n, 6)))
    a, _ = dynamics.acceleration(body, arms, p.gravity, s0, targets, jnp.zeros(6))
    assert -9.81 < float(a[2]) < -9.81 * 10 / (10 + 3 * 1.2 + 1e-3) + 1e-3
