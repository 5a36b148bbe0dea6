"""coopctl.stats: the reductions over ok samples, failure-rate intervals, and the importance-sampling
interval's guard (issue 36, defect 1), with the sequential stopping rule of `montecarlo`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as ss

from coopctl import loss, montecarlo as mc, search, stats
from coopctl.errors import ConfigError

DIM = 11  # the size of z of a small study
P_TRUE = 0.168  # the rate of the event
LEVEL = float(ss.norm.isf(P_TRUE))
A = np.eye(DIM)[0]  # the event: z . A > LEVEL, of probability P_TRUE under the study N(0, I)
LIMITS = {"objective": LEVEL}


def _metrics(j, diverged=None):
    d = np.zeros(j.shape, bool) if diverged is None else diverged
    none = np.zeros(np.shape(j) + (0,))
    return loss.Metrics(j, j, j, j, np.where(d, loss.NONFINITE, loss.OK), none, none)


_draw = jax.jit(jax.vmap(lambda i, s, mu: mc.shifted_sample((), None, s, i, mu)[::2], in_axes=(0, None, None)))


def _importance(shift, n, seed, start=0):
    """n importance samples of the linear event from the proposal at `shift`: (z, log w, Metrics (n,))."""
    z, lw = _draw(jnp.arange(start, start + n), seed, jnp.asarray(shift, jnp.float32))
    z, lw = np.asarray(z, np.float64), np.asarray(lw, np.float64)
    return z, lw, _metrics(z @ A)


def _chunks(parts):
    """`montecarlo.widest`/`stopped` inputs of [(log w, Metrics (C,))] chunks: values and Metrics (C, 1)."""
    vals = [{"log_weight": lw} for lw, _ in parts]
    mets = [loss.Metrics(*(np.asarray(x)[:, None] for x in m)) for _, m in parts]
    return vals, mets


# ----------------------------------------------------------------------------- reductions


def test_reductions_keep_the_bits_of_the_sweep_s_former_numpy():
    """sweep.rows called its own NumPy mean, population std and CVaR; stats' give the same bits."""
    rng = np.random.default_rng(1)
    j = rng.lognormal(1, 1, (6, 9))
    r32 = rng.lognormal(0, 1, (6, 9)).astype(np.float32)
    ok = rng.random((6, 9)) > 0.3
    ok[0], ok[1] = False, True
    cnt = ok.sum(1)
    n = np.maximum(cnt, 1)
    mean = lambda x: np.where(ok, x, 0.0).sum(1) / n
    mu = mean(j)
    for alpha in (0.1, 0.3, 1.0):
        k = np.maximum(1, np.ceil(alpha * cnt)).astype(int)
        worst = -np.sort(-np.where(ok, j, -np.inf), axis=1)
        top = np.arange(j.shape[1])[None] < k[:, None]
        assert np.array_equal(stats.cvar(j, alpha, ok), np.where(top & np.isfinite(worst), worst, 0.0).sum(1) / k)
    assert np.array_equal(stats.mean_ok(j, ok), mu) and np.array_equal(stats.mean_ok(r32, ok), mean(r32))
    assert np.array_equal(stats.std_ok(j, ok), np.sqrt(np.maximum(mean((j - mu[:, None]) ** 2), 0.0)))
    assert np.array_equal(stats.max_ok(r32, ok), np.where(ok, r32, -np.inf).max(1))


def test_reductions_leave_out_what_is_not_ok_and_agree_with_the_tuning_objective():
    x = np.array([[1.0, 2.0, 3.0, 4.0, 100.0]])
    ok = np.array([[True, True, True, True, False]])
    assert stats.mean_ok(x, ok)[0] == 2.5 and stats.std_ok(x, ok)[0] == pytest.approx(np.sqrt(1.25))
    assert stats.cvar(x, 0.5, ok)[0] == 3.5 and stats.cvar(x, 0.01, ok)[0] == 4.0 and stats.cvar(x, 0.4)[0] == 52.0
    assert stats.max_ok(x, ok)[0] == 4.0 and stats.mean_ok(x, ~ok)[0] == 100.0 and stats.mean_ok(x, ok & False)[0] == 0.0
    m = _metrics(jnp.asarray(x, jnp.float32), jnp.asarray(~ok))
    for alpha in (None, 0.5):
        want = loss.reduce(m, alpha)
        got = (stats.mean_ok if alpha is None else lambda v, o, xp: stats.cvar(v, alpha, o, xp))(m.objective, ~m.diverged, jnp)
        assert np.asarray(got) == pytest.approx(np.asarray(want), rel=1e-6)


