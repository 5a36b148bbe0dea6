"""The compile and step time of tune's gradient program (`problem.step_function`, XLA driver)
for a `time:K` gain schedule against its knots K (K = 1: constant gains), on `peel_off_short`.

    python benchmarks/schedule_compile.py [--duration 1] [--seeds 2] [--knots 1,8,32]

Each row: K, the seconds of `lower().compile()`, of the first call and of a second call, and
J and the gradient's norm at the tiled start (the paper's gains in every knot), as JSON lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

import coopctl
from coopctl import gainsched, problem as pb, tune


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--knots", default="1,8,32")
    a = ap.parse_args()
    sc0 = coopctl.load_scenario("peel_off_short")
    sel = sc0.params.plan.selection
    for k in (int(x) for x in a.knots.split(",")):
        g = sc0.gains if k == 1 else gainsched.tile(sc0.gains, "time", k, 4, a.duration, gainsched.TAU)
        sc = dataclasses.replace(sc0, gains=g)
        keys = jax.random.split(jax.random.key(0), a.seeds)
        prob = pb.Problem(sc, keys, np.broadcast_to(1e3, (6,)), pb.Settings(duration=a.duration, impl="xla"), None, None)
        th = pb.Theta(*(np.asarray(x)[None] for x in tune.encode(g, sel)))
        f = pb.step_function(prob)
        t0 = time.perf_counter()
        c = f.lower(th).compile()
        t1 = time.perf_counter()
        jax.block_until_ready(c(th))
        t2 = time.perf_counter()
        r = jax.block_until_ready(c(th))
        t3 = time.perf_counter()
        print(json.dumps({"knots": k, "compile_s": round(t1 - t0, 2), "first_s": round(t2 - t1, 3),
                          "step_s": round(t3 - t2, 3), "j": float(np.asarray(r[0])[0]),
                          "grad_norm": float(np.sqrt(sum(np.sum(np.asarray(x) ** 2) for x in r[1]))),
                          "device": jax.devices()[0].device_kind}), flush=True)


if __name__ == "__main__":
    main()
