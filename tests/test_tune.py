"""Gradients of the objective (finite differences in float64, the three modes), tuning, resume."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coopctl
from coopctl import engine, loss, rollout, runs, tune
from coopctl import linalg as la
from coopctl.errors import ConfigError

DUR = 0.3  # 300 steps, noise on: long enough that every gain matters


@pytest.fixture(scope="module")
def f64():
    with jax.enable_x64(True):
        sc = coopctl.load_scenario("peel_off")
        keys = jax.random.split(jax.random.key(5), 2)
        theta = tune.encode(rollout.cast(sc.gains), sc.params.plan.selection)
        yield sc, keys, theta


def grad_of(sc, keys, theta, **kw):
    pb = tune.Problem(sc, keys, settings=tune.Settings(duration=DUR, **kw))
    return tune.value_and_grad(pb, theta)


def test_reverse_gradient_matches_central_differences(f64):
    sc, keys, theta = f64
    with jax.enable_x64(True):
        val, g, _ = grad_of(sc, keys, theta)
        flat, unravel = jax.flatten_util.ravel_pytree(theta)
        gflat = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
        f = jax.jit(lambda x: tune.objective_at(tune.Settings(duration=DUR), sc, keys, loss.default_weights(sc), unravel(x))[0])
        np.testing.assert_allclose(f(flat), val, rtol=1e-12)
        sel = np.asarray(sc.params.plan.selection) > 0.5
        active = np.concatenate([np.ones(12, bool), sel])  # K on force axes is not a parameter

        def central(i, h):
            e = np.zeros_like(gflat)
            e[i] = h
            return (float(f(flat + e)) - float(f(flat - e))) / (2 * h)

        fd = np.zeros_like(gflat)
        for i in np.nonzero(active)[0]:  # Richardson-extrapolated central differences, O(h^4)
            fd[i] = (4 * central(i, 1e-4) - central(i, 2e-4)) / 3
        assert np.all(gflat[~active] == 0)
        rel = np.abs(gflat[active] - fd[active]) / np.abs(fd[active])
        assert rel.max() < 1e-4, (rel, gflat, fd)
        assert np.abs(fd[active]).min() > 1e-5  # every gain matters on this horizon


@pytest.mark.slow  # 2+ min of compiles on 2 cores; reverse mode is checked against differences above
def test_gradient_modes_agree(f64):
    sc, keys, theta = f64
    with jax.enable_x64(True):
        v_r, g_r, _ = grad_of(sc, keys, theta)
        v_f, g_f, _ = grad_of(sc, keys, theta, grad="forward")
        v_t, g_t, _ = grad_of(sc, keys, theta, grad="truncated", window=1000)  # window >= horizon: exact
        v_s, g_s, _ = grad_of(sc, keys, theta, grad="truncated", window=50)
        flat = lambda g: np.asarray(jax.flatten_util.ravel_pytree(g)[0])
        np.testing.assert_allclose(v_f, v_r, rtol=1e-12)
        np.testing.assert_allclose(flat(g_f), flat(g_r), rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(flat(g_t), flat(g_r), rtol=1e-10, atol=1e-12)
        a, b = flat(g_s), flat(g_r)
        assert not np.allclose(a, b)  # truncation changes the gradient ...
        assert a @ b / np.linalg.norm(a) / np.linalg.norm(b) > 0.5  # ... but not its direction


def test_diverged_samples_are_flagged_and_never_poison_the_mean(scenario):
    g = rollout.cast(scenario.gains)
    bad = g._replace(M=g.M.at[1].set(1e-4))  # depth axis far too light for dt
    gains = jax.tree.map(lambda a, b: jnp.stack([a, b]), g, bad)
    keys = jax.random.split(jax.random.key(0), 2)
    m = engine.metrics(scenario, gains, keys, duration=0.2)
    assert not m.diverged[0].any() and m.diverged[1].all()
    assert np.all(np.isfinite(np.asarray(m.objective)))
    j = engine.objective(scenario, gains, keys, duration=0.2)
    assert np.isfinite(j[0]) and np.isnan(j[1])
    # a gradient through a batch that mixes both stays finite
    mix = lambda d: loss.reduce(loss.Metrics(*(x.reshape(-1) for x in engine.metrics(
        scenario, gains._replace(D=gains.D * d), keys, duration=0.2))))
    assert np.isfinite(float(jax.grad(mix)(1.0)))


def test_tune_lowers_the_objective_and_resumes_exactly(tmp_path, scenario):
    keys = jax.random.split(jax.random.key(1), 2)
    pb = tune.Problem(scenario, keys, settings=tune.Settings(duration=0.3))
    theta0 = tune.encode(rollout.cast(scenario.gains), scenario.params.plan.selection)
    opt = tune.optimizer(0.05, 1.0)
    theta4, _, hist = tune.run(pb, theta0, 4, opt)
    losses = [r.loss for r in hist]
    assert losses[-1] < losses[0] and all(b < a for a, b in zip(losses, losses[1:]))
    final = float(tune.value_and_grad(pb, theta4)[0])
    assert final < losses[0]
    # interrupted after 2 steps, resumed from the checkpoint
    theta2, st2, hist2 = tune.run(pb, theta0, 2, opt)
    inputs = {"scenario": scenario.source}
    ident = runs.identity("tune", inputs=inputs, settings={"a": 1})
    with runs.folder_run(tmp_path / "t", "tune", ident, inputs, resume=False) as run:
        run.save("checkpoint", tune.checkpoint_arrays(2, theta2, st2, hist2))
    with runs.folder_run(tmp_path / "t", "tune", ident, inputs, resume=True) as run:
        start, th, st, h = tune.from_checkpoint(run.load("checkpoint"), theta0, opt)
    assert start == 2 and len(h) == 2
    theta_r, _, _ = tune.run(pb, th, 4, opt, opt_state=st, start=start)
    for a, b in zip(theta_r, theta4):
        np.testing.assert_array_equal(a, b)
    other = runs.identity("tune", inputs=inputs, settings={"a": 2})
    with pytest.raises(coopctl.ConfigError, match="setting a"):
        runs.folder_run(tmp_path / "t", "tune", other, inputs, resume=True)


def test_divergence_cause_is_recorded(scenario):
    """A state that turns NaN is flagged non-finite; one thrown far away is out of bounds only."""
    p = rollout.split(rollout.cast(scenario.params))
    gains = tuple(la.split(x, "v") for x in rollout.cast(scenario.gains))
    w = la.split(loss.default_weights(scenario), "v")
    s = rollout.init(scenario.plant, p)
    step = jax.jit(lambda c: loss.guarded_step(scenario.config, scenario.plant, p, gains, w, None, c))
    nan = s._replace(plant=s.plant._replace(twist=(jnp.float32(jnp.nan),) + s.plant.twist[1:]))
    far = s._replace(plant=s.plant._replace(pos=tuple(x + 1e3 for x in s.plant.pos)))
    z = loss.zeros(jnp.float32)
    _, a = step((nan, z))
    _, b = step((far, z))
    _, c = step((s, z))
    assert bool(a.diverged) and bool(a.nonfinite)
    assert bool(b.diverged) and not bool(b.nonfinite)
    assert not bool(c.diverged) and not bool(c.nonfinite)
    _, a2 = step((far, a))  # the cause is the first one: a sample stays non-finite
    assert bool(a2.nonfinite)


def test_recipe_segment_field_is_refused_by_name():
    """The two-level remat is gone: a recipe that still sets `segment` is told so, not silently ignored."""
    with pytest.raises(ConfigError, match="tune.segment.*removed"):
        tune.check_recipe({"segment": 100}, "recipe.toml")
