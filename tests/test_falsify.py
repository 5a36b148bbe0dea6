"""Beyond plain Monte Carlo: the study in standard-normal coordinates, importance sampling against
closed forms, sequential stopping, scenario perturbations, falsification and robust tuning."""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from click.testing import CliRunner
from scipy import stats

from coopctl import falsify as fz, loss, montecarlo as mc, reliability, rollout, scenario as scn, search, study, uncertainty
from coopctl import stats as cstats
from coopctl.cli import main

ROOT = Path(__file__).resolve().parents[1]

TINY = """
[study]
scenario = "{scenario}"
samples = 120
duration = 0.3
settle = 0.1
chunk = 40
[limits]
objective = {limit}
[perturb]
A_f_scale = {{ dist = "truncnormal", mean = 1.0, std = 0.2, low = 0.5, high = 1.5 }}
sensor_bias = {{ dist = "normal", mean = 0.0, std = [1.0, 1.0, 1.0, 0.1, 0.1, 0.1] }}
mass_scale = {{ dist = "lognormal", median = 1.0, sigma = 0.1 }}
arm_K_scale = {{ dist = "uniform", low = 0.8, high = 1.2 }}
"""


def _study(tmp_path, limit=1e6, name="study.toml"):
    p = tmp_path / name
    p.write_text(TINY.format(scenario=ROOT / "scenes" / "peel_off_short.toml", limit=limit))
    return p


def _gains(tmp_path, gains=None, name="gains.toml"):
    g = gains or scn.load_scenario("peel_off_short").gains
    p = tmp_path / name
    p.write_text("[gains]\n" + "".join(f"{k} = {[float(x) for x in v]}\n" for k, v in zip("MDK", g)))
    return p


def _metrics(**kw):
    n = len(next(iter(kw.values())))
    base = {f: np.zeros(n) for f in loss.COLUMNS} | {f: np.zeros(n, bool) for f in ("diverged", "nonfinite")}
    return loss.from_columns(base | kw)


# ------------------------------------------------------------------------------- z coordinates


def test_from_normal_gives_each_distribution_its_law():
    spec = {"com_offset": {"dist": "normal", "mean": 2.0, "std": 0.5},
            "mass_scale": {"dist": "lognormal", "median": 3.0, "sigma": 0.2},
            "init_pos_error": {"dist": "truncnormal", "mean": 0.0, "std": 1.0, "low": -1.0, "high": 2.0},
            "sensor_bias": {"dist": "uniform", "low": -1.0, "high": 3.0},
            "A_f_scale": {"dist": "constant", "value": 0.7}}
    st = study.parse({"perturb": spec}, 3)
    assert study.dims(st.draws, 3) == 3 + 1 + 3 + 6
    z = jax.random.normal(jax.random.key(3), (40000, study.dims(st.draws, 3)))
    v = jax.vmap(lambda x: study.from_normal(st.draws, x, 3))(z)
    laws = {"com_offset": stats.norm(2.0, 0.5), "mass_scale": stats.lognorm(0.2, scale=3.0),
            "init_pos_error": stats.truncnorm(-1.0, 2.0), "sensor_bias": stats.uniform(-1.0, 4.0)}
    for name, law in laws.items():
        x = np.asarray(v[name], np.float64).ravel()
        assert stats.kstest(x, law.cdf).statistic < 0.01, name
    assert np.all(np.asarray(v["A_f_scale"]) == np.float32(0.7))


# ------------------------------------------------------------------------------- importance sampling


def _linear_event(a, level):
    """Samples of a linear limit state: objective = exp(a . z), failure when a . z > level."""

    def metrics_of(z):
        return _metrics(objective=np.exp(np.asarray(z, np.float64) @ a))

    return metrics_of, {"objective": math.exp(level)}


def test_importance_sampling_matches_the_closed_form_of_a_rare_linear_event():
    dim, level = 12, 4.0  # P(N(0, 1) > 4) = 3.2e-5
    a = np.zeros(dim)
    a[[1, 5]] = [0.6, 0.8]
    metrics_of, limits = _linear_event(a, level)
    draw = jax.jit(jax.vmap(lambda i, s, mu: mc.shifted_sample((), None, s, i, mu)[::2], in_axes=(0, None, None)))

    def sample(shift, stage, n=2000, seed=None):
        z, lw = draw(jnp.arange(n), 100 + stage if seed is None else seed, jnp.asarray(shift, jnp.float32))
        return np.asarray(z, np.float64), np.asarray(lw, np.float64), metrics_of(z)

    shift, log = mc.cross_entropy(sample, dim, limits)
    assert log[-1]["level"] == 0 and len(log) < 10
    assert np.linalg.norm(shift[[0, 2, 3, 4, 6, 7, 8, 9, 10, 11]]) < 0.5  # the directions that do not matter stay put
    z, lw, m = sample(shift, 0, n=4000, seed=0)
    est = cstats.weighted_failures(m, limits, lw)["objective"]
    exact = stats.norm.sf(level)
    assert est["ci95"][0] <= exact <= est["ci95"][1]
    assert abs(est["p"] / exact - 1) < 0.2 and est["ess"] > 200
    # plain sampling would need ~ 1 / p = 30,000 samples to see one failure; 4,000 + CE gave a 20 % estimate
    z0, lw0, m0 = sample(np.zeros(dim), 0, n=4000, seed=0)
    assert cstats.weighted_failures(m0, limits, lw0)["objective"]["count"] <= 2


