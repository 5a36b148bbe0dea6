"""Issue 39's design point (`coopctl falsify --mode probable`) against its closed form and against
today's worst case, as whole commands.

    python benchmarks/design_point.py [--study tuning/peel_off_robustness.toml] [--duration 2] [--settle 0.5]
        [--worst-budget 256] [--restarts 8] [--seed 0] [--rare tuning/peel_off_short_rare.toml] [--rare-samples 20000]
        [--skip closed,robust,rare] [--out FILE.json]

- closed: a study with one axis, the object's mass lognormal (sigma 0.1), no noise, 0.3 s of
  `peel_off_short`, and a limit on J equal to J at the mass exp(0.1 x 2.5): beta's closed form is
  2.5 where no nearer |u| breaks the limit (a grid of u in [-6, 6] checks that J stays below the
  limit for |u| < 2.5), Phi(-2.5) the probability of the mass side.
- robust: the study (49 numbers) on its scenario cut to `--duration` s (`--settle` s left out),
  the paper's gains: `--mode worst --methods gradient --budget B` against the default
  `--mode probable`: |u| of each point, whether the point re-run from worst.toml breaks a limit,
  rollouts and the whole command's wall time (a fresh compilation cache each; the probable
  command again on the cache it filled: warm).
- rare: the rare study (`--rare`, its limit J > 296 broken by about 1.4e-4 of plain samples: 0.000140
  [0.000129, 0.000152] on 4,094,304 plain samples on an H200, benchmarks/README.md): the design
  point's beta, Phi(-beta) and SORM, and `montecarlo --estimator importance --center design
  --samples N`: the estimate, its interval, ESS, and the samples plain sampling would need for
  an interval as narrow.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ONE_AXIS = """[study]
