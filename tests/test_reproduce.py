"""`coopctl reproduce`: a recorded sample re-run from its files matches; a tampered one does not."""

import csv
import json

import pytest
from click.testing import CliRunner

from coopctl import gainfile, gainsched, scenario as scn
from coopctl.cli import main
from coopctl.errors import ConfigError
from test_montecarlo import SHORT

STUDY = SHORT.replace("samples = 6", "samples = 4").replace("duration = 0.2", "duration = 0.1").replace("chunk = 3", "chunk = 2")


def _edit_csv(path, row, column, value):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    rows[row + 1][rows[0].index(column)] = value
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows)


def test_montecarlo_and_sweep_samples_reproduce(tmp_path):
    run = CliRunner().invoke
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    mc = tmp_path / "mc"
    r = run(main, ["montecarlo", "peel_off", "--study", str(study), "--out", str(mc)])
    assert r.exit_code == 0, r.output
    r = run(main, ["reproduce", str(mc), "--sample", "3"])
    assert r.exit_code == 0, r.output
    assert "reproduced bit for bit" in r.output  # the sample's block re-runs as the study ran it
    _edit_csv(mc / "samples.csv", 3, "rms_force", "1.0")
    r = run(main, ["reproduce", str(mc), "--sample", "3"])
    assert r.exit_code == 1 and "not reproduced" in r.output
    r = run(main, ["reproduce", str(mc), "--sample", "4"])
    assert r.exit_code == 2 and "--sample" in r.output
    study.write_text(STUDY.replace("sigma = 0.2", "sigma = 0.3"))
    assert "sigma = 0.2" in STUDY
    r = run(main, ["reproduce", str(mc), "--sample", "0"])
    assert r.exit_code == 2 and "changed" in r.output

    sw = tmp_path / "sw"
    r = run(main, ["sweep", "peel_off", "--random", "3", "--seeds", "2", "--duration", "0.05", "--out", str(sw)])
    assert r.exit_code == 0, r.output
    r = run(main, ["reproduce", str(sw), "--sample", "2"])
    assert r.exit_code == 0 and "reproduced" in r.output, r.output
    r = run(main, ["reproduce", str(tmp_path)])
    assert r.exit_code == 2 and "summary.json" in r.output


def test_importance_sample_reproduces_with_its_proposal(tmp_path):
    from coopctl import reproduce

    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    mc = tmp_path / "imp"
    r = CliRunner().invoke(main, ["montecarlo", "peel_off", "--study", str(study), "--estimator", "importance",
                                  "--ce-samples", "100", "--out", str(mc)])
    assert r.exit_code == 0, r.output
    doc = json.loads((mc / "summary.json").read_text())
    assert doc["estimator"] == "importance" and any(doc["importance"]["shift"]), "the test needs a moved proposal"
    res = reproduce.reproduce(mc, 3)
    assert res.ok and res.same, res.rows  # drawn from the saved proposal, as the run drew it
    assert [q for q, _, _ in res.rows][-1] == "log_weight" and "sample-steps" in res.estimate
    doc["importance"]["shift"] = doc["importance"]["shift"][:-1]
    (mc / "summary.json").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="importance.shift"):
        reproduce.prepare(mc, 3)


def test_sweep_work_is_estimated_and_checked_before_it_starts(tmp_path):
    from coopctl import reproduce, work

    sw = tmp_path / "sw"
    r = CliRunner().invoke(main, ["sweep", "peel_off", "--random", "3", "--seeds", "2", "--duration", "0.05",
                                  "--out", str(sw)])
    assert r.exit_code == 0, r.output
    doc = json.loads((sw / "summary.json").read_text())
    ident = doc["run"]["identity"]
    runs_ = ident["setting chunk"] * ident["setting seeds"]
    assert f"{runs_ * ident['setting steps']:,} sample-steps" in reproduce.prepare(sw, 2).estimate
    ident["setting steps"] = 10 ** 9
    (sw / "summary.json").write_text(json.dumps(doc))
    (sw / "results.csv").unlink()  # nothing is read or run before the work is checked
    with pytest.raises(ConfigError, match=f"{runs_ * 10 ** 9:,} sample-steps.*over the limit.*--max-steps"):
        reproduce.prepare(sw, 2, limits=work.Limits(sample_steps=1e8))


