"""`coopctl simulate` as a library job: one logged rollout, its summary, figures and resume."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from coopctl import work
from coopctl.errors import ConfigError
from coopctl.jobs import common, runner


@dataclasses.dataclass(frozen=True)
class SimulateRequest:
    """One logged run of `scenario` (a TOML path or a bundled name) for `duration` s (None: the
    scenario's), noise seed `seed`; the trajectory npz at `out` [runs/SCENARIO/run.npz], figures and
    summary.json in `plots` [beside `out`] unless `no_plots`."""

    scenario: str = "peel_off"
    duration: float | None = None
    seed: int = 0
    no_noise: bool = False
    gains_file: str | None = None
    log_every: int = 1
    out: str | None = None
    plots: str | None = None
    no_plots: bool = False
    chunk_steps: int = 10_000
    resume: bool = False
    backend: str | None = None
    impl: str = "auto"
    requirements: str | None = None  # a TOML file's [requirements], added to the scenario's

    def __post_init__(self):
        common.ranges(self, duration=((0.0,), None), seed=(0, None), log_every=(1, None), chunk_steps=(1, None))


@dataclasses.dataclass(frozen=True)
class SimulateResult:
    """What the run wrote: the summary (also in summary.json), the trajectory, the files, and timing."""

    name: str
    summary: dict
    trajectory: object
    out: Path
    plots: Path | None
    written: list
    steps: int
    dt: float
    seconds: float
    estimate: str
    requirements: list = dataclasses.field(default_factory=list)  # `requirements.check`'s, without the arrays


def study_metrics(sc, gains, seed: int, duration: float, noise: bool) -> dict:
    """The study metrics (`loss.Metrics`: J, RMS force and depth errors, largest internal force)
    of one rollout of seed `seed`, with the scenario's [metrics] settle and w_motion, on the engine."""
    import jax
    import numpy as np

    from coopctl import engine, loss

    settle, w = sc.metrics
    m = engine.metrics(sc, gains, jax.random.key(seed)[None], duration=duration, weights=w, noise=noise,
                       impl="xla", skip=round(settle / sc.config.dt))
    return ({f"study_{f}": (bool(x[0]) if x.dtype == bool else float(x[0])) for f, x in loss.columns(m).items()}
            | ({"study_margins": np.asarray(m.margins[0], float).tolist()} if sc.config.requirements else {}))


def _resume(run, sc, gains, progress):
    """(steps done, state, log parts) from the chunks a killed simulate left, or None to start afresh."""
    import jax

    from coopctl import rollout

    treedef = jax.tree.structure(rollout.initial_state(sc, gains))
    keys = [f"log_{f}" for f in rollout.Log._fields] + [f"state_{i}" for i in range(treedef.num_leaves)] + ["done"]
    chunks = run.load_prefix(keys)
    runner.note_damaged(run, progress)
    if not chunks:
        progress.note("no saved chunks of this run; starting from the beginning", "note")
        return None
    parts = [rollout.Log(*(jax.numpy.asarray(z[f"log_{f}"]) for f in rollout.Log._fields)) for z in chunks]
    leaves = [jax.numpy.asarray(chunks[-1][f"state_{i}"]) for i in range(treedef.num_leaves)]
    return int(chunks[-1]["done"]), jax.tree.unflatten(treedef, leaves), parts


def _rollout(req, sc, gains, n, run, progress):
    """The logged rollout, saving a chunk every `chunk_steps` and going on from saved ones."""
    import jax
    import numpy as np

    from coopctl import rollout

    start = _resume(run, sc, gains, progress) if req.resume else None
    task = progress.task(f"simulate {sc.name}", total=n, info="compiling" if start is None else "resuming")
    if start is not None:
        task.update(completed=start[0])
    count = [0 if start is None else len(start[2])]
    dt = sc.config.dt

    def report(done, total):
        task.update(completed=done, info=f"t = {done * dt:.1f} / {total * dt:.1f} s")

    def save(done, state, part):
        arrays = {f"log_{f}": np.asarray(v) for f, v in part._asdict().items()}
        arrays |= {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
        run.save(runner.chunk_name(count[0]), arrays | {"done": np.asarray(done)})
        count[0] += 1

    return rollout.simulate(sc, gains, jax.random.key(req.seed), duration=req.duration, noise=not req.no_noise,
                            log_every=req.log_every, progress=report, chunk_steps=req.chunk_steps, on_chunk=save,
                            resume=start)


def _summary(req, sc, traj, g_used, n) -> dict:
    """The run's metrics, divergence and (where the scenario asks) study metrics."""
    from coopctl import logsummary, schedule

    summ = logsummary.summary(traj, sc.params.plan.selection, schedule.depth(sc.config.schedule, sc.params.plan))
    summ |= logsummary.divergence(traj, sc.params.init.pos)
    if sc.metrics:  # the scenario asks for the study metrics of this run (e.g. a falsification's worst case)
        summ |= study_metrics(sc, g_used, req.seed, n * sc.config.dt, not req.no_noise)
    return summ


def simulate(req: SimulateRequest, *, limits: work.Limits | None = None,
             progress: runner.Progress = runner.SILENT) -> SimulateResult:
    """Run `req` and write its files; the result holds the summary written to summary.json."""
    import numpy as np

    from coopctl import files, gainsched, plots as figs, requirements, rollout, runs, schedule

    limits = limits or work.default_limits()
    sc = common.load(req.scenario, req.backend)
    sc = requirements.extend(sc, requirements.load(req.requirements), req.requirements) if req.requirements else sc
    common.driver(sc, req.impl, progress, needs="a logged run of one sample")
    gains = common.gains(req.gains_file, sc, req.duration) if req.gains_file else None
    n = rollout.n_steps_of(sc, req.duration)
    if n % req.log_every:
        raise ConfigError([("--log-every", "--log-every", f"expected a divisor of the step count {n}, got {req.log_every}")])
    out = Path(req.out or Path("runs") / sc.name / "run.npz")
    plots = None if req.no_plots else Path(req.plots or out.parent)
    row, rows = rollout.row_bytes(sc, req.log_every), n // req.log_every
    est = work.check(limits, "simulate", work.Estimate(n, work.LOG_COPIES * rows * row + work.BASE_MEMORY, rows * row))
    inputs = runs.scenario_files(sc) | {"gains": req.gains_file, "requirements": req.requirements}
    g_used = gains if gains is not None else sc.gains
    ident = runs.identity("simulate", inputs=inputs, arrays={"gains": list(gainsched.knots(g_used))},
                          settings={"backend": sc.plant.name, "seed": req.seed, "steps": n, "noise": not req.no_noise,
                                    "log_every": req.log_every, "chunk_steps": req.chunk_steps}
                          | common.schedule_settings(g_used))
    sched = gainsched.is_schedule(g_used)
    if sched:
        check = gainsched.stability(g_used, sc.params.plan.selection, sc.config.dt)
        if not check["stable"]:
            progress.note(f"warning: the gain schedule breaks its stability condition ({gainsched.unstable_text(check)})", "warning")
    extra = (figs.SCHEDULE_FIGURE,) * sched + (figs.REQUIREMENTS_FIGURE,) * bool(sc.config.requirements)
    depth = schedule.depth(sc.config.schedule, sc.params.plan)
    targets = [plots / f for f in (*figs.names(depth), *extra, "summary.json")] if plots else []
    if plots is not None:  # before the run's own checks, which name --out
        runs.check_outputs(targets, inputs, "--plots")
        files.mkdir(plots, "--plots")
    if rows * row > work.GIB:
        progress.note(f"this run needs {est}", "note")
    with runs.file_run(out, "simulate", ident, inputs, resume=req.resume, targets=targets,
                       folders=[plots] if plots else []) as run:
        t0 = time.perf_counter()
        traj = _rollout(req, sc, gains, n, run, progress)
        wall = time.perf_counter() - t0
        files.save_npz(out, traj._asdict())
        run.clear()
        summ = _summary(req, sc, traj, g_used, n)
        checks = requirements.check(sc.config.requirements, traj, traj.t)
        met = [{k: v for k, v in c.items() if k not in ("values", "upper", "lower")} for c in checks]
        written = [out]
        if plots is not None:
            written += figs.figures(traj, depth, plots)
            if checks:
                written += figs.requirements_figure(checks, np.asarray(traj.t), plots / figs.REQUIREMENTS_FIGURE)
            if sched:
                dt = sc.config.dt * req.log_every
                applied = gainsched.series(g_used, traj.phase, sc.config.dt, req.log_every)
                margin = gainsched.kb_series(g_used, applied, sc.params.plan.selection, dt)
                written += figs.schedule_figure(traj, applied, margin, sc.params.plan.selection, plots / figs.SCHEDULE_FIGURE)
                summ |= {f"schedule_{k}": v for k, v in (check | {"kb_margin_run": float(np.min(margin))}).items()}
            files.save_json(plots / "summary.json", {
                "provenance": files.provenance(sc), "run": {"identity": ident, "inputs": run.inputs},
                "scenario": str(Path(sc.source).resolve()), "seed": req.seed, "noise": not req.no_noise,
                "trajectory": {"file": str(out.resolve()), "sha256": files.sha256(out)},
                "gains": gainsched.record(g_used), "duration": n * sc.config.dt,
                "metrics": summ, "requirements": met})
            written.append(plots / "summary.json")
    if summ["diverged"]:
        why = "non-finite values" if summ["result"] == "nonfinite" else f"the object went past {common.bounds_text()}"
        progress.note(f"warning: the run diverged at t = {summ['diverged_at']:g} s ({why}); its metrics are not "
                      "meaningful", "warning")
    return SimulateResult(sc.name, summ, traj, out, plots, written, n, sc.config.dt, wall, est, met)
