"""One tuning step of `coopctl tune` (value and gradient of the objective over the training
seeds, on the driver `tune` picks), timed after its compile, and the trace and compile
themselves, with the process's CPU time. With `--compare N`: N alternating rounds of the tuner's
program ("tune": `kernel.gradient_options`) and each variant of `--against` (XLA's "defaults",
"fusion emitters off", "llvm opt 1", ...), each in a fresh interpreter (nothing traced or
compiled is shared; this CPU is shared, so one round says little).

    python benchmarks/tune_step.py [--scenario peel_off] [--duration 20] [--seeds 16] [--grad reverse]
        [--impl auto] [--compare N] [--against defaults,...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


OPTIONS = {  # the variants `--compare` runs against the tuner's program ("tune")
    "defaults": lambda: {},  # XLA's default options
    "fusion emitters off": lambda: {"xla_cpu_use_fusion_emitters": False},
    "llvm opt 1": lambda: {"xla_backend_optimization_level": 1},
    "llvm opt 0": lambda: {"xla_backend_optimization_level": 0},
}


def one(a):
    import jax

    import coopctl
    from coopctl import rollout, tune

    sc = coopctl.load_scenario(a.scenario)
    keys = jax.random.split(jax.random.key(0), a.seeds)
    st = tune.Settings(duration=a.duration, grad=a.grad, impl=a.impl)
    problem = tune.Problem(sc, keys, settings=st)
    theta = tune.encode(rollout.cast(sc.gains), sc.params.plan.selection)
    fn = tune.step_function(problem)
    if a.options != "tune":
        fn = jax.jit(fn.__wrapped__, compiler_options=OPTIONS[a.options]() or None)
    c0, t0 = time.process_time(), time.perf_counter()
    lowered = fn.lower(theta)
    c1, t1 = time.process_time(), time.perf_counter()
    f = lowered.compile()
    c2, t2 = time.process_time(), time.perf_counter()
    times = []
    for _ in range(a.repeats):
        t3 = time.perf_counter()
        jax.block_until_ready(f(theta))
        times.append(time.perf_counter() - t3)
    dev = jax.devices()[0]
    return {"device": getattr(dev, "device_kind", dev.platform), "options": a.options, "driver": st.driver(),
            "grad": a.grad, "duration_s": a.duration, "seeds": a.seeds, "trace_s": round(t1 - t0, 2), "trace_cpu_s": round(c1 - c0, 2),
            "compile_s": round(t2 - t1, 2), "compile_cpu_s": round(c2 - c1, 2), "step_s": [round(t, 3) for t in times]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--grad", default="reverse")
    ap.add_argument("--impl", default="auto")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="N alternating rounds: the tuner's program, then each --against variant, each in its own interpreter")
    ap.add_argument("--against", default="defaults", help=f"comma-separated variants for --compare: {', '.join(OPTIONS)}")
    ap.add_argument("--options", default="tune", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if not a.compare:
        print(json.dumps(one(a)))
        return
    for name in ("tune", *a.against.split(",")) * a.compare:
        args = [sys.executable, __file__, "--scenario", a.scenario, "--duration", str(a.duration), "--seeds", str(a.seeds),
                "--grad", a.grad, "--impl", a.impl, "--repeats", str(a.repeats), "--options", name]
        p = subprocess.run(args, capture_output=True, text=True)
        if p.returncode:
            sys.exit(f"{name} failed:\n{p.stderr[-3000:]}")
        print(p.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
