"""Is a `coopctl tune` run's dt/2 flag the gains' or the step's? Re-runs the start and tuned gains
of a run's `report.json` at dt, dt/2 and dt/4 on the run's own fresh seeds (the report's dt and
dt/2 J, rebuilt from its seed and `eval_seeds`). J that rises at finer steps means gains leaning
on the integrator's error; J that settles from above, the step's error costing them.

    python benchmarks/dt_refine.py RUN_DIR [RUN_DIR ...] [--out FILE.json]

Analytic scenes only (a MuJoCo plant would be rebuilt per step size; not needed here).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np

import coopctl
from coopctl import engine, hic


def refine(run: Path) -> dict:
    rep = json.loads((run / "report.json").read_text())
    st = rep["settings"]
    sc = coopctl.load_scenario(st["scenario"])
    if sc.config.backend != "analytic":
        sys.exit(f"{run}: backend {sc.config.backend!r}; this script re-runs analytic scenes only")
    fresh = jax.random.split(jax.random.fold_in(jax.random.key(st["seed"]), 1_000_003), st["eval_seeds"])  # as `tune`
    both = hic.Gains(*(np.stack([np.asarray(rep["gains_before"][k], np.float32), np.asarray(rep["gains_after"][k], np.float32)])
                       for k in hic.Gains._fields))
    row = {"run": str(run), "scenario": sc.name, "duration": st["duration"], "margins_after": rep["margins_after"]}
    for n in (1, 2, 4):
        s = dataclasses.replace(sc, config=dataclasses.replace(sc.config, dt=sc.config.dt / n))
        j = np.asarray(engine.objective(s, both, fresh, duration=st["duration"], alpha=st["alpha"] or None), np.float64)
        row[f"dt/{n}"] = {"dt": s.config.dt, "start": float(j[0]), "tuned": float(j[1])}
    row["report"] = {"fresh_after": rep["fresh_after"], "dt_half": rep["dt_half"]["fresh_after"]}
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.out and Path(a.out).exists():
        sys.exit(f"--out {a.out} exists: a benchmark never overwrites; name a new file")
    rows = []
    for run in a.runs:
        rows.append(refine(run))
        r = rows[-1]
        print(f"{run}: tuned {r['dt/1']['tuned']:.4g} / {r['dt/2']['tuned']:.4g} / {r['dt/4']['tuned']:.4g}, "
              f"start {r['dt/1']['start']:.4g} / {r['dt/2']['start']:.4g} / {r['dt/4']['start']:.4g} at dt, dt/2, dt/4 "
              f"(report: {r['report']['fresh_after']:.4g}, {r['report']['dt_half']:.4g}); dt D/M {r['margins_after']['dt_D_over_M']:.3g}")
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
