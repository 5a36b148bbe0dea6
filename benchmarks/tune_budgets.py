"""Whole `coopctl tune` commands under wall-time budgets (issue 20's GPU target): the default
against `--method cma` at several population sizes, each given `--seconds B` for its search,
on a compilation cache warmed once per configuration (what a user's second run gets).

    python benchmarks/tune_budgets.py [--budgets 10,30] [--runs default,cma:12,cma:48,cma:96,adam+forward]
        [--scenario peel_off_short] [--duration 5] [--seeds 4] [--cache DIR] [--out FILE]

Every command gets `--eval-seeds 16 --robustness none --steps 100000` (and `--max-steps 1e15`,
so that the work guard lets that many steps start), so the budget is what stops it. Each row: the budget, the run, the wall time from the shell (Python start, compile,
search, report and files), the search's own seconds and rollouts, the method the report names,
and the tuned gains' J on the 16 fresh seeds. Rows are appended to `--out` (JSON lines) as they
finish, so a call cut short keeps what it ran; an `--out` that exists is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def command(a, run, seconds, steps, out):
    """A run is `default`, a method (`adam`, `lm`, `cma:POPSIZE`) or a method with a gradient
    mode (`adam+forward`, `adam+reverse`; a plain `adam` takes `--grad auto`)."""
    run, _, grad = run.partition("+")
    method = [] if run == "default" else ["--method", run.split(":")[0]] + (
        ["--popsize", run.split(":")[1]] if run.startswith("cma:") else [])
    method += ["--grad", grad] if grad else []
    return [sys.executable, "-m", "coopctl", "--max-steps", "1e15", "tune", a.scenario, "--duration", str(a.duration), "--seeds", str(a.seeds),
            "--eval-seeds", "16", "--robustness", "none", "--steps", str(steps), "--seconds", str(seconds), *method,
            "--out", str(out)]


def once(a, run, seconds, steps, work, env):
    out = Path(tempfile.mkdtemp(dir=work))
    t0 = time.perf_counter()
    p = subprocess.run(command(a, run, seconds, steps, out / "r"), env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        sys.exit(f"{run} failed:\n{p.stderr[-3000:]}")
    rep = json.loads((out / "r" / "report.json").read_text())
    s = rep["search"]
    return {"wall_s": round(wall, 2), "search_s": round(s["seconds"], 2), "rollouts": s["rollouts"],
            "method": s["method"], "popsize": rep["settings"]["popsize"], "starts": rep["settings"]["starts"],
            "grad": rep["settings"].get("grad"), "fresh_j": rep["fresh_after"], "stopped": s.get("stopped")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--budgets", default="10,30")
    ap.add_argument("--runs", default="default,cma:12,cma:48,cma:96")
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--cache", help="compilation cache root (XDG_CACHE_HOME); default: a fresh temporary one")
    ap.add_argument("--out", default="benchmarks/results/tune_budgets.jsonl")
    a = ap.parse_args()
    out = Path(a.out)
    if out.exists():
        sys.exit(f"--out {out} exists: a benchmark never overwrites; name a new file")
    runs = a.runs.split(",")
    budgets = [float(b) for b in a.budgets.split(",")]
    with tempfile.TemporaryDirectory() as work:
        env = dict(os.environ, XDG_CACHE_HOME=a.cache or str(Path(work) / "cache"))
        env.pop("COOPCTL_COMPILE_CACHE", None)
        for run in runs:  # fill the cache for this configuration; not recorded
            once(a, run, 0, 2, work, env)
        for b in budgets:
            for run in runs:
                row = {"budget_s": b, "run": run, **once(a, run, b, 100000, work, env)}
                print(json.dumps(row), flush=True)
                with out.open("a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
