"""What one derivative costs against one forward, on one device: the forward of B samples (the
default driver and XLA), the reverse- and forward-mode gradients (`tune.step_function`, the
default driver: on a GPU the Pallas custom VJP, and one tangent a kernel lane) of 1 start and of
`--starts` starts on the same seeds, and `lsq.derivatives` (J, gradient and Gauss-Newton matrix by forward-mode sensitivities, XLA), each
compiled once (first call: trace and compile, timed) and then timed warm (median of `--repeats`).

    python benchmarks/lsq_cost.py [--scenario peel_off_short] [--duration 5] [--batch 4,48] [--repeats 5]
        [--starts 64] [--skip lsq_derivatives,...] [--out FILE]

Prints one JSON line per (what, B) and, with `--out`, writes them all (refusing a file that exists).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

import coopctl
from coopctl import engine, lsq, rollout, tune


def timed(f, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(f())
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        warm.append(time.perf_counter() - t0)
    return first, float(np.median(warm))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--batch", default="4,48")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--starts", type=int, default=64)
    ap.add_argument("--skip", default="", help="cases left out, comma-separated")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.out and Path(a.out).exists():
        sys.exit(f"{a.out} exists: a benchmark never overwrites")
    sc = coopctl.load_scenario(a.scenario)
    sel = sc.params.plan.selection
    x0 = tune.flat(tune.encode(sc.gains, sel))
    active = tune.bounds(x0, sel, sc.config.dt).active
    n = rollout.n_steps_of(sc, a.duration)
    device = jax.devices()[0].device_kind
    rows = []
    for b in (int(v) for v in a.batch.split(",")):
        keys = jax.random.split(jax.random.key(0), b)
        g1 = tune.decode(tune.unflat(x0[None]), sel, rollout.cast(sc.gains))
        gb = tune.decode(tune.unflat(np.repeat(x0[None], max(1, b // 4), 0)), sel, rollout.cast(sc.gains))
        prob = tune.Problem(sc, keys, None, tune.Settings(duration=a.duration))
        step = tune.step_function(prob)
        fwd = tune.step_function(tune.Problem(sc, keys, None, tune.Settings(duration=a.duration, grad="forward")))
        many = tune.unflat(np.repeat(x0[None], a.starts, 0))
        cases = {
            "forward_default": lambda: engine.metrics(sc, g1, keys, duration=a.duration).objective,
            "forward_xla": lambda: engine.metrics(sc, g1, keys, duration=a.duration, impl="xla").objective,
            "reverse_gradient": lambda: step(tune.unflat(x0[None]))[1],
            "forward_gradient": lambda: fwd(tune.unflat(x0[None]))[1],
            f"reverse_gradient_{a.starts}_starts": lambda: step(many)[1],
            f"forward_gradient_{a.starts}_starts": lambda: fwd(many)[1],
            "lsq_derivatives": lambda: lsq.derivatives(sc, g1, keys, active, duration=a.duration)[2],
        }
        if b > 4:  # a CMA-ES generation's forward: b / 4 gain sets on 4 seeds
            cases["forward_default_generation"] = lambda: engine.metrics(sc, gb, keys[:4], duration=a.duration).objective
        base = None
        for what, f in cases.items():
            if what in a.skip.split(","):
                continue
            first, warm = timed(f, a.repeats)
            base = warm if what == "forward_default" else base
            row = dict(device=device, what=what, batch=b, steps=n, first_call_s=round(first, 3), warm_s=round(warm, 5),
                       per_forward=round(warm / base, 2), directions=int(active.sum()))
            rows.append(row)
            print(json.dumps(row), flush=True)
    if a.out:
        Path(a.out).write_text("\n".join(json.dumps(r) for r in rows) + "\n")


if __name__ == "__main__":
    main()
