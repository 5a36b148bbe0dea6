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


def test_tangent_lanes_give_each_start_its_own_gradient():
    """`problem._lanes` (forward mode, one tangent a sample, as the Pallas driver runs it) against
    reverse mode on a function with the objective's shapes: J (K,) and per-seed values (K, S)."""
    from coopctl import problem

    with jax.enable_x64(True):
        def f(th):  # per start k, seed s: a smooth function of all 18 log-gains of start k
            x = jnp.concatenate(th, -1)
            per_seed = jnp.sin(x @ jnp.arange(1.0, 19.0))[..., None] * jnp.arange(1.0, 4.0) + jnp.sum(x ** 3, -1)[..., None]
            return jnp.mean(per_seed, -1), {"objective": per_seed}

        rng = np.random.default_rng(0)
        two = tune.Theta(*(jnp.asarray(rng.normal(size=(2, 6))) for _ in range(3)))
        sel = np.array([1, 0, 1, 1, 0, 1], bool)  # K on axes 1 and 4 (force axes) gets no lane
        active = np.concatenate([np.ones(12, bool), sel])
        v_l, g_l, m_l = problem._lanes(sel, f, two)
        v_r, g_r, m_r = problem._value_and_grad(f, two)
        assert v_l.shape == (2,) and m_l["objective"].shape == (2, 3) and g_l.log_D.shape == (2, 6)
        np.testing.assert_allclose(v_l, v_r, rtol=1e-14)
        np.testing.assert_allclose(m_l["objective"], m_r["objective"], rtol=1e-14)
        flat_l, flat_r = tune.flat(g_l), tune.flat(g_r)
        np.testing.assert_allclose(flat_l[:, active], flat_r[:, active], rtol=1e-12)
        assert np.all(flat_l[:, ~active] == 0) and np.all(flat_r[:, ~active] != 0)
        one = tune.Theta(*(x[1] for x in two))  # unbatched leaves (6,)
        v1, g1, _ = problem._lanes(sel, f, one)
        np.testing.assert_allclose(v1, v_r[1], rtol=1e-14)
        np.testing.assert_allclose(tune.flat(g1), flat_l[1], rtol=1e-14)


def test_pallas_runs_forward_mode_and_refuses_truncation(monkeypatch):
    from coopctl import policy

    monkeypatch.setattr(policy, "gpu", lambda: False)
    assert policy.driver("pallas", grad="forward") == ("pallas", "")
    assert policy.driver("auto", grad="truncated")[0] == "xla"
    with pytest.raises(ConfigError, match="truncated"):
        policy.driver("pallas", grad="truncated")
    assert [policy.tune_grad(d, m) for d, m in (("pallas", "adam"), ("pallas", "hybrid"), ("pallas", "cma"), ("xla", "adam"))] \
        == ["forward", "forward", "reverse", "reverse"]  # --grad auto, on a CPU


@pytest.mark.slow
@pytest.mark.skipif(jax.default_backend() == "cpu", reason="the Pallas kernel runs interpreted on a CPU")
def test_pallas_tangent_lanes_equal_its_reverse_mode(f64):
    """Forward mode through the Pallas kernel (one tangent a lane, Pallas's jvp of the kernel)
    against its custom VJP, float64, on a GPU (the VJP is checked against central differences in
    test_kernel.py)."""
    sc, keys, theta = f64
    with jax.enable_x64(True):
        v_f, g_f, _ = grad_of(sc, keys, theta, grad="forward", impl="pallas")
        v_r, g_r, _ = grad_of(sc, keys, theta, grad="reverse", impl="pallas")
        np.testing.assert_allclose(v_f, v_r, rtol=1e-12)
        for a, b in zip(g_f, g_r):
            np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-12)
        assert float(np.abs(np.asarray(g_f.log_D)).max()) > 0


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


