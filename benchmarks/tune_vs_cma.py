"""Whole `coopctl tune` commands, the default against stock pycma at 4,800 rollouts, side by
side on one machine (issue 20's CPU target): wall time from the shell (Python start, compile,
search, report and files all count), rollouts, and the tuned gains' J on the report's fresh seeds.

    python benchmarks/tune_vs_cma.py [--scenario peel_off_short] [--duration 5] [--seeds 4] [--seed 0]
        [--repeats 3] [--runs default,pycma_4800] [--tag cpu] [--out-dir benchmarks/results]

Both commands get `--eval-seeds 16 --robustness none`; pycma is `--method cma --steps 100`
(population 12 on a CPU: 100 x 12 x 4 seeds = 4,800 rollouts). "cold" runs each once with an
empty compilation cache; "warm" then alternates the two `--repeats` times on the filled cache
(what a user's second run gets; `--repeats 0`: cold only). `--runs` names the commands
(default: `default,pycma_4800`; also `adam` and `lm`, the methods named). `--seed` picks the training seeds
(and CMA-ES's samples) of both. Writes `tune_vs_cma_{tag}.json`, refusing one that exists.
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


RUNS = {"default": [], "pycma_4800": ["--method", "cma", "--steps", "100"], "adam": ["--method", "adam"],
        "lm": ["--method", "lm"]}


def command(a, extra):
    return [sys.executable, "-m", "coopctl", "tune", a.scenario, "--duration", str(a.duration), "--seeds", str(a.seeds),
            "--seed", str(a.seed), "--eval-seeds", "16", "--robustness", "none", *extra]


def once(a, name, extra, cache, work):
    out = Path(work) / name
    env = dict(os.environ, XDG_CACHE_HOME=cache)
    t0 = time.perf_counter()
    p = subprocess.run(command(a, extra) + ["--out", str(out)], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        sys.exit(f"{name} failed:\n{p.stderr[-3000:]}")
    rep = json.loads((out / "report.json").read_text())
    return {"wall_s": round(wall, 2), "search_s": round(rep["search"]["seconds"], 2), "rollouts": rep["search"]["rollouts"],
            "fresh_j": rep["fresh_after"], "stopped": rep["search"].get("stopped"), "margins": rep.get("margins_after")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", default="default,pycma_4800", help=f"commands to compare, of {sorted(RUNS)}")
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--out-dir", default="benchmarks/results")
    a = ap.parse_args()
    path = Path(a.out_dir) / f"tune_vs_cma_{a.tag}.json"
    if path.exists():
        sys.exit(f"{path} exists: a benchmark never overwrites; name a new --tag or --out-dir")
    runs = {name: RUNS[name] for name in a.runs.split(",")}
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for phase, n in (("cold", 1), ("warm", a.repeats)):
            for i in range(n):
                for name, extra in runs.items():
                    cache = str(Path(work) / (f"cold_{name}" if phase == "cold" else "warm"))
                    r = {"phase": phase, "run": name, **once(a, name, extra, cache, work)}
                    rows.append(r)
                    print(json.dumps(r), flush=True)
            if phase == "cold" and a.repeats:  # fill the warm cache with both commands first
                for name, extra in runs.items():
                    once(a, name, extra, str(Path(work) / "warm"), work)
    summary = {}
    for phase in ("cold", "warm"):
        for name in runs:
            w = sorted(r["wall_s"] for r in rows if r["phase"] == phase and r["run"] == name)
            if w:
                summary[f"{phase}_{name}_median_wall_s"] = w[len(w) // 2]
    print(json.dumps(summary))
    Path(a.out_dir).mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"command": " ".join(command(a, [])[1:]), "rows": rows, "summary": summary}, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
