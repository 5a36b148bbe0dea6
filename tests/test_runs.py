"""The run layer, attacked as a careless or hostile user would: a changed input before --resume,
--out naming an input, a second run on a busy output, foreign files where outputs go, huge or
overflowing work, damaged chunks, crafted records. One test per cause."""

from __future__ import annotations

import csv
import json
import os

import jax
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ROOT, scenario_file
from coopctl import files, jobs, runs
from coopctl.cli import main
from coopctl.errors import ConfigError
from test_montecarlo import SHORT

SWEEP = ["sweep", "peel_off", "--random", "3", "--seeds", "2", "--duration", "0.05", "--chunk", "2"]
# test_kill's, test_sweep's and test_tune's tune settings (their compiled programs are shared through the
# session's compilation cache); 2 seeds, not 1: a batch of one sample compiles 2.5x slower on a CPU
TUNE = ["tune", "peel_off", "--robustness", "none", "--seeds", "2", "--eval-seeds", "2", "--duration", "0.2", "--starts", "2"]


def _run(args):
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert "Traceback" not in r.output, r.output
    return r


def _refused(args, *words):
    r = _run(args)
    assert r.exit_code == 2, r.output
    flat = " ".join(r.output.split())
    for w in words:
        assert w in flat, (w, r.output)
    return flat


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


# ----------------------------------------------------------------------------- identity and resume


def test_resume_refuses_changed_settings_and_names_them(tmp_path):
    out = tmp_path / "sw"
    assert _run(SWEEP + ["--out", out]).exit_code == 0
    before = (out / "results.csv").read_bytes()
    msg = _refused(SWEEP[:-4] + ["--duration", "0.1", "--chunk", "2", "--no-noise", "--out", out, "--resume"], "--resume")
    assert "setting noise (true -> false)" in msg and "setting steps (50 -> 100)" in msg
    assert (out / "results.csv").read_bytes() == before  # nothing mixed in


def test_resume_refuses_a_run_begun_by_other_code(tmp_path, monkeypatch):
    """The same inputs and settings under edited coopctl modules (the version number unchanged):
    refused, naming the source; the source digest is one of the run's versions."""
    out = tmp_path / "sw"
    assert _run(SWEEP + ["--out", out]).exit_code == 0
    assert len(runs.versions()["source"]) == 64
    monkeypatch.setattr(runs, "source", lambda: "0" * 64)
    _refused(SWEEP + ["--out", out, "--resume"], "--resume", 'source ("')


def test_resume_refuses_changed_scenario_mjcf_gains_and_dtype(tmp_path):
    xml = (ROOT / "scenes" / "peel_off.xml").read_text()
    path = scenario_file(tmp_path, mjcf=xml)
    gains = tmp_path / "g.toml"
    gains.write_text("[gains]\nM = [20.0, 20.0, 20.0, 5.0, 5.0, 5.0]\nD = [100.0, 100.0, 100.0, 30.0, 30.0, 30.0]\n"
                     "K = [0.0, 100.0, 0.0, 45.0, 45.0, 45.0]\n")
    out = tmp_path / "sw"
    args = ["sweep", path, "--random", "2", "--seeds", "1", "--duration", "0.02", "--init", gains, "--out", out]
    assert _run(args).exit_code == 0
    assert _run(args + ["--resume"]).exit_code == 0  # the same run resumes
    with jax.enable_x64(True), pytest.raises(ConfigError) as e:  # float64: the job in this process
        jobs.sweep(jobs.SweepRequest(str(path), n_random=2, seeds=1, duration=0.02, init_file=str(gains), out=str(out),
                                     resume=True))
    assert 'dtype ("float32" -> "float64")' in " ".join(str(e.value).split()), e.value
    (tmp_path / "scene.xml").write_text(xml.replace("<mujoco", "<!-- edited -->\n<mujoco", 1))
    _refused(args + ["--resume"], "file mjcf (contents changed)")
    (tmp_path / "scene.xml").write_text(xml)
    path.write_text(path.read_text() + "\n# a comment\n")
    _refused(args + ["--resume"], "file scenario (contents changed)")
    path.write_text(path.read_text().replace("\n# a comment\n", ""))
    gains.write_text(gains.read_text().replace("45.0, 45.0, 45.0", "45.0, 45.0, 46.0"))
    _refused(args + ["--resume"], "file init (contents changed)")