def _search(scenario, **kw):
    # The searches below use 2 Adam starts (and CMA-ES populations of 4) wherever the number does not
    # matter: each start count is another program of ~25 s to compile, the same count one for them all.
    keys = jax.random.split(jax.random.key(1), 2)
    pb = tune.Problem(scenario, keys, settings=tune.Settings(duration=0.3))
    sel = scenario.params.plan.selection
    x0 = tune.flat(tune.encode(scenario.gains, sel))
    return pb, tune.bounds(x0, sel, scenario.config.dt), x0, tune.Options(**kw)


def test_tune_lowers_the_objective_and_resumes_exactly(tmp_path, scenario):
    """Two Adam starts in one batch: the best J never rises, and a run stopped after 2 of 4
    steps and resumed from its checkpoint ends on the same log-gains, bit for bit."""
    pb, b, x0, opt = _search(scenario, method="adam", steps=4, starts=2)
    saved = {}
    res = tune.run(pb, b, x0, opt, callback=lambda r, a: saved.setdefault(r.step, a))
    losses = [r.loss for r in res.history]
    assert losses[-1] < losses[0] and all(b_ <= a_ for a_, b_ in zip(losses, losses[1:]))
    assert res.rollouts == 2 * 2 * 5 and res.x.shape == (2, 18)
    inputs = {"scenario": scenario.source}
    ident = runs.identity("tune", inputs=inputs, settings={"a": 1})
    with runs.folder_run(tmp_path / "t", "tune", ident, inputs, resume=False) as run:
        run.save("checkpoint", saved[1])
    with runs.folder_run(tmp_path / "t", "tune", ident, inputs, resume=True) as run:
        z = dict(run.load("checkpoint"))
    again = tune.run(pb, b, x0, opt, saved=z)
    np.testing.assert_array_equal(again.x, res.x)
    assert [r.loss for r in again.history] == losses and again.rollouts == res.rollouts
    other = runs.identity("tune", inputs=inputs, settings={"a": 2})
    with pytest.raises(coopctl.ConfigError, match="setting a"):
        runs.folder_run(tmp_path / "t", "tune", other, inputs, resume=True)


def test_gradient_steps_stop_once_converged(scenario):
    """`ftol`: a run stops after the first step whose best J fell by at most ftol of itself over
    the last `patience` steps, and says so; ftol 0 runs every step."""
    pb, b, x0, opt = _search(scenario, method="adam", steps=6, starts=2, ftol=10.0, patience=2)  # 2 starts: one program
    res = tune.run(pb, b, x0, opt)
    assert res.stopped == "converged" and len(res.history) == 3
    assert not tune._converged(opt, res.history[:2], 2) and tune._converged(opt, res.history, 3)
    full = tune.run(pb, b, x0, opt._replace(ftol=0.0))
    assert full.stopped == "steps" and len(full.history) == 6
    assert [r.loss for r in full.history[:3]] == [r.loss for r in res.history]
    pb, b, x0, opt = _search(scenario, method="hybrid", steps=4, cma_steps=2, popsize=4, starts=2)
    saved = {}
    tune.run(pb, b, x0, opt._replace(steps=3), callback=lambda r, a: saved.setdefault(r.step, a))
    out = tune.run(pb, b, x0, opt._replace(seconds=1e-9), saved=saved[1])  # resumed at the end of CMA-ES, out of time
    assert out.stopped == "seconds" and len(out.history) == 2


def test_cma_resume_replays_its_generations(scenario):
    """CMA-ES draws from its own generator: a resumed run replays the saved generations without
    rolling them out again and continues exactly as the unbroken run."""
    pb, b, x0, opt = _search(scenario, method="cma", steps=3, popsize=4)
    saved = {}
    res = tune.run(pb, b, x0, opt, callback=lambda r, a: saved.setdefault(r.step, a))
    again = tune.run(pb, b, x0, opt, saved=saved[1])
    np.testing.assert_array_equal(again.x, res.x)
    assert again.rollouts == res.rollouts == 3 * 4 * 2
    assert [r.loss for r in again.history] == [r.loss for r in res.history]
    bad = dict(saved[1], cma_last=saved[1]["cma_last"] + 1e-3)
    with pytest.raises(ConfigError, match="do not replay"):
        tune.run(pb, b, x0, opt, saved=bad)


