"""The library jobs and their runner: resume, damaged chunks, stopping replay, device policy, and
the defects of issue 36 that live in the runner and the jobs (outputs replaced only by whole runs,
work shown before a render, fields named for the option that gave them)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from coopctl import files, jobs, policy, runs, work
from coopctl.cli import main
from coopctl.jobs import runner

ROOT = Path(__file__).resolve().parents[1]

TINY = """
[study]
scenario = "{scenario}"
samples = 8
duration = 0.1
settle = 0.02
chunk = 4
[limits]
objective = 1e6
[perturb]
A_f_scale = {{ dist = "truncnormal", mean = 1.0, std = 0.2, low = 0.5, high = 1.5 }}
"""


class Notes:
    """A `runner.Progress` that keeps every note and task update."""

    def __init__(self):
        self.notes, self.updates = [], []

    def task(self, description, total, completed=0, info=""):
        notes = self

        class T:
            def update(self, completed=None, advance=None, info="", total=None):
                notes.updates.append((description, completed, advance, info))

        return T()

    def note(self, text, kind="info"):
        self.notes.append((kind, text))


def _run(tmp_path, name="job"):
    ident = runs.identity("test", inputs={}, settings={"name": name})
    return runs.folder_run(tmp_path / name, "test", ident, {}, resume=False)


def _compute(log):
    def compute(ks):
        log.extend(ks)
        return [{"x": np.full(3, k, np.float64)} for k in ks]
    return compute


def test_chunks_resume_reuses_whole_chunks_and_recomputes_a_damaged_one(tmp_path):
    log = []
    with _run(tmp_path) as run:
        done = runner.chunks(run, 5, _compute(log), keys=["x"])
    assert log == [0, 1, 2, 3, 4] and done.kept == 5
    chunk = run.state / f"{runner.chunk_name(2)}.npz"
    chunk.write_bytes(chunk.read_bytes()[:-7])  # a torn write
    log.clear()
    ident = runs.identity("test", inputs={}, settings={"name": "job"})
    with runs.folder_run(tmp_path / "job", "test", ident, {}, resume=True) as run:
        done = runner.chunks(run, 5, _compute(log), keys=["x"], resume=True)
    assert log == [2] and run.damaged == [chunk.name]
    assert [float(p["x"][0]) for p in done.parts] == [0, 1, 2, 3, 4]


def test_chunks_stop_is_checked_where_an_unbroken_run_checks_it(tmp_path):
    """A stop after every `group` chunks: a resumed run whose saved chunks reach past the stop ends
    at the same prefix as the unbroken run."""
    stop = lambda parts, mask: "enough" if mask.sum() >= 4 else None
    log = []
    with _run(tmp_path) as run:
        whole = runner.chunks(run, 8, _compute(log), keys=["x"], group=2, stop=stop)
    assert (whole.kept, whole.stop, log) == (4, "enough", [0, 1, 2, 3])
    ident = runs.identity("test", inputs={}, settings={"name": "job"})
    with runs.folder_run(tmp_path / "job", "test", ident, {}, resume=True) as run:
        runner.chunks(run, 8, _compute([]), keys=["x"])  # a later chunk saved too
        log.clear()
        again = runner.chunks(run, 8, _compute(log), keys=["x"], group=2, stop=stop, resume=True)
    assert (again.kept, again.stop, log) == (4, "enough", [])


def test_policy_is_the_one_place_that_knows_the_device(monkeypatch):
    monkeypatch.setattr(policy, "gpu", lambda: False)
    cpu, _ = jobs.tune_options(jobs.TuneRequest(robustness="none"))
    assert (cpu["method"], cpu["popsize"], cpu["robust_samples"]) == ("adam", 12, 1000)
    assert [policy.tune_starts(n, g) for n, g in ((16, "reverse"), (512, "forward"))] == [1, 1]
    monkeypatch.setattr(policy, "gpu", lambda: True)
    gpu, _ = jobs.tune_options(jobs.TuneRequest(robustness="none"))
    assert (gpu["method"], gpu["starts"], gpu["popsize"], gpu["robust_samples"]) == ("cma", 1, 96, 10_000)
    assert policy.default_batch() == 65536 and policy.batch(4) == 16384
    # starts wait for the tuned dimension: forward mode's tangents fill LANES lanes
    assert [policy.tune_starts(n, g) for n, g in ((16, "reverse"), (16, "forward"), (64, "forward"), (512, "forward"),
                                                   (4096, "forward"))] == [64, 64, 16, 2, 1]


def test_tune_setup_resolves_the_driver_and_gradient_mode(monkeypatch):
    """`--grad auto`: forward (tangent lanes) for Adam on a GPU, on either driver; reverse for
    CMA-ES, whose robust runs take XLA instead of being refused, and on a CPU."""
    from coopctl.jobs import _tune

    monkeypatch.setattr(policy, "default_driver", lambda: "pallas")
    monkeypatch.setattr(policy, "gpu", lambda: False)
    setup = lambda **kw: _tune.Setup(jobs.TuneRequest(robustness="none", duration=0.1, seeds=1, eval_seeds=1, **kw),
                                     work.default_limits(), runner.Silent())
    got = lambda **kw: (lambda p: (p.settings.grad, p.settings.driver(p.plants is not None)))(setup(**kw).problem)
    assert got(method="adam") == ("forward", "pallas")
    assert got(method="adam", impl="xla") == ("reverse", "xla")  # on a CPU
    assert got(method="cma") == ("reverse", "pallas")
    assert got(method="cma", study_file="peel_off_robustness") == ("reverse", "xla")
    assert got(method="adam", schedule="phase") == ("reverse", "xla")
    assert got(method="adam", grad="reverse") == ("reverse", "pallas")
    monkeypatch.setattr(policy, "gpu", lambda: True)
    assert got(method="adam", impl="xla") == ("forward", "xla")
    assert got(method="adam", schedule="phase") == ("forward", "xla")
    # the default starts, once the tuned dimension is known (peel_off: 16 log-gains a set, 4 phases)
    assert [setup(method="adam", **kw).opts["starts"] for kw in ({}, {"schedule": "phase"}, {"grad": "reverse"})] \
        == [64, 16, 64]


def test_a_sweep_job_returns_what_it_writes(tmp_path):
    res = jobs.sweep(jobs.SweepRequest("peel_off_short", n_random=3, seeds=2, duration=0.05, out=str(tmp_path / "sw")))
    on_disk = json.loads((tmp_path / "sw" / "summary.json").read_text())
    assert on_disk["best_index"] == res.summary["best_index"] and on_disk["gain_sets"] == 3
    assert res.order[0] == res.summary["best_index"] and len(res.stats) == 3


def _falsify_args(tmp_path, out):
    study = tmp_path / "study.toml"
    study.write_text(TINY.format(scenario=ROOT / "scenes" / "peel_off_short.toml"))
    gains = tmp_path / "gains.toml"
    from coopctl import load_scenario, save_gains

    save_gains(load_scenario("peel_off_short").gains, gains)
    return ["falsify", "--mode", "worst", "--study", str(study), "--gains", str(gains), "--methods", "montecarlo", "--budget", "4",
            "--out", str(out)]


def test_an_interrupted_falsify_leaves_the_last_runs_results_whole(tmp_path, monkeypatch):
    """Defect 4 of issue 36: a re-run on the same --out deleted summary.json and falsify.png before
    any work, so a Ctrl-C left half a result, and its message offered a --resume falsify lacks."""
    from coopctl import falsify as fz

    out = tmp_path / "out"
    args = _falsify_args(tmp_path, out)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert {"summary.json", "falsify.png", "worst.toml"} <= set(before)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(fz, "montecarlo", interrupted)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 130
    assert "--resume" not in r.output
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def _two_results(tmp_path):
    """An output folder with a finished run's results a.txt and b.txt; (folder, the run's identity)."""
    ident = runs.identity("test", inputs={}, settings={})
    out = tmp_path / "o"
    with runs.folder_run(out, "test", ident, {}, resume=False, targets=["a.txt", "b.txt"]):
        for name in ("a.txt", "b.txt"):
            with files.atomic(out / name, "w") as f:
                f.write("first")
    return out, ident


def test_a_whole_fresh_run_removes_the_last_runs_results_it_did_not_write(tmp_path):
    """The other half of that rule: a finished run leaves none of the last run's results beside its own."""
    out, ident = _two_results(tmp_path)
    with runs.folder_run(out, "test", ident, {}, resume=False, targets=["a.txt", "b.txt"]):
        assert (out / "b.txt").is_file()  # kept while the run lives
        with files.atomic(out / "a.txt", "w") as f:
            f.write("second")
    assert (out / "a.txt").read_text() == "second" and not (out / "b.txt").exists()


