"""`coopctl sweep` and `coopctl tune` end to end, and their bad input."""

import csv
import json

import jax
import numpy as np
import pytest
from click.testing import CliRunner

import coopctl
from coopctl import gainfile, gainsched, hic, quat, sweep
from coopctl.cli import main


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def objective_of(scenario, tr):
    """(J, force errors, position errors) written out from a trajectory (MODEL.md, "Tuning objective")."""
    sel = np.asarray(scenario.params.plan.selection) > 0.5
    ferr = (tr.wrench_des_c - tr.wrench_env_c)[:, ~sel]
    e_pos = tr.tool_pos_c - scenario.params.plan.pos
    e_rot = np.asarray(quat.error(jax.numpy.asarray(tr.tool_quat_c), jax.numpy.asarray(scenario.params.plan.quat)))
    e = np.concatenate([e_pos, e_rot], 1)[:, sel]
    return np.sqrt(np.mean(ferr ** 2)) + 1e3 * np.sqrt(np.mean(e ** 2)), ferr, e_pos


def test_sweep_row_of_default_gains_equals_a_single_simulate(tmp_path, scenario):
    out = tmp_path / "sw"
    res = CliRunner().invoke(main, ["sweep", "--grid", "D.x=100:200:2", "--seeds", "1", "--duration", "0.3",
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    rows = read_csv(out / "results.csv")
    assert len(rows) == 2 and float(rows[0]["D_x"]) == 100.0 and float(rows[1]["D_x"]) == 200.0
    assert [r["hurwitz"] + r["discrete_stable"] for r in rows] == ["11", "11"]
    key = jax.random.split(jax.random.key(0), 1)[0]
    tr = jax.tree.map(np.asarray, coopctl.simulate(scenario, key=key, duration=0.3))
    j, ferr, e_pos = objective_of(scenario, tr)
    row = rows[0]
    np.testing.assert_allclose(float(row["objective_mean"]), j, rtol=1e-4)
    np.testing.assert_allclose(float(row["rms_force_error"]), np.sqrt(np.mean(ferr ** 2)), rtol=1e-4)
    np.testing.assert_allclose(float(row["rms_depth_error"]), np.sqrt(np.mean(e_pos[:, 1] ** 2)), rtol=1e-4)
    np.testing.assert_allclose(float(row["max_internal_force"]), tr.internal_force.max(), rtol=1e-4)
    assert row["diverged"] == "0"
    best = gainfile.load_gains(out / "best_gains.toml")
    assert float(best.D[0]) in (100.0, 200.0)
    assert (out / "objective_vs_gains.png").is_file()
    # resume reuses the finished chunk
    res = CliRunner().invoke(main, ["sweep", "--grid", "D.x=100:200:2", "--seeds", "1", "--duration", "0.3",
                                    "--out", str(out), "--resume"])
    assert res.exit_code == 0 and "resumed" in res.output
    assert read_csv(out / "results.csv") == rows


def test_random_and_lhs_designs_cover_their_ranges(scenario):
    rs = sweep.parse("D.x=10:1000:log,K.y=100:300", "--range", grid=False)
    for mode in ("random", "lhs"):
        g = sweep.design(scenario.gains, rs, mode, 64, seed=3)
        assert g.shape == (64, 3, 6)
        assert 10 <= g[:, 1, 0].min() and g[:, 1, 0].max() <= 1000
        assert 100 <= g[:, 2, 1].min() and g[:, 2, 1].max() <= 300
        np.testing.assert_array_equal(g[:, 0], np.broadcast_to(scenario.gains.M, (64, 6)))  # the rest untouched
    lhs = sweep.design(scenario.gains, rs, "lhs", 64, seed=3)
    strata = np.floor((np.log(lhs[:, 1, 0]) - np.log(10)) / (np.log(1000) - np.log(10)) * 64)
    assert sorted(strata) == list(range(64))  # one sample in each stratum
    grid = sweep.design(scenario.gains, sweep.parse("D.x=1:100:3:log,M.y=10:30:3", "--grid", grid=True), "grid")
    assert grid.shape == (9, 3, 6)
    np.testing.assert_allclose(sorted(set(grid[:, 1, 0])), [1, 10, 100])


@pytest.mark.parametrize(
    "args, words",
    [
        (["--grid", "Q.x=1:2:3"], "unknown gain"),
        (["--grid", "D.w=1:2:3"], "unknown gain"),
        (["--grid", "D.x=5:1:3"], "inverted"),
        (["--grid", "D.x=5:5:3"], "inverted"),
        (["--grid", "D.x=0:10:3:log"], "log range"),
        (["--grid", "M.x=-1:10:3"], "positive"),
        (["--grid", "D.x=1:10:1"], "at least 2"),
        (["--random", "0"], "1<=x"),
        (["--lhs", "8", "--range", "K.y=1:2:3:log"], "lo:hi"),
        (["--random", "4", "--grid", "D.x=1:2:2"], "exactly one"),
        ([], "exactly one"),
    ],
)
def test_sweep_bad_input_exits_2(tmp_path, args, words):
    res = CliRunner().invoke(main, ["sweep", *args, "--duration", "0.01", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    assert words in res.output
    assert not (tmp_path / "o").exists()


def test_tune_cli_end_to_end_with_resume(tmp_path):
    out = tmp_path / "tu"
    # test_kill's, test_runs' and test_tune's tune settings too: one set of programs compiled for them all
    common = ["tune", "--seeds", "2", "--eval-seeds", "2", "--duration", "0.2", "--out", str(out),
              "--checkpoint-every", "1", "--starts", "2", "--robust-samples", "3"]
    res = CliRunner().invoke(main, common + ["--steps", "2"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, common + ["--steps", "3", "--resume"])
    assert res.exit_code == 0, res.output
    assert "resuming at step 2" in res.output
    hist = read_csv(out / "history.csv")
    assert [int(r["step"]) for r in hist] == [0, 1, 2]
    rep = json.loads((out / "report.json").read_text())
    assert rep["train_after"] < rep["train_before"]
    assert {"fresh_before", "fresh_after"} <= set(rep)
    assert rep["stability_after"] == {"hurwitz": True, "discrete_stable": True}
    assert rep["search"]["rollouts"] == 2 * 2 * 4 and rep["search"]["seconds"] > 0  # 2 starts x 2 seeds x (1 + 3 steps)
    assert len(rep["search"]["held_out_j"]) == 2 and rep["margins_after"]["dt_D_over_M"] <= 1
    assert abs(rep["dt_half"]["change"]) < 0.05 and rep["dt_half"]["dt"] == 5e-4
    h = rep["dt_half"]  # both gain sets re-run at dt/2: each its own J, near (not at) its J at dt
    assert h["fresh_before"] != h["fresh_after"] and h["diverged_before"] == h["diverged_after"] == 0
    for w in ("before", "after"):
        assert h[f"fresh_{w}"] != rep[f"fresh_{w}"] and abs(h[f"fresh_{w}"] / rep[f"fresh_{w}"] - 1) < 0.05
    assert h["change_before"] == pytest.approx(h["fresh_before"] / rep["fresh_before"] - 1)
    assert "dt/2 against dt" in res.output
    rb = rep["robustness"]
    assert rb["samples"] == 3 and {"start", "tuned", "paired"} <= set(rb) and rb["start"]["any"]["n"] == 3
    assert rep["arm_torques"] is None  # the analytic scene has no arms
    g = gainfile.load_gains(out / "gains.toml")
    assert np.all(np.asarray(g.M) > 0)
    for f in ("loss.png", "force_before_after.png", ".coopctl/tune/checkpoint.npz"):
        assert (out / f).is_file()
    # a changed setting refuses the old checkpoint
    res = CliRunner().invoke(main, common + ["--steps", "3", "--resume", "--lr", "0.3"])
    assert res.exit_code == 2 and "setting lr (0.2 -> 0.3)" in res.output


def test_tune_bad_input(tmp_path):
    bad = tmp_path / "r.toml"
    bad.write_text("[tune]\nsteps = 0\nlr = -1\nflavour = 'x'\n")
    res = CliRunner().invoke(main, ["tune", "--recipe", str(bad)])
    assert res.exit_code == 2
    for w in ("tune.steps", "tune.lr", "tune.flavour"):
        assert w in res.output
    g = tmp_path / "g.toml"
    gainfile.save_gains(hic.Gains(np.full(6, 1.0), np.full(6, 1.0), np.zeros(6)), g)
    res = CliRunner().invoke(main, ["tune", "--init", str(g), "--steps", "1"])
    assert res.exit_code == 2 and "motion axis" in res.output
    res = CliRunner().invoke(main, ["tune", "--steps", "1", "--robustness", "no_such_study"])
    assert res.exit_code == 2 and "no such file or bundled study" in res.output
    res = CliRunner().invoke(main, ["tune", "--steps", "1", "--box", "1.5", "--margin", "0.001"])
    assert res.exit_code == 2 and "widen tune.box" in res.output


def test_gains_file_round_trip(tmp_path):
    g = hic.Gains(np.arange(1.0, 7.0), np.arange(2.0, 8.0), np.array([0, 1.5, 0, 2, 3, 4.0]))
    gainfile.save_gains(g, tmp_path / "g.toml", meta={"note": 'a "quoted" value'})
    back = gainfile.load_gains(tmp_path / "g.toml")
    for a, b in zip(g, back):
        np.testing.assert_array_equal(a, b)
    (tmp_path / "bad.toml").write_text("[gains]\nM = [1, 1, 1, 1, 1, 0]\nD = [1, 1, 1, 1, 1, 1]\n")
    with pytest.raises(coopctl.ConfigError) as e:
        gainfile.load_gains(tmp_path / "bad.toml")
    fields = {k for _, k, _ in e.value.problems}
    assert {"gains.K"} <= fields


SCHED_SWEEP = ["sweep", "--random", "3", "--range", "D.y=50:400:log,K.rx=20:90", "--seeds", "2", "--duration", "0.1"]


def _schedule(scenario, path, changes=()):
    """A by-time schedule of the scenario's gains, two knots in 0.1 s, with `changes` [(leaf, index, value)]."""
    s = gainsched.tile(scenario.gains, "time", 2, horizon=0.1, tau=0.05)
    for leaf, idx, v in changes:
        getattr(s, leaf)[idx] = v
    gainfile.save_gains(s, path)
    return s


def test_sweep_of_an_all_equal_schedule_is_the_sweep_of_its_constants(tmp_path, scenario):
    const = tmp_path / "c.toml"
    gainfile.save_gains(scenario.gains, const)
    _schedule(scenario, tmp_path / "eq.toml")
    tables = {}
    for name in ("c", "eq"):
        res = CliRunner().invoke(main, SCHED_SWEEP + ["--init", str(tmp_path / f"{name}.toml"), "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        tables[name] = read_csv(tmp_path / name / "results.csv")
    c, eq = tables["c"], tables["eq"]
    assert [r["kb_stable"] for r in eq] == ["1"] * 3 and "kb_stable" not in c[0]
    for a, b in zip(c, eq):  # the same rows (every knot's value in the unswept columns), the same bits
        assert {k: b[k] for k in a} == a
    assert gainsched.is_schedule(gainfile.load_gains(tmp_path / "eq" / "best_gains.toml"))


def test_sweep_of_a_varying_schedule_sweeps_inside_it(tmp_path, scenario):
    sched = tmp_path / "var.toml"
    base = _schedule(scenario, sched, [("D", (0, 1, 0), 300.0), ("M", (0, 1, 2), 30.0)])
    out = tmp_path / "sw"
    args = SCHED_SWEEP + ["--init", str(sched), "--out", str(out)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    rows = read_csv(out / "results.csv")
    summ = json.loads((out / "summary.json").read_text())
    assert summ["schedule"]["times"] == [0.0, 0.05] and summ["run"]["identity"]["setting schedule"] == [[0.0, 0.05], "time", 0.05]
    # unswept columns: the knots' geometric mean (the value itself where the knots are equal)
    assert float(rows[0]["D_x"]) == pytest.approx(np.sqrt(100.0 * 300.0)) and float(rows[0]["D_z"]) == 100.0
    best = gainfile.load_gains(out / "best_gains.toml", 1, 0.1)
    i = summ["best_index"]
    assert gainsched.is_schedule(best) and best.times == base.times and best.tau == base.tau
    np.testing.assert_array_equal(best.D[..., 1], float(rows[i]["D_y"]))  # swept: every knot
    np.testing.assert_array_equal(best.K[..., 3], float(rows[i]["K_rx"]))
    np.testing.assert_array_equal(best.D[..., 0], base.D[..., 0])  # unswept: the schedule's knots
    np.testing.assert_array_equal(best.M, base.M)
    keys = jax.random.split(jax.random.key(0), 2)
    j = [objective_of(scenario, jax.tree.map(np.asarray, coopctl.simulate(scenario, best, key=k, duration=0.1)))[0]
         for k in keys]
    np.testing.assert_allclose(np.mean(j), float(rows[i]["objective_mean"]), rtol=1e-4)
    # a resumed sweep with another schedule (times, by, tau or a knot) is another run
    _schedule(scenario, sched, [("D", (0, 1, 0), 300.0), ("M", (0, 1, 2), 31.0)])
    res = CliRunner().invoke(main, args + ["--resume"])
    assert res.exit_code == 2 and "array schedule" in res.output, res.output
    res = CliRunner().invoke(main, SCHED_SWEEP[:3] + ["--init", str(sched), "--duration", "0.1", "--out", str(tmp_path / "d")])
    assert res.exit_code == 2 and "--range" in res.output and "schedule" in res.output