def test_resume_refuses_a_changed_study(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(SHORT)  # test_montecarlo's study as it is: its program compiled once for both
    out = tmp_path / "mc"
    args = ["montecarlo", "peel_off", "--study", study, "--out", out]
    assert _run(args).exit_code == 0
    study.write_text(study.read_text().replace("sigma = 0.2", "sigma = 0.3"))
    _refused(args + ["--resume"], "file study (contents changed)")


def _chunked_sweep(tmp_path, n):
    """A finished sweep of `n` gain sets in chunks of one: (its args, results.csv bytes, state folder)."""
    out = tmp_path / "sw"
    args = ["sweep", "peel_off", "--random", str(n), "--seeds", "1", "--duration", "0.05", "--chunk", "1", "--out", out]
    assert _run(args).exit_code == 0
    return args, (out / "results.csv").read_bytes(), out / ".coopctl" / "sweep"


def test_damaged_chunks_are_recomputed_to_the_same_bytes(tmp_path):
    args, whole, state = _chunked_sweep(tmp_path, 5)
    out = tmp_path / "sw"
    c0, c1, c2 = (state / f"chunk_{k:05d}.npz" for k in range(3))
    c0.write_bytes(c0.read_bytes()[:100])  # truncated
    raw = bytearray(c1.read_bytes())
    raw[-200] ^= 0xFF  # one byte flipped
    c1.write_bytes(bytes(raw))
    other = runs.Run(state, {"x": 1}, {})  # a chunk of another run under the right name
    other.save("chunk_00002", {"objective": np.zeros((1, 1))})
    (state / ".chunk_00003.npz.abc.tmp").write_bytes(b"half a write")  # killed inside a write
    r = _run(args + ["--resume"])
    assert r.exit_code == 0, r.output
    assert "chunk_00000.npz was damaged" in " ".join(r.output.split()) and r.output.count("was damaged") == 3
    assert (out / "results.csv").read_bytes() == whole
    assert not list(state.glob("*.tmp"))


def test_simulate_chunks_of_two_seeds_never_mix(tmp_path):
    out = tmp_path / "run.npz"
    base = ["simulate", "--duration", "0.2", "--chunk-steps", "50", "--no-plots", "--out", out]
    assert _run(base + ["--seed", "1"]).exit_code == 0
    with runs.file_run(out, "simulate", {"x": 1}, {}, resume=False):  # a run of seed 0 in progress
        _refused(base + ["--seed", "0"], "in use by another coopctl run", f"pid {os.getpid()}")
    _refused(base + ["--seed", "0", "--resume"], "--resume")  # the other run's state is not this one's
    assert _run(base + ["--seed", "0"]).exit_code == 0
    with np.load(out) as z:
        assert len(z["t"]) == 200


def test_a_second_run_on_a_busy_output_is_refused(tmp_path):
    out = tmp_path / "sw"
    ident = runs.identity("sweep", inputs={}, settings={})
    with runs.folder_run(out, "sweep", ident, {}, resume=False):
        _refused(SWEEP + ["--out", out], "in use by another coopctl run")
    assert _run(SWEEP + ["--out", out]).exit_code == 0  # free again once it ended


# ----------------------------------------------------------------------------- outputs never destroy inputs


def test_out_naming_an_input_is_refused(tmp_path):
    path = scenario_file(tmp_path)
    text = path.read_text()
    _refused(["simulate", path, "--duration", "0.01", "--out", path], "would replace an input of this run")
    assert path.read_text() == text
    gains = tmp_path / "sw" / "best_gains.toml"
    gains.parent.mkdir()
    gains.write_text("[gains]\nM = [20.0, 20.0, 20.0, 5.0, 5.0, 5.0]\nD = [100.0, 100.0, 100.0, 30.0, 30.0, 30.0]\n"
                     "K = [0.0, 100.0, 0.0, 45.0, 45.0, 45.0]\n")
    _refused(SWEEP + ["--init", gains, "--out", gains.parent], "would replace an input of this run")


def test_foreign_files_are_never_replaced_or_deleted(tmp_path):
    chunks = tmp_path / "x.npz.chunks"
    chunks.mkdir()
    (chunks / "thesis.tex").write_text("my thesis")
    mine = tmp_path / "fig07_depth.png"
    mine.write_bytes(b"my figure")
    _refused(["simulate", "--duration", "0.01", "--out", tmp_path / "x.npz"], "fig07_depth.png",
             "was not written by coopctl")
    assert _run(["simulate", "--duration", "0.01", "--out", tmp_path / "x.npz", "--no-plots"]).exit_code == 0
    assert (chunks / "thesis.tex").read_text() == "my thesis" and mine.read_bytes() == b"my figure"
    assert files.owned(tmp_path / "x.npz")
    assert _run(["simulate", "--duration", "0.01", "--out", tmp_path / "x.npz", "--no-plots"]).exit_code == 0  # its own
    (tmp_path / "x.npz").write_bytes(b"edited by the user")
    _refused(["simulate", "--duration", "0.01", "--out", tmp_path / "x.npz", "--no-plots"], "changed since")
    sw = tmp_path / "sw"
    sw.mkdir()
    (sw / "notes.txt").write_text("keep")
    (sw / "results.csv").write_text("mine")
    _refused(SWEEP + ["--out", sw], "results.csv", "was not written by coopctl")
    (sw / "results.csv").unlink()
    assert _run(SWEEP + ["--out", sw]).exit_code == 0
    assert _run(SWEEP + ["--out", sw]).exit_code == 0  # a fresh run over its own results
    assert (sw / "notes.txt").read_text() == "keep"


def test_library_writers_refuse_foreign_files(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("{}")
    with pytest.raises(ConfigError, match="not written by coopctl"):
        files.save_json(p, {"x": 1})
    q = tmp_path / "b.json"
    files.save_json(q, {"x": 1})
    files.save_json(q, {"x": 2})
    assert json.loads(q.read_text()) == {"x": 2} and files.remove(q) and not q.exists()
    files.save_json(q, {"a": [1.5, float("nan"), (float("inf"), -float("inf"))], "b": {"c": float("nan")}, "d": "NaN"})
    strict = json.loads(q.read_text(), parse_constant=lambda c: pytest.fail(f"{c} is not strict JSON"))
    assert strict == {"a": [1.5, None, [None, None]], "b": {"c": None}, "d": "NaN"}
    with pytest.raises(ConfigError, match="cannot be read") as e:  # a missing file is not "invalid JSON"
        files.read_json(tmp_path / "missing.json", "missing.json")
    assert "not valid JSON" not in str(e.value)
    assert not files.remove(p) and p.exists()


# ----------------------------------------------------------------------------- bounded work, clean errors


def test_huge_work_is_refused_with_its_estimate(tmp_path):
    _refused(["simulate", "--duration", "1e9"], "1,000,000,000,000 steps")
    _refused(["simulate", "--duration", "1e6", "--no-plots", "--out", tmp_path / "r.npz"], "memory", "over the limit",
             "--max-memory")
    _refused(["--max-steps", "1000", "simulate", "--duration", "2", "--out", tmp_path / "r.npz"], "2,000 is over", "--max-steps")
    path = scenario_file(tmp_path, {"sim": {"dt": 1e-12}, "noise": {"sample_time": 1e-10}})
    _refused(["simulate", path, "--no-plots", "--out", tmp_path / "r.npz"], "sim.duration", "steps")
    _refused(["--max-disk", "0.5", "simulate", "--duration", "3600", "--no-plots", "--out", tmp_path / "r.npz"],
             "disk", "over the limit")
    study = tmp_path / "s.toml"
    study.write_text(SHORT.replace("samples = 6", "samples = 1000000000"))
    _refused(["montecarlo", "--study", study, "--out", tmp_path / "mc"], "sample-steps")
    _refused(["sweep", "--random", "1000000000", "--out", tmp_path / "sw"], "over the limit")
    assert not (tmp_path / "mc").exists() and not (tmp_path / "sw").exists() and not (tmp_path / "r.npz").exists()


def test_oversized_and_unreadable_inputs_exit_2(tmp_path):
    _refused(["simulate", "--gains", "/dev/zero", "--duration", "0.01"], "/dev/zero", "not a regular file")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    _refused(["simulate", "--gains", fifo, "--duration", "0.01"], "not a regular file")  # never blocks
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (2 << 20))
    _refused(["simulate", "--gains", big, "--duration", "0.01"], "larger than")
    _refused(["simulate", "--duration", "0.01", "--out", os.fsdecode(os.fsencode(str(tmp_path)) + b"/\xff.npz")], "UTF-8")
    for opt in (["--max-memory", "nan"], ["--max-disk", "inf"]):
        _refused([*opt, "simulate", "--duration", "0.01"], opt[0], "not a finite number")
    _refused(["tune", "--lr", "nan", "--steps", "1"], "--lr", "not a finite number")
    _refused(["sweep", "--random", "2", "--w-motion", "nan"], "--w-motion", "not a finite number")
    loop = tmp_path / "loop.xml"
    os.symlink(loop, loop)
    path = scenario_file(tmp_path)
    path.write_text(path.read_text().replace(str(ROOT / "scenes" / "peel_off.xml"), str(loop)))
    _refused(["simulate", path, "--duration", "0.01"], "scene.mjcf")
    afile = tmp_path / "afile"
    afile.write_text("x")
    _refused(["simulate", "--duration", "0.01", "--out", afile / "run.npz"], "is not a folder")
    _refused(["simulate", "--duration", "0.01", "--out", tmp_path / ("a" * 300 + ".npz")], "too long")
    _refused(["sweep", "--random", "2", "--out", afile], "is a file")


def test_values_that_cannot_run_in_float32_are_refused(tmp_path):
    path = scenario_file(tmp_path, {"environment": {"A_f": 1e308}})
    _refused(["simulate", path, "--duration", "0.01"], "environment.A_f", "float32")
    path = scenario_file(tmp_path, {"noise": {"sensor": 1e-60}})
    _refused(["simulate", path, "--duration", "0.01"], "noise.sensor", "float32")
    study = tmp_path / "s.toml"
    study.write_text(SHORT.replace('median = 1.0, sigma = 0.2', 'median = 1e-50, sigma = 0.2'))
    _refused(["montecarlo", "--study", study, "--out", tmp_path / "mc"], "perturb.mass_scale", "float32")


def test_a_plant_drawn_out_of_its_support_is_flagged(scenario):
    from coopctl import loss, montecarlo as mc, study as stm

    st = stm.parse({"study": {"samples": 8, "duration": 0.01, "chunk": 8},
                    "perturb": {"mass_scale": {"dist": "lognormal", "median": 1.0, "sigma": 1000.0}}}, scenario.n_arms)
    values, met = mc.run_chunk(scenario, st, scenario.gains, np.arange(8))
    v = np.asarray(values["mass_scale"])
    bad = ~(np.isfinite(v) & (v > 0))
    assert (v == 0).any(), "expected a draw that rounds to 0 in float32 at sigma = 1000"
    np.testing.assert_array_equal(np.asarray(met.diverged)[:, 0], bad)
    np.testing.assert_array_equal(np.asarray(met.result)[:, 0], np.where(bad, loss.INVALID_PLANT, loss.OK))
    assert not np.asarray(met.nonfinite).any() and loss.faults(loss.gain_set(met))["invalid_plant"] == bad.sum()


def test_simulate_reports_divergence_like_sweeps(tmp_path):
    gains = tmp_path / "g.toml"
    gains.write_text("[gains]\nM = [20.0, 0.0625, 20.0, 5.0, 5.0, 5.0]\nD = [100.0, 126.0, 100.0, 30.0, 30.0, 30.0]\n"
                     "K = [0.0, 200.0, 0.0, 45.0, 45.0, 45.0]\n")  # dt D_y / M_y = 2: semi-implicit Euler is unstable
    out = tmp_path / "r.npz"
    r = _run(["simulate", "--gains", gains, "--duration", "1", "--out", out])
    assert r.exit_code == 1 and "diverged" in r.output, r.output
    summ = json.loads((tmp_path / "summary.json").read_text())["metrics"]
    assert summ["diverged"] and summ["diverged_at"] is not None and summ["result"] in ("nonfinite", "out_of_bounds")
    sw = _run(["sweep", "--grid", "M.y=0.0625:0.07:2", "--init", gains, "--seeds", "1", "--duration", "1", "--no-noise",
               "--out", tmp_path / "sw"])
    assert sw.exit_code == 0 and "diverged" in sw.output


# ----------------------------------------------------------------------------- reproduce


def test_reproduce_untouched_grid_from_anywhere_and_in_its_dtype(tmp_path, monkeypatch):
    out = tmp_path / "sw"
    monkeypatch.chdir(tmp_path)
    assert _run(["sweep", "--grid", "M.y=10:20:2", "--seeds", "1", "--no-noise", "--duration", "0.3", "--out", "sw"]).exit_code == 0
    monkeypatch.chdir(ROOT)
    r = _run(["reproduce", out, "--sample", "1"])
    assert r.exit_code == 0 and "bit for bit" in r.output, r.output
    x64 = tmp_path / "sw64"  # a float64 run: reproduce turns x64 on itself, and leaves the caller's setting as it was
    with jax.enable_x64(True):
        jobs.sweep(jobs.SweepRequest(grid_spec="M.y=10:20:2", seeds=1, duration=0.05, out=str(x64)))
    res = jobs.reproduce(jobs.ReproduceRequest(str(x64), 0))
    assert res.same and not jax.config.jax_enable_x64


def test_reproduce_validates_what_it_reads(tmp_path):
    out = tmp_path / "sw"
    assert _run(SWEEP + ["--out", out]).exit_code == 0
    doc = json.loads((out / "summary.json").read_text())
    doc["run"]["identity"]["setting seeds"] = 300_000_000
    (out / "summary.json").write_text(json.dumps(doc))
    _refused(["reproduce", out], "setting seeds")
    doc["run"]["identity"]["setting seeds"] = 2
    doc["gain_sets"] = "three"
    (out / "summary.json").write_text(json.dumps(doc))
    _refused(["reproduce", out], "gain_sets")
    (out / "summary.json").write_text("{not json")
    _refused(["reproduce", out], "summary.json", "not valid JSON")


def test_reproduce_refuses_crafted_results_csv(tmp_path):
    out = tmp_path / "sw"
    assert _run(SWEEP + ["--out", out]).exit_code == 0
    rows = _rows(out / "results.csv")
    rows[1][1] = "1e9"  # another gain set than the run's
    with open(out / "results.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    _refused(["reproduce", out], "gain sets differ")
    rows[1][1] = "abc"
    with open(out / "results.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    _refused(["reproduce", out], "expected a number")


def test_render_refuses_crafted_npz_and_summary(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, obj_pos=np.zeros((5, 3)), obj_quat=np.zeros((4, 4)), tool_pos_c=np.zeros((5, 3)))
    _refused(["render", bad], "obj_quat")
    bad.write_bytes(b"PK\x03\x04 not a zip")
    _refused(["render", bad], "cannot be read as an npz")
    good = tmp_path / "good.npz"
    np.savez(good, obj_pos=np.zeros((5, 3)), obj_quat=np.tile([1.0, 0, 0, 0], (5, 1)), tool_pos_c=np.zeros((5, 3)))
    (tmp_path / "summary.json").write_text('{"scenario": 7}')
    _refused(["render", good], "scenario")


def test_shared_figure_folder_and_bookkeeping_paths(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    ident = runs.identity("simulate", inputs={}, settings={})
    with runs.file_run(a, "simulate", ident, {}, resume=False):  # a simulate writing figures into tmp_path
        _refused(["simulate", "--duration", "0.01", "--out", b], "in use by another coopctl run")
    _refused(["simulate", "--duration", "0.01", "--out", tmp_path / ".coopctl" / "x.npz"], "bookkeeping")
    loop = tmp_path / "loop"
    os.symlink(loop, loop)
    _refused(["sweep", "--random", "2", "--duration", "0.01", "--out", loop / "x"], "--out")
    assert _run(["simulate", "--duration", "0.01", "--out", a]).exit_code == 0
    assert _run(["simulate", "--duration", "0.01", "--seed", "1", "--out", b]).exit_code == 0  # summary.json: b
    _refused(["render", a], "summary of another run", "--scenario")


def test_reproduce_takes_the_summary_file_too(tmp_path):
    out = tmp_path / "sw"
    assert _run(SWEEP + ["--out", out]).exit_code == 0
    r = _run(["reproduce", out / "summary.json", "--sample", "2"])
    assert r.exit_code == 0 and "bit for bit" in r.output, r.output


def test_a_damaged_tune_checkpoint_is_refused_by_name(tmp_path):
    out = tmp_path / "tu"
    args = [*TUNE, "--steps", "1", "--out", out]
    assert _run(args).exit_code == 0
    ck = out / ".coopctl" / "tune" / "checkpoint.npz"
    ck.write_bytes(ck.read_bytes()[:-50])
    _refused(args + ["--steps", "2", "--resume"], "checkpoint.npz is damaged")


def test_moved_chunks_are_foreign(tmp_path):
    args, whole, state = _chunked_sweep(tmp_path, 3)
    out = tmp_path / "sw"
    a, b = state / "chunk_00000.npz", state / "chunk_00001.npz"
    tmp = state / "swap"
    a.rename(tmp), b.rename(a), tmp.rename(b)
    r = _run(args + ["--resume"])
    assert r.exit_code == 0 and r.output.count("was damaged or not this run's") == 2, r.output
    assert (out / "results.csv").read_bytes() == whole


def test_one_folder_holds_one_command(tmp_path):
    out = tmp_path / "shared"
    assert _run(SWEEP + ["--out", out]).exit_code == 0
    study = tmp_path / "study.toml"
    study.write_text(SHORT.replace("samples = 6", "samples = 2").replace("chunk = 3", "chunk = 2"))
    _refused(["montecarlo", "--study", study, "--out", out], "holds the results of a coopctl sweep run")
    _refused(["simulate", "--duration", "0.01", "--out", out / "x.npz"], "holds the results of a coopctl sweep run")


def test_tune_resume_needs_at_least_the_saved_steps(tmp_path):
    out = tmp_path / "tu"
    args = [*TUNE, "--checkpoint-every", "2", "--out", out]
    assert _run(args + ["--steps", "4"]).exit_code == 0
    _refused(args + ["--steps", "2", "--resume"], "--steps", "at step 4")


def test_montecarlo_worst_samples_rerun_over_their_own_files(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(SHORT)  # test_montecarlo's study and --worst as they are: their programs compiled once for both
    args = ["montecarlo", "--study", study, "--out", tmp_path / "mc", "--worst", "1"]
    assert _run(args).exit_code == 0
    assert _run(args).exit_code == 0
    assert _run(args + ["--resume"]).exit_code == 0
    mine = next((tmp_path / "mc" / "worst").glob("sample_*.npz"))
    mine.write_bytes(b"the user's file now")
    _refused(args, "was not written by coopctl")
    assert mine.read_bytes() == b"the user's file now"
