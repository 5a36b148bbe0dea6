"""`coopctl sweep` as a library job: many gain sets at once, in resumable chunks, ranked by J."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from coopctl import work
from coopctl.errors import ConfigError
from coopctl.jobs import common, runner


@dataclasses.dataclass(frozen=True)
class SweepRequest:
    """A design of gain sets (exactly one of `grid_spec`, `n_random`, `n_lhs`) over `range_specs`,
    each run against `seeds` shared noise seeds; results in `out` [runs/SCENARIO/sweep]."""

    scenario: str = "peel_off"
    grid_spec: str | None = None
    n_random: int | None = None
    n_lhs: int | None = None
    range_specs: tuple = ()
    init_file: str | None = None
    seeds: int = 4
    seed: int = 0
    duration: float | None = None
    no_noise: bool = False
    w_motion: float = 1e3
    alpha: float = 0.1
    chunk: int | None = None
    out: str | None = None
    resume: bool = False
    backend: str | None = None
    impl: str = "auto"

    def __post_init__(self):
        common.ranges(self, n_random=(1, None), n_lhs=(1, None), seeds=(1, None), seed=(0, None),
                      duration=((0.0,), None), w_motion=(0.0, None), alpha=((0.0,), 1.0), chunk=(1, None))


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """The sweep's summary (summary.json), per gain-set rows, stability, ranking (best first, ten)."""

    name: str
    out: Path
    summary: dict
    gain_sets: np.ndarray
    stats: list
    stable: object
    ranges: list
    order: list
    written: list


def _design(req, sc):
    """(mode, ranges, gain sets) of the request."""
    from coopctl import gainsched, sweep as sw

    modes = [(m, v) for m, v in (("grid", req.grid_spec), ("random", req.n_random), ("lhs", req.n_lhs)) if v is not None]
    if len(modes) != 1:
        raise ConfigError([("sweep", "--grid/--random/--lhs", "expected exactly one of them")])
    mode, arg = modes[0]
    base = common.gains(req.init_file, sc, req.duration) if req.init_file else sc.gains
    if mode == "grid":
        if req.range_specs:
            raise ConfigError([("sweep", "--range", "goes with --random or --lhs; a grid carries its own ranges")])
        ranges = sw.parse(req.grid_spec, "--grid", grid=True)
    elif gainsched.is_schedule(base) and not req.range_specs:
        raise ConfigError([(req.init_file, "--range", "with a gain schedule as --init, name the swept gains with --range: "
                                                      "the default ranges sweep every acting gain, which would set each "
                                                      "one constant over the knots and leave no schedule")])
    else:
        ranges = (sw.parse(",".join(req.range_specs), "--range", grid=False) if req.range_specs
                  else sw.default_ranges(base, sc.params.plan.selection))
    return mode, arg, ranges, base


def ranking(stats) -> list[int]:
    """Gain-set indices by mean J, best first; diverged and NaN last (the table's order)."""
    key = np.where(np.asarray([r.diverged for r in stats]) > 0, np.inf, np.nan_to_num(
        np.asarray([r.objective_mean for r in stats], float), nan=np.inf))
    return np.argsort(key, kind="stable")[:10].tolist()


