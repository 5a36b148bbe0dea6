"""`coopctl falsify` as a library job: search a study's support for its most probable failure
(FORM's design point, `--mode probable`) or for the plant and noise seed that break a limit worst
(`--mode worst`); the point found as a scenario that `simulate` re-runs."""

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
    a metric): `mode` "probable", the design point on `budget` rollouts (None: `falsify.BUDGET`),
    or "worst", each of `methods` (None: all) on `budget` rollouts."""

    study_file: str
    gains_file: str
    scenario: str | None = None
    mode: str = "probable"
    target: str = "any"
    budget: int | None = None
    restarts: int = 8
    lr: float | None = None  # --mode worst's Adam step (`falsify.LR` where not given)
    methods: str | None = None
    seed: int = 0
    out: str | None = None
    requirements: str | None = None  # a TOML file's [requirements], added to the study's and the scenario's

    def __post_init__(self):
        from coopctl import falsify as fz

        if self.mode not in fz.MODES:
            raise ConfigError([("falsify", "--mode", f"expected one of {list(fz.MODES)}, got {self.mode!r}")])
        for field, given in (("--methods", self.methods), ("--lr", self.lr)):
            if self.mode == "probable" and given is not None:
                raise ConfigError([("falsify", field, f"{field} is an option of --mode worst; --mode probable runs the "
                                                      "design-point search alone")])
        common.ranges(self, budget=(1, None), restarts=(1, None), lr=((0.0,), None), seed=(0, None))

    @property
    def rollouts(self) -> int:
        """The budget of a search."""
        from coopctl import falsify as fz

        return fz.BUDGET[self.mode] if self.budget is None else self.budget

    @property
    def step(self) -> float:
        """--mode worst's Adam step."""
        from coopctl import falsify as fz

        return fz.LR if self.lr is None else self.lr


@dataclasses.dataclass(frozen=True)
class FalsifyResult:
    """Each method's search (`falsify.Search`), the worst of them, summary.json's content."""

    found: list
    worst: object
    summary: dict
    command: str
    out: Path
    design: object = None  # `falsify.Design` of --mode probable


def _setup(req):
    """(scenario, study, gains, methods, `falsify.setup`) of a request, checked."""
    from coopctl import falsify as fz, gainsched, requirements, study

    study_file = str(study.resolve(req.study_file))
    sc = common.load(req.scenario or study.scenario_of(study_file))
    if sc.plant.name != "analytic":
        raise ConfigError([(sc.source, "sim.backend", "falsify differentiates the analytic plant; expected \"analytic\"")])
    sc, st = requirements.in_study(sc, study.load(study_file, sc.n_arms), req.requirements)
    study.steps(st, sc)
    gains = common.gains(req.gains_file, sc, st.duration)
    flags = gainsched.stable(gains, sc.params.plan.selection, sc.config.dt)
    if not all(flags.values()):
        raise ConfigError([(req.gains_file, "gains", f"fails the stability flags {flags}: falsifying an unstable gain "
                                                     "set finds nothing a stable one would not")])
    chosen = ["design"] if req.mode == "probable" else list(
        dict.fromkeys(m.strip() for m in (req.methods or ",".join(fz.METHODS)).split(",") if m.strip()))
    if req.mode == "worst" and (not chosen or any(m not in fz.METHODS for m in chosen)):
        raise ConfigError([("falsify", "--methods", f"expected a comma-separated subset of {list(fz.METHODS)}, "
                                                    f"got {req.methods!r}")])
    s = fz.setup(sc, st, gains, req.target)
    if req.mode == "probable" and req.target != "any" and req.target not in st.limits:
        raise ConfigError([("falsify", "--target", f"--mode probable needs a limit on {req.target!r} (the failure "
                                                   f"event); the study's [limits] has {sorted(st.limits)}")])
    return study_file, sc, st, gains, chosen, s


