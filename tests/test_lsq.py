"""Least squares: J's forward-mode gradient and Gauss-Newton matrix (`lsq`) against an independent
reference and central differences in float64; Levenberg-Marquardt (`lsq.lm`): descent, no NaN,
the feasible set, resume; `tune --method lm` end to end and its bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from click.testing import CliRunner

import coopctl
from coopctl import engine, feasible, gainsched, loss, lsq, rollout, search, tune
from coopctl import linalg as la
from coopctl.cli import main

N = 60  # steps: three noise holds of the default sample time and more; every gain moves J


def _residual_series(sc, x, key, n):
    """(n, 12) per-step residuals (force axes, then weighted motion axes) of log-gains x (18,), by a
    plain scan of `rollout.step` (no guard, no sums): the reference's own loop."""
    cfg, dtype = sc.config, rollout.float_dtype()
    p = rollout.Known(sc.params).p  # compiled in, as the engine does
    w = la.split(jnp.asarray(engine.weights_of(sc)), "v")
    gains = tune.decode(tune.unflat(x), sc.params.plan.selection, rollout.cast(sc.gains))
    g = tuple(la.split(v, "v") for v in gains)
    hold = rollout.holds(cfg, n)[0]

    def body(s, i):
        s2, row = rollout.step(cfg, sc.plant, p, g, s, rollout.hold_noise(cfg, p, key, i // hold, dtype))
        f, m, _ = loss.residuals(w, row)
        return s2, jnp.stack([jnp.asarray(v, dtype) for v in f + m])

    return jax.lax.scan(body, rollout.init(sc.plant, p, dtype), jnp.arange(n))[1]


def _reference(sc, x, key, n, active):
    """(J, gradient (18,), Gauss-Newton matrix (18, 18)) from the residual series and its full
    forward-mode Jacobian (n, 12, 18): the closed forms of `lsq`'s docstring."""
    sel = np.asarray(sc.params.plan.selection) > 0.5
    series = jax.jit(lambda y: _residual_series(sc, y, key, n))
    r = np.asarray(series(jnp.asarray(x)), np.float64)
    jr = np.array(jax.jit(jax.jacfwd(series))(jnp.asarray(x)), np.float64)
    jr[..., ~active] = 0.0
    j, grad, gn = 0.0, np.zeros(18), np.zeros((18, 18))
    none = np.zeros(6, bool)
    for cols in (np.concatenate([~sel, none]), np.concatenate([none, sel])):  # the force term's axes, the motion term's
        rk, jk = r[:, cols].reshape(-1), jr[:, cols].reshape(-1, 18)
        c = rk.size
        f = np.sqrt(rk @ rk / c)
        gk = jk.T @ rk / (c * f)
        j, grad, gn = j + f, grad + gk, gn + jk.T @ jk / (c * f) - np.outer(gk, gk) / f
    return j, grad, gn


@pytest.fixture(scope="module")
def f64():
    with jax.enable_x64(True):
        sc = coopctl.load_scenario("peel_off")
        sel = sc.params.plan.selection
        x0 = tune.flat(tune.encode(sc.gains, sel))
        active = tune.bounds(x0, sel, sc.config.dt).active
        keys = jax.random.split(jax.random.key(3), 2)
        gains = tune.decode(tune.unflat(x0[None]), sel, rollout.cast(sc.gains))
        m, g, h = lsq.derivatives(sc, gains, keys, active, duration=N * sc.config.dt)
        yield sc, x0, active, keys, m, g, h


def test_gradient_and_gauss_newton_match_an_independent_reference(f64):
    """Per seed, J, dJ/dx and the Gauss-Newton matrix summed along the scan equal those built from
    the stored residual series and its full Jacobian; the matrix is symmetric and positive
    semi-definite, and zero outside the tuned entries."""
    sc, x0, active, keys, m, g, h = f64
    with jax.enable_x64(True):
        for s in range(2):
            j_ref, g_ref, h_ref = _reference(sc, x0, keys[s], N, active)
            np.testing.assert_allclose(float(m.objective[0, s]), j_ref, rtol=1e-12)
            np.testing.assert_allclose(np.asarray(g[0, s]), g_ref, rtol=1e-9, atol=1e-12 * np.abs(g_ref).max())
            np.testing.assert_allclose(np.asarray(h[0, s]), h_ref, rtol=1e-9, atol=1e-12 * np.abs(h_ref).max())
    hh = np.asarray(h[0, 0])
    assert np.all(hh[~active] == 0) and np.all(hh[:, ~active] == 0)
    np.testing.assert_allclose(hh, hh.T, rtol=1e-12, atol=1e-15)
    ev = np.linalg.eigvalsh(hh[np.ix_(active, active)])
    assert ev.min() > -1e-9 * ev.max() and ev.max() > 0


def test_gradient_matches_central_differences(f64):
    """The mean over seeds of the forward-mode gradient against Richardson-extrapolated central
    differences of the engine's own J (float64), on every tuned entry."""
    sc, x0, active, keys, m, g, h = f64
    with jax.enable_x64(True):
        j, d = lsq.mean(m, g, h)
        sel, template = sc.params.plan.selection, rollout.cast(sc.gains)
        f = jax.jit(lambda y: jnp.mean(engine.metrics(sc, tune.decode(tune.unflat(y), sel, template), keys,
                                                      duration=N * sc.config.dt, impl="xla").objective))
        np.testing.assert_allclose(float(f(jnp.asarray(x0))), j[0], rtol=1e-12)

        def central(i, step):
            e = np.zeros(18)
            e[i] = step
            return (float(f(jnp.asarray(x0 + e))) - float(f(jnp.asarray(x0 - e)))) / (2 * step)

        fd = {i: (4 * central(i, 1e-4) - central(i, 2e-4)) / 3 for i in np.flatnonzero(active)}
        scale = max(abs(v) for v in fd.values())
        for i, v in fd.items():  # O(h^4) differences across the contact's kink: ~1e-5 of the largest entry
            assert abs(d.grad[0, i] - v) <= 1e-4 * abs(v) + 1e-6 * scale, (i, d.grad[0, i], v)
        assert np.all(d.grad[0, ~active] == 0)


@pytest.mark.slow
def test_schedule_derivatives_match_reverse_mode_and_the_tiling(f64):
    """A gain schedule's forward-mode gradient equals reverse mode through the engine's J in float64
    at unequal knots; at equal knots (the constants' run), the constants' gradient and Gauss-Newton
    matrix are the schedule's pulled back through the tiling, d x_knots = T d x_const."""
    sc, x0, active, keys, m, g, h = f64
    with jax.enable_x64(True):
        sel, dt = sc.params.plan.selection, sc.config.dt
        sched = gainsched.tile(sc.gains, "time", 2, 4, N * dt / 2, 0.01)
        xs = tune.flat(tune.encode(sched, sel))
        act = tune.bounds(xs, sel, dt).active
        t = np.kron(np.eye(3), np.tile(np.eye(6), (2, 1)))  # (36, 18): every knot a copy of the constants
        np.testing.assert_array_equal(xs, t @ x0)
        tiled = rollout.cast(sched)
        _, gs, hs = lsq.derivatives(sc, tune.decode(tune.unflat(xs[None]), sel, tiled), keys, act, duration=N * dt)
        np.testing.assert_allclose(np.asarray(gs[0]) @ t, np.asarray(g[0]), rtol=1e-9, atol=1e-12 * np.abs(g).max())
        np.testing.assert_allclose(t.T @ np.asarray(hs[0]) @ t, np.asarray(h[0]), rtol=1e-9, atol=1e-12 * np.abs(h).max())
        x = xs + 0.05 * np.where(act, np.random.default_rng(0).standard_normal(xs.shape), 0.0)
        _, gx, _ = lsq.derivatives(sc, tune.decode(tune.unflat(x[None]), sel, tiled), keys, act, duration=N * dt)
        j = lambda y: engine.metrics(sc, tune.decode(tune.unflat(y[None]), sel, tiled), keys, duration=N * dt,
                                     impl="xla").objective[0]
        ref = np.asarray(jax.jit(jax.jacrev(j))(jnp.asarray(x)))
        assert np.abs(ref[:, act]).min(1).max() > 0  # the later knot moves J too
        np.testing.assert_allclose(np.asarray(gx[0]), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


def _rosenbrock(x):
    """A least-squares toy in the first 2 of 18 entries: residuals (10 (x1 - x0^2), 1 - x0), J =
    |r|^2 / 2; NaN where x0 > 1.5 (a region where a run would diverge)."""
    r = np.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], -1)
    jac = np.zeros((len(x), 2, 18))
    jac[:, 0, 0], jac[:, 0, 1], jac[:, 1, 0] = -20 * x[:, 0], 10.0, -1.0
    j = 0.5 * np.sum(r ** 2, -1)
    j = np.where(x[:, 0] > 1.5, np.nan, j)
    return j, (np.einsum("kri,kr->ki", jac, r), np.einsum("kri,krj->kij", jac, jac))


def _box():
    lo, hi = np.full(18, -3.0), np.full(18, 3.0)
    active = np.zeros(18, bool)
    active[:2] = True
    lo[2:], hi[2:] = 0.0, 0.0
    return feasible.Bounds(lo, hi, active, np.zeros(6, bool), 50.0, 50.0)


def test_levenberg_marquardt_descends_never_takes_nan_and_resumes():
    """From two starts, LM reaches Rosenbrock's minimum (1, 1) in tens of steps; J never rises;
    the NaN region's steps are rejected; a resumed state continues exactly."""
    b = _box()
    sr = lsq.lm(b, 1.0, 2.0)
    x0 = np.zeros((2, 18))
    x0[0, :2], x0[1, :2] = (-1.2, 1.0), (1.4, 0.5)

    asked = []

    def objective(x, need):
        asked.append(need)
        j, d = _rosenbrock(x)
        return j, (d if need == "gn" else None), None

    saved, seen = {}, []

    def stop(s):
        if sr.steps(s) == 10 and not saved:
            saved.update(sr.save(s))
        return "steps" if sr.steps(s) >= 60 else None

    state, _ = search.drive(sr, objective, sr.init(x0), stop, lambda a, s, x, j, _: seen.append(s.j.copy()))
    best_x, best_j = sr.best(state)
    np.testing.assert_allclose(best_x[:, :2], 1.0, atol=1e-4)
    assert np.all(best_j < 1e-8) and state.rejected.sum() > 0
    # a step is asked for its J alone, derivatives only where one was taken: never twice in a row
    assert asked[0] == "gn" and asked.count(False) == 60 and asked.count("gn") <= 1 + 60
    assert all(not (a == b == "gn") for a, b in zip(asked, asked[1:]))
    assert all(np.all(np.isfinite(s)) for s in seen) and all(np.all(b_ <= a_) for a_, b_ in zip(seen, seen[1:]))
    again, _ = search.drive(sr, objective, sr.restore(saved, x0, "test"), stop)
    np.testing.assert_array_equal(again.x, state.x)
    with pytest.raises(coopctl.ConfigError, match="lm_lam"):
        sr.restore(dict(saved, lm_lam=-saved["lm_lam"]), x0, "test")


def test_levenberg_marquardt_steps_stay_in_the_margin():
    """A step that the model would take across a margin face slides along it: the point stays
    feasible without a projection, and moves."""
    b = feasible.Bounds(np.full(18, -5.0), np.full(18, 5.0), np.ones(18, bool), np.ones(6, bool), 0.0, 0.0)
    x = np.zeros(18)  # on every margin face: log D = log M, log K = log M
    g = np.zeros(18)
    g[6] = -1.0  # J falls as D_x grows: into the face dt D/M <= margin
    g[0] = 0.5  # and as M_x falls
    d = lsq.lm_step(b, x, g, np.eye(18), 1e-3, 1.0)
    rows, c = feasible.faces(b)
    assert np.all(rows @ (x + d) - c <= 1e-9)
    assert g @ d < -0.1  # a descent step, along the face


def test_tune_lm_end_to_end_and_bad_input(tmp_path):
    """`tune --method lm` tunes and writes its report; what least squares cannot serve, and a
    damping or trust that is not positive, exit 2 naming the field."""
    common = ["tune", "peel_off", "--method", "lm", "--robustness", "none", "--seeds", "2", "--eval-seeds", "2",
              "--duration", "0.2"]
    r = CliRunner().invoke(main, common + ["--steps", "3", "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    import json

    rep = json.loads((tmp_path / "t" / "report.json").read_text())
    # 2 seeds: the start's derivatives, 3 steps run forward, derivatives after each step taken but the last
    assert rep["train_after"] < rep["train_before"] and 2 * 4 <= rep["search"]["rollouts"] <= 2 * 6
    for extra, field in ((["--alpha", "0.2"], "--alpha"), (["--study", "peel_off_robustness"], "--study")):
        r = CliRunner().invoke(main, common + extra + ["--out", str(tmp_path / "x")])
        assert r.exit_code == 2 and field in r.output, r.output
    for key in ("damping", "trust"):
        recipe = tmp_path / f"{key}.toml"
        recipe.write_text(f"[tune]\nmethod = \"lm\"\n{key} = -1.0\n")
        r = CliRunner().invoke(main, ["tune", "--recipe", str(recipe), "--out", str(tmp_path / "y")])
        assert r.exit_code == 2 and f"tune.{key}" in r.output, r.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
