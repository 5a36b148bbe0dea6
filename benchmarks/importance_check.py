"""Importance sampling against plain Monte Carlo where plain is affordable.

    python benchmarks/importance_check.py STUDY.toml [--plain 30000] [--pick 10000] [--samples 3000]
        [--ce-samples 1000] [--quantile 0.999] [--out FILE.json]

The study's [limits] are replaced by one limit on the objective J: its `--quantile` over the
first `--pick` plain samples (seed 0). The plain estimate of P(J > limit) comes from the other
`--plain` - `--pick` samples (Wilson 95 %), so it is independent of the choice of the limit;
then `coopctl montecarlo --estimator importance` estimates it with `--samples` samples after
its cross-entropy stages, and the script prints both with the plain samples an interval of the
importance estimate's width would need (n = p (1 - p) (2 z / width)^2).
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("study")
    ap.add_argument("--plain", type=int, default=30000)
    ap.add_argument("--pick", type=int, default=10000)
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--ce-samples", type=int, default=1000)
    ap.add_argument("--quantile", type=float, default=0.999)
    ap.add_argument("--out")
    a = ap.parse_args()
    from coopctl import montecarlo as mc, scenario, stats, study

    st0 = study.load(a.study, 3)
    sc = scenario.load_scenario(st0.scenario if Path(st0.scenario).is_absolute() else study.scenario_of(a.study))
    st = st0._replace(samples=a.plain, chunk=min(4096, a.plain))
    t0 = time.perf_counter()
    _, m = mc.run_chunk(sc, st, sc.gains, np.arange(a.plain))
    t_plain = time.perf_counter() - t0
    j = np.where(np.asarray(m.diverged)[:, 0], np.inf, np.asarray(m.objective)[:, 0])
    limit = float(np.quantile(j[:a.pick], a.quantile))
    k, n = int(np.sum(j[a.pick:] > limit)), a.plain - a.pick
    plain = {"count": k, "n": n, "p": k / n, "ci95": list(stats.wilson(k, n)), "seconds": t_plain}
    text = Path(a.study).read_text()
    text = re.sub(r"\[limits\][^\[]*", f"[limits]\nobjective = {limit!r}\n\n", text)
    work = Path(tempfile.mkdtemp(prefix="importance_check_"))
    (work / "study.toml").write_text(text.replace(f'scenario = "{st0.scenario}"', f'scenario = "{sc.source}"'))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "coopctl", "montecarlo", "--study", str(work / "study.toml"), "--samples",
                        str(a.samples), "--estimator", "importance", "--ce-samples", str(a.ce_samples), "--out",
                        str(work / "is")], capture_output=True, text=True)
    if r.returncode:
        sys.exit(r.stderr[-3000:])
    s = json.loads((work / "is" / "summary.json").read_text())
    est = s["failures"]["objective"] | {"seconds": time.perf_counter() - t0,
                                        "cross_entropy_samples": a.ce_samples * len(s["importance"]["cross_entropy"])}
    width = est["ci95"][1] - est["ci95"][0]
    need = est["p"] * (1 - est["p"]) * (2 * stats.Z95 / width) ** 2 if width > 0 else float("nan")
    out = {"limit": limit, "quantile": a.quantile, "plain": plain, "importance": est,
           "plain_samples_for_the_same_width": need, "cross_entropy": s["importance"]["cross_entropy"]}
    print(json.dumps(out, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