def _search(req, s, chosen, impl, progress) -> tuple:
    """(each method's search on the same budget, the `falsify.Design` of --mode probable or None)."""
    from coopctl import falsify as fz, policy

    found, n, design = [], req.rollouts, None
    for m in chosen:
        task = progress.task(m, total=n, info="compiling")
        show = lambda k, best, task=task: task.update(completed=k, info=f"best {best:.4g}")
        if m == "design":
            show = lambda k, beta, task=task: task.update(completed=k, info=f"nearest failure |u| {beta:.4g}")
            design = fz.design(s, n, req.restarts, req.seed, progress=show)
            found.append(design.search)
        elif m == "gradient":
            found.append(fz.gradient(s, n, req.restarts, req.step, req.seed, show))
        elif m == "montecarlo":
            found.append(fz.montecarlo(s, n, req.seed, min(n, policy.batch(1)), impl, show))
        else:
            found.append(fz.cma(s, n, req.seed, 0, impl, show))
        task.update(total=found[-1].spent, completed=found[-1].spent, info=_ended[found[-1].stopped])
    return found, design


_ended = {"diverged": "stopped: a rollout diverged", "budget": "budget spent", "converged": "converged",
          "stalled": "every restart stopped"}


def _again(worst, text, st, gains, s, target, staged: Path, progress, reqs=()) -> dict:
    """The worst case re-run from its scenario text (as `simulate worst.toml` runs it, with the
    requirements `reqs` in force), with its score."""
    import dataclasses

    from coopctl import falsify as fz, loss, scenario as scn
    from coopctl.jobs._simulate import study_metrics

    with open(staged, "w") as f:
        f.write(text)
    try:
        sc = scn.load_scenario(staged)
        sc = dataclasses.replace(sc, config=dataclasses.replace(sc.config, requirements=tuple(reqs)))
        again = study_metrics(sc, gains, worst.seed, st.duration, st.noise)
    finally:
        staged.unlink(missing_ok=True)
    m_again = loss.from_columns({f: np.asarray([again[f"study_{f}"]]) for f in loss.COLUMNS}
                                | ({"margins": np.asarray([again["study_margins"]])} if reqs else {}))
    again["score"] = float(fz.violation(m_again, s.limits, target)[0])
    if (again["score"] >= 0) != (worst.best >= 0):
        progress.note(f"re-run from worst.toml, the score is {again['score']:.4g} against the search's "
                      f"{worst.best:.4g}: so near the limit, rounding decides whether it is broken", "warning")
    return again


def _design(d, s, names, sc, st) -> dict:
    """summary.json's "design" of a design-point search (`falsify.Design`)."""
    from coopctl import falsify as fz, reliability

    f, u = d.form, d.search.z
    failed = bool(np.isfinite(f.beta))
    alpha = u / f.beta if failed and f.beta > 0 else None
    order = [] if alpha is None else np.argsort(-alpha ** 2, kind="stable")
    return {"failed": failed, "beta": f.beta if failed else None, "pf_form": f.pf_form, "pf_form_sum": f.pf_form_sum,
            "pf_sorm": f.pf_sorm, "sorm": "Breitung: Phi(-beta) prod (1 + beta kappa_i)^(-1/2)",
            "curvatures": None if f.curvatures is None else f.curvatures.tolist(), "sorm_asymmetry": f.sorm_asymmetry,
            "sorm_rollouts": f.sorm_evaluations, "alignment": f.alignment, "stopped": f.stopped,
            "noise": (f"held at noise seed {d.search.seed}: beta and Phi(-beta) are that realisation's" if st.noise
                      else "off"),
            "reach_max": float(max(s.reach)), "reach_min": float(min(s.reach)),
            "reach": fz.reach_text(s.reach), "at_reach": [names[i] for i in np.flatnonzero(np.abs(u) >= np.asarray(s.reach) - 1e-9)],
            "direction_cosines": [{"axis": names[i], "alpha": float(alpha[i]), "alpha2": float(alpha[i] ** 2)} for i in order],
            "points": [{"beta": b, "pf_form": reliability.phi_minus(b), "u": p.tolist(),
                        "values": {k: v.tolist() for k, v in fz.values_of(s, p, sc.n_arms).items()}} for b, p in f.points]}


