"""Stability flags of target-impedance gains against the eigenvalues of the stepped axis."""

import numpy as np

from coopctl import hic


def _radius(m, d, k, dt):
    """Spectral radius of semi-implicit Euler for M a + D v + K x = 0 on state (x, v)."""
    a, b = d / m, k / m
    mat = np.array([[1 - dt * dt * b, dt * (1 - dt * a)], [-dt * b, 1 - dt * a]])
    return np.max(np.abs(np.linalg.eigvals(mat)))


def test_discrete_flag_is_the_unit_disc_and_hurwitz_the_signs():
    rng = np.random.default_rng(0)
    dt = 1e-3
    sel = np.array([0, 1, 0, 1, 1, 1.0])
    n, agree = 4000, 0
    for _ in range(n):
        m = rng.uniform(0.5, 30, 6) * np.where(rng.random(6) < 0.05, -1, 1)
        d = m / dt * rng.uniform(-0.2, 2.5, 6)  # dt D / M across the edge at 2
        k = m / dt**2 * rng.uniform(-0.2, 4.5, 6)
        st = hic.stability(hic.Gains(m, d, k), sel, dt)
        ok_axes = [(_radius(m[j], d[j], k[j], dt) < 1 - 1e-12) if sel[j] else (0 < dt * d[j] / m[j] < 2)
                   for j in range(6)]
        agree += bool(st.discrete) == all(ok_axes)
        want_h = all(m > 0) and all(d > 0) and all(k[sel > 0.5] > 0)
        assert bool(st.hurwitz) == want_h
    assert agree == n
    # The paper's gains are stable both ways; batched leaves give one flag per gain set.
    g = hic.Gains(np.array([[20.0, 20, 20, 5, 5, 5]] * 2), np.array([[100.0, 126, 100, 30, 30, 30]] * 2),
                  np.array([[0.0, 200, 0, 45, 45, 45], [0.0, 0, 0, 45, 45, 45]]))
    st = hic.stability(g, sel, dt)
    assert np.asarray(st.hurwitz).tolist() == [True, False] and np.asarray(st.discrete).tolist() == [True, False]
