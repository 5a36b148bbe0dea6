"""Do the two time loops agree bit for bit? `rollout.run` (the log that `simulate` writes) and
`kernel.run` (the metrics every other command reads) step the same `rollout.step` from the same
state, noise key and gains; this prints the largest difference between their final states.

    python benchmarks/one_loop_bits.py [--scenario peel_off_short] [--steps 300] [--seed 3]

A nonzero difference means that merging the two loops into one (issue 36's "one solve") moves
the last bits of one of the two outputs, whichever loop the merge keeps: XLA fuses the step with
what each loop adds (the guard and the RMS sums, or the log row) and rounds differently.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from coopctl import engine, kernel, load_scenario, rollout
from coopctl import linalg as la


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    sc = load_scenario(a.scenario)
    key, known, g = jax.random.key(a.seed), rollout.Known(sc.params), rollout.cast(sc.gains)
    logged, _ = rollout._run(sc.config, sc.plant, known, None, g, key, rollout.initial_state(sc), a.steps, 1)
    w = tuple(float(x) for x in engine.weights_of(sc))

    @jax.jit
    def metric_loop(key):
        carry = kernel.start(sc.plant, known.p, rollout.float_dtype())
        return kernel.run(sc.config, sc.plant, known.p, tuple(la.split(x, "v") for x in g), w, key, carry, a.steps)[0]

    diff = [float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
            for x, y in zip(jax.tree.leaves(logged), jax.tree.leaves(metric_loop(key)))]
    print(json.dumps({"scenario": a.scenario, "steps": a.steps, "dtype": str(rollout.float_dtype()),
                      "leaves": len(diff), "leaves_differing": sum(d > 0 for d in diff), "max_abs_diff": max(diff)}))


if __name__ == "__main__":
    main()
