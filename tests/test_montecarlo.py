"""Monte Carlo studies: perturbations, statistics against closed forms, devices, processes, resume."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from click.testing import CliRunner

from coopctl import montecarlo as mc, quat, rollout, stats, study, uncertainty
from coopctl.cli import main
from coopctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
F, D_X, A_F, DEPTH = 100.0, 100.0, 1e5, 0.01  # the paper's scene: force, D_t,x, A_f, depth


def _study(tmp_path, text, name="study.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


SHORT = """
[study]
samples = 6
duration = 0.2
chunk = 3
[limits]
rms_force = 20.0
[perturb]
mass_scale = { dist = "lognormal", median = 1.0, sigma = 0.2 }
com_offset = { dist = "normal", mean = 0.0, std = 0.02 }
grasp_rot_error = { dist = "normal", mean = 0.0, std = 0.01 }
sensor_bias = { dist = "normal", mean = 0.0, std = [1.0, 1.0, 1.0, 0.1, 0.1, 0.1] }
"""


def _csv(path):
    with open(path) as f:
        return list(csv.reader(f))


def _cli(args, env=None, **kw):
    """Run the CLI in a fresh interpreter (its own device count)."""
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "coopctl", *args], env=e, capture_output=True, text=True, **kw)


# ------------------------------------------------------------------------------- perturbations


def test_perturbations_apply_to_the_plant_only_unless_told(scenario):
    p = rollout.cast(scenario.params)
    draws = study.parse({"perturb": {"mass_scale": {"dist": "constant", "value": 1.5},
                                     "inertia_scale": {"dist": "constant", "value": 2.0, "apply": "both"},
                                     "grasp_pos_error": {"dist": "constant", "value": 0.01, "apply": "model"}}}, 3).draws
    vals = {"mass_scale": 1.5, "inertia_scale": 2.0, "grasp_pos_error": np.full((3, 3), 0.01)}
    q = uncertainty.perturb(p, vals, draws)
    assert float(q.plant.mass) == pytest.approx(15.0) and float(q.model.mass) == pytest.approx(10.0)
    np.testing.assert_allclose(q.plant.inertia, 2 * p.plant.inertia)
    np.testing.assert_allclose(q.model.inertia, 2 * p.model.inertia)
    np.testing.assert_allclose(q.plant.grasp_pos, p.plant.grasp_pos)
    np.testing.assert_allclose(q.model.grasp_pos, p.model.grasp_pos + 0.01)


def test_com_offset_moves_the_mass_not_the_body(scenario):
    """Grasp and tool points stay where they are in the world; the controller still measures the
    point it takes for the COM, so the initial measured tool pose is the nominal one."""
    p = rollout.cast(jax.tree.map(np.asarray, scenario.params))
    draws = study.parse({"perturb": {"com_offset": {"dist": "constant", "value": [0.1, -0.05, 0.02]}}}, 3).draws
    q = uncertainty.perturb(p, {"com_offset": np.array([0.1, -0.05, 0.02])}, draws)
    world = lambda params, body: params.init.pos + quat.rotate(params.init.quat, body.tool_pos)
    np.testing.assert_allclose(world(q, q.plant), world(p, p.plant), atol=1e-6)
    assert np.linalg.norm(q.init.pos - p.init.pos) > 0.05
    qt = rollout.split(q)
    m = rollout.measure(qt, qt.init)
    np.testing.assert_allclose(np.stack(m.pos), p.init.pos, atol=1e-6)
    s0 = rollout.init(scenario.plant, qt)
    np.testing.assert_allclose(np.stack(s0.ref.pos), p.init.pos, atol=1e-6)


def test_draws_do_not_depend_on_chunking_or_other_parameters(scenario):
    one = study.parse({"perturb": {"mass_scale": {"dist": "uniform", "low": 0.5, "high": 1.5}}}, 3).draws
    two = study.parse({"perturb": {"mass_scale": {"dist": "uniform", "low": 0.5, "high": 1.5},
                                   "A_f_scale": {"dist": "uniform", "low": 0.5, "high": 1.5}}}, 3).draws
    f = lambda draws, i: study.draw(draws, uncertainty.sample_keys(0, i)[0], 3, np.float32)["mass_scale"]
    a = [float(f(one, i)) for i in range(5)]
    assert a == [float(f(two, i)) for i in range(5)]
    assert len(set(a)) == 5 and all(0.5 <= x <= 1.5 for x in a)


def test_distributions_have_their_moments():
    spec = {"a": {"dist": "normal", "mean": 2.0, "std": 0.5}, "b": {"dist": "lognormal", "median": 3.0, "sigma": 0.2},
            "c": {"dist": "truncnormal", "mean": 0.0, "std": 1.0, "low": -1.0, "high": 2.0},
            "d": {"dist": "uniform", "low": -1.0, "high": 3.0}}
    names = {"a": "com_offset", "b": "mass_scale", "c": "init_pos_error", "d": "sensor_bias"}
    st = study.parse({"perturb": {names[k]: v for k, v in spec.items()}}, 3)
    keys = jax.vmap(lambda i: uncertainty.sample_keys(7, i)[0])(np.arange(20000))
    v = jax.vmap(lambda k: study.draw(st.draws, k, 3, np.float32))(keys)
    a, b, c, d = (np.asarray(v[names[k]]).ravel() for k in "abcd")
    assert abs(a.mean() - 2.0) < 0.01 and abs(a.std() - 0.5) < 0.01
    assert abs(np.median(b) - 3.0) < 0.02 and abs(np.log(b).std() - 0.2) < 0.005
    from scipy import stats as sp

    assert c.min() >= -1.0 and c.max() <= 2.0
    assert abs(c.mean() - sp.truncnorm(-1.0, 2.0).mean()) < 0.01
    assert d.min() >= -1.0 and d.max() <= 3.0 and abs(d.mean() - 1.0) < 0.03


# ------------------------------------------------------------------------------- closed forms


def test_cutting_coefficient_changes_the_steady_force_error_as_the_formula_says(scenario):
    """Noise off: after settling, the x force error is F D_t / (D_t + s A_f d) (MODEL.md); the RMS
    over the two force axes (z is idle) is that over sqrt 2. Statistics match the per-sample values."""
    st = study.parse({"study": {"duration": 6.0, "settle": 4.0, "noise": False},
                      "perturb": {"A_f_scale": {"dist": "uniform", "low": 0.5, "high": 1.5}}}, 3)
    v, m = mc.run_chunk(scenario, st, scenario.gains, np.arange(4))
    s = v["A_f_scale"]
    expect = F * D_X / (D_X + s * A_F * DEPTH) / np.sqrt(2)
    np.testing.assert_allclose(m.rms_force[:, 0], expect, rtol=3e-3)
    assert np.ptp(expect) > 1.0  # the draws really spread the error
    one = jax.tree.map(lambda x: x[:, 0], m)
    d = stats.metric_stats(one)["rms_force"]
    assert d["mean"] == pytest.approx(float(np.mean(expect)), rel=3e-3)
    assert d["q50"] == pytest.approx(float(np.median(m.rms_force[:, 0].astype(np.float64))), rel=1e-12)


def test_heavier_plant_tracks_force_worse(scenario):
    """+50 % object mass in the plant alone: uncompensated weight on the z force axis.

    One compiled study for both runs (the plant's parameters are traced, the draws static): the
    nominal plant is the same study's x1.5 applied to a plant of 1/1.5 the mass. Two samples a
    run (identical with noise off): XLA on a CPU compiles a batch of one 2.5x slower."""
    import dataclasses

    heavy = study.parse({"study": {"duration": 2.0, "noise": False},
                         "perturb": {"mass_scale": {"dist": "constant", "value": 1.5}}}, 3)
    p = scenario.params
    light = dataclasses.replace(scenario, params=p._replace(plant=p.plant._replace(mass=p.plant.mass / 1.5)))
    f_heavy = mc.run_chunk(scenario, heavy, scenario.gains, np.arange(2))[1].rms_force[:, 0]
    f_nom = mc.run_chunk(light, heavy, scenario.gains, np.arange(2))[1].rms_force[:, 0]
    assert np.all(f_heavy > 1.3 * f_nom)


EVERY_FACTOR = {"mass_scale": {"dist": "lognormal", "median": 1.0, "sigma": 0.2},
                "inertia_scale": {"dist": "lognormal", "median": 1.0, "sigma": 0.3},
                "arm_M_scale": {"dist": "uniform", "low": 0.5, "high": 1.5},
                "arm_D_scale": {"dist": "uniform", "low": 0.5, "high": 1.5},
                "arm_K_scale": {"dist": "uniform", "low": 0.5, "high": 1.5},
                "grasp_pos_error": {"dist": "normal", "mean": 0.0, "std": 0.01}}


def test_a_factor_keeps_the_zeros_and_equal_entries_of_the_inertia_and_the_arms(scenario):
    """`_mixed` folds what is zero or equal in the scene's inertia and arm diagonals (`la.share`):
    exact only while every draw on them is one factor of the whole matrix, which this checks for
    every draw that exists, at random values."""
    from coopctl import linalg as la

    p = rollout.cast(scenario.params)
    spec = lambda par: ({"dist": "normal", "mean": 0.0, "std": 0.01} if par.support == "real" else
                        {"dist": "uniform", "low": 0.7, "high": 1.3}) | ({"apply": "both"} if par.model_too else {})
    draws = study.parse({"perturb": {name: spec(par) for name, par in uncertainty.PARAMS.items()}}, 3).draws
    vals = uncertainty.draw(draws, jax.random.key(3), 3, p.gravity.dtype)
    q = rollout.split(uncertainty.perturb(p, vals, draws))
    nominal = rollout.split(p)
    for got, nom in [(q.plant.inertia, nominal.plant.inertia), (q.model.inertia, nominal.model.inertia),
                     *((d, n) for ds, ns in zip(q.arms, nominal.arms) for d, n in zip(ds, ns))]:
        got = np.asarray(got)  # (the shared zeros are Python floats: exact in any dtype)
        assert got.tobytes() == np.asarray(la.share(got, np.asarray(nom)), got.dtype).tobytes()  # to the bit, -0.0 too
    # and the compiled-in plants share them: one value for an isotropic block, known zeros
    st = study.parse({"perturb": EVERY_FACTOR}, 3)
    vals = jax.vmap(lambda k: uncertainty.draw(st.draws, k, 3, p.gravity.dtype))(jax.random.split(jax.random.key(0), 2))
    m = mc._mixed(rollout.Known(p).params, vals, st.draws, lambda x: x, 2)
    (d0, d1, d2, *_), inertia = m.arms.D[1], m.plant.inertia
    assert d0 is d1 is d2 and not la.known(d0) and la.iso(m.arms.M[0][3:]) is not None
    assert all(inertia[i][j] == 0.0 and la.known(inertia[i][j]) for i in range(3) for j in range(3) if i != j)


def test_compiled_in_plants_fold_their_isotropic_arms_through_the_kernel(scenario, monkeypatch):
    """What `_mixed` shares stays one value through the kernel's vmap (`kernel._run`), so the scene's
    isotropic arm blocks and object inertia build no rotation matrix: none with the scene compiled
    in, some with every number traced (traced only, nothing compiled)."""
    from coopctl import quat

    calls = []
    monkeypatch.setattr(quat, "to_matrix", lambda q, f=quat.to_matrix: calls.append(1) or f(q))
    st = study.parse({"perturb": EVERY_FACTOR}, 3)
    p = rollout.cast(scenario.params)
    z = np.zeros((2, study.dims(st.draws, 3)), np.float32)
    keys = jax.vmap(jax.random.key)(np.arange(2))
    w, g = rollout.cast(np.full(6, st.w_motion)), rollout.cast(hic_gains(scenario))
    count = {}
    for name, params in (("known", rollout.Known(p)), ("traced", p)):
        calls.clear()
        jax.eval_shape(lambda z: mc.evaluate_z(scenario.config, scenario.plant, st.draws, 5, 0, params, g, w, z, keys)[1], z)
        count[name] = len(calls)
    assert count["known"] == 0 < count["traced"], count


def test_compiled_in_plants_give_the_traced_plants_numbers(scenario):
    """The same plants (every factor, and grasp errors) through `evaluate_z` with the scene compiled
    in (`rollout.Known`, entries folded and shared) and traced (nothing folded): the same metrics
    to float32 rounding."""
    st = study.parse({"study": {"duration": 0.05, "settle": 0.01}, "perturb": EVERY_FACTOR}, 3)
    p = rollout.cast(scenario.params)
    z = np.random.default_rng(1).normal(size=(3, study.dims(st.draws, 3)))
    keys = jax.vmap(jax.random.key)(np.arange(3))
    args = (scenario.config, scenario.plant, st.draws, 50, 10)
    w, g = rollout.cast(np.full(6, st.w_motion)), rollout.cast(hic_gains(scenario))
    _, known = mc.evaluate_z(*args, rollout.Known(p), g, w, z, keys)
    _, traced = mc.evaluate_z(*args, p, g, w, z, keys)
    for a, b in zip(known, traced):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=2e-4, atol=1e-6)
    assert np.ptp(np.asarray(known.objective)) > 0  # the plants differ


def hic_gains(scenario):
    from coopctl import gainsched

    return gainsched.batched(gainsched.as_set(scenario.gains))


def test_no_perturbation_is_the_batched_objective(scenario):
    st = study.parse({"study": {"duration": 0.3}}, 3)
    m = mc.run_chunk(scenario, st, scenario.gains, np.arange(3))[1]
    keys = jax.vmap(lambda i: uncertainty.sample_keys(0, i)[1])(np.arange(3))
    ref = coopctl_metrics(scenario, keys)
    np.testing.assert_allclose(m.objective[:, 0], ref.objective, rtol=1e-5)  # another batch shape: ulps


def coopctl_metrics(scenario, keys):
    from coopctl import engine

    return engine.metrics(scenario, scenario.gains, keys, duration=0.3)


def test_wilson_interval_solves_the_score_equation_and_covers():
    z = stats.Z95
    for k, n in ((3, 10), (0, 25), (25, 25), (417, 1000)):
        lo, hi = stats.wilson(k, n)
        p = k / n
        for b in (lo, hi):
            if 0 < b < 1:
                assert (p - b) ** 2 == pytest.approx(z * z * b * (1 - b) / n, rel=1e-9)
        assert lo <= p <= hi
    assert stats.wilson(0, 25)[0] == 0.0 and stats.wilson(25, 25)[1] == 1.0
    from scipy import stats as sp

    for k, n in ((3, 10), (0, 25), (417, 1000), (9999, 10000)):  # scipy's own Wilson interval
        ci = sp.binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert stats.wilson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)
    rng = np.random.default_rng(0)
    n, p = 200, 0.07
    ks = rng.binomial(n, p, size=4000)
    cover = np.mean([lo <= p <= hi for lo, hi in (stats.wilson(int(k), n) for k in ks)])
    assert 0.93 < cover < 0.97


def test_failures_count_diverged_samples_and_keep_them_out_of_the_statistics():
    from coopctl import loss

    m = loss.Metrics(np.array([1.0, 2.0, np.nan, 4.0]), np.array([10.0, 30.0, np.nan, 50.0]),
                     np.zeros(4), np.zeros(4), np.array([0, 0, loss.NONFINITE, 0]), np.zeros((4, 0)), np.zeros((4, 0)))
    f = stats.failures(m, {"rms_force": 40.0})
    assert f["diverged"]["count"] == 1 and f["rms_force"]["count"] == 2 and f["any"]["count"] == 2
    s = stats.metric_stats(m)["rms_force"]
    assert s["n"] == 3 and s["mean"] == pytest.approx(30.0) and s["std"] == pytest.approx(20.0)


# ------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("text, field", [
    ('[perturb]\nmass_scael = { dist = "uniform", low = 0.9, high = 1.1 }', "perturb.mass_scael"),
    ('[perturb]\ncom_offset = { dist = "normal", mean = 0.0, std = -0.1 }', "perturb.com_offset.std"),
    ('[perturb]\nA_f_scale = { dist = "uniform", low = 1.2, high = 1.2 }', "perturb.A_f_scale.low"),
    ('[perturb]\nmass_scale = { dist = "normal", mean = 1.0, std = 0.1 }', "perturb.mass_scale"),
    ('[perturb]\nmass_scale = { dist = "uniform", low = 0.0, high = 1.1 }', "perturb.mass_scale"),
    ('[perturb]\nmass_scale = { dist = "beta", a = 1 }', "perturb.mass_scale.dist"),
    ('[perturb]\nsensor_bias = { dist = "normal", mean = 0.0, std = [1.0, 2.0] }', "perturb.sensor_bias.std"),
    ('[perturb]\narm_M_scale = { dist = "uniform", low = 0.9, high = 1.1, apply = "model" }', "perturb.arm_M_scale.apply"),
    ("[study]\nsamples = 0", "study.samples"),
    ("[study]\nchunk = -1", "study.chunk"),
    ("[study]\nduration = 1.0\nsettle = 2.0", "study.settle"),
    ("[limits]\nrms_forse = 1.0", "limits.rms_forse"),
    ("[limits]\nrms_force = -1.0", "limits.rms_force"),
    ("[stuff]\na = 1", "stuff"),
    ("[study\nsamples = 3", "study"),
    ("[study]\nduration = 0.0025\nsettle = 0.0024", "study.settle"),  # both round to 2 steps of 1 ms: none measured
    ("[study]\nduration = 1e9", "study.duration"),  # past 2^31 steps
    ("[study]\nscenario = 5", "study.scenario"),
])
def test_bad_study_names_the_field(tmp_path, text, field):
    path = _study(tmp_path, text)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(path), "--out", str(out)])
    assert r.exit_code == 2, r.output
    assert field in r.output and "Traceback" not in r.output
    assert not out.exists()


def test_error_messages_keep_their_bracketed_words(tmp_path):
    """Rich markup must not eat "[gains]" from a message."""
    g = tmp_path / "empty.toml"
    g.write_text("")
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(_study(tmp_path, SHORT)), "--gains", str(g), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "[gains]" in r.output, r.output


@pytest.mark.parametrize("opt", ["--samples", "--chunk"])
def test_zero_samples_or_chunk_is_refused(tmp_path, opt):
    path = _study(tmp_path, SHORT)
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(path), opt, "0", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and opt in r.output


def test_study_for_another_arm_count_is_refused():
    with pytest.raises(ConfigError, match="perturb.arm_K_scale.low"):
        study.parse({"perturb": {"arm_K_scale": {"dist": "uniform", "low": [0.5] * 3, "high": [2.0] * 3}}}, 4)


# ------------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    """The short study on this process (one CPU device), with the same gains twice."""
    tmp = tmp_path_factory.mktemp("mc")
    path = _study(tmp, SHORT)
    gains = tmp / "data_gains.toml"
    from coopctl import gainfile, load_scenario

    gainfile.save_gains(load_scenario("peel_off").gains, gains)
    out = tmp / "one"
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(path), "--out", str(out), "--worst", "1"])
    assert r.exit_code == 0, r.output
    out2 = tmp / "paired"
    r2 = CliRunner().invoke(main, ["montecarlo", "--study", str(path), "--out", str(out2),
                                   "--gains", str(gains), "--gains", str(gains)])
    assert r2.exit_code == 0, r2.output
    return tmp, path, out, out2, r.output


def test_cli_writes_the_table_summary_and_figures(one_device):
    tmp, _, out, _, output = one_device
    rows = _csv(out / "samples.csv")
    assert len(rows) == 7 and rows[0][:3] == ["index", "mass_scale", "com_offset.x"]
    s = json.loads((out / "summary.json").read_text())
    assert s["gain_stability"] == {"scenario": {"hurwitz": True, "discrete_stable": True}}
    j = np.array([float(r[rows[0].index("objective")]) for r in rows[1:]])
    assert s["metrics"]["objective"]["mean"] == pytest.approx(j.mean(), rel=1e-12)
    f = s["failures"]["rms_force"]
    k = sum(float(r[rows[0].index("rms_force")]) > 20.0 for r in rows[1:])
    assert f["count"] == k and f["n"] == 6 and f["ci95"] == pytest.approx(list(stats.wilson(k, 6)))
    assert set(s["sensitivity"]["rms_force"]) >= {"mass_scale", "com_offset.z", "sensor_bias.tz"}
    for fig in ("metrics.png", "sensitivity.png"):
        assert (out / fig).stat().st_size > 10_000
    assert "failures" in output and "rms_force" in output
    prov = s["provenance"]
    assert len(prov["scenario_sha256"]) == 64 and prov["backend"] == "analytic" and prov["jax"] == jax.__version__


def test_worst_sample_is_rerun_with_its_recorded_numbers(one_device):
    """--worst re-simulates the sample with the largest J, logged: its force error is the recorded one."""
    _, _, out, _, _ = one_device
    rows = _csv(out / "samples.csv")
    j = [float(r[rows[0].index("objective")]) for r in rows[1:]]
    i = int(np.argmax(j))
    with np.load(out / "worst" / f"sample_{i}.npz") as z:
        err = (z["wrench_des_c"] - z["wrench_env_c"])[:, [0, 2]]  # the force axes x, z
    rms = float(np.sqrt(np.mean(err.astype(np.float64) ** 2)))
    assert rms == pytest.approx(float(rows[i + 1][rows[0].index("rms_force")]), rel=1e-4)
    assert (out / "worst" / f"sample_{i}" / "overview.png").is_file()


def test_a_fresh_run_removes_only_its_own_worst_samples(tmp_path):
    """The last run's worst samples go; a user's file in worst/, another command's results there and
    a worst/ that links elsewhere are never touched."""
    path = _study(tmp_path, SHORT)
    out = tmp_path / "o"
    mcarlo = lambda *a: CliRunner().invoke(main, ["montecarlo", "--study", str(path), "--out", str(out), *a])
    r = mcarlo("--worst", "1")
    assert r.exit_code == 0, r.output
    (mine,) = (out / "worst").glob("sample_*.npz")
    user = out / "worst" / "sample_99.npz"
    user.write_bytes(b"a user's file")
    r = mcarlo()
    assert r.exit_code == 0, r.output
    assert not mine.exists() and not mine.with_suffix("").exists() and user.read_bytes() == b"a user's file"
    r = CliRunner().invoke(main, ["simulate", "peel_off_short", "--duration", "0.01", "--no-plots", "--out", str(out / "worst" / "sim.npz")])
    assert r.exit_code == 0, r.output
    r = mcarlo("--worst", "1")
    assert r.exit_code == 2 and "simulate run" in r.output and (out / "worst" / "sim.npz").is_file()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "sample_0.npz").write_bytes(b"x")
    (out / "worst").rename(tmp_path / "moved")
    (out / "worst").symlink_to(elsewhere)
    r = mcarlo()
    assert r.exit_code == 2 and "worst" in r.output and (elsewhere / "sample_0.npz").read_bytes() == b"x"


def test_a_gains_file_name_with_a_comma_keeps_the_table_whole(tmp_path):
    from coopctl import gainfile, load_scenario

    g = tmp_path / "a,b.toml"
    gainfile.save_gains(load_scenario("peel_off").gains, g)
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(_study(tmp_path, SHORT)), "--gains", str(g), "--gains", str(g),
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = _csv(out / "samples.csv")
    assert {len(x) for x in rows} == {len(rows[0])} and "objective@a,b" in rows[0]


def test_same_gains_twice_pair_to_zero(one_device):
    _, _, one, paired, _ = one_device
    s = json.loads((paired / "summary.json").read_text())
    d = s["paired"]["data_gains' - data_gains"]
    assert abs(d["objective"]["mean"]) < 1e-4 and d["failures"]["any"]["only_b"] == 0  # seeds differing would give ~10
    a, b = _csv(one / "samples.csv"), _csv(paired / "samples.csv")
    col = b[0].index("objective@data_gains")
    # the same samples as the run with one gain set (another batch shape: equal to float32 rounding)
    np.testing.assert_allclose([float(r[col]) for r in b[1:]], [float(r[a[0].index("objective")]) for r in a[1:]], rtol=1e-5)
    assert [r[1:4] for r in b[1:]] == [r[1:4] for r in a[1:]]  # identical draws


def test_four_devices_give_the_same_table(one_device):
    tmp, path, out, _, _ = one_device
    out4 = tmp / "four"
    r = _cli(["montecarlo", "--study", str(path), "--out", str(out4)],
             env={"XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "on 4 device(s), 1 process(es)" in " ".join(r.stderr.split())
    assert _csv(out4 / "samples.csv") == _csv(out / "samples.csv")


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_give_the_same_table(one_device):
    """jax.distributed on localhost: 2 processes x 2 CPU devices; process 0 writes the files."""
    tmp, path, out, _, _ = one_device
    outd = tmp / "dist"
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-m", "coopctl", "montecarlo", "--study", str(path), "--out", str(outd),
                               "--coordinator", f"localhost:{port}", "--num-processes", "2", "--process-id", str(i)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    res = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), res
    assert "on 4 device(s), 2 process(es)" in " ".join(res[0][1].split())
    assert _csv(outd / "samples.csv") == _csv(out / "samples.csv")


def test_resume_after_kill_matches(tmp_path):
    text = SHORT.replace("samples = 6", "samples = 8").replace("duration = 0.2", "duration = 2.0").replace("chunk = 3", "chunk = 2")
    path = _study(tmp_path, text)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(path), "--out", str(whole)])
    assert r.exit_code == 0, r.output
    p = subprocess.Popen([sys.executable, "-m", "coopctl", "montecarlo", "--study", str(path), "--out", str(cut)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = cut / ".coopctl" / "montecarlo"
    first = chunks / "chunk_00000.npz"
    t0 = time.time()
    while not first.exists() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = sorted(f.name for f in chunks.glob("*.npz"))
    assert "chunk_00000.npz" in done and not (cut / "samples.csv").exists()
    for f in done:  # every chunk under its final name is whole
        with np.load(chunks / f) as z:
            assert len(z["index"]) == 2
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(path), "--out", str(cut), "--resume"])
    assert r.exit_code == 0, r.output
    assert (cut / "samples.csv").read_bytes() == (whole / "samples.csv").read_bytes()
    other = _study(tmp_path, text.replace("sigma = 0.2", "sigma = 0.3"), "other.toml")
    r = CliRunner().invoke(main, ["montecarlo", "--study", str(other), "--out", str(cut), "--resume"])
    assert r.exit_code == 2 and "differs" in r.output


def test_student_t_quantile_series_matches_scipy():
    from scipy import stats as sp

    for df in (1, 5, 29, 30, 45, 200, 9999):
        assert abs(stats.t975(df) - sp.t.ppf(0.975, df)) < 1e-8


def test_spearman_matrix_matches_scipy_pairwise():
    """One rank pass for every (column, metric) pair gives scipy's pairwise rho, ties and constant columns included."""
    from scipy import stats as sp

    r = np.random.default_rng(0)
    x = r.normal(size=(300, 4))
    x[:, 2], x[:, 3] = 1.0, np.round(x[:, 3])
    y = np.stack([x[:, 0] + r.normal(size=300), r.integers(0, 3, 300)], 1)
    got = stats.spearman(x, y)
    assert np.isnan(got[2]).all()
    assert stats.spearman(np.zeros((0, 4)), np.zeros((0, 2))).shape == (4, 2)  # every sample diverged: NaN, no crash
    for i in (0, 1, 3):
        for j in range(2):
            assert abs(got[i, j] - sp.spearmanr(x[:, i], y[:, j]).statistic) < 1e-12


def test_pallas_driver_runs_per_sample_plants(scenario):
    """Monte Carlo through the Pallas kernel (interpreted on a CPU): the perturbed parameters
    that vary are rows of the kernel, the rest one value; the metrics equal the XLA driver's."""
    st = study.load(Path(__file__).parents[1] / "tuning" / "peel_off_robustness.toml", 3)._replace(
        duration=0.03, settle=0.0, chunk=5)
    a = mc.run_blocks(scenario, st, scenario.gains, [np.arange(5)], "xla")[0][1]
    b = mc.run_blocks(scenario, st, scenario.gains, [np.arange(5)], "pallas")[0][1]
    for f in ("objective", "rms_force", "rms_depth", "internal_max"):
        np.testing.assert_allclose(np.asarray(getattr(b, f)), np.asarray(getattr(a, f)), rtol=2e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(b.diverged), np.asarray(a.diverged))
    assert len(set(np.round(np.asarray(a.objective).ravel(), 3))) == 5  # the plants really differ
