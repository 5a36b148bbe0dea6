"""Falsification against plain Monte Carlo and CMA-ES on a rare failure (issue 21's target).

    python benchmarks/falsify_check.py [--study tuning/peel_off_robustness.toml] [--scenario peel_off_short]
        [--duration 3] [--settle 1] [--gains FILE] [--plain 100000] [--pick 20000] [--quantile 0.9997]
        [--budget 320] [--restarts 8] [--seeds 0,1,2,3,4] [--cma-budget 4000] [--plain-npz FILE] [--out FILE.json]

The study's perturbations run on `--scenario` for `--duration` s (`--settle` s left out of the
metrics), and its [limits] are replaced by one limit on the objective J: its `--quantile` over
the first `--pick` plain samples (seed 0). The plain failure rate P(J > limit) and the rollouts to
plain Monte Carlo's first failure come from the other samples, so they are independent of the
choice of the limit. Then, for each of `--seeds`, the whole command `coopctl falsify` runs every
method on `--budget` rollouts, and CMA-ES alone again on `--cma-budget` (to find where it first
breaks the limit); `coopctl simulate` re-runs the first seed's worst case from `worst.toml`. `--plain-npz` keeps the plain
samples' J (and reuses them when the file belongs to the same settings).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def study_text(path: Path, scenario: str, duration: float, settle: float, limit: float) -> str:
    """The study at `path` with its [study] scenario and horizon, and [limits] = {objective: limit}."""
    from coopctl import scenario as scn

    text = path.read_text()
    src = str(Path(scn.load_scenario(scenario).source).resolve())
    for key, val in (("scenario", json.dumps(src)), ("duration", repr(duration)), ("settle", repr(settle))):
        text, n = re.subn(rf"(?m)^{key}\s*=.*$", f"{key} = {val}", text, count=1)
        if not n:
            sys.exit(f"{path}: no study.{key} line to replace")
    return re.sub(r"\[limits\][^\[]*", f"[limits]\nobjective = {limit!r}\n\n", text)


def coopctl(*args, ok=(0,)) -> float:
    """Run `coopctl ARGS` (exit on a return code not in `ok`); its wall time in seconds."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "coopctl", *map(str, args)], capture_output=True, text=True)
    if r.returncode not in ok:
        sys.exit(f"coopctl {' '.join(map(str, args))} exited {r.returncode}:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default="tuning/peel_off_robustness.toml")
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--settle", type=float, default=1.0)
    ap.add_argument("--gains", help="Gains TOML (default: the scene's, the paper's).")
    ap.add_argument("--plain", type=int, default=100000)
    ap.add_argument("--pick", type=int, default=20000)
    ap.add_argument("--quantile", type=float, default=0.9997)
    ap.add_argument("--budget", type=int, default=320)
    ap.add_argument("--restarts", type=int, default=8)
    ap.add_argument("--seeds", default="0,1,2,3,4", help="falsify --seed of each run, comma-separated")
    ap.add_argument("--cma-budget", type=int, default=4000)
    ap.add_argument("--plain-npz")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.out and Path(a.out).exists():
        sys.exit(f"--out {a.out} exists: a benchmark never overwrites; name a new file")
    try:
        seeds = list(dict.fromkeys(int(x) for x in a.seeds.split(",")))
    except ValueError:
        sys.exit(f"--seeds: expected comma-separated integers, got {a.seeds!r}")
    from coopctl import gainfile, montecarlo as mc, scenario, stats, study

    sc = scenario.load_scenario(a.scenario)
    gains = gainfile.load_gains(a.gains) if a.gains else sc.gains
    work = Path(tempfile.mkdtemp(prefix="falsify_check_"))
    probe = work / "probe.toml"
    probe.write_text(study_text(Path(a.study), a.scenario, a.duration, a.settle, 1.0))
    st = study.load(probe, sc.n_arms)._replace(samples=a.plain, chunk=min(4096, a.plain))
    key = {"study": Path(a.study).read_text(), "scenario": a.scenario, "duration": a.duration, "settle": a.settle,
           "gains": [np.asarray(g).tolist() for g in gains], "plain": a.plain}
    saved = Path(a.plain_npz) if a.plain_npz else None
    if saved and saved.exists() and str(np.load(saved)["key"]) == json.dumps(key, sort_keys=True):
        z = np.load(saved)
        j, t_plain = z["j"], float(z["seconds"])
        print(f"plain samples from {saved}", file=sys.stderr)
    else:
        t0 = time.perf_counter()
        _, m = mc.run_chunk(sc, st, gains, np.arange(a.plain))
        t_plain = time.perf_counter() - t0
        j = np.where(np.asarray(m.diverged)[:, 0], np.inf, np.asarray(m.objective)[:, 0])
        if saved:
            np.savez(saved, j=j, seconds=t_plain, key=json.dumps(key, sort_keys=True))
    limit = float(np.quantile(j[:a.pick], a.quantile))
    rest = j[a.pick:] > limit
    k, n = int(rest.sum()), len(rest)
    first = int(np.argmax(rest)) + 1 if k else None
    plain = {"count": k, "n": n, "p": k / n, "ci95": list(stats.wilson(k, n)), "seconds": t_plain,
             "rollouts_to_first_failure": first, "expected_rollouts_to_first_failure": n / k if k else None}
    print(f"limit J > {limit:.6g}; plain: {k}/{n} = {k / n:.3g} {plain['ci95']}, first failure at {first}", file=sys.stderr)

    (work / "study.toml").write_text(study_text(Path(a.study), a.scenario, a.duration, a.settle, limit))
    gfile = work / "gains.toml"
    gfile.write_text("[gains]\n" + "".join(f"{f} = {np.asarray(g, float).tolist()}\n" for f, g in zip("MDK", gains)))
    runs = {}
    for seed in seeds:
        for kind, args in (("all", ["--mode", "worst", "--budget", a.budget, "--restarts", a.restarts]),
                           ("cma", ["--mode", "worst", "--budget", a.cma_budget, "--methods", "cma"])):
            name = f"{kind}_seed{seed}"
            wall = coopctl("falsify", "--study", work / "study.toml", "--gains", gfile, *args, "--seed", seed,
                           "--out", work / name)
            s = json.loads((work / name / "summary.json").read_text())
            runs[name] = {"wall_s": wall, "methods": {m: {k2: r[k2] for k2 in ("best", "violated", "rollouts_to_first_violation",
                                                                               "rollouts", "stopped", "seconds")}
                                                      for m, r in s["methods"].items()},
                          "worst": {k2: s["worst"][k2] for k2 in ("method", "score", "noise_seed", "command")}}
            print(name, json.dumps({m: r["rollouts_to_first_violation"] for m, r in runs[name]["methods"].items()}),
                  f"{wall:.1f} s", file=sys.stderr)
    first = f"all_seed{seeds[0]}"
    seed = runs[first]["worst"]["noise_seed"]
    coopctl("simulate", work / first / "worst.toml", "--seed", seed, "--out", work / "sim" / "run.npz",
            ok=(0, 1))  # 1: the re-run diverged (a failure, as in the search)
    again = json.loads((work / "sim" / "summary.json").read_text())["metrics"]
    sim = {"study_objective": again["study_objective"], "breaks_the_limit": bool(again["study_diverged"] or again["study_objective"] > limit),
           "diverged": again["study_diverged"]}
    out = {"settings": vars(a), "limit": {"objective": limit, "quantile": a.quantile, "picked_from": a.pick},
           "plain": plain, "falsify": runs, "simulate_worst": sim, "work": str(work)}
    print(json.dumps(out, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
