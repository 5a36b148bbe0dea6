"""Time and peak memory of each gradient mode of the tuning objective.

    python benchmarks/grad_modes.py [--seeds 16] [--horizons 1000,4000] [--out FILE.json]

For each horizon T (steps) and mode it prints compile time, the time of one gradient (after
compilation), and XLA's peak temporary memory for the compiled program (memory_analysis),
per sample. Reverse mode on the XLA driver keeps each step's carry and recomputes the step;
`--impl pallas` (GPU) times the Pallas custom VJP instead.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

import coopctl
from coopctl import rollout, tune

MODES = [
    ("reverse", dict(grad="reverse")),
    ("forward", dict(grad="forward")),
    ("truncated (window 250)", dict(grad="truncated", window=250)),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--horizons", default="1000,4000")
    ap.add_argument("--impl", default="xla", choices=["xla", "pallas"])
    ap.add_argument("--out")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    keys = jax.random.split(jax.random.key(0), a.seeds)
    theta = tune.encode(rollout.cast(sc.gains), sc.params.plan.selection)
    rows = []
    print(f"device: {jax.devices()[0].device_kind}, {a.seeds} seeds, scenario {a.scenario}")
    print(f"{'T':>6} {'mode':<26} {'compile s':>9} {'grad s':>8} {'peak MiB':>9} {'KiB/sample':>10}")
    for t in (int(x) for x in a.horizons.split(",")):
        for name, kw in MODES:
            st = tune.Settings(duration=t * sc.config.dt, impl=a.impl, **kw)
            fn = tune.step_function(tune.Problem(sc, keys, 1e3, st))
            t0 = time.perf_counter()
            comp = fn.lower(theta).compile()
            t_comp = time.perf_counter() - t0
            mem = comp.memory_analysis()
            peak = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) if mem else float("nan")
            jax.block_until_ready(comp(theta))
            t0 = time.perf_counter()
            jax.block_until_ready(comp(theta))
            t_run = time.perf_counter() - t0
            rows.append(dict(T=t, mode=name, impl=st.driver(), compile_s=t_comp, grad_s=t_run, peak_bytes=peak, seeds=a.seeds,
                             device=jax.devices()[0].device_kind))
            print(f"{t:>6} {name:<26} {t_comp:>9.1f} {t_run:>8.3f} {peak / 2**20:>9.1f} {peak / a.seeds / 1024:>10.1f}", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
