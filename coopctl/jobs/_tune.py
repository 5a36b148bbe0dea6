"""`coopctl tune` as a library job: the recipe and options resolved into settings, the search
checkpointed in its run, and the report (training and fresh seeds, dt/2, robustness, arms)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path

import numpy as np

from coopctl import work
from coopctl.errors import ConfigError
from coopctl.jobs import common, runner

FREE = ("steps", "seconds", "ftol", "patience", "eval_seeds", "checkpoint_every", "robustness",
        "robust_samples")  # settings a resume may change


@dataclasses.dataclass(frozen=True)
class TuneRequest:
    """A tuning run: a recipe (TOML with a [tune] table) and options that override it (None: the
    recipe's or the default); see `coopctl tune --help` and `tune.RECIPE` for each field."""

    scenario: str | None = None
    recipe: str | None = None
    init_file: str | None = None
    method: str | None = None
    starts: int | None = None
    steps: int | None = None
    lr: float | None = None
    ftol: float | None = None
    clip: float | None = None
    popsize: int | None = None
    separable: bool | None = None
    seconds: float | None = None
    box: float | None = None
    margin: float | None = None
    seeds: int | None = None
    eval_seeds: int | None = None
    robustness: str | None = None
    robust_samples: int | None = None
    study_file: str | None = None
    draws: str | None = None
    objective: str | None = None
    duration: float | None = None
    grad: str | None = None
    window: int | None = None
    alpha: float | None = None
    w_motion: float | None = None
    seed: int | None = None
    checkpoint_every: int | None = None
    out: str | None = None
    resume: bool = False
    backend: str | None = None
    impl: str = "auto"
    schedule: str | None = None
    tau: float | None = None
    force: bool = False
    requirements: str | None = None  # a TOML file's [requirements]: J is minimised subject to them


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """The tuned gains, the search (`tune.Result`), the report (report.json) and the chosen start."""

    name: str
    out: Path
    options: dict
    search: object
    chosen: int
    report: dict
    gains: object


def options(req: TuneRequest) -> tuple[dict, set]:
    """(settings, the names set by the recipe or the request): defaults < recipe < request, then the
    device's defaults (`policy`) and the robust-tuning rules; `starts` stays 0 (the default) until
    `Setup` knows the tuned dimension and the gradient mode (`policy.tune_starts`)."""
    from coopctl import policy, study, tune as tn

    opts = tn.recipe_defaults()
    recipe = tn.load_recipe(req.recipe) if req.recipe else {}
    opts.update(recipe)
    given = {f.name: getattr(req, f.name) for f in dataclasses.fields(req)
             if f.name not in ("recipe", "init_file", "out", "resume", "backend", "impl", "study_file", "force",
                               "requirements")}
    given["study"] = req.study_file
    given = {k: v for k, v in given.items() if v is not None}
    set_here = set(given) | set(recipe)
    opts.update(tn.check_recipe(given, "tune"))
    robust = opts["study"] != "none"
    if robust:
        opts["study"] = str(study.resolve(opts["study"]))
        if opts["scenario"] == tn.RECIPE["scenario"][0] and "scenario" not in set_here:
            opts["scenario"] = study.scenario_of(opts["study"])
    if opts["objective"] == "auto":
        opts["objective"] = "failure" if robust else "mean"
    if opts["method"] == "auto":
        opts["method"] = policy.tune_method(robust, _schedule_asked(req, opts), opts["separable"],
                                            bool(_required(common.load(opts["scenario"]), req, opts).config.requirements))
    opts["popsize"] = opts["popsize"] or policy.tune_popsize()
    if opts["method"] == "cma":
        opts["starts"] = 1
    tn.check_separable(opts["method"], opts["separable"])
    if opts["method"] == "lm":  # before any work: what least squares cannot tune
        from coopctl import lsq

        lsq.check(tn.Settings(objective=opts["objective"], alpha=opts["alpha"] or None), robust)
    if opts["draws"] == "auto":
        opts["draws"] = "fresh" if robust and opts["method"] == "cma" else "fixed"
    if opts["draws"] == "fresh" and (not robust or opts["method"] != "cma"):
        raise ConfigError([("tune", "--draws", "fresh draws are built for robust CMA-ES: expected --study and "
                                               f"--method cma (or auto), got --method {opts['method']}"
                                               + ("" if robust else " and no --study"))])
    opts["robust_samples"] = opts["robust_samples"] or policy.robust_samples()
    return opts, set_here


def _required(sc, req, opts):
    """The scenario with the recipe's [requirements] and --requirements' added: J is then minimised
    subject to every requirement in force (`requirements.penalized`), which lm cannot do."""
    from coopctl import requirements as rq, tomlfile

    doc = tomlfile.read_toml(Path(req.recipe), "recipe") if req.recipe else {}
    sc = rq.extend(sc, rq.parse(doc["requirements"], req.recipe) if "requirements" in doc else (), req.recipe)
    sc = rq.extend(sc, rq.load(req.requirements), req.requirements) if req.requirements else sc
    if sc.config.requirements and opts["method"] == "lm":
        raise ConfigError([("tune", "--method", "lm fits J's residuals and cannot keep requirements; expected adam, "
                                                "cma or hybrid")])
    return sc


def _schedule_asked(req, opts) -> bool:
    """Whether this run tunes a gain schedule (--schedule, or a schedule file as --init)."""
    if opts["schedule"] != "none":
        return True
    if not req.init_file:
        return False
    from coopctl import tomlfile

    with contextlib.suppress(ConfigError):
        return "schedule" in tomlfile.read_toml(Path(req.init_file), "gains")
    return False


def _robustness_study(opts) -> None:
    """Resolve and check the report's robustness study before any work (a bad file fails now)."""
    from coopctl import scenario as scn, study

    if opts["robustness"] == "none":
        return
    try:
        opts["robustness"] = str(study.resolve(opts["robustness"]))
        rsc = scn.load_scenario(study.scenario_of(opts["robustness"]))
        study.steps(study.load(opts["robustness"], rsc.n_arms), rsc)
    except ConfigError as e:
        raise common.renamed(e, "--study", "--robustness") from None


def _study(sc, opts, set_here):
    """(scenario, study) of robust tuning, checked: the study's requirements join the scenario's
    and its failure event "requirements" (`requirements.in_study`); its duration, w_motion
    (unless set) and limits apply."""
    from coopctl import requirements as rq, study

    sc, st = rq.in_study(sc, study.load(opts["study"], sc.n_arms))
    study.steps(st, sc)
    if not st.draws or all(d.dist == "constant" for d in st.draws):
        raise ConfigError([(st.source, "perturb", "robust tuning needs at least one random perturbation")])
    if opts["objective"] == "failure" and not st.limits:
        raise ConfigError([(st.source, "limits", "--objective failure needs at least one limit")])
    if sc.plant.name != "analytic":
        raise ConfigError([(sc.source, "sim.backend", "robust tuning draws plants of the analytic backend; "
                                                      "expected \"analytic\"")])
    for k, v in (("duration", st.duration), ("w_motion", st.w_motion)):
        if k not in set_here:
            opts[k] = v
    if "robustness" not in set_here:
        opts["robustness"] = opts["study"]
    return sc, st


def _plants(sc, st, opts, keys, held, fresh):
    """Robust tuning's plant sets of the training, held-out and fresh seeds (`streams.robust_plants`),
    and with --draws fresh, the drawer of generation g's (`streams.robust_fresh`)."""
    from coopctl import streams, tune as tn

    if st is None:
        return {}, None
    base = streams.robust_plants(st.seed, opts["seed"])
    drawers = {n: tn.plant_drawer(sc, st, n) for n in {len(keys), len(held)}}  # one program a set size
    sets = {name: drawers[len(k)](streams.wrap(base + i)) for i, (name, k) in
            enumerate((("train", keys), ("held", held), ("fresh", fresh)))}
    draw = None
    if opts["draws"] == "fresh":
        draw = lambda g: drawers[len(keys)](streams.robust_fresh(base, g), tries=4)
    return sets, draw


def _estimate(opts, n, dims: int) -> work.Estimate:
    """The search's and the report's sample-steps, the tape's memory; for lm, a tangent a tuned
    log-gain (dims) on each step of its derivatives, and its (dims, dims) sums a sample (device,
    and their float64 mean on the host) and a start (the checkpoint); forward mode, as lm, a
    tangent a tuned log-gain."""
    total, k = opts["steps"], opts["starts"]
    per_iter = max(k, opts["popsize"] if opts["method"] not in ("adam", "lm") else 0)
    lm = opts["method"] == "lm"
    tangents = lm or (opts["method"] in ("adam", "hybrid") and opts["grad"] == "forward")
    search = (total * (2 + dims) if tangents else 3 * total) + 4  # a forward and the tangents an iteration
    return work.Estimate(
        search * per_iter * opts["seeds"] * n + (k + 12) * opts["eval_seeds"] * n,  # the report's, twice
        per_iter * opts["seeds"] * n * work.TAPE_STEP + (k * opts["seeds"] + opts["eval_seeds"]) * work.SAMPLE_MEMORY
        + lm * k * opts["seeds"] * dims ** 2 * work.LM_SUMS + work.BASE_MEMORY,
        work.TUNE_DISK + lm * 2 * k * dims ** 2 * 8)


class Setup:
    """Everything a tuning run is made of, resolved and checked before any work."""

    def __init__(self, req: TuneRequest, limits, progress):
        from coopctl import feasible, gainsched, policy, rollout, runs, tune as tn

        opts, set_here = options(req)
        _robustness_study(opts)
        sc = _required(common.load(opts["scenario"], req.backend), req, opts)
        sc, st = _study(sc, opts, set_here) if opts["study"] != "none" else (sc, None)
        if st is None and opts["objective"] == "failure":
            raise ConfigError([("tune", "--objective", "failure needs a study's [limits]: give --study")])
        start = common.gains(req.init_file, sc, opts["duration"]) if req.init_file else sc.gains
        sel = sc.params.plan.selection
        tn.check_start(start, sel, req.init_file or sc.source)
        start = _scheduled(start, sc, opts, req, progress)
        if gainsched.is_schedule(start):
            sc = dataclasses.replace(sc, gains=start)  # the template every decode of the search keeps
        x0 = tn.flat(tn.encode(start, sel))
        b = tn.bounds(x0, sel, sc.config.dt, opts["box"], opts["margin"], start.tau if gainsched.is_schedule(start) else 0)
        if not np.allclose(tn.project(b, x0), x0):
            kb = (f", Kronander-Billard margin {float(feasible.kb(b, x0)):.3g} (kept >= {feasible.KB_MIN:g})"
                  if b.tau > 0 else "")
            progress.note(f"the start is outside the feasible set (dt D/M, dt^2 K/M <= {opts['margin']:g}): "
                          f"{tn.margins(x0, sc.config.dt)}{kb}; it starts from its projection", "warning")
        n = rollout.n_steps_of(sc, opts["duration"])
        impl = common.driver(sc, req.impl, progress, grad=opts["grad"].replace("auto", "reverse"),
                             needs=tn.Settings.needs(st is not None, gainsched.is_schedule(start)))
        if opts["grad"] == "auto":
            opts["grad"] = policy.tune_grad(impl, opts["method"])
        lanes = "forward" if opts["method"] == "lm" else opts["grad"]  # lm carries a tangent per log-gain too
        opts["starts"] = opts["starts"] or policy.tune_starts(int(b.active.sum()), lanes)
        work.check(limits, "tune", _estimate(opts, n, int(b.active.sum())))
        keys, fresh, held = tn.seed_keys(opts["seed"], opts["seeds"], opts["eval_seeds"])
        weights = np.broadcast_to(np.asarray(opts["w_motion"], float), (6,))
        settings = tn.Settings(duration=opts["duration"], alpha=opts["alpha"] or None, grad=opts["grad"],
                               window=opts["window"], impl=impl, objective=opts["objective"],
                               limits=tuple(sorted(st.limits.items())) if st else (),
                               skip=round(st.settle / sc.config.dt) if st else 0)
        opts["impl"] = settings.driver(st is not None, gainsched.is_schedule(start))
        sets, draw = _plants(sc, st, opts, keys, held, fresh)
        self.problem = tn.Problem(sc, keys, weights, settings, sets.get("train"), draw)
        self.search = tn.Options(**{f: opts[f] for f in tn.Options._fields if f in opts})
        self.inputs = runs.scenario_files(sc) | {"init": req.init_file, "recipe": req.recipe,
                                                 "requirements": req.requirements} | (
            {"study": opts["study"]} if st is not None else {})
        self.identity = runs.identity("tune", inputs=self.inputs, arrays={"start_gains": list(gainsched.knots(start))},
                                      settings={k: v for k, v in opts.items() if k not in (*FREE, "scenario", "schedule", "tau")}
                                      | {"backend": sc.plant.name} | common.schedule_settings(start))
        self.sc, self.st, self.opts, self.x0, self.bounds = sc, st, opts, x0, b
        self.keys, self.fresh, self.held, self.weights, self.settings, self.sets = keys, fresh, held, weights, settings, sets


def _scheduled(start, sc, opts, req, progress):
    """The gains the search starts from: `start`, or with --schedule SPEC, constants tiled into that
    schedule (knots over each phase's even share of the horizon, or over the horizon); a start
    schedule that breaks its stability condition is refused unless --force."""
    from coopctl import gainsched, schedule
    from coopctl.errors import Problems

    spec = opts["schedule"]
    phases = schedule.phases(sc.config.schedule, sc.params.plan)
    if gainsched.is_schedule(start) and req.tau is not None and req.tau != start.tau:
        progress.note(f"--tau {req.tau:g} is not used: the --init schedule keeps its own tau = {start.tau:g} s", "warning")
    if spec != "none":
        try:
            by, k = gainsched.parse_spec(spec)
        except ValueError as e:
            raise ConfigError([("tune", "--schedule", str(e))]) from None
        if gainsched.is_schedule(start):
            if (start.by, start.shape[1]) != (by, k):
                raise ConfigError([("tune", "--schedule", f"the --init schedule is {start.by}:{start.shape[1]}, not {spec}; "
                                                          "give the one or the other")])
        else:
            horizon = opts["duration"] / gainsched.n_sets(by, phases)
            start = gainsched.tile(start, by, k, phases, horizon, opts["tau"])
            pb = Problems("tune")
            gainsched.check(pb, start, phases, opts["duration"], "--schedule", sc.config.dt)
            if pb:
                raise pb.error()
    if gainsched.is_schedule(start):
        check = gainsched.stability(start, sc.params.plan.selection, sc.config.dt)
        if not check["stable"] and not req.force:
            raise ConfigError([("tune", "--init", f"the start schedule breaks its stability condition "
                                                  f"({gainsched.unstable_text(check)}); give --force to start from it anyway")])
        tuned = 12 + int(np.sum(np.asarray(sc.params.plan.selection) > 0.5))
        progress.note(f"tuning a gain schedule by {start.by}: {start.shape[0]} set(s) x {start.shape[1]} knot(s) "
                      f"x {tuned} gains, blend tau = {start.tau:g} s")
    return start


class Ahead:
    """fn() on a daemon thread, so that its compiles overlap the caller's work (XLA compiles with the
    GIL released), under the caller's x64 setting; `result()` waits for it and gives its value, or
    None where it failed or is still running (the caller then does that work itself)."""

    def __init__(self, fn):
        import threading

        import jax

        self._value, x64 = None, bool(jax.config.jax_enable_x64)

        def work_():
            with contextlib.suppress(Exception), jax.enable_x64(x64):
                self._value = fn()

        self._thread = threading.Thread(target=work_, name="coopctl-ahead", daemon=True)
        self._thread.start()

    def result(self, timeout=None):
        self._thread.join(timeout)
        return None if self._thread.is_alive() else self._value


def report_ahead(sc, opts, x0, keys, fresh, weights):
    """What the report needs compiled, done while the search runs (same shapes, the start gains in
    place of the tuned ones): `tune.report`'s programs, and the start's figure rollout (returned)."""
    from coopctl import rollout, tune as tn

    _, start_g, _ = tn.report(sc, opts, x0, x0, keys, fresh, weights)
    return rollout.simulate(sc, start_g, fresh[0], duration=opts["duration"])


def _saved(run, s: Setup, out, progress):
    """The checkpoint to resume from, checked against this run's search."""
    from coopctl import tune as tn

    saved = run.load("checkpoint")
    if saved is None:
        what = f"{run.state / 'checkpoint.npz'} is damaged" if run.damaged else "no checkpoint was saved"
        raise ConfigError([(str(out), "--resume", f"{what}; run without --resume to start afresh")])
    saved = dict(saved)
    tn.check_checkpoint(saved, s.problem, s.bounds, s.x0, s.search, where=str(out))
    progress.note(f"resuming at step {int(saved['step'])} of {s.opts['steps']}")
    return saved


def _search(s: Setup, run, saved, progress, ahead):
    """The search, its checkpoints saved every `checkpoint_every` iterations."""
    from coopctl import tune as tn

    opts, total, every = s.opts, s.opts["steps"], s.opts["checkpoint_every"]
    cma = f"population {opts['popsize']}" + (", separable" if opts["separable"] else "")
    what = {"adam": f"{opts['starts']} start(s)", "lm": f"{opts['starts']} start(s)", "cma": cma,
            "hybrid": f"{cma}, then {opts['starts']} start(s)"}[opts["method"]]
    task = progress.task(f"tune ({opts['method']}, {what})", total=total,
                         completed=saved and int(saved["step"]) or 0, info="compiling")

    def report(rec, arrays):
        if not ahead and (opts["method"] != "hybrid" or math.isfinite(rec.grad_norm)):
            ahead.append(Ahead(lambda: report_ahead(s.sc, s.opts, s.x0, s.keys, s.fresh, s.weights)))
        task.update(completed=rec.step + 1, info=f"J = {rec.loss:.4g}  {rec.rollouts:,} rollouts"
                                                 + (f"  {rec.rejected} rejected" if rec.rejected else ""))
        if (rec.step + 1) % every == 0 or rec.step + 1 == total:
            run.save("checkpoint", arrays)

    res = tn.run(s.problem, s.bounds, s.x0, s.search, saved=saved, callback=report)
    if res.stopped == "converged":
        progress.note(f"converged: the best training J fell by at most {100 * opts['ftol']:g}% over the last "
                      f"{opts['patience']} steps (step {len(res.history)} of {total}; --ftol 0 runs every step)")
    return res


def _choose(s: Setup, res, progress):
    """(the chosen start, its held-out J per start or None, the robust objective of start and tuned)."""
    from coopctl import tune as tn

    i, j_held = (0, None) if len(res.x) == 1 else tn.select(
        tn.Problem(s.sc, s.held, s.weights, s.settings, s.sets.get("held")), res)
    if j_held is not None:
        progress.note(f"start {i} of {len(res.x)} chosen on {len(s.held)} held-out seeds (J {j_held[i]:.4g}; "
                      f"median of the starts {np.nanmedian(j_held):.4g})")
    robust = None if s.st is None else {
        name: {"start": float(f(tn.unflat(s.x0))), "tuned": float(f(tn.unflat(res.x[i])))}
        for name, f in ((n, tn.value_function(tn.Problem(s.sc, k, s.weights, s.settings, s.sets[n]), strict=False))
                        for n, k in (("train", s.keys), ("fresh", s.fresh)))}
    return i, j_held, robust


def tune(req: TuneRequest, *, limits: work.Limits | None = None,
         progress: runner.Progress = runner.SILENT) -> TuneResult:
    """Tune the gains of `req`; writes gains.toml, history.csv, report.json and figures in its folder."""
    from coopctl import gainsched, plots as figs, runs
    from coopctl.jobs import _tune_report as tune_report

    s = Setup(req, limits or work.default_limits(), progress)
    out = common.out_folder(req.out, s.sc, "tune")
    targets = ["gains.toml", "history.csv", "report.json", *figs.TUNING_FIGURES] + (
        [figs.SCHEDULE_FIGURE] if gainsched.is_schedule(s.sc.gains) else [])
    with runs.folder_run(out, "tune", s.identity, s.inputs, resume=req.resume, targets=targets) as run:
        saved = _saved(run, s, out, progress) if req.resume else None
        ahead = []  # the report's compiles, once the search's own have ended (its first gradient step or generation)
        try:
            res = _search(s, run, saved, progress, ahead)
            i, j_held, robust = _choose(s, res, progress)
            rep, tuned = tune_report.finish(s, out, res, i, j_held, run, robust,
                                            ahead[0].result() if ahead else None, progress)
        finally:  # never leave the thread inside XLA at exit
            for t in ahead:
                t.result(timeout=120)
    return TuneResult(s.sc.name, out, s.opts, res, i, rep, tuned)
