"""The search layer on closed-form objectives: each searcher's ask/tell, the hybrid's handoff,
checkpoints that restore exactly and refuse what does not fit, and the one fitness rule."""

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from coopctl import feasible, search, tune
from coopctl.errors import ConfigError

SEL = np.array([0, 1, 0, 1, 1, 1], float)
X0 = np.log(np.array([20, 20, 20, 5, 5, 5, 100, 126, 100, 30, 30, 30, 1, 200, 1, 45, 45, 45], float))
B = feasible.bounds(X0, SEL, 1e-3, box=10.0, margin=1.0)
AIM = X0 + np.where(B.active, 0.5, 0.0)  # inside the set


def bowl(x, grad):
    """A quadratic J (P,) about AIM and its gradient (P, 18)."""
    d = np.asarray(x, np.float64) - AIM
    return np.sum(d ** 2, -1), 2 * d, None


def run(sr, state, n):
    return search.drive(sr, bowl, state, lambda s: "steps" if sr.steps(s) >= n else None)[0]


def test_fitness_ranks_non_finite_last_for_tuning_and_first_for_falsification():
    j = np.array([1.0, np.nan, 3.0, -np.inf])
    np.testing.assert_array_equal(search.fitness(j), [1.0, 30.0, 3.0, 30.0])
    np.testing.assert_array_equal(search.fitness(j, "first"), [1.0, -30.0, 3.0, -30.0])
    assert search.fitness(np.array([np.nan]))[0] == 1e30 and search.fitness(np.array([np.nan]), "first")[0] == -1e30


def test_adam_descends_inside_the_set_and_restores_exactly():
    sr = search.adam(B, 0.2, lr_max=0.4)
    s = run(sr, sr.init(feasible.starts(B, X0, 3, 3.0, 0)), 4)
    assert sr.steps(s) == 4 and np.all(s.best_j <= bowl(feasible.project(B, feasible.starts(B, X0, 3, 3.0, 0)), True)[0])
    np.testing.assert_array_equal(feasible.project(B, s.x), s.x)
    again = sr.restore(sr.save(s), feasible.starts(B, X0, 3, 3.0, 0), "t")
    a, b = run(sr, s, 7), run(sr, again, 7)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.best_j, b.best_j)


def test_plain_adam_is_optax_adam_bit_for_bit():
    """Without a set or step control, op by op, the searcher's steps are `optax.adam`'s."""
    rng = np.random.default_rng(0)
    y0 = rng.normal(size=(4, 5)).astype(np.float32)
    sr = search.adam(None, 0.3, clip=None, control=False, compiled=False)
    grads = [rng.normal(size=(4, 5)).astype(np.float32) * 10.0 ** rng.uniform(-3, 3) for _ in range(6)]
    s = sr.init(y0)
    opt = optax.adam(0.3)
    y, st = jnp.asarray(y0), opt.init(jnp.asarray(y0))
    for g in grads:
        x, s = sr.ask(s)
        np.testing.assert_array_equal(x, np.asarray(y))
        s = sr.tell(s, x, np.zeros(4, np.float32), g)
        upd, st = opt.update(jnp.asarray(g), st)
        y = optax.apply_updates(y, upd)


def test_cma_restores_by_replaying_its_log_and_refuses_a_foreign_one():
    sr = search.cma(0.3, 6, 1, b=B, keep=2)
    s = run(sr, sr.init(X0), 3)
    assert s.f.shape == (3, 6) and len(s.top_x) == 2 and s.top_j[0] <= s.top_j[1]
    saved = sr.save(s)
    a, b = run(sr, s, 5), run(sr, sr.restore(saved, X0, "t"), 5)
    np.testing.assert_array_equal(a.f, b.f)
    np.testing.assert_array_equal(a.top_x, b.top_x)
    with pytest.raises(ConfigError, match="do not replay"):
        sr.restore(dict(saved, cma_f=saved["cma_f"][:, ::-1].copy()), X0, "t")
    with pytest.raises(ConfigError, match="cma_last"):
        sr.restore(dict(saved, cma_last=saved["cma_last"][:, :3]), X0, "t")


def test_separable_cma_keeps_a_diagonal_covariance_and_descends():
    """sep-CMA-ES (`diagonal`): pycma's diagonal sampler, not its full one; on a bowl it descends
    and ends inside the set."""
    sr = search.cma(0.3, 8, 1, b=B, diagonal=True)
    s0 = sr.init(X0)
    assert s0.es.opts["CMA_diagonal"] is True and type(s0.es.sm).__name__ != "GaussFullSampler"
    assert type(search.cma(0.3, 8, 1, b=B).init(X0).es.sm).__name__ == "GaussFullSampler"
    s = run(sr, s0, 30)
    x, j = sr.best(s)
    assert j[0] < 0.1 * bowl(X0, False)[0]
    np.testing.assert_array_equal(feasible.project(B, x), x)
    for method in ("adam", "lm"):
        with pytest.raises(ConfigError, match="--separable"):
            tune.check_separable(method, True)
    with pytest.raises(ConfigError, match="tune.separable.*true or false"):
        tune.check_recipe({"separable": 1}, "recipe.toml")


def test_a_generation_cut_short_is_not_told():
    sr = search.cma(1.0, 0, 0, box=(-4.0, 4.0), nonfinite="first")
    s = sr.init(np.zeros(3))
    x, s = sr.ask(s)
    assert sr.steps(sr.tell(s, x, np.zeros(len(x) - 1))) == 0 and sr.steps(sr.tell(s, x, np.zeros(len(x)))) == 1


def test_sequence_hands_its_best_points_to_the_second_searcher():
    cma, adam = search.cma(0.3, 6, 1, b=B, keep=2), search.adam(B, 0.2)
    sr = search.sequence(cma, adam, 2)
    s = run(sr, sr.init(X0), 2)
    assert s.second is None and not sr.grad(s)
    x, asked = sr.ask(s)  # the handoff: the second's first ask is the first's best points
    np.testing.assert_array_equal(x, cma.best(s.first)[0])
    assert sr.grad(asked) and sr.steps(asked) == 2
    s = run(sr, s, 4)
    assert sr.steps(s) == 4 and adam.steps(s.second) == 2
    again = sr.restore(sr.save(s), X0, "t")
    np.testing.assert_array_equal(run(sr, again, 5).second.x, run(sr, s, 5).second.x)
    with pytest.raises(ConfigError, match="adam_j"):
        sr.restore(dict(sr.save(s), adam_j=np.zeros(5)), X0, "t")
