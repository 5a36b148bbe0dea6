"""Issue 38's "better control" line: whole `coopctl tune` commands that tune constant gains and
gain schedules on the same budget of rollouts, scored by their own report on the same fresh seeds.

    python benchmarks/schedule_vs_constant.py [--runs const:cma,phase:cma,phase:adam,phase:4:cma]
        [--rollouts 30720] [--scenario peel_off_short] [--duration 20] [--seeds 8] [--eval-seeds 32]
        [--init GAINS] [--starts K] [--tune-args '...'] [--out FILE] [--keep DIR]

A run is SCHEDULE:METHOD (`const` for constant gains; SCHEDULE as `tune --schedule`). Every
command gets `--robustness none --seed 0` and as many iterations as make `--rollouts` (CMA-ES:
population x seeds a generation; Adam: starts x seeds a step, `--ftol 0`), so every run spends
the same rollouts; the report's fresh seeds are the same for every run (same --seed). `--init`
starts the schedule runs from those gains (e.g. a constant run's tuned gains.toml, tiled);
`--starts` sets Adam's starts (default: `policy.tune_starts` of the run's tuned log-gains). Each row:
the run, wall time from the shell (start, compile, search, report), the search's seconds and
rollouts, training and fresh J, fresh J at dt/2, and a schedule's Kronander-Billard margin.
Rows are appended to `--out` (JSON lines) as they finish; an `--out` that exists is refused.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def default_starts(a, sched: str, method: str) -> int:
    """`tune --starts 0` for SCHEDULE on `a.scenario` (`policy.tune_starts` of its tuned log-gains:
    12 + the motion axes a gain set, K on the force axes being fixed), in the mode `tune` takes."""
    import numpy as np

    from coopctl import gainsched, policy, scenario as scn, schedule

    sc = scn.load_scenario(a.scenario)
    k = (sched.split(":") + ["1"])[:2]
    sets = 1 if sched == "const" else gainsched.n_sets(k[0], schedule.phases(sc.config.schedule, sc.params.plan)) * int(k[1])
    tuned = sets * (12 + int(np.sum(np.asarray(sc.params.plan.selection) > 0.5)))
    grad = next((w.split("=")[-1] for w in a.tune_args.replace("--grad ", "--grad=").split() if w.startswith("--grad=")), "auto")
    return policy.tune_starts(tuned, "forward" if method == "lm" else policy.tune_grad("xla", method) if grad == "auto" else grad)


def command(a, run, out, gpu: bool):
    parts = run.split(":")
    sched, method = (parts[0], parts[1]) if parts[0] in ("const", "phase") and len(parts) == 2 else (":".join(parts[:2]), parts[2])
    per = (96 if gpu else 12) if method == "cma" else (a.starts or default_starts(a, sched, method))
    steps = max(1, math.ceil(a.rollouts / (per * a.seeds)))
    extra = [] if sched == "const" else ["--schedule", sched] + (["--init", a.init] if a.init else [])
    extra += ["--starts", str(a.starts)] if a.starts and method == "adam" else []
    return [sys.executable, "-m", "coopctl", "--max-steps", "1e15", "tune", a.scenario, "--duration", str(a.duration),
            "--seeds", str(a.seeds), "--eval-seeds", str(a.eval_seeds), "--robustness", "none", "--seed", "0",
            "--method", method, "--steps", str(steps), "--ftol", "0", *extra, *a.tune_args.split(), "--out", str(out)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", default="const:cma,phase:cma,phase:adam,phase:4:cma")
    ap.add_argument("--rollouts", type=int, default=30720)
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--eval-seeds", type=int, default=32)
    ap.add_argument("--init", help="gains the schedule runs start from (tiled)")
    ap.add_argument("--starts", type=int, default=0, help="Adam's starts (0: the device's default)")
    ap.add_argument("--tune-args", default="", help="more `coopctl tune` options for every run, e.g. '--margin 0.2'")
    ap.add_argument("--out", default="benchmarks/results/schedule_vs_constant.jsonl")
    ap.add_argument("--keep", help="folder for each run's tune folder (default: a temporary one)")
    a = ap.parse_args()
    out = Path(a.out)
    if out.exists():
        sys.exit(f"{out} exists; give another --out")
    import jax

    gpu = jax.default_backend() == "gpu"
    work = Path(a.keep or tempfile.mkdtemp())
    work.mkdir(parents=True, exist_ok=True)
    for run in a.runs.split(","):
        folder = work / run.replace(":", "_")
        t0 = time.perf_counter()
        p = subprocess.run(command(a, run, folder, gpu), capture_output=True, text=True, env=os.environ.copy())
        wall = time.perf_counter() - t0
        if p.returncode:
            print(f"{run} failed:\n{p.stderr[-3000:]}", file=sys.stderr)
            continue
        rep = json.loads((folder / "report.json").read_text())
        s = rep["search"]
        row = {"run": run, "init": a.init, "tune_args": a.tune_args, "device": jax.devices()[0].device_kind, "wall_s": round(wall, 1), "search_s": round(s["seconds"], 1),
               "rollouts": s["rollouts"], "train_j": rep["train_after"], "fresh_j": rep["fresh_after"],
               "fresh_j_start": rep["fresh_before"], "fresh_j_dt_half": rep["dt_half"]["fresh_after"],
               "dt_half_change": rep["dt_half"]["change"], "kb_margin": rep.get("kb_margin_after"),
               "eval_seeds": a.eval_seeds, "seeds": a.seeds, "duration": a.duration}
        print(json.dumps(row), flush=True)
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