def test_render_shows_its_work_before_drawing(tmp_path, monkeypatch, scenario):
    """Defect 5 of issue 36: a small npz that declares many rows was drawn with no estimate shown;
    now the rows and memory are said first, and refused past --max-memory."""
    from coopctl import rollout
    from coopctl.jobs import _render as rj

    p = rollout.cast(scenario.params)
    rows = 200_000
    run = tmp_path / "run.npz"
    np.savez_compressed(run, obj_pos=np.repeat(np.asarray(p.init.pos)[None], rows, 0),
                        obj_quat=np.repeat(np.asarray(p.init.quat)[None], rows, 0), tool_pos_c=np.zeros((rows, 3)))
    seen = Notes()
    drawn = []
    monkeypatch.setattr(rj, "_draw", lambda spec, frames, video: drawn.append(seen.notes[:]) or ([str(frames / "f")], "x"))
    res = rj.render(jobs.RenderRequest(str(run), scenario="peel_off", out=str(tmp_path / "f")), progress=seen)
    assert drawn and any("200,000 logged rows" in t and "sample-steps" in t and "of memory" in t for _, t in drawn[0])
    assert res.frames <= rj.MAX_FRAMES + 1
    with pytest.raises(Exception, match="memory"):
        rj.render(jobs.RenderRequest(str(run), scenario="peel_off", out=str(tmp_path / "g")),
                  limits=work.Limits(memory=1e6))


