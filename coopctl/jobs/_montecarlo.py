"""`coopctl montecarlo` as a library job: a study's perturbed plants in resumable chunks, plain or
importance sampling, with sequential stopping, over one or several processes."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from coopctl import work
from coopctl.errors import ConfigError
from coopctl.jobs import common, runner
from coopctl.jobs._montecarlo_report import MonteCarloResult, finish



@dataclasses.dataclass(frozen=True)
class MonteCarloRequest:
    """A study (`study_file`) of `scenario` [the study's], for gain sets `gains_files` [the
    scenario's]; `until_ci`: stop once every failure rate's 95 % interval is narrower."""

    study_file: str
    scenario: str | None = None
    samples: int | None = None
    gains_files: tuple = ()
    chunk: int | None = None
    out: str | None = None
    resume: bool = False
    worst: int = 0
    until_ci: float | None = None
    estimator: str = "plain"
    event: str | None = None  # importance sampling's: "any" where not given
    ce_samples: int | None = None  # importance sampling's: 1000 where not given
    center: str | None = None  # importance sampling's proposal: "ce" (cross-entropy) where not given, or "design"
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    backend: str | None = None
    impl: str = "auto"
    requirements: str | None = None  # a TOML file's [requirements], added to the study's and the scenario's

    def __post_init__(self):
        common.ranges(self, samples=(1, None), chunk=(1, None), worst=(0, None), until_ci=((0.0,), 1.0),
                      ce_samples=(10, None))
        if self.estimator not in ("plain", "importance"):
            raise ConfigError([("MonteCarloRequest", "--estimator", f"expected plain or importance, got {self.estimator!r}")])
        if self.center not in (None, "ce", "design"):
            raise ConfigError([("montecarlo", "--center", f"expected ce or design, got {self.center!r}")])
        if self.center == "design" and self.ce_samples is not None:
            raise ConfigError([("montecarlo", "--ce-samples", "--ce-samples sizes the cross-entropy stages of --center ce; "
                                                              "--center design finds its centres by falsify's design search")])
        defaults = {"event": "any", "center": "ce", "ce_samples": None if self.center == "design" else 1000}
        for f, default in defaults.items():
            opt = "--" + f.replace("_", "-")
            if self.estimator == "importance":
                object.__setattr__(self, f, default if getattr(self, f) is None else getattr(self, f))
            elif getattr(self, f) is not None:
                raise ConfigError([("montecarlo", opt, f"{opt} is an option of --estimator importance; add that or "
                                                       f"leave {opt} out")])


def gain_sets(files_, sc, duration=None) -> list:
    """[(label, gains)] from gains files, constants or schedules for `sc` (labels: file stems, made unique)."""
    out = []
    for f in files_:
        label = Path(f).stem
        while label in [x for x, _ in out]:
            label += "'"
        out.append((label, common.gains(f, sc, duration)))
    return out


def _check(req, sc, st) -> None:
    """Refuse what the backend, the estimator or the process count cannot run."""
    from coopctl.uncertainty import BODY_DRAWS  # the perturbations a MuJoCo backend cannot take

    bad = [d.name for d in st.draws if d.name in BODY_DRAWS] if sc.plant.name != "analytic" else []
    if bad:
        raise ConfigError([(st.source, f"perturb.{bad[0]}", f"the {sc.plant.name} backend builds its bodies from "
                            "the scene once; perturb masses, inertias and grasp geometry with --backend analytic")])
    if req.estimator == "importance":
        if not st.limits:
            raise ConfigError([(st.source, "limits", "--estimator importance needs at least one limit to aim at")])
        if req.event != "any" and req.event not in st.limits:
            raise ConfigError([("montecarlo", "--event", f"expected 'any' or one of the study's limits "
                                                         f"{sorted(st.limits)}, got {req.event!r}")])
        for bad_, field, why in ((len(req.gains_files) > 1, "--gains", "aims its proposal at one gain set; give one"),
                                 (req.coordinator, "--coordinator", "runs in one process"),
                                 (req.worst, "--worst", "does not combine with --worst, which re-runs plain samples")):
            if bad_:
                raise ConfigError([("montecarlo", field, f"--estimator importance {why}")])
        if not st.draws or all(d.dist == "constant" for d in st.draws):
            raise ConfigError([(st.source, "perturb", "--estimator importance needs at least one random perturbation")])
        if req.center == "design" and sc.plant.name != "analytic":
            raise ConfigError([("montecarlo", "--center", "design differentiates the analytic plant (falsify's design "
                                                          "search); use --backend analytic or --center ce")])
    if req.until_ci is not None and req.coordinator:
        raise ConfigError([("montecarlo", "--until-ci", "stops one process's loop; run it without --coordinator")])


def worst_targets(out: Path) -> list[str]:
    """What a last montecarlo run wrote under `out/worst` (`sample_I.npz` and the files of the
    `sample_I/` figure folders), relative to `out`; refuses a `worst` that is a symbolic link."""
    import re

    from coopctl import files

    w = out / "worst"
    if w.is_symlink() or (w.exists() and not w.is_dir()):
        raise ConfigError([(str(out), "--out", f"{w} is not a folder of its own (a link or a file); montecarlo keeps its "
                                               "worst samples there: move it away or choose another output")])
    if not w.is_dir():
        return []
    mine = [p for p in w.iterdir() if re.fullmatch(r"sample_\d+(\.npz)?", p.name) and not p.is_symlink()]
    found = [p for p in mine if p.is_file()] + [q for p in mine if p.is_dir() for q in p.iterdir() if q.is_file()]
    return [str(p.relative_to(out)) for p in found if files.owned(p)]


def _estimate(n, ce, ce_samples, sets, cols, c, steps, n_chunks, tape=0) -> work.Estimate:
    """Sample-steps of the samples and of the cross-entropy stages or the design search (`tape`:
    the memory of its gradient); their memory and disk."""
    return work.Estimate(
        (n + ce) * sets * steps,
        max((n + min(ce, ce_samples)) * (sets * work.MC_SET_MEMORY + work.MC_COLUMN_MEMORY * cols)
            + c * sets * work.SAMPLE_MEMORY, tape) + work.BASE_MEMORY,
        n * (sets * work.MC_SET_DISK + work.MC_COLUMN_DISK * cols) + n_chunks * work.CHUNK_FILE)


def _open(req, sc, st, out, sets, impl, n, c, steps):
    """The run (the lead's; None elsewhere), refused on every process where the lead refuses it."""
    from coopctl import gainsched, plots as figs, runs

    importance = req.estimator == "importance"
    inputs = runs.scenario_files(sc) | {"study": req.study_file, "requirements": req.requirements} | {
        f"gains {l}": f for (l, _), f in zip(sets, req.gains_files)}
    ident = runs.identity("montecarlo", inputs=inputs, arrays={"gains": [np.stack(gainsched.knots(g)) for _, g in sets]},
                          settings={"backend": sc.plant.name, "impl": impl, "samples": n, "chunk": c, "steps": steps}
                          | common.schedule_settings(next((g for _, g in sets if gainsched.is_schedule(g)), None))
                          | ({"estimator": req.estimator, "event": req.event}
                             | ({"center": "design"} if req.center == "design" else {"ce_samples": req.ce_samples})
                             if importance else {}))
    targets = ["samples.csv", "summary.json", *figs.MONTECARLO_FIGURES, *worst_targets(out)]
    run, refused = None, None
    if runner.lead():
        try:
            run = runs.folder_run(out, "montecarlo", ident, inputs, resume=req.resume, targets=targets,
                                  folders=["worst"] if req.worst or (out / "worst").is_dir() else [])
        except ConfigError as e:
            refused = e
    if not runner.agree(refused is None) and not runner.lead():
        raise ConfigError([(str(out), "--out", "process 0 refused this run (see its message)")])
    if refused is not None:
        raise refused
    return run


def shift(sc, st, gains, impl, event, ce_samples, run, progress):
    """The importance-sampling mean shift and the cross-entropy log. The searcher's state is saved
    in the run after every stage (`ce_stage`), so a resume goes on from the last one, and a
    finished search is reused whole; each stage draws its own stream (`streams.ce_stage`)."""
    from coopctl import loss, montecarlo as mc, search, streams, study

    task = progress.task("cross-entropy", total=work.CE_STAGES * ce_samples, info="compiling")
    dim = study.dims(st.draws, sc.n_arms)
    sr = search.cross_entropy(dim, stages=work.CE_STAGES)  # the one `mc.cross_entropy` drives: its checkpoint
    part = run.load("ce_stage", list(sr.save(sr.init())))
    start = None if part is None else sr.restore(part, None, "the cross-entropy checkpoint")
    if start is not None:
        task.update(advance=sr.steps(start) * ce_samples, info=f"resumed after stage {sr.steps(start)}")

    def sample(mu, stage):  # none of the stages enter the estimate
        s = st._replace(seed=streams.ce_stage(st.seed, stage), chunk=min(st.chunk, ce_samples))
        v, m = mc.run_chunk(sc, s, gains, np.arange(ce_samples), impl, mu)
        task.update(advance=ce_samples, info=f"stage {stage + 1}")
        return v["z"], v["log_weight"], loss.gain_set(m)

    mu, log = mc.cross_entropy(sample, dim, st.limits, event, stages=work.CE_STAGES, start=start,
                               on_stage=lambda state: run.save("ce_stage", sr.save(state)))
    task.update(completed=work.CE_STAGES * ce_samples, info=f"{len(log)} stage(s), |shift| {np.linalg.norm(mu):.3g}")
    return mu, log


MAX_CENTRES = 4  # design points a proposal mixes at most (the nearest), weighted by their Phi(-beta_k)
CENTRE_SHARE = 0.01  # ... each with Phi(-beta_k) at least this share of the nearest's


def centres(sc, st, gains, event, run, progress):
    """((centres (K, dim), log weights (K,)), their record) of --center design: the design points of
    `event` (falsify's `design` on the study, the first gain set), nearest first, at most
    MAX_CENTRES, each with Phi(-beta_k) >= CENTRE_SHARE Phi(-beta_1), weighted in proportion to
    Phi(-beta_k). Saved in the run (`design`), so that a resume reuses them; none found within
    reach (or beta = 0, the nominal plant failing) exits 2."""
    from coopctl import falsify as fz, reliability

    saved = run.load("design", keys=("centres", "beta", "pf_sorm", "rollouts", "noise_seed"))
    if saved is not None:
        return _mixture(saved), _design_record(saved)
    s = fz.setup(sc, st, gains, event)
    task = progress.task("design point", total=fz.BUDGET["probable"], info="compiling")
    d = fz.design(s, fz.BUDGET["probable"], progress=lambda k, beta: task.update(completed=k, info=f"nearest failure |u| {beta:.4g}"))
    f = d.form
    task.update(total=f.spent, completed=f.spent, info=f"beta {f.beta:.4g}")
    if not f.points or f.beta == 0:
        raise ConfigError([("montecarlo", "--center", (f"no design point: nothing broke the {event} limit within "
                                                       f"{fz.reach_text(s.reach)} on {f.spent} rollouts" if not f.points else
                                                       "the nominal plant breaks the limit already (beta = 0)")
                                                      + "; use --center ce")])
    lead = reliability.log_phi_minus(f.beta)
    pts = [(b, p) for b, p in f.points if reliability.log_phi_minus(b) >= math.log(CENTRE_SHARE) + lead][:MAX_CENTRES]
    saved = {"centres": np.stack([p for _, p in pts]), "beta": np.asarray([b for b, _ in pts]),
             "pf_sorm": np.asarray(np.nan if f.pf_sorm is None else f.pf_sorm),
             "rollouts": np.asarray(f.spent + f.sorm_evaluations), "noise_seed": np.asarray(d.search.seed)}
    run.save("design", saved)
    return _mixture(saved), _design_record(saved)


def _mixture(saved) -> tuple:
    """(centres (K, dim), log weights (K,)) of the design points, weights in proportion to Phi(-beta_k)."""
    from coopctl import reliability

    lw = np.asarray([reliability.log_phi_minus(b) for b in saved["beta"].tolist()])  # in logs: Phi(-38.5) is 0
    return np.asarray(saved["centres"], np.float64), lw - np.logaddexp.reduce(lw)


def _design_record(saved) -> dict:
    """summary.json's importance.design of --center design, from what `centres` saved."""
    from coopctl import reliability

    sorm = float(saved["pf_sorm"])
    return {"beta": saved["beta"].tolist(), "pf_form": [reliability.phi_minus(b) for b in saved["beta"].tolist()],
            "pf_sorm": None if np.isnan(sorm) else sorm, "rollouts": int(saved["rollouts"]),
            "noise_seed": int(saved["noise_seed"])}


def _split(part, draws, extra):
    """A chunk's arrays as (drawn values {name: (C, ...)} with `extra`, `loss.Metrics` (C, G))."""
    from coopctl import loss

    if part is None:
        return None, None
    return ({d.name: part[f"v_{d.name}"] for d in draws} | {x: part[x] for x in extra},
            loss.Metrics(*(part[f"m_{f}"] for f in loss.Metrics._fields)))


class _Setup:
    """The study, scenario, gain sets and sizes of a request, checked before any work."""

    def __init__(self, req, limits, progress):
        from coopctl import engine, falsify as fz, gainsched, loss, policy, requirements, rollout, study

        sc = common.load(req.scenario or study.scenario_of(req.study_file), req.backend)
        sc, st = requirements.in_study(sc, study.load(req.study_file, sc.n_arms), req.requirements)
        study.steps(st, sc)
        st = st._replace(samples=req.samples or st.samples,
                         chunk=req.chunk or st.chunk or policy.batch(len(req.gains_files) or 1))
        _check(req, sc, st)
        self.steps = rollout.n_steps_of(sc, st.duration)
        self.sets = gain_sets(req.gains_files, sc, st.duration) or [("scenario", sc.gains)]
        self.gains = gainsched.stack([g for _, g in self.sets])
        self.impl = common.driver(sc, req.impl, progress, needs=engine.needs(self.gains))
        self.out = common.out_folder(req.out, sc, "montecarlo")
        self.n, self.c = st.samples, min(st.chunk, st.samples)
        self.n_chunks = -(-self.n // self.c)
        design = req.estimator == "importance" and req.center == "design"  # its search: budget + SORM, as gradients
        ce = (0 if req.estimator != "importance" else work.FALSIFY_STEP_COST * (
            fz.BUDGET["probable"] + 2 * study.dims(st.draws, sc.n_arms) + fz.RESTARTS) if design else
              work.CE_STAGES * req.ce_samples)
        self.estimate = work.check(limits, "montecarlo", _estimate(
            self.n, ce, req.ce_samples or 0, len(self.sets), len(study.columns(st.draws, sc.n_arms)), self.c, self.steps,
            self.n_chunks, fz.RESTARTS * self.steps * work.TAPE_STEP if design else 0))
        self.sc, self.st = sc, st
        self.extra = ["log_weight"] if req.estimator == "importance" else []
        self.keys = ["index", *(f"v_{d.name}" for d in st.draws), *self.extra,
                     *(f"m_{f}" for f in loss.Metrics._fields)]


def _loop(req, s: _Setup, run, mu, progress):
    """The samples' chunks through the runner: (chunks, kept prefix, the stop's widths or None)."""
    import jax

    from coopctl import montecarlo as mc

    n, c, t0 = s.n, s.c, time.perf_counter()
    index = lambda k: np.arange(k * c, min(n, (k + 1) * c))
    task = progress.task("montecarlo", total=n, info="compiling")
    def compute(ks):
        out = []
        for k, (v, m) in zip(ks, mc.run_blocks(s.sc, s.st._replace(chunk=c), s.gains, [index(k) for k in ks],
                                               s.impl, mu)):
            out.append({"index": index(k), **{f"v_{a}": b for a, b in v.items() if a not in ("log_weight", "z")},
                        **{x: v[x] for x in s.extra}, **{f"m_{a}": b for a, b in m._asdict().items()}})
        return out

    ran = [0]  # samples run (not resumed) so far

    def info(ks, old):
        if old:
            return "resumed"
        ran[0] += sum(len(index(k)) for k in ks)
        return f"chunk {ks[-1] + 1}/{s.n_chunks}, {ran[0] * s.steps * len(s.sets) / (time.perf_counter() - t0):.3g} sample-steps/s"

    def stop(parts, mask):
        if req.until_ci is None:
            return None
        vals, mets = zip(*(_split(p, s.st.draws, s.extra) for p in parts))
        return mc.stopped(list(vals), list(mets), s.st.limits, req.until_ci, mask, req.event)

    done = runner.chunks(run, s.n_chunks, compute, keys=s.keys, resume=req.resume and run is not None,
                         valid=lambda k, z: np.array_equal(z["index"], index(k)), group=jax.device_count(),
                         stop=stop, share=runner.share, task=task, info=info, size=lambda k: len(index(k)))
    runner.note_damaged(run, progress)
    return done


def _stopping(req, s, vals, mets, kept, halt) -> dict | None:
    """The sequential stopping record of summary.json (None without --until-ci)."""
    from coopctl import montecarlo as mc

    if req.until_ci is None:
        return None
    importance = req.estimator == "importance"
    mask = np.arange(len(vals)) < kept
    return {"rule": "every failure rate's 95% interval narrower than until_ci", "until_ci": req.until_ci,
            "interval": ("importance weights: the hull of the normal interval and Wilson's at the variance-equivalent "
                         "n; none (ci95 [0, 1], reliable false) below stats.MIN_SAMPLES samples or stats.MIN_ESS")
            if importance else "Wilson", "budget": s.n,
            "samples": int(sum(len(mets[k].objective) for k in range(kept))),
            "stopped_by": "width" if halt is not None else "budget",
            "widest": halt or mc.widest(vals, mets, s.st.limits, mask, req.event),
            "kinds": f"the {req.event} rate" if importance else "every failure rate of every gain set"}


def montecarlo(req: MonteCarloRequest, *, limits: work.Limits | None = None,
               progress: runner.Progress = runner.SILENT) -> MonteCarloResult | None:
    """Run the study of `req`; the lead process writes samples.csv, summary.json and figures and
    returns the result (the other processes of a distributed run return None)."""
    import contextlib

    import jax

    from coopctl import files

    runner.distributed(req.coordinator, req.num_processes, req.process_id)
    s = _Setup(req, limits or work.default_limits(), progress)
    lead = runner.lead()
    progress = progress if lead else runner.SILENT
    run = _open(req, s.sc, s.st, s.out, s.sets, s.impl, s.n, s.c, s.steps)
    progress.note(f"{s.n:,} samples x {len(s.sets)} gain set(s) x {s.steps:,} steps in {s.n_chunks} chunk(s) of {s.c}, "
                  f"on {jax.device_count()} device(s), {jax.process_count()} process(es): {s.estimate}")
    t0 = time.perf_counter()
    with run or contextlib.nullcontext():
        importance = req.estimator == "importance"
        mu, ce_log = ((None, None) if not importance else
                      centres(s.sc, s.st, s.sets[0][1], req.event, run, progress) if req.center == "design" else
                      shift(s.sc, s.st, s.gains, s.impl, req.event, req.ce_samples, run, progress))
        done = _loop(req, s, run, mu, progress)
        if not lead:
            return None
        vals, mets = map(list, zip(*(_split(p, s.st.draws, s.extra) for p in done.parts)))
        stopping = _stopping(req, s, vals, mets, done.kept, done.stop)
        imp = None if not importance else {"event": req.event, "center": req.center} | (
            {"shift": mu.tolist(), "cross_entropy": ce_log, "ce_samples": req.ce_samples} if req.center == "ce" else
            {"shift": mu[0].tolist(), "log_weights": mu[1].tolist(), "weights": np.exp(mu[1]).tolist(), "design": ce_log})
        st = s.st._replace(samples=stopping["samples"] if stopping else s.n)
        res = finish(req, s, st, vals[:done.kept], mets[:done.kept], run, t0, stopping, imp, progress)
        run.finish()  # the last run's results that this one did not write anew go, then their emptied folders
        for d in (s.out / "worst").glob("sample_*") if (s.out / "worst").is_dir() else ():
            files.prune(d)
    return res