@pytest.mark.parametrize("command", ["falsify", "simulate", "tune"])
def test_another_commands_folder_is_named(tmp_path, command):
    folder = tmp_path / command
    state = folder / ".coopctl" / command / ("r.npz" if command == "simulate" else "")
    state.mkdir(parents=True)
    (state / "run.json").write_text(json.dumps({"identity": {"command": command}}))
    if command != "tune":  # tune writes report.json, the others a summary.json with their run's identity
        (folder / "summary.json").write_text(json.dumps({"run": {"identity": {"command": command, "dtype": "float32"},
                                                                 "inputs": {}}}))
    r = CliRunner().invoke(main, ["reproduce", str(folder)])
    assert r.exit_code == 2 and f"coopctl {command} run" in r.output and "montecarlo or sweep" in r.output, r.output


def _tampered(folder, edit, sample, *words):
    """reproduce of `folder` after `edit(summary)`: refused (exit 2) naming `words`; the summary restored."""
    path = folder / "summary.json"
    text = path.read_text()
    doc = json.loads(text)
    edit(doc)
    path.write_text(json.dumps(doc))
    r = CliRunner().invoke(main, ["reproduce", str(folder), "--sample", str(sample)])
    path.write_text(text)
    assert r.exit_code == 2 and all(w in r.output for w in words), r.output


def _schedule_file(tmp_path):
    """A by-time schedule of peel_off's gains, two knots in 0.1 s, D_x and K_y moving."""
    sched = gainsched.tile(scn.load_scenario("peel_off").gains, "time", 2, horizon=0.1, tau=0.05)
    sched.D[0, 1, 0], sched.K[0, 1, 1] = 300.0, 250.0
    gainfile.save_gains(sched, tmp_path / "sched.toml")
    return tmp_path / "sched.toml"


def test_montecarlo_of_a_schedule_reproduces(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    mc = tmp_path / "mc"
    r = CliRunner().invoke(main, ["montecarlo", "peel_off", "--study", str(study), "--gains", str(_schedule_file(tmp_path)),
                                  "--out", str(mc)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["reproduce", str(mc), "--sample", "3"])
    assert r.exit_code == 0 and "reproduced bit for bit" in r.output, r.output  # rebuilt from gain_schedules

    def knot(doc, field, v):  # D_x of the second knot
        doc[field]["sched"]["D" if field == "gain_schedules" else 1][0][1][0] = v

    _tampered(mc, lambda d: knot(d, "gain_values", 301.0), 3, "gain_values")
    _tampered(mc, lambda d: knot(d, "gain_schedules", 301.0), 3, "gain_schedules.sched", "knots differ")
    _tampered(mc, lambda d: d["gain_schedules"]["sched"].update(tau=0.06), 3, "gain_schedules.sched", "tau")
    _tampered(mc, lambda d: d["gain_schedules"]["sched"].update(times=[0.0, 0.2]), 3, "gain_schedules.sched.times")
    _tampered(mc, lambda d: d.pop("gain_schedules"), 3, "gain_schedules")


def test_sweep_of_a_schedule_reproduces(tmp_path):
    sw = tmp_path / "sw"  # a sweep inside a schedule: its rows re-run as schedules
    r = CliRunner().invoke(main, ["sweep", "peel_off", "--random", "3", "--range", "D.y=50:400:log", "--seeds", "2",
                                  "--duration", "0.1", "--init", str(_schedule_file(tmp_path)), "--out", str(sw)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["reproduce", str(sw), "--sample", "2"])
    assert r.exit_code == 0 and "reproduced bit for bit" in r.output, r.output
    _tampered(sw, lambda d: d["schedule"]["D"][0][1].__setitem__(0, 301.0), 2, "schedule", "knots differ")
    _tampered(sw, lambda d: d["schedule"].update(by="phase"), 2, "schedule.M", "phases")
    _tampered(sw, lambda d: d.pop("schedule"), 2, "schedule")
