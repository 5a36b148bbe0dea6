"""Gain schedules (`coopctl.gainsched`): equal knots are the constant gains bit for bit, the blend
has no jump, the gradient in the knots matches central differences, Kronander-Billard's
condition, the projection that keeps it, files and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coopctl import engine, feasible, gainfile, gainsched, hic, rollout, scenario as scn
from coopctl.errors import ConfigError, Problems


@pytest.fixture(scope="module")
def sc():
    return scn.load_scenario("peel_off_short")


def test_equal_knots_are_the_constant_gains_bit_for_bit(sc):
    keys = jax.random.split(jax.random.key(3), 2)
    base = engine.metrics(sc, sc.gains, keys, duration=0.3, impl="xla")  # a schedule runs on XLA only
    for sched in (gainsched.tile(sc.gains, "phase", 3, 4, 0.1), gainsched.tile(sc.gains, "time", 4, 4, 0.3)):
        m = engine.metrics(sc, sched, keys, duration=0.3, impl="xla")
        for a, b in zip(base, m):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    a = rollout.simulate(sc, sc.gains, 1, duration=0.2)
    b = rollout.simulate(sc, gainsched.tile(sc.gains, "phase", 2, 4, 0.1), 1, duration=0.2)
    for f in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=f)


def test_a_schedule_changes_the_run_and_batches(sc):
    keys = jax.random.split(jax.random.key(0), 2)
    s = gainsched.tile(sc.gains, "time", 2, 4, 0.2)
    s.D[0, 1, 0] *= 4.0  # x damping x4 from t = 0.1 s
    one = engine.metrics(sc, s, keys, duration=0.3, impl="xla")
    base = engine.metrics(sc, sc.gains, keys, duration=0.3, impl="xla")
    assert not np.allclose(np.asarray(one.objective), np.asarray(base.objective))
    both = jax.tree.map(lambda a, b: np.stack([a, b]), s, gainsched.tile(sc.gains, "time", 2, 4, 0.2))
    m = engine.metrics(sc, both, keys, duration=0.3, impl="xla")
    assert m.objective.shape == (2, 2)
    np.testing.assert_allclose(np.asarray(m.objective[0]), np.asarray(one.objective), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m.objective[1]), np.asarray(base.objective), rtol=1e-12)


def test_blend_is_smooth_and_follows_its_closed_form():
    g = hic.Gains(np.full(6, 2.0), np.full(6, 10.0), np.full(6, 30.0))
    s = gainsched.tile(g, "phase", 1, 4, tau=0.02)
    s.D[1] = 40.0  # phase 1: damping x4
    dt = 1e-3
    phase = np.array([0] * 50 + [1] * 150)
    with jax.enable_x64(True):
        series = gainsched.series(s, phase, dt)  # the step's own filter (`applied`, `advance`), scanned
    d = series[:, 6]
    a = -np.expm1(-dt / 0.02)
    assert np.all(d[:50] == 10.0) and np.all(series[:, :6] == 2.0)  # equal values stay exact
    assert abs(d[50] / d[49] - 4.0 ** a) < 1e-12  # the first step of phase 1: one blend step
    assert np.max(np.abs(np.diff(np.log(d)))) <= a * np.log(4.0) + 1e-12  # never a jump
    k = np.arange(150)
    np.testing.assert_allclose(np.log(40.0 / d[50:]), np.log(4.0) * (1 - a) ** (k + 1), rtol=1e-9, atol=1e-14)


def test_knots_interpolate_in_the_log():
    g = hic.Gains(np.ones(6), np.ones(6), np.ones(6))
    s = gainsched.tile(g, "time", 3, 4, times=(0.0, 1.0, 3.0))
    s.K[0, 1] = 4.0
    s.K[0, 2] = 16.0
    at = lambda t: float(gainsched.target(gainsched.split(s), 0, t, t)[2][0])
    with jax.enable_x64(True):
        assert at(0.0) == 1.0 and at(0.5) == pytest.approx(2.0, rel=1e-12) and at(2.0) == pytest.approx(8.0, rel=1e-12)
        assert at(3.0) == 16.0 and at(10.0) == 16.0


def test_gradient_in_the_knots_matches_central_differences(sc):
    with jax.enable_x64(True):
        _gradient_check(sc)


def _gradient_check(sc):
    keys = jax.random.split(jax.random.key(5), 2)
    base = gainsched.tile(sc.gains, "time", 2, 4, 0.1, tau=0.02)

    def j(logd):
        s = base._replace(D=jnp.asarray(base.D).at[0, :, 0].set(jnp.exp(logd)))
        return engine.objective(sc, s, keys, duration=0.2, impl="xla")

    h = 1e-5
    for x in (jnp.log(jnp.asarray([100.0, 300.0])), jnp.log(jnp.asarray([100.0, 100.0]))):  # equal knots: a tiled start
        g = jax.grad(j)(x)
        fd = np.array([(j(x.at[i].add(h)) - j(x.at[i].add(-h))) / (2 * h) for i in range(2)])
        assert np.all(np.abs(fd) > 1e-6), fd  # both knots act on J
        np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-9)


def test_kronander_billard_lyapunov_function_decreases():
    """Where the condition holds for alpha, V = (v + alpha x)^2/2 + (k + alpha d - alpha^2) x^2/2
    of x'' + d(t) x' + k(t) x = 0 never grows; a schedule that breaks it is reported as such."""
    rng = np.random.default_rng(0)
    dt, tau = 1e-4, 0.1
    t = np.arange(0, 3, dt)
    d = 6.0 * np.exp(0.3 * np.sin(2 * t))
    k = 10.0 * np.exp(0.3 * np.cos(3 * t))
    alpha = 0.5 * d.min()
    kd, dd = np.gradient(k, dt), np.gradient(d, dt)
    assert np.all(d > alpha) and np.all(kd + alpha * dd - 2 * alpha * k < 0)
    x, v = rng.normal(size=2)
    vs = []
    for i in range(len(t)):
        vs.append(0.5 * (v + alpha * x) ** 2 + 0.5 * (k[i] + alpha * d[i] - alpha ** 2) * x ** 2)
        v += dt * (-d[i] * v - k[i] * x)
        x += dt * v
    assert np.all(np.diff(vs) <= 1e-12)
    g = hic.Gains(np.full(6, 1.0), np.full(6, 6.0), np.full(6, 10.0))
    sel = np.array([0, 1, 0, 1, 1, 1])
    const = gainsched.tile(g, "phase", 1, 4, tau=tau)
    assert np.allclose(gainsched.kb_margin(const, sel, 1e-3)[sel > 0], 1.0)
    wild = gainsched.tile(g, "phase", 1, 4, tau=tau)
    wild.K[2, 0, 1] = 100.0  # a factor 10 in K on the motion axis y: 1 - ln 10 / (2 * 3 * 0.1) < 0
    mu = gainsched.kb_margin(wild, sel, 1e-3)
    assert mu[1] == pytest.approx(1 - np.log(10.0) / (2 * 3.0 * tau)) and mu[1] < 0
    assert np.isnan(mu[0]) and not gainsched.stability(wild, sel, 1e-3)["kb_stable"]
    wild.K[2, 0, 0] = 100.0  # a force axis: no condition
    assert np.isnan(gainsched.kb_margin(wild, sel, 1e-3)[0])