# ----------------------------------------------------------------------------- importance sampling's interval


def test_importance_interval_at_ess_1_is_not_reported_and_does_not_stop():
    """Issue 36, defect 1: a far proposal (|shift| = 4.4 past a 17 % event) and 2 samples gave a
    normal interval of a few 1e-6 around a rate of 2.7e-6 at ESS 1, and --until-ci stopped on it."""
    _, lw, m = _importance(4.4 * A, 2, seed=3)
    r = stats.weighted_failures(m, LIMITS, lw)["objective"]
    assert r["p"] < 1e-4 and r["ess"] < 2  # the estimate itself is as bad as the issue's
    assert r["ci95"][0] <= P_TRUE <= r["ci95"][1]
    assert r["reliable"] is False and r["ci95"] == [0.0, 1.0]
    vals, mets = _chunks([(lw, m)])
    have = np.array([True])
    for until in (0.5, 2.0):  # not even a width limit above 1 stops on it
        assert mc.stopped(vals, mets, LIMITS, until, have, "objective") is None
    assert mc.widest(vals, mets, LIMITS, have, "objective") == {"objective": 1.0}


def test_importance_interval_needs_both_samples_and_effective_failures():
    _, lw, m = _importance(4.4 * A, 200, seed=5)  # 200 samples, but a handful of effective failures
    r = stats.weighted_failures(m, LIMITS, lw)["objective"]
    assert r["n"] >= stats.MIN_SAMPLES and r["ess"] < stats.MIN_ESS and not r["reliable"]
    _, lw, m = _importance(np.zeros(DIM), stats.MIN_SAMPLES - 1, seed=5)  # plain draws, too few of them
    r = stats.weighted_failures(m, LIMITS, lw)["objective"]
    assert r["ess"] >= stats.MIN_ESS and not r["reliable"] and r["ci95"] == [0.0, 1.0]


def test_well_sampled_importance_interval_covers_and_stops():
    parts = [_importance(1.0 * A, 2000, seed=7, start=s)[1:] for s in (0, 2000)]
    vals, mets = _chunks(parts)
    lw = np.concatenate([p[0] for p in parts])
    m = loss.Metrics(*(np.concatenate(x) for x in zip(*[p[1] for p in parts])))
    r = stats.weighted_failures(m, LIMITS, lw)["objective"]
    assert r["reliable"] and r["ess"] > 100 and r["ci95"][0] <= P_TRUE <= r["ci95"][1]
    assert stats.width(r["ci95"]) < 0.03
    got = mc.stopped(vals, mets, LIMITS, 0.05, np.array([True, True]), "objective")
    assert got == {"objective": stats.width(r["ci95"])}
    assert mc.stopped(vals, mets, LIMITS, 0.001, np.array([True, True]), "objective") is None


def test_weighted_interval_is_never_narrower_than_the_normal_one():
    rng = np.random.default_rng(0)
    for p, se in zip(rng.random(200) ** 3, rng.random(200) ** 2 * 0.1):
        lo, hi = stats.weighted_interval(float(p), float(se), 500)
        assert 0.0 <= lo <= max(0.0, p - stats.Z95 * se) and min(1.0, p + stats.Z95 * se) <= hi <= 1.0
    lo, hi = stats.weighted_interval(0.02, 0.002, 1000)  # few effective failures: wider above than below
    assert hi - 0.02 > 0.02 - lo


