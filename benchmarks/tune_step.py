"""One tuning step of `coopctl tune` (value and gradient of the objective over the training
seeds, on the driver `tune` picks), timed after its compile, and the trace and compile
themselves. With `--compare N`: N alternating pairs of the tuner's program (XLA's default
options for one plant) and the same with the CPU's fusion emitters off (what a gradient through
per-sample plants uses, `kernel.plant_gradient_options`), each in a fresh interpreter (nothing
traced or compiled is shared; this CPU is shared, so one pair says little).

    python benchmarks/tune_step.py [--scenario peel_off] [--duration 20] [--seeds 16] [--grad reverse]
        [--impl auto] [--compare N]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


def one(a):
    import jax

    import coopctl
    from coopctl import kernel, rollout, tune

    sc = coopctl.load_scenario(a.scenario)
    keys = jax.random.split(jax.random.key(0), a.seeds)
    st = tune.Settings(duration=a.duration, grad=a.grad, impl=a.impl)
    problem = tune.Problem(sc, keys, settings=st)
    theta = tune.encode(rollout.cast(sc.gains), sc.params.plan.selection)
    fn = tune.step_function(problem)
    if a.options == "fusion emitters off":
        fn = jax.jit(fn.__wrapped__, compiler_options=kernel.plant_gradient_options() or None)
    t0 = time.perf_counter()
    lowered = fn.lower(theta)
    t1 = time.perf_counter()
    f = lowered.compile()
    t2 = time.perf_counter()
    times = []
    for _ in range(a.repeats):
        t3 = time.perf_counter()
        jax.block_until_ready(f(theta))
        times.append(time.perf_counter() - t3)
    dev = jax.devices()[0]
    return {"device": getattr(dev, "device_kind", dev.platform), "options": a.options, "driver": st.driver(),
            "grad": a.grad, "duration_s": a.duration, "seeds": a.seeds, "trace_s": round(t1 - t0, 2),
            "compile_s": round(t2 - t1, 2), "step_s": [round(t, 3) for t in times]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--grad", default="reverse")
    ap.add_argument("--impl", default="auto")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="N alternating pairs: the tuner's program, then with the fusion emitters off, each in its own interpreter")
    ap.add_argument("--options", default="tune", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if not a.compare:
        print(json.dumps(one(a)))
        return
    for name in ("tune", "fusion emitters off") * a.compare:
        args = [sys.executable, __file__, "--scenario", a.scenario, "--duration", str(a.duration), "--seeds", str(a.seeds),
                "--grad", a.grad, "--impl", a.impl, "--repeats", str(a.repeats), "--options", name]
        p = subprocess.run(args, capture_output=True, text=True)
        if p.returncode:
            sys.exit(f"{name} failed:\n{p.stderr[-3000:]}")
        print(p.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