def test_projection_keeps_every_knot_feasible_and_the_condition():
    g = hic.Gains(np.full(6, 20.0), np.full(6, 100.0), np.array([0.0, 200.0, 0.0, 45.0, 45.0, 45.0]))
    sel = np.array([0, 1, 0, 1, 1, 1])
    from coopctl import problem

    s = gainsched.tile(g, "phase", 2, 4, tau=0.1)
    x0 = problem.flat(problem.encode(s, sel))
    assert x0.shape == (4 * 2 * 18,)
    b = feasible.bounds(x0, sel, 1e-3, 100.0, 1.0, 0.1)
    rng = np.random.default_rng(1)
    x = feasible.project(b, x0 + rng.normal(scale=2.0, size=(5, x0.size)))
    assert np.all(x >= b.lo - 1e-12) and np.all(x <= b.hi + 1e-12)
    m, d, k = b.thirds(x)
    assert np.all(d - m <= b.log_d + 1e-12) and np.all((k - m)[..., sel > 0] <= b.log_k + 1e-12)
    assert np.all(feasible.kb(b, x) >= feasible.KB_MIN - 1e-9)
    np.testing.assert_allclose(feasible.project(b, x), x, atol=1e-9)  # a projection: feasible points stay
    back = problem.decode(problem.unflat(x[0]), sel, s)
    assert gainsched.is_schedule(back) and np.shape(back.M) == (4, 2, 6) and back.times == s.times


