"""Issue 38's scaling figure: whole `coopctl tune` commands' time to a fixed training J as the
number of tuned log-gains grows, the gradient (Adam) against CMA-ES.

    python benchmarks/schedule_scaling.py [--knots 1,4,16,32] [--methods adam,cma] [--target 4.0]
        [--seconds 100] [--scenario peel_off_short] [--duration 5] [--seeds 4] [--out FILE] [--figure PNG]
    python benchmarks/schedule_scaling.py --plot FILE [--figure PNG]    # redraw from the rows

A run is a method (`adam`, `cma`, or `sepcma`: `--method cma --separable`) at K knots: K = 1
tunes constant gains (16 tuned log-gains in the paper's scene), K > 1 the `time:K` schedule
(16 K tuned: every knot acts over the whole horizon), both from the scenario's (the paper's)
gains, tiled. Every command gets `--robustness none --seed 0 --ftol 0`, the device's default
starts or population, and `--seconds` for its search, so the budget is what stops it. A run's
time to the target is the search's clock (`history.csv`'s seconds: from the search's start,
trace and compile included) at the first row whose best training J is at or below `--target`;
`wall_s` is the whole command's (start-up, search, report). After its first step a tune
compiles its report on a thread beside the search, on the same cores. Rows are appended to
`--out` (JSON lines) as they finish; an `--out` that exists is refused. This process never
starts JAX (the device is each command's own, from its report).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def command(a, method: str, k: int, out: Path) -> list[str]:
    sched = ["--schedule", f"time:{k}"] if k > 1 else []
    method = ["--method", "cma", "--separable"] if method == "sepcma" else ["--method", method]
    return [sys.executable, "-m", "coopctl", "--max-steps", "1e15", "tune", a.scenario, "--duration", str(a.duration),
            "--seeds", str(a.seeds), "--eval-seeds", str(a.eval_seeds), "--robustness", "none", "--seed", "0",
            *method, "--steps", "100000", "--seconds", str(a.seconds), "--ftol", "0", *sched,
            "--out", str(out)]


def tuned_per_set(scenario: str) -> int:
    """Tuned log-gains of one gain set (M, D on 6 axes, K on the motion axes), asked of a child on
    the CPU so that this process holds no device."""
    code = ("import sys, numpy as np, coopctl; sc = coopctl.load_scenario(sys.argv[1]); "
            "print(12 + int(np.sum(np.asarray(sc.params.plan.selection) > 0.5)))")
    out = subprocess.run([sys.executable, "-c", code, scenario], capture_output=True, text=True, check=True,
                         env=os.environ | {"JAX_PLATFORMS": "cpu"})
    return int(out.stdout.split()[-1])


def history(folder: Path) -> list[tuple[float, float]]:
    """(search seconds, best-so-far training J) of each history row."""
    best, rows = float("inf"), []
    with open(folder / "history.csv") as f:
        for r in csv.DictReader(f):
            j = float(r["loss"])
            best = min(best, j) if j == j else best
            rows.append((float(r["seconds"]), best))
    return rows


def time_to(rows, target: float):
    return next((s for s, j in rows if j <= target), None)


def figure(rows: list[dict], target: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = {"adam": "tab:blue", "cma": "tab:orange", "sepcma": "tab:green"}
    styles = {}
    for r in rows:
        h = r["history"]
        ls = styles.setdefault(r["dims"], ["-", "--", "-.", ":", (0, (1, 3))][len(styles) % 5])
        ax.plot([s for s, _ in h], [j for _, j in h], color=colors.get(r["method"], "k"), ls=ls,
                label=f"{r['method']}, {r['dims']} log-gains")
    ax.axhline(target, color="gray", lw=0.8)
    ax.set(yscale="log", xlabel="search time, s (compile included)", ylabel="best training J",
           title=f"{rows[0]['scenario']}, {rows[0]['duration']:g} s, {rows[0]['seeds']} seeds, {rows[0]['device']}")
    ax.legend(fontsize=7)
    for m in sorted({r["method"] for r in rows}):
        rs = sorted((r for r in rows if r["method"] == m), key=lambda r: r["dims"])
        hit = [(r["dims"], r["t_target"]) for r in rs if r["t_target"] is not None]
        miss = [(r["dims"], r["seconds"]) for r in rs if r["t_target"] is None]
        bx.plot(*zip(*hit), "o-", color=colors.get(m, "k"), label=f"{m}: time to J = {target:g}") if hit else None
        if miss:
            bx.plot(*zip(*miss), "^", color=colors.get(m, "k"), mfc="none", ms=9,
                    label=f"{m}: not reached in its budget")
    bx.set(xscale="log", yscale="log", xlabel="tuned log-gains", ylabel="seconds", title="time to the target J")
    bx.set_xticks(sorted({r["dims"] for r in rows}), [str(d) for d in sorted({r["dims"] for r in rows})])
    bx.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--knots", default="1,4,16,32")
    ap.add_argument("--methods", default="adam,cma")
    ap.add_argument("--target", type=float, default=4.0)
    ap.add_argument("--seconds", type=float, default=100.0)
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--eval-seeds", type=int, default=8)
    ap.add_argument("--out", default="benchmarks/results/schedule_scaling.jsonl")
    ap.add_argument("--figure", default=None, help="PNG (default: --out's or --plot's name, .png)")
    ap.add_argument("--plot", help="redraw the figure from these rows and stop")
    a = ap.parse_args()
    if a.plot:
        rows = [json.loads(line) for line in open(a.plot)]
        figure(rows, rows[0]["target"], Path(a.figure or Path(a.plot).with_suffix(".png")))
        return
    out = Path(a.out)
    if out.exists():
        sys.exit(f"{out} exists; give another --out")
    per_set = tuned_per_set(a.scenario)
    work, rows = Path(tempfile.mkdtemp()), []
    print(f"tune folders in {work}", flush=True)
    for method in a.methods.split(","):
        for k in (int(x) for x in a.knots.split(",")):
            folder = work / f"{method}_{k}"
            t0 = time.perf_counter()
            p = subprocess.run(command(a, method, k, folder), capture_output=True, text=True, env=os.environ.copy())
            wall = time.perf_counter() - t0
            if p.returncode:
                print(f"{method} K={k} failed:\n{p.stderr[-3000:]}", file=sys.stderr)
                continue
            rep = json.loads((folder / "report.json").read_text())
            h = history(folder)
            row = {"method": method, "knots": k, "dims": per_set * k, "target": a.target, "t_target": time_to(h, a.target),
                   "wall_s": round(wall, 1), "search_s": round(rep["search"]["seconds"], 1),
                   "rollouts": rep["search"]["rollouts"], "steps": rep["search"]["steps_taken"],
                   "train_j": rep["train_after"], "fresh_j": rep["fresh_after"], "start_j": rep["train_before"],
                   "history": [[round(s, 2), j] for s, j in h], "device": rep["provenance"].get("device"),
                   "scenario": a.scenario, "duration": a.duration, "seeds": a.seeds, "seconds": a.seconds}
            rows.append(row)
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print({k2: v for k2, v in row.items() if k2 != "history"}, flush=True)
    if rows:
        figure(rows, a.target, Path(a.figure or out.with_suffix(".png")))


if __name__ == "__main__":
    main()
