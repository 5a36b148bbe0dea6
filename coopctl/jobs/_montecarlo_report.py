"""The end of a Monte Carlo job: the statistics, samples.csv, summary.json, the figures and the
worst samples re-run with full logs."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """The study's statistics (`montecarlo.StudyResult`: per gain set, summary.json's content) and files."""

    study: object
    summary: dict
    limits: dict
    out: Path
    written: list
    seconds: float
    importance: bool


def rerun_worst(sc, st, res, gains, k: int, out: Path) -> list[str]:
    """Re-simulate the `k` worst samples (by J) of the base gain set with full logs and figures
    (worst/sample_I.npz and worst/sample_I/); the files written, relative to `out`."""
    import jax

    from coopctl import files, montecarlo as mc, plots as figs, rollout, schedule, uncertainty

    written = []
    for i in mc.worst(res, k):
        params, key, _ = uncertainty.sample_params(sc, st, i)
        one = dataclasses.replace(sc, params=params, config=dataclasses.replace(sc.config, noise=st.noise))
        traj = rollout.simulate(one, jax.tree.map(lambda x: np.asarray(x[0]), gains), key, duration=st.duration,
                                noise=st.noise)
        files.save_npz(out / "worst" / f"sample_{i}.npz", traj._asdict())
        figs.figures(traj, schedule.depth(sc.config.schedule, sc.params.plan), out / "worst" / f"sample_{i}")
        written.append(f"worst/sample_{i}.npz")
    return written


def finish(req, s, st, vals, mets, run, t0, stopping=None, imp=None, progress=None):
    """Reduce the kept chunks into a `MonteCarloResult` and write its files."""
    from coopctl import files, montecarlo as mc, plots as figs

    sc, out = s.sc, s.out
    log_w = np.concatenate([v["log_weight"] for v in vals]) if imp else None
    res = mc.summarize(sc, st, s.sets, vals, mets, log_w)
    summary = res.summary | {"estimator": "importance" if imp else "plain"} | ({"importance": imp} if imp else {}) | (
        {"stopping": stopping} if stopping else {}) | {
        "study": str(Path(req.study_file).resolve()), "scenario": str(Path(sc.source).resolve()),
        "chunk": min(st.chunk, st.samples), "backend": sc.plant.name,
        "run": {"identity": run.identity, "inputs": run.inputs}, "provenance": files.provenance(sc)}
    files.save_json(out / "summary.json", summary)
    files.save_csv(out / "samples.csv", *mc.samples_table(res))
    written = ["samples.csv", "summary.json"]
    written += [p.name for p in figs.montecarlo_figures(res.by, st.limits, summary["sensitivity"], out, log_w)]
    written += rerun_worst(sc, st, res, s.gains, req.worst, out)
    fl = summary["faults"]
    if fl["diverged"] and progress is not None:
        invalid = f"{fl['invalid_plant']} not a valid plant, " if "invalid_plant" in fl else ""
        progress.note(f"{fl['diverged']} sample(s) diverged ({fl['nonfinite']} non-finite, {invalid}"
                      f"{fl['out_of_bounds']} out of bounds): counted as failures, left out of the metric statistics",
                      "warning")
    return MonteCarloResult(res, summary, st.limits, out, written, time.perf_counter() - t0, imp is not None)