def test_zero_log_weights_give_about_plain_wilson():
    j = np.random.default_rng(2).normal(size=400)
    r = stats.weighted_failures(_metrics(j), LIMITS, np.zeros(400))["objective"]
    k = int(np.sum(j > LEVEL))
    assert r["reliable"] and r["p"] == k / 400
    lo, hi = stats.wilson(k, 400)  # the hull holds plain sampling's interval, and not much more
    assert r["ci95"][0] <= lo and hi <= r["ci95"][1] and stats.width(r["ci95"]) < 1.1 * (hi - lo)


def test_cross_entropy_at_ten_samples_does_not_jump_to_a_single_draw():
    """Issue 36: --ce-samples 10 moved the shift to |z| = 4.4 on a 17 % event (an elite of one
    sample is its own mean, with no spread to test it by); the elite now takes `MIN_ELITE`."""
    for s0 in range(5):
        sample = lambda shift, stage: _importance(shift, 10, seed=100 * s0 + stage)
        shift, log = mc.cross_entropy(sample, DIM, LIMITS)
        assert np.linalg.norm(shift) < 1.5, (s0, log)


def test_cross_entropy_resumed_after_a_stage_ends_where_an_unbroken_search_does():
    """Its state after each stage is a checkpoint: stopped after its first stage, resumed from what
    `on_stage` kept, it ends on the unbroken search's shift and log, and draws no stage twice."""
    rare = {"objective": float(ss.norm.isf(1e-4))}  # a rare event: several stages
    drawn = []

    def sample(shift, stage):
        drawn.append(stage)
        return _importance(shift, 200, seed=stage)

    states = []
    whole = mc.cross_entropy(sample, DIM, rare, on_stage=states.append)
    assert len(whole[1]) >= 2, whole[1]
    kept, drawn[:] = [], []
    sr = search.cross_entropy(DIM)

    def stop_after_one(state):
        kept.append(sr.save(state))  # the checkpoint: the state's arrays, restored below
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        mc.cross_entropy(sample, DIM, rare, on_stage=stop_after_one)
    again = mc.cross_entropy(sample, DIM, rare, start=sr.restore(kept[-1], None, "test"))
    np.testing.assert_array_equal(again[0], whole[0])
    assert again[1] == whole[1] and drawn == list(range(len(whole[1])))
    done = mc.cross_entropy(sample, DIM, rare, start=sr.restore(sr.save(states[-1]), None, "test"))
    np.testing.assert_array_equal(done[0], whole[0])  # a finished search, restored, draws nothing more
    assert done[1] == whole[1] and len(drawn) == len(whole[1])
    fresh = sr.restore(sr.save(sr.init()), None, "test")
    assert sr.steps(fresh) == 0 and np.all(fresh.shift == 0) and sr.best(fresh)[1].shape == (1,)


def test_a_cross_entropy_checkpoint_it_could_not_have_written_is_refused_by_field():
    """Every field of a restored state is checked: dtype, shape, and what the search can produce."""
    sr = search.cross_entropy(DIM, stages=3)
    s = sr.init()
    for level in (-3.0, -2.5):  # both stages short of the event (levels < 0)
        z = np.random.default_rng(0).normal(size=(50, DIM))
        s = sr.tell(s, (s.shift, sr.steps(s)), search.Draws(z, np.zeros(50), z[:, 0] + level))
    good = sr.save(s)
    assert sr.steps(sr.restore(good, None, "test")) == 2
    bad = {
        "ce_shift": [good["ce_shift"].astype(np.float32), np.full(DIM, np.nan), np.array(["a"] * DIM)],
        "ce_level": [good["ce_level"].astype(complex), good["ce_level"][None], np.array([0.0, -0.1]),
                     np.array([-np.inf, -0.1]), np.zeros(4)],
        "ce_failures": [np.array([-1, 2]), good["ce_failures"].astype(np.float64)],
        "ce_norm": [np.array([0.5, np.nan]), good["ce_norm"] + 1.0],
    }
    for field, values in bad.items():
        for v in values:
            saved = dict(good, **{field: v})
            if field == "ce_level" and np.ndim(v) == 1 and len(v) == 4:
                saved |= {"ce_failures": np.zeros(4, np.int64), "ce_norm": np.zeros(4)}
            with pytest.raises(ConfigError, match="ce_"):
                sr.restore(saved, None, "test")
    with pytest.raises(ConfigError, match="ce_shift"):  # a shift before any stage is the start's
        sr.restore(dict(sr.save(sr.init()), ce_shift=np.ones(DIM)), None, "test")
    with pytest.raises(ConfigError, match="no field ce_norm"):
        sr.restore({k: v for k, v in good.items() if k != "ce_norm"}, None, "test")