def test_file_round_trip_and_bad_input(tmp_path, sc):
    s = gainsched.tile(sc.gains, "phase", 2, 4, 10.0)
    s.D[1, 1, 2] = 7.0
    path = tmp_path / "s.toml"
    gainfile.save_gains(s, path, meta={"source": "test"})
    back = gainfile.load_gains(path, 4, 20.0)
    assert back.times == s.times and back.by == "phase" and back.tau == s.tau
    for f in "MDK":
        np.testing.assert_array_equal(getattr(back, f), getattr(s, f))
    with pytest.raises(ConfigError, match="schedule.M"):
        gainfile.load_gains(path, 1, 20.0)  # a constant task schedule has one phase
    text = path.read_text()
    bad = {"times = [0.0, 5.0]": ("times = [0.0, 0.0]", "schedule.times"),
           'by = "phase"': ('by = "sometimes"', "schedule.by"),
           "tau = 0.1": ("tau = -1.0", "schedule.tau")}
    for old, (new, field) in bad.items():
        assert old in text, old
        (tmp_path / "b.toml").write_text(text.replace(old, new, 1))
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            gainfile.load_gains(tmp_path / "b.toml", 4, 20.0)
    (tmp_path / "b.toml").write_text(text.replace("M = [[20.0", "M = [[-20.0", 1))
    with pytest.raises(ConfigError, match=r"phase 0, knot 0\]\.M"):
        gainfile.load_gains(tmp_path / "b.toml", 4, 20.0)
    t = gainsched.tile(sc.gains, "time", 2, 4, 30.0)
    pb = Problems("x")
    gainsched.check(pb, t, 4, 10.0)
    assert any(f == "schedule.times" and "horizon" in m for _, f, m in pb.items)
    for spec in ("phase", "phase:3", "time:2"):
        gainsched.parse_spec(spec)
    for spec in ("time", "phase:0", "phase:x", "knots:2", "", "phase:65", "time:99999999999"):
        with pytest.raises(ValueError, match="phase, phase:K or time:K"):
            gainsched.parse_spec(spec)
    close = gainsched.tile(sc.gains, "time", 2, 4, times=(0.0, 1e-4))  # knots closer than a step
    pb = Problems("x")
    gainsched.check(pb, close, 4, 10.0, dt=1e-3)
    assert any(f == "schedule.times" and "a step" in m for _, f, m in pb.items)
    pb = Problems("x")
    gainsched.check(pb, gainsched.tile(sc.gains, "phase", tau=1e308), 4, 10.0, dt=1e-3)
    assert any(f == "schedule.tau" for _, f, m in pb.items)


def test_pallas_refuses_a_schedule_by_name(sc):
    from coopctl import policy

    with pytest.raises(ConfigError, match="gain schedules"):
        policy.driver("pallas", needs=engine.needs(gainsched.tile(sc.gains)))
    with pytest.raises(ConfigError, match="gain schedules"):
        engine.metrics(sc, gainsched.tile(sc.gains), jax.random.split(jax.random.key(0), 1), duration=0.01, impl="pallas")
    with pytest.raises(ValueError, match="needs its filter"):  # a state made without the schedule
        p = rollout.split(rollout.cast(sc.params))
        s0 = rollout.init(sc.plant, p)
        rollout.step(sc.config, sc.plant, p, gainsched.split(rollout.cast(gainsched.tile(sc.gains))), s0, None)


