"""A `coopctl tune` run's gains re-checked the two ways issue 20 names, on the run's own fresh
seeds (rebuilt from its `--seed` and `--eval-seeds`, `tune.seed_keys`):

- the step: the start and tuned gains at dt, dt/2 and dt/4 (its analytic scenario). J that rises
  at finer steps means gains leaning on the integrator's error; J that settles from above, the
  step's error costing them;
- the arms: both gain sets on `--arms-scene`'s articulated arms against its analytic plant (J and
  diverged seeds, the first `--arm-seeds` fresh seeds), and the peak joint torque against the
  motors' limits (`tune.arm_torques`, fresh seed 0). `--arms-scene none` skips it.

    python benchmarks/recheck.py RUN_DIR [RUN_DIR ...] [--arms-scene peel_off_arms] [--arm-seeds 4]
        [--out FILE.json]

The arms scene must share the run's dynamics (peel_off_short and peel_off_arms do; not checked).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import coopctl
from coopctl import engine, files, hic, loss, runs, tune
from coopctl.errors import ConfigError
from coopctl import scenario as scn


def recheck(run: Path, arms_scene: str, arm_seeds: int) -> dict:
    try:
        rep = files.read_json(run / "report.json", "report.json")
    except ConfigError as e:
        sys.exit(f"{run}: not a coopctl tune run: {e}")
    st = rep["settings"]
    sc = coopctl.load_scenario(st["scenario"])
    if sc.plant.name != "analytic":
        sys.exit(f"{run}: backend {sc.plant.name!r}; the step check re-runs analytic scenes only")
    _, fresh, _ = tune.seed_keys(st["seed"], st["seeds"], st["eval_seeds"])
    if arm_seeds > len(fresh):
        sys.exit(f"--arm-seeds {arm_seeds}: the run has only {len(fresh)} fresh seeds")
    ev = dict(duration=st["duration"], weights=np.broadcast_to(np.asarray(st["w_motion"], float), (6,)))
    alpha = st["alpha"] or None
    gains = [hic.Gains(*(np.asarray(rep[f"gains_{w}"][k], np.float32) for k in hic.Gains._fields)) for w in ("before", "after")]
    both = hic.Gains(*(np.stack(v) for v in zip(*gains)))
    ident = rep["run"]["identity"]  # the run's build and device, and this script's build
    row = {"run": str(run), "source": ident.get("source"), "device": ident.get("device_kind"), "recheck_source": runs.source(),
           "scenario": sc.name, "duration": st["duration"], "margins_after": rep["margins_after"],
           "report": {"fresh_after": rep["fresh_after"], "dt_half": rep["dt_half"]["fresh_after"]}}
    for n in (1, 2, 4):
        s = tune.finer(sc, n)
        j = np.asarray(engine.objective(s, both, fresh, alpha=alpha, **ev), np.float64)
        row[f"dt/{n}"] = {"dt": s.config.dt, "start": float(j[0]), "tuned": float(j[1])}
    if arms_scene == "none":
        return row
    sa = coopctl.load_scenario(arms_scene)
    if sa.plant.name != "arms":
        sys.exit(f"--arms-scene {arms_scene}: backend {sa.plant.name!r}, expected 'arms'")
    for name, s in (("analytic", scn.with_backend(sa, "analytic")), ("arms", sa)):
        m = engine.metrics(s, both, fresh[:arm_seeds], **ev)
        j, div = np.asarray(loss.reduce(m, alpha), np.float64), np.asarray(m.diverged).sum(-1)
        row[name] = {k: {"J": float(j[i]), "diverged": int(div[i])} for i, k in enumerate(("start", "tuned"))}
    tq = tune.arm_torques(sa, *gains, fresh[0], st["duration"])
    row["torque"] = {k: {f: v[f] for f in ("peak_over_limit", "peak_at", "clipped_fraction", "diverged", "diverged_at")}
                     for k, v in tq.items() if k != "limit"}
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--arms-scene", default="peel_off_arms")
    ap.add_argument("--arm-seeds", type=int, default=4)
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.out and Path(a.out).exists():
        sys.exit(f"--out {a.out} exists: a benchmark never overwrites; name a new file")
    rows = []
    for run in a.runs:  # each row written as it ends, so a later run's failure keeps it
        rows.append(recheck(run, a.arms_scene, a.arm_seeds))
        print(json.dumps(rows[-1]), flush=True)
        if a.out:
            Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
