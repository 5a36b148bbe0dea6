"""One tuning step of `coopctl tune` (value and gradient of the objective over the training
seeds, on the driver `tune` picks), timed after its compile, and the compile itself: with the
tuner's XLA options (`kernel.gradient_options`) and, with `--compare`, with XLA's defaults first.

    python benchmarks/tune_step.py [--duration 20] [--seeds 16] [--grad reverse] [--impl auto] [--compare]
"""

from __future__ import annotations

import argparse
import json
import time

import jax

import coopctl
from coopctl import rollout, tune


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--grad", default="reverse")
    ap.add_argument("--impl", default="auto")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", action="store_true", help="also compile and time with XLA's default options")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    keys = jax.random.split(jax.random.key(0), a.seeds)
    st = tune.Settings(duration=a.duration, grad=a.grad, impl=a.impl)
    problem = tune.Problem(sc, keys, settings=st)
    theta = tune.encode(rollout.cast(sc.gains), sc.params.plan.selection)
    tuned = tune.step_function(problem)
    dev = jax.devices()[0]
    for name, fn in ([("xla defaults", jax.jit(tuned.__wrapped__))] if a.compare else []) + [("tune", tuned)]:
        t0 = time.perf_counter()
        f = fn.lower(theta).compile()
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(theta))
            times.append(time.perf_counter() - t0)
        print(json.dumps({"device": getattr(dev, "device_kind", dev.platform), "options": name, "driver": st.driver(),
                          "grad": a.grad, "duration_s": a.duration, "seeds": a.seeds, "compile_s": round(compile_s, 2),
                          "step_s": [round(t, 3) for t in times]}))


if __name__ == "__main__":
    main()