def test_applied_gains_meet_the_condition_under_random_switching():
    """A schedule with a positive margin: along the gains the filter applies under random phase
    switches, every motion axis has d > alpha and k' + alpha d' - 2 alpha k < 0 (the condition
    itself, rates by differences), with alpha = half the least d of the knots."""
    rng = np.random.default_rng(2)
    sel = np.array([0, 1, 0, 1, 1, 1])
    g = hic.Gains(np.full(6, 2.0), np.full(6, 12.0), np.full(6, 20.0))
    s = gainsched.tile(g, "phase", 3, 4, 0.6, tau=0.1)
    for leaf, scale in (("M", 0.02), ("D", 0.03), ("K", 0.05)):
        getattr(s, leaf)[...] *= np.exp(rng.uniform(-scale, scale, size=(4, 3, 6)))
    mu = gainsched.kb_margin(s, sel, 1e-3)
    assert np.all(mu[sel > 0] > 0) and np.all(mu[sel > 0] < 1)
    dt = 1e-3
    runs = np.concatenate([np.full(rng.integers(20, 400), p % 4) for p in range(12)])
    with jax.enable_x64(True):
        a = gainsched.series(s, runs, dt)
    d, k = a[:, 6:12] / a[:, :6], a[:, 12:] / a[:, :6]
    alpha = 0.5 * np.min(np.asarray(s.D).reshape(-1, 6) / np.asarray(s.M).reshape(-1, 6), 0)
    kd, dd = np.diff(k, axis=0) / dt, np.diff(d, axis=0) / dt
    cond = kd + alpha * dd - 2 * alpha * k[:-1]
    assert np.all(d[:, sel > 0] > alpha[sel > 0]) and np.all(cond[:, sel > 0] < 0)


# ------------------------------------------------------------------------------- commands

def _schedule_file(tmp_path, sc, by="time", k=2, horizon=0.3, name="sched.toml", changes=()):
    s = gainsched.tile(sc.gains, by, k, 4, horizon, tau=0.05)
    for leaf, idx, v in changes:
        getattr(s, leaf)[idx] = v
    path = tmp_path / name
    gainfile.save_gains(s, path)
    return path