def test_steps_that_blow_up_are_rejected_and_nothing_ends_in_nan(scenario):
    """At a step size 100x the default every start overshoots: those steps are rejected and
    retried smaller, the kept J stays finite and never rises, and every point stays feasible."""
    pb, b, x0, opt = _search(scenario, method="adam", steps=4, starts=2, lr=20.0, lr_max=40.0)
    res = tune.run(pb, b, x0, opt)
    assert res.rejected > 0 and np.all(np.isfinite(res.j))
    losses = [r.loss for r in res.history]
    assert all(np.isfinite(losses)) and all(b_ <= a_ for a_, b_ in zip(losses, losses[1:]))
    assert np.all(res.x >= b.lo - 1e-9) and np.all(res.x <= b.hi + 1e-9)
    m = tune.margins(res.x[0], scenario.config.dt)
    assert m["dt_D_over_M"] <= 1 + 1e-9 and m["dt2_K_over_M"] <= 1 + 1e-9


def test_projection_lands_in_the_box_and_the_margin():
    """Random points far outside: the projection satisfies every bound, moves feasible points
    not at all, and leaves K_t on force axes where it was."""
    sel = np.array([0, 1, 0, 1, 1, 1], float)
    x0 = np.log(np.array([20, 20, 20, 5, 5, 5, 100, 126, 100, 30, 30, 30, 1, 200, 1, 45, 45, 45], float))
    b = tune.bounds(x0, sel, 1e-3, box=1e4, margin=1.0)
    x = x0 + np.random.default_rng(0).normal(scale=8.0, size=(500, 18))
    p = tune.project(b, x)
    assert np.all(p >= b.lo - 1e-12) and np.all(p <= b.hi + 1e-12)
    assert np.all(p[:, 6:12] - p[:, :6] <= b.log_d + 1e-12)
    assert np.all((p[:, 12:] - p[:, :6])[:, sel > 0] <= b.log_k + 1e-12)
    assert np.all(p[:, 12:][:, sel == 0] == x0[12:][sel == 0])
    np.testing.assert_array_equal(tune.project(b, x0), x0)
    with pytest.raises(ConfigError, match="margin"):  # even D_t / 1.5 over M_t * 1.5 has dt D/M > 1e-3
        tune.bounds(x0, sel, 1e-3, box=1.5, margin=1e-3)
    tight = tune.bounds(x0, sel, 1e-3, box=100.0, margin=1e-3)  # the start is outside; its projection is not
    p0 = tune.project(tight, x0)
    assert np.all(p0 >= tight.lo - 1e-12) and np.all(p0 <= tight.hi + 1e-12)
    assert tune.margins(p0, 1e-3)["dt_D_over_M"] <= 1e-3 * (1 + 1e-9)


def test_projected_gradient_slides_along_the_faces_it_presses():
    """At points on margin and box faces, a small step against `tangent` stays feasible without
    projecting (the faces are linear in log-gains), where one against the gradient does not; it
    still descends (g . t >= 0), no other feasible direction is nearer -g, and inside the set
    it is g itself."""
    sel = np.array([0, 1, 0, 1, 1, 1], float)
    x0 = np.log(np.array([20, 20, 20, 5, 5, 5, 100, 126, 100, 30, 30, 30, 1, 200, 1, 45, 45, 45], float))
    g = np.random.default_rng(1).normal(size=(200, 18))
    inner = tune.bounds(x0, sel, 1e-3, box=1e4, margin=1.0)
    np.testing.assert_array_equal(tune.tangent(inner, np.repeat(x0[None], 200, 0), g * inner.active), g * inner.active)
    b = tune.bounds(x0, sel, 1e-3, box=3.0, margin=2e-3)
    x = tune.project(b, x0 + np.random.default_rng(2).normal(scale=3.0, size=(200, 18)))  # on many faces
    assert np.mean(x[:, 6:12] - x[:, :6] >= b.log_d - 1e-9) > 0.2 and np.mean(np.isclose(x, b.hi) | np.isclose(x, b.lo)) > 0.2
    t = tune.tangent(b, x, g * b.active)
    assert np.all(np.sum(t * g * b.active, -1) >= -1e-12)
    step = x - 1e-6 * t
    assert np.max(np.abs(tune.project(b, step) - step)) < 1e-12
    plain = x - 1e-6 * g * b.active  # the gradient itself presses against the faces: projecting moves it
    assert np.max(np.abs(tune.project(b, plain) - plain)) > 1e-7
    for seed in range(4):  # -t is the feasible direction nearest -g: other feasible directions are no nearer
        other = tune.tangent(b, x, (g + 0.3 * np.random.default_rng(10 + seed).normal(size=g.shape)) * b.active)
        assert np.all(np.sum((t - g * b.active) ** 2, -1) <= np.sum((other - g * b.active) ** 2, -1) + 1e-12)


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
    assert int(a.result) == loss.NONFINITE
    assert int(b.result) == loss.OUT_OF_BOUNDS
    assert int(c.result) == loss.OK
    _, a2 = step((far, a))  # the cause is the first one: a sample stays non-finite
    assert int(a2.result) == loss.NONFINITE