def test_zero_log_weights_are_plain_monte_carlo():
    m = _metrics(objective=np.array([1.0, 5.0, 2.0, 7.0]), diverged=np.array([False, False, True, False]))
    lim = {"objective": 4.0}
    w = cstats.weighted_failures(m, lim, np.zeros(4))
    p = cstats.failures(m, lim)
    for k in p:
        assert w[k]["p"] == p[k]["p"] and w[k]["count"] == p[k]["count"]
    assert mc.scores(m, lim)[2] == math.inf and mc.scores(m, lim)[3] == pytest.approx(math.log(7 / 4))


def test_importance_cli_runs_cross_entropy_and_reports_weights(tmp_path):
    p = _study(tmp_path, limit=1e6)
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--estimator", "importance", "--ce-samples", "40",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["estimator"] == "importance" and 1 <= len(s["importance"]["cross_entropy"]) <= 10
    assert len(s["importance"]["shift"]) == 1 + 6 + 1 + 3
    assert s["failures"]["any"]["count"] == 0 and "ess" in s["failures"]["any"]
    header = (tmp_path / "o" / "samples.csv").read_text().splitlines()[0].split(",")
    assert header[-1] == "log_weight"


def test_importance_options_without_importance_are_refused(tmp_path):
    for args in (["--event", "objective"], ["--ce-samples", "100"]):
        r = CliRunner().invoke(main, ["montecarlo", "--study", str(_study(tmp_path)), *args, "--out", str(tmp_path / "o")])
        assert r.exit_code == 2 and args[0] in r.output and "--estimator importance" in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, field", [(["--event", "rms_depth"], "--event"),
                                         (["--gains", "G", "--gains", "G"], "--gains")])
def test_importance_refuses_what_it_cannot_aim_at(tmp_path, args, field):
    p = _study(tmp_path)
    g = str(_gains(tmp_path))
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--estimator", "importance",
                                  *[g if a == "G" else a for a in args], "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and field in r.output


# ------------------------------------------------------------------------------- sequential stopping


def test_until_ci_stops_at_the_first_chunk_narrow_enough(tmp_path):
    p = _study(tmp_path, limit=1e6)
    # chunks of 20 (the next test's: one program for both); the stop is checked after each chunk
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--chunk", "20", "--until-ci", "0.1",
                                  "--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    # no failure: the Wilson width after n samples is about z^2 / n = 3.84 / n, under 0.1 from n = 40 (two chunks;
    # after the first, n = 20, it is not)
    assert s["stopping"]["stopped_by"] == "width" and s["samples"] == 40 == s["stopping"]["samples"]
    assert max(s["stopping"]["widest"].values()) < 0.1
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--chunk", "20", "--until-ci", "0.001",
                                  "--out", str(tmp_path / "b")])
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert s["stopping"]["stopped_by"] == "budget" and s["samples"] == 120


def test_until_ci_resumed_past_a_lost_chunk_stops_where_an_unbroken_run_does(tmp_path):
    """A damaged chunk after the stopping point must not shift rows: the resumed run keeps the same
    prefix of samples, row i is sample i, and --worst re-runs the sample the table names."""
    p = _study(tmp_path, limit=1e6)
    a, b = tmp_path / "a", tmp_path / "b"
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--samples", "120", "--chunk", "20", "--out", str(a)])
    assert r.exit_code == 0, r.output
    (a / ".coopctl" / "montecarlo" / "chunk_00001.npz").write_bytes(b"garbage")
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--samples", "120", "--chunk", "20", "--until-ci", "0.1",
                                  "--resume", "--out", str(a)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--samples", "120", "--chunk", "20", "--until-ci", "0.1",
                                  "--out", str(b)])
    assert r.exit_code == 0, r.output
    assert (a / "samples.csv").read_bytes() == (b / "samples.csv").read_bytes()
    s = json.loads((a / "summary.json").read_text())
    assert s["stopping"]["samples"] == 40 == json.loads((b / "summary.json").read_text())["stopping"]["samples"]


# ------------------------------------------------------------------------------- scenario perturbations