def test_plots_and_robustness_errors_name_their_own_options(tmp_path):
    """Defect 7 of issue 36: errors of --plots named --out, and errors of --robustness named --study."""
    plots = tmp_path / "p"
    plots.mkdir()
    (plots / "summary.json").write_text("{}")  # not coopctl's: it must not be replaced
    r = CliRunner().invoke(main, ["simulate", "peel_off_short", "--duration", "0.01", "--out", str(tmp_path / "r.npz"),
                                  "--plots", str(plots)])
    assert r.exit_code == 2 and "--plots" in r.output and "--out" not in r.output, r.output
    r = CliRunner().invoke(main, ["tune", "peel_off_short", "--robustness", "no_such_study", "--out", str(tmp_path / "t")])
    assert r.exit_code == 2 and "--robustness" in r.output and "--study" not in r.output, r.output


def test_a_resumed_run_also_removes_the_results_its_fresh_start_kept(tmp_path):
    """A fresh run interrupted and then resumed ends as an unbroken one: the run before it leaves
    none of its results beside the new ones (the list of them is kept in run.json)."""
    out, ident = _two_results(tmp_path)
    with pytest.raises(KeyboardInterrupt), runs.folder_run(out, "test", ident, {}, resume=False, targets=["a.txt", "b.txt"]):
        raise KeyboardInterrupt
    assert (out / "a.txt").read_text() == (out / "b.txt").read_text() == "first"  # interrupted: left as they were
    with runs.folder_run(out, "test", ident, {}, resume=True, targets=["a.txt", "b.txt"]):
        with files.atomic(out / "a.txt", "w") as f:
            f.write("second")
    assert (out / "a.txt").read_text() == "second" and not (out / "b.txt").exists()


@pytest.mark.parametrize("make, option", [
    (lambda: jobs.SweepRequest(n_random=0), "--random"),
    (lambda: jobs.SimulateRequest(log_every=0), "--log-every"),
    (lambda: jobs.SimulateRequest(duration=float("nan")), "--duration"),
    (lambda: jobs.MonteCarloRequest("s.toml", until_ci=1.5), "--until-ci"),
    (lambda: jobs.MonteCarloRequest("s.toml", event="any"), "--event"),
    (lambda: jobs.FalsifyRequest("s.toml", "g.toml", budget=-1), "--budget"),
    (lambda: jobs.RenderRequest("r.npz", width=8), "--width"),
])
def test_a_request_refuses_what_the_command_line_refuses(make, option):
    """The library's requests check their numbers as the options do, naming the option."""
    from coopctl.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        make()
    assert [p[1] for p in e.value.problems] == [option]