def test_recipe_segment_field_is_refused_by_name():
    """The two-level remat is gone: a recipe that still sets `segment` is told so, not silently ignored."""
    with pytest.raises(ConfigError, match="tune.segment.*removed"):
        tune.check_recipe({"segment": 100}, "recipe.toml")


def test_report_work_ahead_runs_beside_the_search_and_changes_nothing(scenario, tmp_path, monkeypatch):
    """`coopctl tune` compiles its report on a thread while the search runs (`jobs._tune.Ahead`): the
    start's figure rollout it gives is the one the finish would simulate, a search beside it ends
    where it ends alone, and where the thread fails the command still writes every file."""
    from click.testing import CliRunner

    from coopctl import cli
    from coopctl.jobs import _tune as tj

    assert tj.Ahead(lambda: 3).result() == 3 and tj.Ahead(lambda: 1 / 0).result() is None
    pb, b, x0, opt = _search(scenario, method="adam", steps=3, starts=2)
    fresh = jax.random.split(jax.random.key(2), 3)
    opts = tune.recipe_defaults() | {"duration": 0.3, "impl": None}
    alone = tune.run(pb, b, x0, opt)
    ahead = tj.Ahead(lambda: tj.report_ahead(scenario, opts, x0, pb.keys, fresh, None))
    beside = tune.run(pb, b, x0, opt)
    got = ahead.result()
    assert got is not None
    start = jax.tree.map(np.asarray, tune.decode(tune.unflat(x0), scenario.params.plan.selection, rollout.cast(scenario.gains)))
    jax.tree.map(np.testing.assert_array_equal, got, rollout.simulate(scenario, start, fresh[0], duration=0.3))
    np.testing.assert_array_equal(beside.x, alone.x)

    def broken(*a):
        raise RuntimeError("ahead failed")

    monkeypatch.setattr(tj, "report_ahead", broken)
    out = tmp_path / "t"
    r = CliRunner().invoke(cli.main, ["tune", "peel_off", "--duration", "0.2", "--seeds", "2", "--eval-seeds", "2",
                                      "--starts", "2", "--robustness", "none", "--steps", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert all((out / f).is_file() for f in ("gains.toml", "report.json", "force_before_after.png", "loss.png"))


def test_report_work_ahead_keeps_the_callers_x64():
    """A `jax.enable_x64` context belongs to its thread: `jobs._tune.Ahead` carries the caller's setting over."""
    from coopctl.jobs import _tune as tj

    for on in (True, False):
        with jax.enable_x64(on):
            assert tj.Ahead(lambda: jnp.zeros(1).dtype).result() == (jnp.float64 if on else jnp.float32)


def test_report_scores_each_seed_set_on_its_own_seeds(scenario):
    """`tune.report` runs the training and fresh seeds in one batch: each J is still the
    objective of its own seeds alone (a cut in the wrong place, or the sets swapped, fails)."""
    keys, fresh = jax.random.split(jax.random.key(3), 2), jax.random.split(jax.random.key(4), 3)
    sel = scenario.params.plan.selection
    x0 = tune.flat(tune.encode(rollout.cast(scenario.gains), sel))
    x = x0 + np.linspace(-0.3, 0.3, 18)  # another gain set, still stable
    opts = tune.recipe_defaults() | {"duration": DUR, "impl": None}
    rep, start, tuned = tune.report(scenario, opts, x0, x, keys, fresh, None)
    for name, k in (("train", keys), ("fresh", fresh)):
        for when, g in (("before", start), ("after", tuned)):
            alone = float(engine.objective(scenario, g, k, duration=DUR))
            assert rep[f"{name}_{when}"] == pytest.approx(alone, rel=1e-6), (name, when)
    assert abs(rep["train_before"] / rep["fresh_before"] - 1) > 1e-3  # the sets' J differ by far more than the tolerance
    half = tune.finer(scenario)
    for when, g in (("before", start), ("after", tuned)):
        alone = float(engine.objective(half, g, fresh, duration=DUR))
        assert rep["dt_half"][f"fresh_{when}"] == pytest.approx(alone, rel=1e-6), when


def _fake_objective(monkeypatch):
    """tune.run on a quadratic in place of the rollouts (no compile): J = |x - x*|^2."""
    def vg(problem):
        aim = np.zeros(18)
        return lambda x: (np.sum((x - aim) ** 2, -1), 2 * (x - aim))

    monkeypatch.setattr(tune, "_vg", vg)
    monkeypatch.setattr(tune, "value_function", lambda problem, **kw: lambda th: np.sum(tune.flat(th) ** 2, -1))
    gn = lambda x: (np.sum(x ** 2, -1), tune.lsq.Derivatives(2 * x, np.broadcast_to(2 * np.eye(18), (len(x), 18, 18))))
    monkeypatch.setattr(tune.lsq, "function", lambda problem, active: gn)


@pytest.mark.parametrize("method", ["adam", "cma", "hybrid", "lm"])
def test_a_checkpoint_that_does_not_fit_the_run_is_refused_by_field(scenario, monkeypatch, method):
    """Defect 6: a checkpoint is checked field by field against the state this run would build:
    a wrong-shaped array, a negative step, a step its state has not taken, a field no run saves
    are each one ConfigError naming the field, from `check_checkpoint` and from `run` alike."""
    _fake_objective(monkeypatch)
    pb, b, x0, opt = _search(scenario, method=method, steps=4, starts=2, popsize=4, cma_steps=2)
    saved = []
    tune.run(pb, b, x0, opt, callback=lambda r, a: saved.append(dict(a)))
    good = saved[-1]
    tune.check_checkpoint(good, pb, b, x0, opt)
    assert tune.run(pb, b, x0, opt, saved=saved[1]).history[-1].step == 3
    name = {"cma": "cma_top_x", "lm": "lm_x"}.get(method, "adam_x")
    bad = {"shape": (dict(good, **{name: good[name][:, :5]}), name),
           "negative step": (dict(good, step=np.asarray(-5)), "step"),
           "step not taken": (dict(good, step=np.asarray(2)), "step"),
           "extra field": (dict(good, other=np.zeros(3)), "other"),
           "history": (dict(good, hist_loss=good["hist_loss"][:2]), "hist_loss")}
    for what, (arrays, field) in bad.items():
        with pytest.raises(ConfigError, match=field) as e:
            tune.check_checkpoint(arrays, pb, b, x0, opt, where="out")
        assert len(e.value.problems) == 1 and e.value.problems[0][:2] == ("out", "--resume"), what
        with pytest.raises(ConfigError, match=field):
            tune.run(pb, b, x0, opt, saved=arrays)
    with pytest.raises(ConfigError, match="--steps >= 4"):
        tune.check_checkpoint(good, pb, b, x0, opt._replace(steps=3, cma_steps=1))
