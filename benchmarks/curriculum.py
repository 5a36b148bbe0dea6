"""A horizon curriculum for the gradient tuner (issue 20: "measure each choice; keep what wins"):
Adam (`tune.run`, its defaults) on shorter horizons first, each stage starting where the last
ended, against the default (the final horizon only). Each plan runs in a fresh interpreter
(nothing compiled is shared between plans); its wall time counts every stage's compile.

    python benchmarks/curriculum.py [--scenario peel_off_short] [--seeds 4] [--eval-seeds 16]
        [--plans 5;1,5;2,5] [--stage-steps 20] [--tag cpu] [--out-dir benchmarks/results]

A plan lists horizons in seconds; every stage but the last takes `--stage-steps` steps, the
last runs to the tuner's stopping rule (at most 100 steps). Reported per plan: steps and
rollouts per stage, sample-seconds (rollouts x horizon), wall seconds, the final training J
and the J on fresh seeds at the last horizon. Writes `curriculum_{tag}.json`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def one(a, plan):
    import numpy as np

    import coopctl
    from coopctl import tune

    t0 = time.perf_counter()
    sc = coopctl.load_scenario(a.scenario)
    sel = sc.params.plan.selection
    keys, fresh, _ = tune.seed_keys(0, a.seeds, a.eval_seeds)  # as `coopctl tune --seed 0`
    x = x0 = tune.flat(tune.encode(sc.gains, sel))
    b = tune.bounds(x0, sel, sc.config.dt)
    stages = []
    for i, dur in enumerate(plan):
        last = i == len(plan) - 1
        opt = tune.Options(steps=100 if last else a.stage_steps, ftol=tune.Options().ftol if last else 0.0)
        s0 = time.perf_counter()
        res = tune.run(tune.Problem(sc, keys, 1e3, tune.Settings(duration=dur)), b, x, opt)
        x = res.x[int(np.argmin(res.j))]
        stages.append({"duration_s": dur, "steps": len(res.history), "rollouts": res.rollouts,
                       "sample_seconds": res.rollouts * dur, "train_j": float(np.min(res.j)),
                       "seconds": round(time.perf_counter() - s0, 2), "stopped": res.stopped})
    final = tune.Settings(duration=plan[-1])
    j_fresh = float(tune.value_function(tune.Problem(sc, fresh, 1e3, final), strict=False)(tune.unflat(x)))
    return {"plan": plan, "stages": stages, "wall_s": round(time.perf_counter() - t0, 2),
            "rollouts": sum(s["rollouts"] for s in stages), "sample_seconds": sum(s["sample_seconds"] for s in stages),
            "train_j": stages[-1]["train_j"], "fresh_j": j_fresh}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--eval-seeds", type=int, default=16)
    ap.add_argument("--plans", default="5;1,5;2,5")
    ap.add_argument("--stage-steps", type=int, default=20)
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--out-dir", default="benchmarks/results")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        print(json.dumps(one(a, [float(d) for d in a.one.split(",")])))
        return
    rows = []
    for p in a.plans.split(";"):
        args = [sys.executable, __file__, "--scenario", a.scenario, "--seeds", str(a.seeds), "--eval-seeds",
                str(a.eval_seeds), "--stage-steps", str(a.stage_steps), "--one", p]
        r = subprocess.run(args, capture_output=True, text=True)
        if r.returncode:
            sys.exit(f"plan {p} failed:\n{r.stderr[-3000:]}")
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    import jax

    dev = jax.devices()[0]
    doc = {"device": getattr(dev, "device_kind", dev.platform), "scenario": a.scenario, "seeds": a.seeds,
           "eval_seeds": a.eval_seeds, "stage_steps": a.stage_steps, "rows": rows}
    path = Path(a.out_dir) / f"curriculum_{a.tag}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