def _summary(req, study_file, sc, st, s, found, worst, values, cmd, again, run, design) -> dict:
    """summary.json of a falsification."""
    from coopctl import falsify as fz, files, study

    limited = req.target == "any" or req.target in st.limits
    names = study.columns([d for d in st.draws if d.dist != "constant"], sc.n_arms)
    return {
        "mode": req.mode, "target": req.target, "limits": st.limits, "dims": s.dim,
        **({"k_sigma": fz.K_SIGMA} if req.mode == "worst" else {}),
        "budget": req.rollouts, "restarts": req.restarts, "seed": req.seed, "study": study_file,
        "gains": str(Path(req.gains_file).resolve()), "axes": names,
        **({"design": _design(design, s, names, sc, st)} if design else {}),
        "methods": {r.method: {"best": r.best, "violated": bool(limited and r.best >= 0),
                               "rollouts_to_first_violation": r.first, "rollouts": r.spent, "stopped": r.stopped,
                               "seconds": r.seconds, "noise_seed": r.seed, "z": r.z.tolist(), "norm_z": float(np.linalg.norm(r.z)),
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
    n = req.rollouts
    held = min(req.restarts, n) if {"gradient", "design"} & set(chosen) else 0  # restarts past the budget are not run
    sorm = 2 * s.dim + req.restarts if req.mode == "probable" else 0  # SORM's curvatures (batches of restarts), beyond the search
    est = work.check(limits or work.default_limits(), "falsify", work.Estimate(
        (n * len(chosen) + sorm) * s.n_steps * work.FALSIFY_STEP_COST,
        work.BASE_MEMORY + held * s.n_steps * work.TAPE_STEP, work.TUNE_DISK))
    out = common.out_folder(req.out, sc, "falsify")
    inputs = runs.scenario_files(sc) | {"study": study_file, "gains": req.gains_file, "requirements": req.requirements}
    ident = runs.identity("falsify", inputs=inputs, arrays={"gains": list(gainsched.knots(gains))},
                          settings={"mode": req.mode, "target": req.target, "budget": n, "restarts": req.restarts,
                                    "methods": chosen, "seed": req.seed, "impl": impl} | common.schedule_settings(gains)
                          | ({"lr": req.step} if req.mode == "worst" else {}))
    what = "its most probable failure (the design point)" if req.mode == "probable" else "the worst case"
    progress.note(f"falsify {Path(req.gains_file).name} on {Path(study_file).name}: {what} in {s.dim} perturbation numbers, "
                  f"target {req.target}, {n:,} rollouts a method of {s.n_steps:,} steps: {est}")
    with runs.folder_run(out, "falsify", ident, inputs, resume=False,
                         targets=["worst.toml", "summary.json", "falsify.png"]) as run:
        found, design = _search(req, s, chosen, impl, progress)
        worst = max(found, key=lambda r: r.best)
        values = fz.values_of(s, worst.z, sc.n_arms)
        cmd = (f"coopctl simulate worst.toml --seed {worst.seed}{'' if st.noise else ' --no-noise'}"
               + (f" --gains {Path(req.gains_file).resolve()}" if gainsched.is_schedule(gains) else "")
               + (f" --requirements {Path(req.requirements).resolve()}" if req.requirements else ""))
        label = (f"the most probable failure (design point, |u| = beta = {design.form.beta:.6g}, score {worst.best:.6g})"
                 if design and np.isfinite(design.form.beta) else
                 f"no failure: the highest score it reached ({worst.best:.6g})" if design else
                 f"the worst case ({worst.method}, score {worst.best:.6g})")
        text = fz.worst_toml(str(Path(sc.source).resolve()), st, gains, values, worst.seed,
                             f"The point that `coopctl falsify` found: {label}.\nRe-run: {cmd}")
        again = _again(worst, text, st, gains, s, req.target, run.state / "worst.toml", progress, sc.config.requirements)
        summary = _summary(req, study_file, sc, st, s, found, worst, values, cmd, again, run, design)
        with files.atomic(out / "worst.toml", "w") as f:
            f.write(text)
        files.save_json(out / "summary.json", summary)
        if design:
            figs.design_figure(design, summary["design"], out)
        else:
            figs.falsify_figure(found, req.target == "any" or req.target in st.limits, out)
    return FalsifyResult(found, worst, summary, cmd, out, design)
