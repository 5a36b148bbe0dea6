"""The drivers against each other, on whatever device JAX has:

    python benchmarks/kernel_check.py [--batch 1024] [--steps 2000] [--impls pallas,xla-const,pallas-const]

Per-sample metrics of `kernel.metrics` (impl xla and pallas, the scene traced or compiled in
with `-const`) against the XLA driver with the scene traced, same gains and noise keys;
prints the largest relative difference of each metric and whether any sample diverged. (The
model itself is checked against an independent float64 NumPy loop in tests/test_reference.py.)
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

import coopctl
from coopctl import hic, kernel, loss, rollout


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--impls", default="pallas,xla-const,pallas-const")
    ap.add_argument("--block", type=int, default=128)
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    params = rollout.cast(sc.params)
    g = np.stack([np.asarray(x) for x in sc.gains])
    gb = np.repeat(g[None], a.batch, 0) * np.exp(np.random.default_rng(0).normal(0, 0.1, (a.batch, 3, 6)))
    gains = rollout.cast(hic.Gains(*np.moveaxis(gb, 1, 0)))
    keys = jax.random.split(jax.random.key(0), a.batch)
    w = loss.default_weights(sc)
    ref = kernel.metrics(sc.config, sc.plant, params, gains, keys, w, a.steps, impl="xla")
    out = {"device": str(jax.devices()[0].device_kind), "batch": a.batch, "steps": a.steps}
    for impl in a.impls.split(","):
        p = kernel.Const(sc.params, w) if impl.endswith("-const") else params
        m = kernel.metrics(sc.config, sc.plant, p, gains, keys, w, a.steps, impl=impl.removesuffix("-const"), block=a.block)
        rel = {}
        for f in ("objective", "rms_force", "rms_depth", "internal_max"):
            x, y = np.asarray(getattr(m, f), float), np.asarray(getattr(ref, f), float)
            rel[f] = float(np.max(np.abs(x - y) / np.maximum(np.abs(y), 1e-12)))
        rel["diverged_differs"] = int(np.sum(np.asarray(m.diverged) != np.asarray(ref.diverged)))
        out[impl] = rel
    print(json.dumps(out))


if __name__ == "__main__":
    main()
