"""The reverse-mode gradient through per-sample plants (falsification's ascent step; robust
tuning's gradient is the same kind of program) compiled with XLA's default CPU options and with
those of `policy.plant_gradient_options`: compile seconds and seconds a call, side by side.

    python benchmarks/plant_gradient.py [--study tuning/peel_off_robustness.toml]
        [--scenario peel_off_short] [--duration 1] [--restarts 16] [--calls 2] [--limit 1200]

Every perturbation of the study is searched; its duration and settle are replaced by
`--duration` and a tenth of it. Each option set runs in a fresh interpreter (no compilation
cache), stopped after `--limit` seconds. Writes `benchmarks/results/plant_gradient_{platform}.json`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

OPTIONS = {"default": {}, "fusion_emitters_off": {"xla_cpu_use_fusion_emitters": False}}


def one(a, options):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from coopctl import falsify as fz, scenario as scn, study

    sc = scn.load_scenario(a.scenario)
    st = study.load(a.study, sc.n_arms)._replace(duration=a.duration, settle=a.duration / 10)
    s = fz.setup(sc, st, sc.gains, "any")
    y = jnp.asarray(np.random.default_rng(0).normal(size=(a.restarts, s.dim)) * 0.3, jnp.float32)
    seeds = jnp.arange(a.restarts, dtype=jnp.int32)
    lowered = jax.jit(fz._ascent_step, static_argnames=fz._STATIC[:-1]).lower(
        s.cfg, s.plant, s.draws, s.n_steps, s.skip, s.params, s.gains, s.weights, s.limits, s.target, y, seeds)
    t0 = time.perf_counter()
    c = lowered.compile(compiler_options=options)
    row = {"compile_s": round(time.perf_counter() - t0, 1), "calls_s": [], "dim": s.dim, "steps": s.n_steps}
    print(json.dumps(row), flush=True)
    for _ in range(a.calls):
        t0 = time.perf_counter()
        v, g, _ = jax.block_until_ready(c(s.plant, s.gains, s.weights, y, seeds))
        row["calls_s"].append(round(time.perf_counter() - t0, 3))
        print(json.dumps(row), flush=True)
    row["grad_abs_sum"] = float(np.abs(np.asarray(g, np.float64)).sum())
    row["platform"] = jax.default_backend()
    print(json.dumps(row), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default=str(Path(__file__).parents[1] / "tuning" / "peel_off_robustness.toml"))
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--restarts", type=int, default=16)
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--limit", type=float, default=1200)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one is not None:
        return one(a, json.loads(a.one))
    base = [sys.executable, __file__, "--study", a.study, "--scenario", a.scenario, "--duration", str(a.duration),
            "--restarts", str(a.restarts), "--calls", str(a.calls)]
    rows = {}
    for name, opts in OPTIONS.items():
        t0 = time.perf_counter()
        try:
            p = subprocess.run(base + ["--one", json.dumps(opts)], capture_output=True, text=True, timeout=a.limit)
            out, done = p.stdout, p.returncode == 0
        except subprocess.TimeoutExpired as e:
            out, done = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or ""), False
        last = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
        rows[name] = {"options": opts, **(last[-1] if last else {}), "finished": done,
                      "wall_s": round(time.perf_counter() - t0, 1)}
        print(name, json.dumps(rows[name]), flush=True)
    platform = next((r["platform"] for r in rows.values() if "platform" in r), "cpu")
    path = Path(__file__).parent / "results" / f"plant_gradient_{platform}.json"
    path.write_text(json.dumps({"command": " ".join(["python", "benchmarks/plant_gradient.py", *sys.argv[1:]]),
                                "study": a.study, "scenario": a.scenario, "duration": a.duration,
                                "restarts": a.restarts, "limit_s": a.limit, "rows": rows}, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
