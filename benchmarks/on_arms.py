"""A `coopctl tune` run's start and tuned gains on the articulated arms: the objective J and the
diverged seeds on the run's own fresh seeds, on the analytic plant and on `--arms-scene`'s arms
backend, and the peak joint torque against the motors' limits (`tune.arm_torques`, fresh seed 0).

    python benchmarks/on_arms.py RUN_DIR [RUN_DIR ...] [--arms-scene peel_off_arms] [--seeds 4]
        [--duration D (default: the run's)] [--out FILE.json]

The run's scenario must be the arms scene's dynamics (peel_off_short and peel_off_arms share
theirs; the script does not check it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

import coopctl
from coopctl import engine, hic, loss, tune
from coopctl import scenario as scn


def on_arms(run: Path, arms_scene: str, seeds: int, duration: float | None) -> dict:
    rep = json.loads((run / "report.json").read_text())
    st = rep["settings"]
    duration = duration or st["duration"]
    sa = coopctl.load_scenario(arms_scene)
    if sa.config.backend != "arms":
        sys.exit(f"--arms-scene {arms_scene}: backend {sa.config.backend!r}, expected 'arms'")
    fresh = jax.random.split(jax.random.fold_in(jax.random.key(st["seed"]), 1_000_003), st["eval_seeds"])[:seeds]  # as `tune`
    gains = {n: hic.Gains(*(np.asarray(rep[f"gains_{w}"][k], np.float32) for k in hic.Gains._fields))
             for n, w in (("start", "before"), ("tuned", "after"))}
    both = hic.Gains(*(np.stack(v) for v in zip(gains["start"], gains["tuned"])))
    row = {"run": str(run), "scenario": st["scenario"], "arms_scene": arms_scene, "duration": duration, "seeds": seeds}
    for name, sc in (("analytic", scn.with_backend(sa, "analytic")), ("arms", sa)):
        m = engine.metrics(sc, both, fresh, duration=duration)
        j = np.asarray(loss.reduce(m), np.float64)  # what engine.objective returns
        div = np.asarray(m.diverged).reshape(2, -1).sum(1)
        row[name] = {"start": {"J": float(j[0]), "diverged": int(div[0])}, "tuned": {"J": float(j[1]), "diverged": int(div[1])}}
    tq = tune.arm_torques(sa, gains["start"], gains["tuned"], fresh[0], duration)
    row["torque"] = {k: {f: v[f] for f in ("peak_over_limit", "peak_at", "clipped_fraction", "diverged", "diverged_at")} for k, v in tq.items() if k != "limit"}
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--arms-scene", default="peel_off_arms")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--duration", type=float)
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.out and Path(a.out).exists():
        sys.exit(f"--out {a.out} exists: a benchmark never overwrites; name a new file")
    rows = []
    for run in a.runs:
        rows.append(on_arms(run, a.arms_scene, a.seeds, a.duration))
        print(json.dumps(rows[-1]), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
