"""One tuning step of `coopctl tune` (value and gradient of the objective over the training
seeds, on the driver `tune` picks), timed after its compile, and the trace and compile
themselves, with the process's CPU time. With `--compare N`: N alternating rounds of the tuner's
program ("tune": XLA's default options for one plant) and each variant of `--against` ("fusion
emitters off", "llvm opt 1", "llvm opt 0", "small batch": the emitters off and LLVM opt 1), each
in a fresh interpreter (nothing traced or compiled is shared; this CPU is shared, so one round
says little). With `--same-process N`: the
same variants compiled in one interpreter, then N calls of each, alternating.

    python benchmarks/tune_step.py [--scenario peel_off] [--duration 20] [--seeds 16] [--grad reverse]
        [--impl auto] [--compare N | --same-process N] [--against "fusion emitters off",...]
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import time


OPTIONS = {  # the variants `--compare` and `--same-process` run against the tuner's program ("tune")
    "fusion emitters off": lambda: importlib.import_module("coopctl.policy").plant_gradient_options(),
    "small batch": lambda: {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1},
    "llvm opt 1": lambda: {"xla_backend_optimization_level": 1},
    "llvm opt 0": lambda: {"xla_backend_optimization_level": 0},
}


def _setup(a):
    """(settings, the scenario's start gains as a Theta, the tuner's jitted step)."""
    import jax

    import coopctl
    from coopctl import rollout, tune
    from coopctl.errors import ConfigError

    try:  # a scenario or setting coopctl refuses: its message, not a traceback
        sc = coopctl.load_scenario(a.scenario)
        st = tune.Settings(duration=a.duration, grad=a.grad, impl=a.impl)
        problem = tune.Problem(sc, jax.random.split(jax.random.key(0), a.seeds), settings=st)
        step = tune.step_function(problem)
    except ConfigError as e:
        sys.exit(str(e))
    return st, tune.encode(rollout.cast(sc.gains), sc.params.plan.selection), step


def one(a):
    import jax

    st, theta, fn = _setup(a)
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


def same_process(a, names):
    """Step seconds of "tune" and the variants in one interpreter, their calls alternating (less
    noise than runs in separate interpreters on a shared CPU). Each one's CPU seconds are its
    lower and compile; "tune" goes first, so its seconds include the whole trace, which the later
    variants partly reuse: compare their steps, not their compiles."""
    import statistics

    import jax

    _, theta, base = _setup(a)
    fns = {"tune": base} | {n: jax.jit(base.__wrapped__, compiler_options=OPTIONS[n]() or None) for n in names}
    compiled, cpu = {}, {}
    for n, fn in fns.items():
        c0 = time.process_time()
        compiled[n] = fn.lower(theta).compile()
        cpu[n] = round(time.process_time() - c0, 2)
        jax.block_until_ready(compiled[n](theta))
    times = {n: [] for n in fns}
    for _ in range(a.same_process):
        for n, f in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(theta))
            times[n].append(time.perf_counter() - t0)
    for n in fns:
        print(json.dumps({"options": n, "seeds": a.seeds, "duration_s": a.duration, "lower_and_compile_cpu_s": cpu[n],
                          "step_median_s": round(statistics.median(times[n]), 4), "step_min_s": round(min(times[n]), 4),
                          "calls": a.same_process}), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--grad", default="reverse")
    ap.add_argument("--impl", default="auto")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls after the compile (not used by --same-process)")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--compare", type=int, default=0, metavar="N",
                    help="N alternating rounds: the tuner's program, then each --against variant, each in its own interpreter")
    ap.add_argument("--against", default=None, help="comma-separated variants for --compare or --same-process, run beside \"tune\" (XLA's "
                    f"defaults, as tune compiles): {', '.join(OPTIONS)}; default: fusion emitters off")
    ap.add_argument("--options", default="tune", help=argparse.SUPPRESS)
    how.add_argument("--same-process", type=int, default=0, metavar="N",
                    help="compile the tuner's program and each --against variant in this interpreter, then alternate N calls of each")
    a = ap.parse_args()
    if a.compare < 0 or a.same_process < 0 or a.repeats < 1:
        ap.error("--compare and --same-process take N >= 0 (0: off), --repeats N >= 1")
    if a.options not in ("tune", *OPTIONS):
        ap.error(f"--options: expected tune or one of {list(OPTIONS)}")
    if a.seeds < 1 or not a.duration > 0:
        ap.error("--seeds takes N >= 1 and --duration seconds > 0")
    if a.against is not None and not (a.compare or a.same_process):
        ap.error("--against needs --compare N or --same-process N")
    names = list(dict.fromkeys(n.strip() for n in (a.against or "fusion emitters off").split(",") if n.strip()))
    if not names:
        ap.error(f"--against: no names given; expected names from {list(OPTIONS)}")
    if unknown := [n for n in names if n not in OPTIONS]:
        ap.error(f"--against: unknown {unknown}; expected names from {list(OPTIONS)}")
    if not a.compare and not a.same_process:
        print(json.dumps(one(a)))
        return
    if a.same_process:
        return same_process(a, names)
    for name in ("tune", *names) * a.compare:
        args = [sys.executable, __file__, "--scenario", a.scenario, "--duration", str(a.duration), "--seeds", str(a.seeds),
                "--grad", a.grad, "--impl", a.impl, "--repeats", str(a.repeats), "--options", name]
        p = subprocess.run(args, capture_output=True, text=True)
        if p.returncode:
            sys.exit(f"{name} failed:\n{p.stderr[-3000:]}")
        print(p.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