def test_an_importance_study_killed_in_its_cross_entropy_search_resumes_to_the_same_files(tmp_path, monkeypatch):
    """The job saves the cross-entropy state after every stage (`ce_stage`): killed after its
    first stage and resumed, the study writes the unbroken run's shift, log and samples, and the
    resumed search draws only the stages the killed one did not finish."""
    from pathlib import Path

    from coopctl import jobs

    study = tmp_path / "study.toml"
    scene = Path(__file__).resolve().parents[1] / "scenes" / "peel_off_short.toml"
    study.write_text(f'[study]\nscenario = "{scene}"\nsamples = 20\nduration = 0.05\nchunk = 10\n'
                     '[limits]\nobjective = 1e6\n[perturb]\nmass_scale = { dist = "lognormal", median = 1.0, sigma = 0.1 }\n')
    req = lambda out, resume=False: jobs.MonteCarloRequest(str(study), out=str(tmp_path / out), estimator="importance",
                                                           ce_samples=10, resume=resume, impl="xla")
    whole = jobs.montecarlo(req("whole")).summary["importance"]
    assert len(whole["cross_entropy"]) >= 2  # no failures: every stage runs
    real, stages = mc.cross_entropy, []

    def killed(sample, *a, on_stage=None, **kw):
        def stop(state):
            on_stage(state)
            raise KeyboardInterrupt

        return real(lambda mu, k: stages.append(k) or sample(mu, k), *a, on_stage=stop, **kw)

    monkeypatch.setattr(mc, "cross_entropy", killed)
    with pytest.raises(KeyboardInterrupt):
        jobs.montecarlo(req("broken"))
    monkeypatch.setattr(mc, "cross_entropy", lambda sample, *a, **kw: real(
        lambda mu, k: stages.append(k) or sample(mu, k), *a, **kw))
    again = jobs.montecarlo(req("broken", resume=True)).summary["importance"]
    assert again["shift"] == whole["shift"] and again["cross_entropy"] == whole["cross_entropy"]
    assert stages == list(range(len(whole["cross_entropy"])))
    assert (tmp_path / "broken" / "samples.csv").read_bytes() == (tmp_path / "whole" / "samples.csv").read_bytes()


# ----------------------------------------------------------------------------- plain rates and stopping


def test_plain_stopping_takes_the_widest_wilson_interval_of_every_gain_set():
    rng = np.random.default_rng(3)
    j = rng.normal(size=(3, 40, 2))  # 3 chunks of 40 samples, 2 gain sets
    mets = [loss.Metrics(x, x, x, x, np.zeros(x.shape, np.int32), np.zeros(x.shape + (0,)), np.zeros(x.shape + (0,))) for x in j]
    vals = [{} for _ in mets]
    have = np.array([True, True, False])
    k = (j[:2] > LEVEL).reshape(80, 2).sum(0)
    want = max(stats.width(stats.wilson(int(x), 80)) for x in k)
    assert mc.widest(vals, mets, LIMITS, have)["objective"] == want
    assert mc.stopped(vals, mets, LIMITS, want + 1e-9, have) == mc.widest(vals, mets, LIMITS, have)
    assert mc.stopped(vals, mets, LIMITS, want, have) is None and mc.stopped(vals, mets, LIMITS, None, have) is None
    assert mc.widest(vals, mets, LIMITS, np.zeros(3, bool)) == {} and mc.stopped(vals, mets, LIMITS, 1.0, np.zeros(3, bool)) is None