def sweep(req: SweepRequest, *, limits: work.Limits | None = None,
          progress: runner.Progress = runner.SILENT) -> SweepResult:
    """Run the sweep of `req` and write results.csv, best_gains.toml, summary.json and figures."""
    import jax

    from coopctl import engine, gainsched, loss, plots as figs, policy, rollout, runs, sweep as sw

    sc = common.load(req.scenario, req.backend)
    mode, arg, ranges, base = _design(req, sc)
    names = [r.name for r in ranges]
    knots = {"schedule": np.stack(gainsched.knots(base))} if gainsched.is_schedule(base) else {}  # under the swept gains
    n = rollout.n_steps_of(sc, req.duration)
    out = common.out_folder(req.out, sc, "sweep")
    b = sw.size(ranges, mode, arg)
    chunk = min(req.chunk or policy.batch(req.seeds), b)
    per_run = work.SAMPLE_MEMORY + sum(x.nbytes for x in knots.values())
    est = work.check(limits or work.default_limits(), "sweep", work.Estimate(
        b * req.seeds * n, b * work.SWEEP_ROW_MEMORY + chunk * req.seeds * per_run + work.BASE_MEMORY,
        b * work.SWEEP_ROW_DISK))
    gain_sets = sw.design(base, ranges, mode, arg, req.seed)
    impl = common.driver(sc, req.impl, progress, needs=engine.needs(base))
    keys = jax.random.split(jax.random.key(req.seed), req.seeds)
    n_chunks = -(-b // chunk)
    inputs = runs.scenario_files(sc) | {"init": req.init_file}
    ident = runs.identity("sweep", inputs=inputs, arrays={"gain_sets": gain_sets} | knots,
                          settings={"backend": sc.plant.name, "impl": impl, "mode": mode,
                                    "ranges": [r._asdict() for r in ranges], "seeds": req.seeds, "seed": req.seed,
                                    "steps": n, "noise": not req.no_noise, "w_motion": req.w_motion, "chunk": chunk}
                          | common.schedule_settings(base))  # alpha: only the tables, made anew
    targets = ["results.csv", "best_gains.toml", "summary.json", *figs.SWEEP_FIGURES]
    progress.note(f"{b:,} gain sets x {req.seeds} seeds x {n:,} steps in {n_chunks} chunk(s): {est}")
    with runs.folder_run(out, "sweep", ident, inputs, resume=req.resume, targets=targets) as run:
        task = progress.task("sweep", total=b, info="compiling")

        def compute(ks):
            return [sw.evaluate(sc, sw.sets(base, gain_sets[k * chunk:(k + 1) * chunk], names), keys, chunk,
                                duration=req.duration, weights=req.w_motion, noise=not req.no_noise, impl=impl)._asdict()
                    for k in ks]

        done = runner.chunks(run, n_chunks, compute, keys=loss.Metrics._fields, resume=req.resume, task=task,
                             size=lambda k: len(gain_sets[k * chunk:(k + 1) * chunk]),
                             info=lambda ks, old: f"chunk {ks[-1] + 1}/{n_chunks}" + (" (resumed)" if old else ""))
        runner.note_damaged(run, progress)
        parts = [loss.Metrics(*(p[f] for f in loss.Metrics._fields)) for p in done.parts]
        res = _finish(req, sc, out, mode, ranges, base, gain_sets, parts, n, chunk, run)
    _warn(res.summary, sc.config.dt, progress)
    return res


def _warn(s: dict, dt: float, progress) -> None:
    """Say how many gain sets diverged or are unstable (flagged in results.csv)."""
    if s["diverged_gain_sets"]:
        fl = s["faults"]
        progress.note(f"{s['diverged_gain_sets']} gain set(s) had diverged seeds ({fl['diverged']} samples: "
                      f"{fl['nonfinite']} non-finite, {fl['out_of_bounds']} out of bounds): flagged in results.csv, left "
                      "out of the statistics", "warning")
    for key, what, col in (
            ("not_hurwitz_gain_sets", "outside the stable region of the target impedance (not Hurwitz)", "hurwitz"),
            ("discrete_unstable_gain_sets", f"unstable when stepped at dt = {dt:g} s (semi-implicit Euler)",
             "discrete_stable"),
            ("kb_unstable_gain_sets", "break the schedule's Kronander-Billard condition", "kb_stable")):
        if s.get(key):
            progress.note(f"{s[key]} gain set(s) {what}: {col} column of results.csv", "warning")


def _finish(req, sc, out, mode, ranges, base, gain_sets, parts, n, chunk, run) -> SweepResult:
    """Reduce the chunks and write the sweep's files."""
    from coopctl import files, gainfile, gainsched, hic, loss, plots as figs, sweep as sw

    m = loss.Metrics(*(np.concatenate(x) for x in zip(*parts)))
    names = [r.name for r in ranges]
    stats, stable, core = sw.summarize(gain_sets, m, req.alpha, sc.params.plan.selection, sc.config.dt, base, names)
    files.save_csv(out / "results.csv", *sw.table(gain_sets, stats, stable))
    written = [out / "results.csv"]
    written += figs.sweep_figures(gain_sets, [r.objective_mean for r in stats], ranges, out, grid=mode == "grid")
    summary = core | {"scenario": str(Path(sc.source).resolve()), "mode": mode, "seeds": req.seeds, "seed": req.seed,
                      "duration": n * sc.config.dt, "steps": n, "noise": not req.no_noise, "w_motion": req.w_motion,
                      "alpha": req.alpha, "chunk": chunk, "backend": sc.plant.name,
                      "run": {"identity": run.identity, "inputs": run.inputs}, "ranges": [r._asdict() for r in ranges]}
    if gainsched.is_schedule(base):  # the knots under the swept gains, as `reproduce` rebuilds them
        summary["schedule"] = gainsched.record(base)
    i_best = core["best_index"]
    if i_best is not None:
        best = sw.sets(base, gain_sets[i_best], names)
        gainfile.save_gains(best if gainsched.is_schedule(best) else hic.Gains(*best), out / "best_gains.toml",
                            meta={"source": "coopctl sweep", "scenario": sc.name,
                                  "objective_mean": stats[i_best].objective_mean})
        written.append(out / "best_gains.toml")
    files.save_json(out / "summary.json", summary | {"provenance": files.provenance(sc)})
    written.append(out / "summary.json")
    return SweepResult(sc.name, out, summary, gain_sets, stats, stable, ranges, ranking(stats), written)