def test_simulate_takes_a_schedule_and_draws_its_gains(tmp_path, sc):
    import json

    from click.testing import CliRunner

    from coopctl.cli import main

    path = _schedule_file(tmp_path, sc, changes=[("D", (0, 1, 0), 300.0), ("K", (0, 1, 1), 210.0)])
    r = CliRunner().invoke(main, ["simulate", "peel_off_short", "--gains", str(path), "--duration", "0.3",
                                  "--out", str(tmp_path / "o" / "run.npz")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "o" / "gains.png").is_file()
    summ = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summ["gains"]["times"] == [0.0, 0.15] and summ["metrics"]["schedule_kb_stable"] is True
    assert 0 < summ["metrics"]["schedule_kb_margin"] < 1  # K_y varies: a margin below the constants' 1
    bad = _schedule_file(tmp_path, sc, horizon=1.0, name="late.toml")  # knot at 0.5 s of a 0.3 s run
    r = CliRunner().invoke(main, ["simulate", "peel_off_short", "--gains", str(bad), "--duration", "0.3",
                                  "--out", str(tmp_path / "p" / "run.npz")])
    assert r.exit_code == 2 and "schedule.times" in r.output and "horizon" in r.output


def test_tune_schedule_refuses_bad_specs_and_unstable_starts(tmp_path, sc):
    from click.testing import CliRunner

    from coopctl.cli import main

    base = ["tune", "peel_off_short", "--duration", "0.2", "--seeds", "1", "--eval-seeds", "1", "--steps", "1",
            "--robustness", "none"]
    for spec in ("phase:0", "time", "knots", "phase:99999999999", "phase:60"):  # phase:60: knots closer than dt
        r = CliRunner().invoke(main, base + ["--schedule", spec, "--out", str(tmp_path / "a")])
        assert r.exit_code == 2 and "--schedule" in r.output, r.output
    wild = _schedule_file(tmp_path, sc, by="phase", k=1, horizon=5.0, name="wild.toml", changes=[("K", (2, 0, 1), 2000.0)])
    r = CliRunner().invoke(main, base + ["--init", str(wild), "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "Kronander-Billard" in r.output and "--force" in r.output
    r = CliRunner().invoke(main, base + ["--init", str(wild), "--schedule", "phase:2", "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "--schedule" in r.output


@pytest.mark.slow
def test_tune_schedule_end_to_end_keeps_the_condition(tmp_path):
    import json

    from click.testing import CliRunner

    from coopctl.cli import main

    r = CliRunner().invoke(main, ["tune", "peel_off_short", "--schedule", "phase", "--method", "cma", "--popsize", "6",
                                  "--duration", "0.4", "--seeds", "2", "--eval-seeds", "2", "--steps", "3",
                                  "--robustness", "none", "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "t" / "report.json").read_text())
    assert rep["gains_after"]["by"] == "phase" and np.shape(rep["gains_after"]["M"]) == (4, 1, 6)
    assert rep["kb_margin_after"] >= feasible.KB_MIN - 1e-6 and all(rep["stability_after"].values())
    assert (tmp_path / "t" / "gains.png").is_file()
    tuned = gainfile.load_gains(tmp_path / "t" / "gains.toml", 4, 0.4)
    assert gainsched.is_schedule(tuned) and tuned.shape == (4, 1)
    r = CliRunner().invoke(main, ["tune", "peel_off_short", "--schedule", "time:2", "--method", "lm",  # every method
                                  "--duration", "0.2", "--seeds", "2", "--eval-seeds", "2", "--steps", "2",
                                  "--robustness", "none", "--out", str(tmp_path / "lm")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "lm" / "report.json").read_text())
    assert rep["search"]["method"] == "lm" and rep["train_after"] < rep["train_before"]
    assert rep["gains_after"]["by"] == "time" and np.shape(rep["gains_after"]["M"]) == (1, 2, 6)


STUDY = """
[study]
scenario = "{scenario}"
samples = 24
duration = 0.3
settle = 0.1
chunk = 12
[limits]
objective = 1e6
[perturb]
mass_scale = {{ dist = "lognormal", median = 1.0, sigma = 0.1 }}
"""


@pytest.mark.slow
def test_montecarlo_and_falsify_take_a_schedule(tmp_path, sc):
    """A schedule beside constant gains in one study (the constants tiled into its form: their
    numbers are their own run's), and falsify of a schedule whose worst case re-runs with it."""
    import json
    from pathlib import Path

    from click.testing import CliRunner

    from coopctl.cli import main

    study_path = tmp_path / "study.toml"
    study_path.write_text(STUDY.format(scenario=Path(scn.resolve("peel_off_short"))))
    const = tmp_path / "const.toml"
    gainfile.save_gains(sc.gains, const)
    sched = _schedule_file(tmp_path, sc, changes=[("D", (0, 1, 0), 300.0)])
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(study_path), "--gains", str(const), "--gains", str(sched),
                                  "--out", str(tmp_path / "mc")])
    assert r.exit_code == 0, r.output
    summ = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert set(summ["gain_schedules"]) == {"sched"} and summ["gain_stability"]["sched"]["kb_stable"]
    alone = CliRunner().invoke(main, ["montecarlo", "--study", str(study_path), "--gains", str(const),
                                      "--out", str(tmp_path / "mc1")])
    assert alone.exit_code == 0, alone.output
    one = json.loads((tmp_path / "mc1" / "summary.json").read_text())
    assert one["metrics"] == summ["metrics"]  # the constants, tiled, run as themselves
    assert summ["by_gains"]["sched"]["metrics"] != summ["metrics"]
    r = CliRunner().invoke(main, ["reproduce", str(tmp_path / "mc"), "--sample", "3"])
    assert r.exit_code == 0 and "reproduced" in r.output, r.output
    r = CliRunner().invoke(main, ["falsify", "--mode", "worst", "--study", str(study_path), "--gains", str(sched), "--budget", "8",
                                  "--methods", "montecarlo", "--out", str(tmp_path / "fz")])
    assert r.exit_code == 0, r.output
    fz = json.loads((tmp_path / "fz" / "summary.json").read_text())
    assert str(sched.resolve()) in fz["worst"]["command"] and "[gains]" not in (tmp_path / "fz" / "worst.toml").read_text()