def test_scenario_perturb_table_is_one_study_sample(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('extends = "peel_off_short"\n[perturb]\nmass_scale = 1.25\n'
                 'grasp_pos_error = { value = [[0.001, 0.0, 0.0], [0.0, 0.002, 0.0], [0.0, 0.0, 0.003]], apply = "both" }\n')
    base, sc = scn.load_scenario("peel_off_short"), scn.load_scenario(p)
    assert sc.params.plant.mass == pytest.approx(12.5) and sc.params.model.mass == base.params.model.mass
    d = np.diag([0.001, 0.002, 0.003])
    np.testing.assert_allclose(sc.params.plant.grasp_pos, base.params.plant.grasp_pos + d)
    np.testing.assert_allclose(sc.params.model.grasp_pos, base.params.model.grasp_pos + d)


@pytest.mark.parametrize("line, field", [("mass_scale = -1.0", "perturb.mass_scale"), ("nope = 1.0", "perturb.nope"),
                                         ("arm_M_scale = [1.0, 2.0]", "perturb.arm_M_scale"),
                                         ('sensor_bias = { value = 1.0, apply = "both" }', "perturb.sensor_bias.apply"),
                                         ('mass_scale = { dist = "normal", mean = 1.0, std = 0.1 }', "perturb.mass_scale")])
def test_bad_scenario_perturbation_names_the_field(tmp_path, line, field):
    p = tmp_path / "s.toml"
    p.write_text(f'extends = "peel_off_short"\n[perturb]\n{line}\n')
    r = CliRunner().invoke(main, ["simulate", str(p), "--duration", "0.01", "--out", str(tmp_path / "r.npz")])
    assert r.exit_code == 2 and field in r.output


# ------------------------------------------------------------------------------- falsification


@pytest.fixture(scope="module")
def falsified(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("falsify")
    base = scn.load_scenario("peel_off_short")
    st = study.load(_study(tmp, limit=1e6), base.n_arms)
    s = fz.setup(base, st, base.gains, "objective")
    z0 = np.random.default_rng(1).normal(size=(64, s.dim))
    j0, _ = fz.score(s, z0, np.arange(64))  # log(J / 1e6)
    limit = 1e6 * float(np.exp(np.quantile(j0, 0.97)))  # a limit about 3 % of plain samples break
    p = _study(tmp, limit=limit)
    out = tmp / "out"
    r = CliRunner().invoke(main, ["falsify", "--mode", "worst", "--study", str(p), "--gains", str(_gains(tmp)), "--budget", "48",
                                  "--restarts", "4", "--lr", "0.3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out, limit, json.loads((out / "summary.json").read_text())


def test_falsify_writes_its_summary_figure_and_worst_case(falsified):
    out, limit, s = falsified
    assert set(s["methods"]) == {"gradient", "montecarlo", "cma"} and (out / "falsify.png").is_file()
    assert all(m["rollouts"] == 48 and m["stopped"] == "budget" for m in s["methods"].values())  # none diverged here
    best = max(m["best"] for m in s["methods"].values())
    assert s["worst"]["score"] == best
    assert s["methods"][s["worst"]["method"]]["violated"] == (best >= 0)
    for m in s["methods"].values():  # every search stays in the support: |z| <= 4 for gradient and CMA-ES
        if m is not s["methods"]["montecarlo"]:
            assert np.max(np.abs(m["z"])) <= fz.K_SIGMA + 1e-6


def test_gradient_ascent_breaks_the_limit_that_plain_sampling_rarely_breaks(falsified):
    _, _, s = falsified
    g = s["methods"]["gradient"]
    assert g["violated"] and g["rollouts_to_first_violation"] <= 48 and g["rollouts_to_first_violation"] % 4 == 0
    assert g["best"] > s["methods"]["montecarlo"]["best"]  # 12 steps of 4 restarts against 48 plain draws
    assert s["worst"]["reproduced"]["score"] == pytest.approx(s["worst"]["score"], abs=1e-4)


def test_worst_toml_reruns_to_the_same_numbers_with_simulate(falsified, tmp_path):
    out, limit, s = falsified
    w = s["worst"]
    r = CliRunner().invoke(main, ["simulate", str(out / "worst.toml"), "--seed", str(w["noise_seed"]),
                                  "--out", str(tmp_path / "run.npz")])
    assert r.exit_code in (0, 1), r.output
    got = json.loads((tmp_path / "summary.json").read_text())["metrics"]
    assert got["study_objective"] == w["reproduced"]["study_objective"]  # simulate prints what the summary recorded
    # the search ran the same plant in a batch of traced plants; the scenario compiles it in: float32 rounding only
    assert math.log(got["study_objective"] / limit) == pytest.approx(w["score"], abs=1e-4)


def test_falsify_bad_input_exits_2_naming_the_field(tmp_path):
    g = str(_gains(tmp_path))
    empty = tmp_path / "empty.toml"
    empty.write_text('[study]\nscenario = "peel_off_short"\nduration = 0.1\n[limits]\nobjective = 10.0\n')
    nolim = tmp_path / "nolim.toml"
    nolim.write_text(TINY.format(scenario="peel_off_short", limit=1.0).replace("objective = 1.0", "nope = 1.0"))
    bad = scn.load_scenario("peel_off_short").gains._replace(D=np.full(6, 3000.0), M=np.full(6, 1.0))
    wide = tmp_path / "wide.toml"  # exp(4 sigma) overflows: the edge of the search is no plant
    wide.write_text(TINY.format(scenario="peel_off_short", limit=1.0).replace("sigma = 0.1", "sigma = 1e3"))
    for args, field in (([str(empty), g], "perturb"), ([str(nolim), g], "limits.nope"),
                        ([str(_study(tmp_path)), str(_gains(tmp_path, bad, "bad.toml"))], "gains"),
                        ([str(wide), g], "perturb.mass_scale")):
        r = CliRunner().invoke(main, ["falsify", "--study", args[0], "--gains", args[1], "--out", str(tmp_path / "o")])
        assert r.exit_code == 2 and field in r.output, r.output
    r = CliRunner().invoke(main, ["falsify", "--study", str(_study(tmp_path)), "--gains", g, "--budget", "0"])
    assert r.exit_code == 2 and "--budget" in r.output


def test_falsify_gradient_matches_finite_differences(tmp_path):
    base = scn.load_scenario("peel_off_short")
    st = study.load(_study(tmp_path), base.n_arms)._replace(duration=0.05, settle=0.0)
    s = fz.setup(base, st, base.gains, "objective")
    # two restarts, the first checked (the second: a batch of one compiles 2.5x slower on a CPU)
    y = jnp.asarray(np.random.default_rng(0).normal(size=(2, s.dim)) * 0.3, jnp.float32)
    seeds = jnp.asarray([3, 4], jnp.int32)
    args = (s.cfg, s.plant, s.draws, s.n_steps, s.skip, s.params, s.gains, s.weights, s.limits, s.target)
    v, g, _ = fz._ascent(*args, y, seeds)
    f = lambda yy: float(fz._score(*args, fz.K_SIGMA * jnp.tanh(yy), seeds)[0][0])
    for i in (0, 3, 7):  # A_f_scale, a sensor-bias axis, mass_scale
        e = jnp.zeros_like(y).at[0, i].set(1e-2)
        fd = (f(y + e) - f(y - e)) / 2e-2
        assert float(g[0, i]) == pytest.approx(fd, rel=0.05, abs=1e-3), i


# ------------------------------------------------------------------------------- the design point (FORM)


def _state(v, g):
    """A batched limit state `u (R, n) -> (score (R,), gradient (R, n))` from per-point callables."""
    return lambda u: (np.array([v(x) for x in u]), np.array([g(x) for x in u]))


def _form(state, n, restarts=4, budget=200, seed=0):
    u0 = np.asarray(jax.random.normal(jax.random.key(seed), (restarts, n)), np.float64)
    u0[0] = 0.0
    return reliability.form(state, u0, np.full(n, 8.0), budget)


def test_form_finds_a_paraboloids_design_point_its_curvature_and_breitungs_probability():
    """Failure where u0 + 0.1 u1^2 >= 3 (u2 idle): beta = 3 at (3, 0, 0); the surface bends toward
    the origin along u1 with curvature -0.2 (failure grows past the half-space), none along u2."""
    d = _form(_state(lambda x: x[0] + 0.1 * x[1] ** 2 - 3.0, lambda x: np.array([1.0, 0.2 * x[1], 0.0])), 3)
    assert d.beta == pytest.approx(3.0, abs=2 * reliability.EPS) and d.score >= 0 and d.stopped == "converged"
    assert np.allclose(d.u, [d.beta, 0, 0], atol=1e-6) and d.alignment == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(np.sort(d.curvatures), [-0.2, 0.0], atol=1e-9) and d.sorm_evaluations == 4  # 2 (n - 1), one batch of 4
    assert d.sorm_asymmetry < 1e-9
    assert d.pf_form == pytest.approx(stats.norm.sf(d.beta), rel=1e-12)
    assert d.pf_sorm == pytest.approx(stats.norm.sf(d.beta) / math.sqrt(1 - 0.2 * d.beta), rel=1e-9)


def test_form_reports_each_region_of_a_two_sided_failure_nearest_first():
    """Failure where |u0 - 0.5| >= 3.5 (u0 <= -3 or u0 >= 4): the restarts that start on either side
    of 0.5 find either design point."""
    d = _form(_state(lambda x: (x[0] - 0.5) ** 2 - 12.25, lambda x: np.array([2 * (x[0] - 0.5), 0.0])), 2, restarts=8)
    (b1, p1), (b2, p2) = d.points[:2]
    assert b1 == pytest.approx(3.0, abs=0.01) and b2 == pytest.approx(4.0, abs=0.01) and p1[0] < 0 < p2[0]
    assert d.beta == b1 and d.pf_form == pytest.approx(stats.norm.sf(b1))


def test_form_closes_in_on_a_failure_that_has_no_gradient():
    """A divergence (score +inf, no gradient) past u0 = 2 before the smooth score reaches the limit
    at 5: the nearest failure is the divergence's edge, found by halving the step, from the
    origin and from starts inside the divergence (which step back toward the origin)."""
    state = _state(lambda x: np.inf if x[0] >= 2.0 else x[0] - 5.0, lambda x: np.array([1.0, 0.0]))
    u0 = np.array([[0.0, 0.0], [6.0, 0.5], [7.0, -0.3]])
    d = reliability.form(state, u0, np.full(2, 8.0), 200)
    assert 2.0 <= d.beta <= 2.0 * (1 + 10 * reliability.TOL) and d.score == np.inf
    assert d.curvatures is None and d.pf_sorm is None and d.alignment is None  # no gradient at a divergence: no SORM
    for start in u0[1:]:  # each restart alone gets there too
        one = reliability.form(state, start[None], np.full(2, 8.0), 200)
        assert 2.0 <= one.beta <= 2.1, (start, one.beta)


def test_form_steps_inside_the_reach_toward_a_linearisation_far_past_it():
    """Failure where exp(u0 - 5) >= 1 (beta = 5): at the origin the gradient is e^-5, so the
    linearisation's point lies near u0 = 148, far past the reach (8). The step aims at its clip, so
    that halving it moves the candidate (aimed past the reach, every halving gave the same
    clipped point and the restart stalled at 8)."""
    state = _state(lambda x: math.expm1(x[0] - 5.0), lambda x: np.array([math.exp(x[0] - 5.0), 0.0]))
    d = reliability.form(state, np.zeros((1, 2)), np.full(2, 8.0), 200)
    assert d.beta == pytest.approx(5.0, abs=2 * reliability.EPS) and d.stopped == "converged"


@pytest.mark.parametrize("n, a", [(3, 0.16), (10, 0.145)])
def test_breitung_is_not_given_where_it_blows_up(n, a):
    """Failure where u0 + a (u1^2 + ... + u_{n-1}^2) >= 3: beta = 3 with kappa_i = -2a. At a = 0.16
    on 2 axes 1 + beta kappa_i = 0.04 < SORM_FLOOR (Breitung would give 0.034); at a = 0.145 on 9
    it is 0.13, but the product gives 13, not a probability. SORM is not given; the curvatures are."""
    state = _state(lambda x: x[0] + a * np.sum(x[1:] ** 2) - 3.0, lambda x: np.concatenate([[1.0], 2 * a * x[1:]]))
    d = _form(state, n)
    assert d.beta == pytest.approx(3.0, abs=2 * reliability.EPS) and np.allclose(d.curvatures, -2 * a, atol=1e-6)
    assert d.pf_sorm is None and d.pf_form == pytest.approx(stats.norm.sf(d.beta), rel=1e-12)


def test_mixture_weights_of_far_design_points_stay_finite():
    """Phi(-40) underflows float64; the weights in proportion to Phi(-beta_k) are taken in logs."""
    from coopctl.jobs import _montecarlo

    _, lw = _montecarlo._mixture({"centres": np.zeros((2, 3)), "beta": np.array([40.0, 40.5])})
    assert np.all(np.isfinite(lw)) and np.logaddexp.reduce(lw) == pytest.approx(0.0, abs=1e-12)
    assert lw[0] - lw[1] == pytest.approx(stats.norm.logsf(40.0) - stats.norm.logsf(40.5), rel=1e-9)


def test_form_without_a_failure_says_so():
    d = _form(_state(lambda x: -1.0 - x @ x, lambda x: -2.0 * x), 2, budget=40)
    assert d.beta == np.inf and not d.points and d.pf_form is None and d.pf_sorm is None and d.first is None
    assert d.spent <= 40


def test_design_reach_stops_where_a_draws_support_ends():
    """The design search's bound on each |u_i|: 8 where the draw stays in its support there and
    moves smoothly up to there, else the first of REACH that does: a lognormal of sigma 12
    overflows float32 at u = 8 (e^96), not at 7; a uniform's float32 steps stop before 5; a
    truncated normal whose upper bound is 90 sigma out jumps to it (10) near u = 5.5, and one
    whose lower bound is 1.7 sigma up near 4.85."""
    st = study.parse({"perturb": {"mass_scale": {"dist": "lognormal", "median": 1.0, "sigma": 12.0},
                                  "inertia_scale": {"dist": "lognormal", "median": 1.0, "sigma": 0.15},
                                  "arm_M_scale": {"dist": "uniform", "low": 0.8, "high": 1.2},
                                  "A_f_scale": {"dist": "truncnormal", "mean": 1.0, "std": 0.1, "low": 0.5, "high": 10.0},
                                  "A_tau_scale": {"dist": "truncnormal", "mean": 1.0, "std": 0.1, "low": 1.17, "high": 10.0},
                                  "sensor_noise_power": {"dist": "constant", "value": 0.2}}}, 3)
    assert fz._reach(st.draws, 3, jnp.float32) == (7.0, 8.0, 4.0, 4.0, 4.0, 5.0, 4.0)


ONE_AXIS = """
[study]
scenario = "{scenario}"
duration = 0.3
settle = 0.1
noise = false
[limits]
objective = {limit!r}
[perturb]
mass_scale = {{ dist = "lognormal", median = 1.0, sigma = 0.1 }}
"""


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    """`coopctl falsify` (--mode probable, the default) on one axis with a closed form: the mass
    lognormal (sigma 0.1), no noise, the limit J at the mass exp(0.1 x 2.5), so that beta = 2.5
    where no nearer mass breaks it (checked on a grid)."""
    tmp = tmp_path_factory.mktemp("design")
    base = scn.load_scenario("peel_off_short")
    p = tmp / "one.toml"
    p.write_text(ONE_AXIS.format(scenario=ROOT / "scenes" / "peel_off_short.toml", limit=1.0))
    s = fz.setup(base, study.load(p, base.n_arms), base.gains, "objective")
    grid = np.linspace(-2.5, 2.5, 11)[1:-1, None]
    v, _ = fz.score(s, np.concatenate([[[2.5]], grid]), np.zeros(len(grid) + 1, int))
    assert np.all(v[1:] < v[0])  # J(u) < J(2.5) for |u| < 2.5: no nearer failure
    limit = float(np.exp(v[0]))
    p.write_text(ONE_AXIS.format(scenario=ROOT / "scenes" / "peel_off_short.toml", limit=limit))
    out = tmp / "out"
    r = CliRunner().invoke(main, ["falsify", "--study", str(p), "--gains", str(_gains(tmp)), "--restarts", "4",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out, limit, json.loads((out / "summary.json").read_text()), r.output, p


def test_design_point_matches_the_closed_form_of_one_axis(designed):
    out, limit, s, output, _ = designed
    d = s["design"]
    assert s["mode"] == "probable" and set(s["methods"]) == {"design"} and (out / "falsify.png").is_file()
    assert d["failed"] and d["beta"] == pytest.approx(2.5, rel=0.01)  # the tolerance; EPS biases it by ~0.2 %
    assert d["pf_form"] == pytest.approx(stats.norm.sf(d["beta"])) and d["pf_sorm"] == d["pf_form"]  # one axis: no curvature
    assert d["direction_cosines"] == [{"axis": "mass_scale", "alpha": 1.0, "alpha2": 1.0}] and d["noise"] == "off"
    (near, far) = d["points"]
    assert far["u"][0] < 0 < near["u"][0] and far["beta"] > near["beta"]  # the light side fails too, further out
    assert d["pf_form_sum"] == pytest.approx(stats.norm.sf(near["beta"]) + stats.norm.sf(far["beta"]))
    assert s["methods"]["design"]["rollouts"] <= 200 and d["stopped"] == "converged" and "k_sigma" not in s
    assert f"{d['beta']:.4g}" in output


def test_design_point_reruns_with_simulate_and_still_fails(designed, tmp_path):
    out, limit, s, _, _ = designed
    w = s["worst"]
    assert w["method"] == "design" and w["reproduced"]["score"] >= 0 and w["score"] >= 0
    r = CliRunner().invoke(main, ["simulate", str(out / "worst.toml"), "--seed", str(w["noise_seed"]), "--no-noise",
                                  "--out", str(tmp_path / "run.npz")])
    assert r.exit_code in (0, 1), r.output
    got = json.loads((tmp_path / "summary.json").read_text())["metrics"]
    assert got["study_objective"] == w["reproduced"]["study_objective"] and got["study_objective"] >= limit


def test_importance_sampling_at_the_design_points_matches_the_one_axis_probability(designed, tmp_path):
    """montecarlo --center design on the one-axis study: a mixture at both design points (the heavy
    and the light side); its estimate against the failure probability integrated on a grid of u."""
    _, _, s, _, p = designed
    base = scn.load_scenario("peel_off_short")
    setup = fz.setup(base, study.load(p, base.n_arms), base.gains, "any")
    u = np.linspace(-7.0, 7.0, 1401)
    v, _ = fz.score(setup, u[:, None], np.zeros(len(u), int))
    exact = float(np.sum(stats.norm.pdf(u) * (v >= 0)) * (u[1] - u[0]))  # P(fail), both sides
    out = tmp_path / "is"
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--estimator", "importance", "--center", "design",
                                  "--samples", "400", "--chunk", "200", "--out", str(out)])
    assert r.exit_code == 0, r.output
    summ = json.loads((out / "summary.json").read_text())
    imp, rate = summ["importance"], summ["failures"]["any"]
    assert imp["center"] == "design" and len(imp["shift"]) == 2 and imp["design"]["beta"][0] == pytest.approx(s["design"]["beta"], rel=1e-3)
    pf = [stats.norm.sf(b) for b in imp["design"]["beta"]]
    assert imp["weights"] == pytest.approx([p / sum(pf) for p in pf])  # each centre's share: its Phi(-beta)
    assert rate["ci95"][0] <= exact <= rate["ci95"][1] and rate["p"] == pytest.approx(exact, rel=0.2), (rate, exact)
    assert rate["ess"] > 10 * 400 * exact  # plain sampling would see about 3 failures in 400
    r = CliRunner().invoke(main, ["reproduce", str(out), "--sample", "7"])
    assert r.exit_code == 0 and "reproduced" in r.output, r.output


@pytest.mark.parametrize("args, field", [(["--center", "design", "--ce-samples", "20"], "--ce-samples"),
                                         (["--center", "elsewhere"], "--center"), (["--center", "design"], "--estimator")])
def test_center_bad_input_exits_2_naming_the_field(tmp_path, args, field):
    extra = [] if field == "--estimator" else ["--estimator", "importance"]
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(_study(tmp_path)), *extra, *args])
    assert r.exit_code == 2 and field in r.output, r.output


def test_a_limit_that_holds_within_reach_is_reported_and_gives_importance_sampling_no_centre(tmp_path):
    """Nothing within the design search's reach breaks the limit: falsify reports it (a warning and
    a summary, not an error); montecarlo --center design has no centre and exits 2 naming it."""
    p, out = _study(tmp_path, limit=1e30), tmp_path / "o"
    r = CliRunner().invoke(main, ["falsify", "--study", str(p), "--gains", str(_gains(tmp_path)), "--budget", "24",
                                  "--out", str(out)])  # 8 restarts: montecarlo's search below runs the same program
    assert r.exit_code == 0 and "no failure within |u_i| <= 8 (5 on 1, 4 on 3 axes" in r.output, r.output
    d = json.loads((out / "summary.json").read_text())["design"]
    assert d["reach_max"] == 8.0 and d["reach_min"] == 4.0  # the uniform arm_K_scale (3 axes), the truncated A_f_scale
    assert not d["failed"] and d["beta"] is None and d["pf_form"] is None and d["direction_cosines"] == [] and not d["points"]
    assert d["stopped"] in ("stalled", "budget") and (out / "worst.toml").is_file() and (out / "falsify.png").is_file()
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(p), "--estimator", "importance", "--center", "design",
                                  "--samples", "20", "--out", str(tmp_path / "mc")])
    assert r.exit_code == 2 and "--center" in r.output and "no design point" in r.output, r.output


