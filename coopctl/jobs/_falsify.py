"""`coopctl falsify` as a library job: search a study's support for the plant and noise seed that
break a limit worst; the worst case as a scenario that `simulate` re-runs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from coopctl import work
from coopctl.errors import ConfigError
from coopctl.jobs import common, runner


@dataclasses.dataclass(frozen=True)
class FalsifyRequest:
    """Falsify `gains_file` on the support of `study_file` against its limits (`target`: "any" or
    a metric), each of `methods` on `budget` rollouts."""

    study_file: str
    gains_file: str
    scenario: str | None = None
    target: str = "any"
    budget: int = 2000
    restarts: int = 8
    lr: float = 0.3
    methods: str = "gradient,montecarlo,cma"
    seed: int = 0
    out: str | None = None

    def __post_init__(self):
        common.ranges(self, budget=(1, None), restarts=(1, None), lr=((0.0,), None), seed=(0, None))


@dataclasses.dataclass(frozen=True)
class FalsifyResult:
    """Each method's search (`falsify.Found`), the worst of them, summary.json's content."""

    found: list
    worst: object
    summary: dict
    command: str
    out: Path


def _setup(req):
    """(scenario, study, gains, methods, `falsify.setup`) of a request, checked."""
    from coopctl import falsify as fz, gainsched, study

    study_file = str(study.resolve(req.study_file))
    sc = common.load(req.scenario or study.scenario_of(study_file))
    if sc.plant.name != "analytic":
        raise ConfigError([(sc.source, "sim.backend", "falsify differentiates the analytic plant; expected \"analytic\"")])
    st = study.load(study_file, sc.n_arms)
    study.steps(st, sc)
    gains = common.gains(req.gains_file, sc, st.duration)
    flags = gainsched.stable(gains, sc.params.plan.selection, sc.config.dt)
    if not all(flags.values()):
        raise ConfigError([(req.gains_file, "gains", f"fails the stability flags {flags}: falsifying an unstable gain "
                                                     "set finds nothing a stable one would not")])
    chosen = list(dict.fromkeys(m.strip() for m in req.methods.split(",") if m.strip()))
    if not chosen or any(m not in fz.METHODS for m in chosen):
        raise ConfigError([("falsify", "--methods", f"expected a comma-separated subset of {list(fz.METHODS)}, "
                                                    f"got {req.methods!r}")])
    return study_file, sc, st, gains, chosen, fz.setup(sc, st, gains, req.target)


def _search(req, s, chosen, impl, progress) -> list:
    """Each method's search on the same budget."""
    from coopctl import falsify as fz, policy

    found = []
    for m in chosen:
        task = progress.task(m, total=req.budget, info="compiling")
        show = lambda n, best, task=task: task.update(completed=n, info=f"best {best:.4g}")
        if m == "gradient":
            found.append(fz.gradient(s, req.budget, req.restarts, req.lr, req.seed, show))
        elif m == "montecarlo":
            found.append(fz.montecarlo(s, req.budget, req.seed, min(req.budget, policy.batch(1)), impl, show))
        else:
            found.append(fz.cma(s, req.budget, req.seed, 0, impl, show))
        task.update(total=found[-1].spent, completed=found[-1].spent,
                    info="stopped: a rollout diverged" if found[-1].stopped == "diverged" else "budget spent")
    return found


def _again(worst, text, st, gains, s, target, staged: Path, progress) -> dict:
    """The worst case re-run from its scenario text (as `simulate worst.toml` runs it), with its score."""
    from coopctl import falsify as fz, loss, scenario as scn
    from coopctl.jobs._simulate import study_metrics

    with open(staged, "w") as f:
        f.write(text)
    try:
        again = study_metrics(scn.load_scenario(staged), gains, worst.seed, st.duration, st.noise)
    finally:
        staged.unlink(missing_ok=True)
    m_again = loss.from_columns({f: np.asarray([again[f"study_{f}"]]) for f in loss.COLUMNS})
    again["score"] = float(fz.violation(m_again, s.limits, target)[0])
    if (again["score"] >= 0) != (worst.best >= 0):
        progress.note(f"re-run from worst.toml, the score is {again['score']:.4g} against the search's "
                      f"{worst.best:.4g}: so near the limit, rounding decides whether it is broken", "warning")
    return again