scenario = "{scenario}"
duration = 0.3
settle = 0.1
noise = false
[limits]
objective = {limit!r}
[perturb]
mass_scale = {{ dist = "lognormal", median = 1.0, sigma = 0.1 }}
"""


def falsify(study, gains, out, *args, cache=None):
    """A whole `coopctl falsify` command on compilation cache `cache` (default: a fresh one):
    (summary.json, wall s)."""
    env = os.environ | {"XDG_CACHE_HOME": cache or tempfile.mkdtemp()}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "coopctl", "falsify", "--study", str(study), "--gains", str(gains),
                        "--out", str(out), *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if p.returncode:
        sys.exit(f"falsify {' '.join(args)} failed:\n{p.stderr[-3000:]}")
    return json.loads((out / "summary.json").read_text()), round(wall, 1)


def closed(work: Path, gains: Path) -> dict:
    from coopctl import falsify as fz, scenario as scn, study

    base = scn.load_scenario("peel_off_short")
    path = work / "one_axis.toml"
    path.write_text(ONE_AXIS.format(scenario=base.source, limit=1.0))
    s = fz.setup(base, study.load(path, base.n_arms), base.gains, "objective")
    grid = np.linspace(-6.0, 6.0, 49)
    v, _ = fz.score(s, np.concatenate([[[2.5]], grid[:, None]]), np.zeros(50, int))
    limit = float(np.exp(v[0]))  # J at u = 2.5 (score log(J / 1) there)
    inside = np.abs(grid) < 2.5
    nearest_ok = bool(np.all(v[1:][inside] < v[0]))
    path.write_text(ONE_AXIS.format(scenario=base.source, limit=limit))
    summ, wall = falsify(path, gains, work / "closed", "--restarts", "4")
    d = summ["design"]
    return {"limit": limit, "nearest_is_2_5": nearest_ok, "beta": d["beta"], "beta_closed_form": 2.5,
            "rel_error": d["beta"] / 2.5 - 1, "pf_form": d["pf_form"], "pf_closed_form": 0.5 * math.erfc(2.5 / math.sqrt(2)),
            "points": [p["beta"] for p in d["points"]], "rollouts": summ["methods"]["design"]["rollouts"], "wall_s": wall}


def robust(a, work: Path, gains: Path) -> dict:
    from coopctl import scenario as scn

    text = (ROOT / a.study).read_text()
    sc = re.search(r'(?m)^scenario\s*=\s*"([^"]+)"', text).group(1)
    for key, val in (("scenario", json.dumps(str(Path(scn.load_scenario(sc).source).resolve()))),
                     ("duration", repr(a.duration)), ("settle", repr(a.settle))):
        text = re.sub(rf"(?m)^{key}\s*=.*$", f"{key} = {val}", text, count=1)
    path = work / "study.toml"
    path.write_text(text)
    seed = ["--seed", str(a.seed), "--restarts", str(a.restarts)]
    worst, w_wall = falsify(path, gains, work / "worst", "--mode", "worst", "--methods", "gradient", "--budget",
                            str(a.worst_budget), *seed)
    cache = tempfile.mkdtemp()
    prob, p_wall = falsify(path, gains, work / "probable", *seed, cache=cache)
    _, warm_wall = falsify(path, gains, work / "probable_warm", *seed, cache=cache)
    g, d = worst["methods"]["gradient"], prob["design"]
    return {"dims": prob["dims"], "worst": {"norm_u": g["norm_z"], "score": g["best"], "stopped": g["stopped"],
                                            "rollouts": g["rollouts"], "reproduced_score": worst["worst"]["reproduced"]["score"],
                                            "wall_s": w_wall},
            "probable": {"beta": d["beta"], "pf_form": d["pf_form"], "pf_sorm": d["pf_sorm"], "points": [p["beta"] for p in d["points"]],
                         "score": prob["methods"]["design"]["best"], "stopped": prob["methods"]["design"]["stopped"],
                         "rollouts": prob["methods"]["design"]["rollouts"], "sorm_rollouts": d["sorm_rollouts"],
                         "reproduced_score": prob["worst"]["reproduced"]["score"], "direction_cosines": d["direction_cosines"][:8], "alignment": d["alignment"],
                         "search_s": prob["methods"]["design"]["seconds"], "wall_s": p_wall, "warm_wall_s": warm_wall},
            "ratio_norm": (math.inf if d["beta"] is None else d["beta"]) / g["norm_z"] if g["norm_z"] > 0 else None}


def rare(a, work: Path, gains: Path) -> dict:
    summ, wall = falsify(ROOT / a.rare, gains, work / "rare_falsify")
    d = summ["design"]
    env = os.environ | {"XDG_CACHE_HOME": tempfile.mkdtemp()}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "coopctl", "montecarlo", "--study", str(ROOT / a.rare), "--gains", str(gains),
                        "--estimator", "importance", "--center", "design", "--samples", str(a.rare_samples),
                        "--out", str(work / "rare_is")], capture_output=True, text=True, env=env)
    is_wall = time.perf_counter() - t0
    if p.returncode:
        sys.exit(f"montecarlo --center design failed:\n{p.stderr[-3000:]}")
    mc = json.loads((work / "rare_is" / "summary.json").read_text())
    f = mc["failures"]["any"]
    half = (f["ci95"][1] - f["ci95"][0]) / 2
    plain_n = f["p"] * (1 - f["p"]) * (1.96 / half) ** 2 if half > 0 else None  # Wald's n for the same half-width
    return {"design": {"beta": d["beta"], "pf_form": d["pf_form"], "pf_sorm": d["pf_sorm"], "points": [x["beta"] for x in d["points"]],
                       "rollouts": summ["methods"]["design"]["rollouts"], "sorm_rollouts": d["sorm_rollouts"],
                       "direction_cosines": d["direction_cosines"][:6], "stopped": d["stopped"], "wall_s": wall},
            "importance": {"samples": a.rare_samples, "p": f["p"], "ci95": f["ci95"], "ess": f["ess"], "count": f["count"],
                           "design_rollouts": mc["importance"]["design"]["rollouts"], "centres": len(mc["importance"]["shift"]),
                           "wall_s": round(is_wall, 1), "plain_samples_for_that_interval": plain_n},
            "plain_gpu": {"p": 0.000140, "ci95": [0.000129, 0.000152], "n": 4094304}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default="tuning/peel_off_robustness.toml")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--settle", type=float, default=0.5)
    ap.add_argument("--worst-budget", type=int, default=256)
    ap.add_argument("--restarts", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rare", default="tuning/peel_off_short_rare.toml")
    ap.add_argument("--rare-samples", type=int, default=20000)
    ap.add_argument("--skip", default="")
    ap.add_argument("--out")
    a = ap.parse_args()
    from coopctl import scenario as scn

    work = Path(tempfile.mkdtemp())
    gains = work / "gains.toml"
    g = scn.load_scenario("peel_off_short").gains  # the paper's (peel_off's are the same)
    gains.write_text("[gains]\n" + "".join(f"{k} = {[float(x) for x in v]}\n" for k, v in zip("MDK", g)))
    row = {"seed": a.seed, "restarts": a.restarts}
    for name, fn in (("closed", lambda: closed(work, gains)), ("robust", lambda: robust(a, work, gains)),
                     ("rare", lambda: rare(a, work, gains))):
        if name not in a.skip.split(","):
            row[name] = fn()
            print(json.dumps({name: row[name]}), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(row, indent=1) + "\n")


if __name__ == "__main__":
    main()