@pytest.mark.parametrize("args, field", [(["--mode", "nope"], "--mode"), (["--methods", "cma"], "--methods"),
                                         (["--lr", "0.1"], "--lr"), (["--mode", "worst", "--methods", "design"], "--methods"),
                                         (["--target", "rms_force"], "--target")])
def test_falsify_mode_bad_input_exits_2_naming_the_field(tmp_path, args, field):
    r = CliRunner().invoke(main, ["falsify", "--study", str(_study(tmp_path)), "--gains", str(_gains(tmp_path)), *args])
    assert r.exit_code == 2 and field in r.output, r.output


# ------------------------------------------------------------------------------- robust tuning


def test_robust_tuning_trains_on_the_studys_plants(tmp_path):
    p = _study(tmp_path, limit=120.0)
    out = tmp_path / "t"
    r = CliRunner().invoke(main, ["tune", "--study", str(p), "--seeds", "3", "--eval-seeds", "3", "--steps", "2",
                                  "--popsize", "4", "--robust-samples", "20", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    ro = rep["robust_objective"]
    assert ro["objective"] == "failure" and 0 <= ro["train"]["tuned"] <= ro["train"]["start"] <= 1
    assert rep["robustness"]["study"] == str(p.resolve()) and rep["robustness"]["samples"] == 20
    assert rep["settings"]["method"] == "cma" and rep["settings"]["duration"] == 0.3
    assert rep["settings"]["draws"] == "fresh"  # auto: fresh draws with CMA-ES


def test_robust_tuning_with_fresh_draws_scores_its_result_on_the_training_plants(tmp_path, monkeypatch):
    """--draws fresh: each CMA-ES generation runs on its own plants (a new stream each), and the
    point it returns (the best of the distribution's means) is scored on the fixed training set."""
    from coopctl import tune as tn

    seen = []
    drawer = tn.plant_drawer

    def spy(*args):
        d = drawer(*args)
        return lambda seed, **kw: seen.append(seed) or d(seed, **kw)

    monkeypatch.setattr(tn, "plant_drawer", spy)
    p = _study(tmp_path, limit=120.0)
    out = tmp_path / "t"
    r = CliRunner().invoke(main, ["tune", "--study", str(p), "--draws", "fresh", "--seeds", "3", "--eval-seeds", "3",
                                  "--steps", "3", "--popsize", "4", "--robustness", "none", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    assert rep["settings"]["draws"] == "fresh" and rep["search"]["rollouts"] == 3 * (4 + 1) * 3 + 3  # and the start
    gen = seen[3:]  # after the training, held-out and fresh sets: one stream a generation
    assert len(gen) == 3 and len(set(gen)) == 3 and not set(gen) & set(seen[:3])
    assert rep["search"]["train_j"][0] == pytest.approx(rep["robust_objective"]["train"]["tuned"], rel=1e-6)
    sc = scn.load_scenario("peel_off_short")
    st = study.load(p, sc.n_arms)
    params = rollout.cast(sc.params)  # the drawer (seed an argument) gives the plants of the seed compiled in
    _, old, _, _ = jax.jit(jax.vmap(lambda i: uncertainty.draw_sample(st.draws, params, np.int32(gen[0]), i)))(jnp.arange(3))
    new = tn.plants(sc, st, gen[0], 3)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new)))


def test_fresh_draws_score_each_generation_on_its_own_plants_and_resume_exactly(tmp_path):
    from coopctl import tune as tn

    sc = scn.load_scenario("peel_off_short")
    st = study.load(_study(tmp_path, limit=120.0), sc.n_arms)
    keys = jax.random.split(jax.random.key(0), 2)
    settings = tn.Settings(duration=0.2, objective="failure", limits=tuple(sorted(st.limits.items())), skip=50)
    drawer = tn.plant_drawer(sc, st, 2)
    draw = lambda g: drawer(100 + g)
    problem = tn.Problem(sc, keys, None, settings, drawer(7), draw)
    sel = sc.params.plan.selection
    x0 = tn.flat(tn.encode(sc.gains, sel))
    b = tn.bounds(x0, sel, sc.config.dt)
    opt = tn.Options(method="cma", steps=3, popsize=4)
    saved = []
    res = tn.run(problem, b, x0, opt, callback=lambda rec, arrays: saved.append(dict(arrays)))
    vf = tn.value_function(problem, plants_arg=True)
    es = search.cma(opt.sigma, opt.popsize, opt.seed, b=b, means=True)
    state = es.init(x0)
    for g, arrays in enumerate(saved):  # generation g was ranked by J on draw(g), not on the training plants
        x, state = es.ask(state)
        state = es.tell(state, x, np.asarray(vf(tn.unflat(x), draw(g)), np.float64))
        np.testing.assert_allclose(arrays["cma_f"][g], state.f[g], rtol=1e-6)
    means = saved[-1]["cma_means"]
    j = np.asarray(vf(tn.unflat(means), problem.plants), np.float64)
    assert len(means) == 4 and np.array_equal(means[0], x0)  # the start, then each generation's mean
    assert res.j[0] == pytest.approx(np.min(j), rel=1e-6) and res.rollouts == 3 * 4 * 2 + 4 * 2
    again = tn.run(problem, b, x0, opt, saved=saved[1])  # resumed after generation 2
    np.testing.assert_array_equal(again.x, res.x)
    assert again.rollouts == res.rollouts and np.array_equal(again.j, res.j)


def test_robust_tuning_bad_input(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text('[study]\nscenario = "peel_off_short"\n[limits]\nobjective = 10.0\n')
    r = CliRunner().invoke(main, ["tune", "--study", str(empty), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "perturb" in r.output
    r = CliRunner().invoke(main, ["tune", "peel_off_short", "--objective", "failure", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--objective" in r.output
    r = CliRunner().invoke(main, ["tune", "peel_off_short", "--draws", "fresh", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--draws" in r.output and "no --study" in r.output
    r = CliRunner().invoke(main, ["tune", "--study", str(_study(tmp_path)), "--draws", "fresh", "--method", "adam",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--draws" in r.output and "--method adam" in r.output


def test_best_so_far_curve_steps_at_each_improving_sample():
    """Plain sampling's curve steps at every sample that beats the best so far (so the figure
    shows where it rose, not one point a batch); a batch that ran together is one point."""
    b = fz._Best(2)
    z = np.arange(8.0).reshape(4, 2)
    b.add([1.0, 0.0, 3.0, 2.0], z, [10, 11, 12, 13], True)
    b.add([np.nan, 5.0], z[:2], [14, 15], True)
    assert b.rollouts == [1, 3, 4, 6] and b.curve == [1.0, 3.0, 3.0, 5.0]
    assert b.first == 1 and b.best == 5.0 and b.seed == 15
    b.add([7.0, 6.0], z[:2], [16, 17], True, batched=True)
    assert b.rollouts[-1] == 8 and b.curve[-1] == 7.0 and len(b.curve) == 5


def test_weighted_tail_at_the_limit_is_the_weighted_rate():
    """metrics.png under importance sampling plots the weighted tail P(metric > x): at a limit it
    is `weighted_failures`' rate (diverged samples above every x); plain, the usual ECDF."""
    from coopctl import plots

    rng = np.random.default_rng(0)
    n = 500
    obj = rng.lognormal(3.0, 0.5, n)
    div = rng.random(n) < 0.05
    lw = rng.normal(-1.0, 1.0, n)  # mean weight about 0.6
    m = _metrics(objective=obj, diverged=div)
    p = cstats.weighted_failures(m, {"objective": 30.0}, lw)["objective"]["p"]
    x, tail, w = plots.distribution(obj, div, lw)
    assert np.all(np.diff(x) >= 0) and x.size == (~div).sum() and np.all(np.diff(tail) <= 0)
    assert tail[np.searchsorted(x, 30.0, side="right") - 1] == pytest.approx(p, rel=1e-12)
    assert abs(np.exp(lw).mean() - 1) > 0.1  # so a self-normalised curve would miss it
    x, cdf, _ = plots.distribution(obj, div)
    assert cdf[-1] == 1.0 and cdf[np.searchsorted(x, 30.0, side="right") - 1] == pytest.approx(np.mean(obj[~div] <= 30.0))


def test_a_search_stops_at_its_first_diverged_rollout(monkeypatch):
    """A diverged rollout scores +inf, the most any can: each search stops there, says so, and
    keeps that plant; with none, it spends its budget."""
    s = types.SimpleNamespace(cfg=None, plant=None, draws=None, n_steps=1, skip=0, params=None, gains=None,
                              weights=None, limits=(("objective", 1.0),), target="any", dim=3)
    calls = []

    def ascent(*args):  # the third gradient step diverges on restart 1
        y = args[-2]
        calls.append(1)
        v = np.full(len(y), -1.0)
        if len(calls) == 3:
            v[1] = np.inf
        return jnp.asarray(v), jnp.ones_like(y), fz.K_SIGMA * jnp.tanh(y)

    monkeypatch.setattr(fz, "_ascent", ascent)
    r = fz.gradient(s, budget=64, restarts=4)
    assert (r.stopped, r.spent, r.first, r.best, len(calls)) == ("diverged", 12, 12, math.inf, 3)
    calls.clear()
    r = fz.gradient(s, budget=8, restarts=4)  # the budget ends it first
    assert (r.stopped, r.spent, r.first) == ("budget", 8, None)

    def score(s_, z, seeds, impl="xla", size=0):
        v = np.where(np.asarray(seeds) % 1_000_000 == 5, np.inf, -1.0)
        return v, None

    monkeypatch.setattr(fz, "score", score)
    r = fz.montecarlo(s, budget=100, chunk=4)
    assert (r.stopped, r.spent, r.first, r.seed % 1_000_000) == ("diverged", 8, 6, 5)
    r = fz.cma(s, budget=1000, popsize=4)
    assert (r.stopped, r.spent, r.first) == ("diverged", 8, 8) and r.seed % 1_000_000 == 5


def test_falsify_command_reports_a_search_that_a_divergence_ended(tmp_path, monkeypatch):
    """The CLI end to end with the gradient's second step made to diverge: summary.json and the
    table say what ended it, and the progress lines close at the rollouts it spent."""
    def ascent(*args):
        y = args[-2]
        v = jnp.where(jnp.asarray(ascent.n) >= 1, jnp.inf, -1.0) * jnp.ones(len(y))
        ascent.n += 1
        return v, jnp.zeros_like(y), fz.K_SIGMA * jnp.tanh(y)

    ascent.n = 0
    monkeypatch.setattr(fz, "_ascent", ascent)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["falsify", "--mode", "worst", "--study", str(_study(tmp_path)), "--gains", str(_gains(tmp_path)),
                                  "--methods", "gradient", "--budget", "40", "--restarts", "4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    g = json.loads((out / "summary.json").read_text())["methods"]["gradient"]
    assert (g["stopped"], g["rollouts"], g["rollouts_to_first_violation"]) == ("diverged", 8, 8)
    assert "gradient: 8/8 stopped: a rollout diverged" in r.output and "diverged" in r.output.split("ended by")[-1]
