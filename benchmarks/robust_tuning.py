"""Robust tuning against plain tuning at equal iterations, scored on fresh plants: whole commands.

    python benchmarks/robust_tuning.py [--study peel_off_robustness] [--method cma] [--steps 20]
        [--popsize 12] [--seeds 8] [--samples 10000] [--runs plain,robust,fresh]
        [--out benchmarks/results/robust_tuning_TAG.json]

Runs `coopctl tune` with the same method, iterations, population and training seeds: `plain`
on the nominal plant (objective J); `robust` with `--study` (each training seed on a plant
drawn from the study, a fixed training set, the smooth failure-rate objective against its
limits); `fresh` the same with `--draws fresh` (new plants each generation, and one more
rollout a seed for each generation's mean: (P + 1) / P of the others' rollouts); all over the
study's duration. Then `coopctl montecarlo --study` scores the start, plain and robust gains on
the same `--samples` fresh samples (the study's own seed; the tuner's plants come from other
streams) and prints each failure rate with its Wilson 95 % interval.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(args):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "coopctl", *args], capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"coopctl {' '.join(args)} failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default="peel_off_robustness")
    ap.add_argument("--method", default="cma")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--popsize", type=int, default=12)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--runs", default="plain,robust,fresh")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.out and Path(a.out).exists():
        sys.exit(f"--out {a.out} exists: a benchmark never overwrites; name a new file")
    from coopctl import study

    path = str(study.resolve(a.study))
    st = study.load(path, 3)
    work = Path(tempfile.mkdtemp(prefix="robust_tuning_"))
    common = ["--method", a.method, "--steps", str(a.steps), "--popsize", str(a.popsize), "--seeds", str(a.seeds),
              "--duration", str(st.duration), "--w-motion", str(st.w_motion), "--robustness", "none"]
    extra = {"plain": [], "robust": ["--study", path, "--draws", "fixed"], "fresh": ["--study", path, "--draws", "fresh"]}
    runs = a.runs.split(",")
    if not runs or set(runs) - set(extra):
        sys.exit(f"--runs: expected a comma-separated subset of {list(extra)}, got {a.runs!r}")
    if "fresh" in runs and a.method != "cma":
        sys.exit(f"--runs fresh needs --method cma (fresh draws are built for CMA-ES), got --method {a.method}")
    seconds = {n: _run(["tune", st.scenario, *common, *extra[n], "--out", str(work / n)]) for n in runs}
    from coopctl import gainfile, scenario

    gains = [work / f"{n}.toml" for n in ("start", *runs)]
    gainfile.save_gains(scenario.load_scenario(st.scenario).gains, gains[0])
    for n in runs:
        gainfile.save_gains(gainfile.load_gains(work / n / "gains.toml"), work / f"{n}.toml")
    seconds["montecarlo"] = _run(["montecarlo", "--study", path, "--samples", str(a.samples), "--out", str(work / "mc"),
                                  *[x for g in gains for x in ("--gains", str(g))]])
    s = json.loads((work / "mc" / "summary.json").read_text())
    rep = {n: json.loads((work / n / "report.json").read_text())["search"] for n in runs}
    out = {"study": path, "settings": vars(a), "seconds": seconds, "rollouts": {n: r["rollouts"] for n, r in rep.items()},
           "failures": {l: s["by_gains"][l]["failures"] for l in s["by_gains"]}}
    for label, f in out["failures"].items():
        print(label, {k: f"{100 * d['p']:.2f}% [{100 * d['ci95'][0]:.2f}, {100 * d['ci95'][1]:.2f}]" for k, d in f.items()})
    print("rollouts", out["rollouts"], "seconds", {k: round(v, 1) for k, v in seconds.items()})
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
