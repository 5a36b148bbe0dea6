"""`coopctl reproduce`: a recorded sample re-run from its files matches; a tampered one does not."""

import csv

from click.testing import CliRunner

from coopctl.cli import main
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
