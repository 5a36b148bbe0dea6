"""Gradient tuning against random search and CMA-ES at an equal budget of rollouts.

    pip install '.[bench]'
    python benchmarks/compare_tuners.py [--scenario peel_off_short] [--duration 5] [--seeds 4]
                                        [--budget 40] [--eval-seeds 16] [--out FILE.json]

Every method starts from (or around) the scenario's gains, searches the same log-gain space
(M_t, D_t on every axis, K_t on motion axes: 16 parameters), sees the same training seeds, and
may spend `budget x seeds` rollouts: `budget` Adam steps (one gradient over the seeds each),
`budget` random gain sets (log-uniform in [x/3, 3x]), or `budget` CMA-ES candidates. A
gradient costs more than a forward rollout, so wall time is reported beside the budget. Each
method's final gains are then scored on fresh seeds none of them saw.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import coopctl
from coopctl import engine, hic, loss, rollout, sweep, tune


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--budget", type=int, default=40)
    ap.add_argument("--eval-seeds", type=int, default=16)
    ap.add_argument("--popsize", type=int, default=8)
    ap.add_argument("--out")
    a = ap.parse_args()
    import cma

    sc = coopctl.load_scenario(a.scenario)
    sel = sc.params.plan.selection
    key = jax.random.key(0)
    keys = jax.random.split(key, a.seeds)
    fresh = jax.random.split(jax.random.fold_in(key, 99), a.eval_seeds)
    g0 = rollout.cast(sc.gains)
    theta0 = tune.encode(g0, sel)
    flat0, unravel = jax.flatten_util.ravel_pytree(theta0)
    active = np.concatenate([np.ones(12, bool), np.asarray(sel) > 0.5])

    def gains_of(x):
        full = np.asarray(flat0).copy()
        full[active] = x
        return jax.tree.map(np.asarray, tune.decode(unravel(jnp.asarray(full)), sel, g0))

    def score(g_batch, ks):
        """Objective (B,) of a batch of gains (B, 3, 6) over seeds ks."""
        g = hic.Gains(*np.moveaxis(np.asarray(g_batch), 1, 0))
        return np.asarray(engine.objective(sc, g, ks, duration=a.duration))

    stack = lambda gs: np.stack([np.stack(g) for g in gs])
    j0_train = float(score(stack([g0]), keys)[0])
    j0_fresh = float(score(stack([g0]), fresh)[0])
    results = {}

    # Gradient: Adam on log-gains, `budget` steps.
    t0 = time.perf_counter()
    pb = tune.Problem(sc, keys, settings=tune.Settings(duration=a.duration))
    theta, _, hist = tune.run(pb, theta0, a.budget, tune.optimizer(0.05, 1.0))
    g_grad = jax.tree.map(np.asarray, tune.decode(theta, sel, g0))
    results["gradient (Adam)"] = dict(gains=g_grad, wall=time.perf_counter() - t0, rollouts=a.budget * a.seeds)

    # Random search: `budget` log-uniform gain sets in [x/3, 3x], all at once.
    t0 = time.perf_counter()
    rs = sweep.default_ranges(sc.gains, sel)
    cand = sweep.design(sc.gains, rs, "random", a.budget, seed=1)
    j = score(cand, keys)
    best = int(np.nanargmin(j))
    results["random search"] = dict(gains=hic.Gains(*cand[best]), wall=time.perf_counter() - t0,
                                    rollouts=a.budget * a.seeds)

    # CMA-ES on the active log-gains, sigma 0.3 (a factor of about 1.35).
    t0 = time.perf_counter()
    es = cma.CMAEvolutionStrategy(np.asarray(flat0)[active], 0.3, {"popsize": a.popsize, "seed": 1, "verbose": -9})
    used, best_x, best_j = 0, np.asarray(flat0)[active], np.inf
    while used < a.budget:
        xs = es.ask()[: a.budget - used]
        js = score(stack([gains_of(x) for x in xs]), keys)
        js = np.where(np.isfinite(js), js, 1e9)
        if len(xs) == a.popsize:
            es.tell(xs, js.tolist())
        i = int(np.argmin(js))
        if js[i] < best_j:
            best_j, best_x = js[i], xs[i]
        used += len(xs)
    results["CMA-ES"] = dict(gains=gains_of(best_x), wall=time.perf_counter() - t0, rollouts=used * a.seeds)

    rows = []
    print(f"{a.scenario}, {a.duration:g} s, {a.seeds} training seeds, budget {a.budget} x {a.seeds} rollouts, "
          f"{a.eval_seeds} fresh seeds; start: train {j0_train:.3f}, fresh {j0_fresh:.3f}")
    print(f"{'method':<18} {'rollouts':>8} {'wall s':>8} {'J train':>9} {'J fresh':>9} {'fresh vs start':>15}")
    for name, r in results.items():
        jt = float(score(stack([r["gains"]]), keys)[0])
        jf = float(score(stack([r["gains"]]), fresh)[0])
        rows.append(dict(method=name, rollouts=r["rollouts"], wall_s=r["wall"], train=jt, fresh=jf,
                         gains={k: np.asarray(v).tolist() for k, v in hic.Gains(*r["gains"])._asdict().items()}))
        print(f"{name:<18} {r['rollouts']:>8} {r['wall']:>8.1f} {jt:>9.3f} {jf:>9.3f} {100 * (jf - j0_fresh) / j0_fresh:>+14.1f}%")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(args=vars(a), start_train=j0_train, start_fresh=j0_fresh, rows=rows,
                           device=jax.devices()[0].device_kind), f, indent=2)


if __name__ == "__main__":
    main()