def _summary(req, study_file, sc, st, s, found, worst, values, cmd, again, run) -> dict:
    """summary.json of a falsification."""
    from coopctl import falsify as fz, files

    limited = req.target == "any" or req.target in st.limits
    return {
        "target": req.target, "limits": st.limits, "k_sigma": fz.K_SIGMA, "dims": s.dim, "budget": req.budget,
        "restarts": req.restarts, "seed": req.seed, "study": study_file, "gains": str(Path(req.gains_file).resolve()),
        "methods": {r.method: {"best": r.best, "violated": bool(limited and r.best >= 0),
                               "rollouts_to_first_violation": r.first, "rollouts": r.spent, "stopped": r.stopped,
                               "seconds": r.seconds, "noise_seed": r.seed, "z": r.z.tolist(),
                               "values": {k: v.tolist() for k, v in fz.values_of(s, r.z, sc.n_arms).items()}}
                    for r in found},
        "worst": {"method": worst.method, "score": worst.best, "noise_seed": worst.seed, "command": cmd,
                  "values": {k: v.tolist() for k, v in values.items()}, "reproduced": again},
        "run": {"identity": run.identity, "inputs": run.inputs}, "provenance": files.provenance(sc),
    }


def falsify(req: FalsifyRequest, *, limits: work.Limits | None = None,
            progress: runner.Progress = runner.SILENT) -> FalsifyResult:
    """Run the searches of `req`; writes worst.toml, summary.json and falsify.png, all three only
    once every search has ended (an interrupted run leaves the last run's files as they were)."""
    from coopctl import falsify as fz, files, gainsched, plots as figs, runs

    study_file, sc, st, gains, chosen, s = _setup(req)
    impl = "xla"  # every search on the XLA driver with the unperturbed plant compiled in, as `simulate` re-runs it
    held = min(req.restarts, req.budget) if "gradient" in chosen else 0  # restarts past the budget are not run
    est = work.check(limits or work.default_limits(), "falsify", work.Estimate(
        req.budget * len(chosen) * s.n_steps * work.FALSIFY_STEP_COST,
        work.BASE_MEMORY + held * s.n_steps * work.TAPE_STEP, work.TUNE_DISK))
    out = common.out_folder(req.out, sc, "falsify")
    inputs = runs.scenario_files(sc) | {"study": study_file, "gains": req.gains_file}
    ident = runs.identity("falsify", inputs=inputs, arrays={"gains": list(gainsched.knots(gains))},
                          settings={"target": req.target, "budget": req.budget, "restarts": req.restarts, "lr": req.lr,
                                    "methods": chosen, "seed": req.seed, "impl": impl} | common.schedule_settings(gains))
    progress.note(f"falsify {Path(req.gains_file).name} on {Path(study_file).name}: {s.dim} perturbation numbers, "
                  f"target {req.target}, {req.budget:,} rollouts a method of {s.n_steps:,} steps: {est}")
    with runs.folder_run(out, "falsify", ident, inputs, resume=False,
                         targets=["worst.toml", "summary.json", "falsify.png"]) as run:
        found = _search(req, s, chosen, impl, progress)
        worst = max(found, key=lambda r: r.best)
        values = fz.values_of(s, worst.z, sc.n_arms)
        cmd = (f"coopctl simulate worst.toml --seed {worst.seed}{'' if st.noise else ' --no-noise'}"
               + (f" --gains {Path(req.gains_file).resolve()}" if gainsched.is_schedule(gains) else ""))
        text = fz.worst_toml(str(Path(sc.source).resolve()), st, gains, values, worst.seed,
                             f"The worst case that `coopctl falsify` found ({worst.method}, score {worst.best:.6g}).\n"
                             f"Re-run: {cmd}")
        again = _again(worst, text, st, gains, s, req.target, run.state / "worst.toml", progress)
        summary = _summary(req, study_file, sc, st, s, found, worst, values, cmd, again, run)
        with files.atomic(out / "worst.toml", "w") as f:
            f.write(text)
        files.save_json(out / "summary.json", summary)
        figs.falsify_figure(found, req.target == "any" or req.target in st.limits, out)
    return FalsifyResult(found, worst, summary, cmd, out)
