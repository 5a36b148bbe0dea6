"""The tuners of `coopctl tune` against each other, each run to the end of its budget on the
same objective, bounds, stability margin, training seeds and device.

    python benchmarks/compare_tuners.py [--scenario peel_off_short] [--duration 5] [--seeds 4]
        [--eval-seeds 16] [--runs adam:100,cma:400,hybrid:100] [--starts 1] [--popsize 12]
        [--tag cpu] [--out-dir benchmarks/results] [--figures docs/figures]

`--runs` lists method:iterations (Adam or LM steps, or CMA-ES generations); `cma` with popsize 12
and sigma 0.3 is stock pycma (400 generations x 12 x 4 seeds = 19,200 rollouts; it passes
4,800 at generation 100). For each run it records the best training J so far against
rollouts and wall time (compile included: `tune.run` starts its clock before the first
call), then scores each best-so-far point on fresh seeds none of the tuners saw (one batch,
not counted). It writes `tuners_{tag}.json`, the figures `tuners_{tag}_rollouts.png` and
`tuners_{tag}_seconds.png`, and prints the rollouts and seconds each run took to reach
given fresh-seed objectives.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

import coopctl
from coopctl import tune

TARGETS = (10.0, 5.0, 4.0, 3.5, 3.0, 2.8, 2.66)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--eval-seeds", type=int, default=16)
    ap.add_argument("--runs", default="adam:100,cma:400,hybrid:100")
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--popsize", type=int, default=12)
    ap.add_argument("--lr", type=float, default=tune.Options().lr)
    ap.add_argument("--damping", type=float, default=tune.Options().damping)
    ap.add_argument("--trust", type=float, default=tune.Options().trust)
    ap.add_argument("--impl", default=None)
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--out-dir", default="benchmarks/results")
    ap.add_argument("--figures", default="docs/figures")
    a = ap.parse_args()

    sc = coopctl.load_scenario(a.scenario)
    sel = sc.params.plan.selection
    keys, fresh, _ = tune.seed_keys(0, a.seeds, a.eval_seeds)  # as `coopctl tune --seed 0`
    x0 = tune.flat(tune.encode(sc.gains, sel))
    b = tune.bounds(x0, sel, sc.config.dt)
    st = tune.Settings(duration=a.duration, impl=a.impl)
    train = tune.Problem(sc, keys, 1e3, st)
    score = tune.value_function(tune.Problem(sc, fresh, 1e3, st), strict=False)  # diverged fresh seeds left out
    j0_train, j0_fresh = (float(tune.value_function(p, strict=False)(tune.unflat(x0)))
                          for p in (train, tune.Problem(sc, fresh, 1e3, st)))
    print(f"{a.scenario}, {a.duration:g} s, {a.seeds} training seeds, {a.eval_seeds} fresh seeds, "
          f"{jax.devices()[0].device_kind}; start: train {j0_train:.3f}, fresh {j0_fresh:.3f}", flush=True)
    rows = []
    for spec in a.runs.split(","):
        method, steps = spec.split(":")
        opt = tune.Options(method=method, steps=int(steps), starts=a.starts, popsize=a.popsize, lr=a.lr,
                           damping=a.damping, trust=a.trust, ftol=0.0)  # every run to the end of its budget
        res = tune.run(train, b, x0, opt)
        h = res.history
        g = np.stack([np.stack(r.gains).reshape(-1) for r in h])
        x = np.log(np.where(g > 0, g, 1.0))  # K_t on force axes (0) is not a parameter
        uniq, inv = np.unique(x, axis=0, return_inverse=True)
        jf = np.asarray(score(tune.unflat(uniq)), float)[inv.reshape(-1)]
        name = f"{method} ({opt.starts} start{'s' * (opt.starts > 1)})" if method in ("adam", "lm") else \
            f"{method} (popsize {opt.popsize})" if method == "cma" else f"hybrid (popsize {opt.popsize}, {opt.starts} start)"
        row = dict(method=method, name=name, steps=int(steps), rollouts=[r.rollouts for r in h],
                   seconds=[r.seconds for r in h], train=[r.loss for r in h], fresh=jf.tolist(),
                   rejected=res.rejected, final_train=h[-1].loss, final_fresh=float(jf[-1]),
                   total_rollouts=res.rollouts, total_seconds=res.seconds,
                   margins=tune.margins(x[-1], sc.config.dt))
        rows.append(row)
        print(f"{name:<28} {res.rollouts:>7,} rollouts {res.seconds:>7.1f} s  train {h[-1].loss:.3f}  "
              f"fresh {jf[-1]:.3f}  rejected {res.rejected}", flush=True)
    print("\nrollouts / seconds to reach a fresh-seed J (best-so-far point):")
    print(f"{'run':<28}" + "".join(f"{t:>16g}" for t in TARGETS))
    for r in rows:
        cells = []
        for t in TARGETS:
            i = next((i for i, v in enumerate(r["fresh"]) if v <= t), None)
            cells.append("-" if i is None else f"{r['rollouts'][i]:,} / {r['seconds'][i]:.0f}s")
            r.setdefault("reach", {})[str(t)] = None if i is None else dict(rollouts=r["rollouts"][i], seconds=r["seconds"][i])
        print(f"{r['name']:<28}" + "".join(f"{c:>16}" for c in cells))
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"tuners_{a.tag}.json", "w") as f:
        json.dump(dict(args=vars(a), device=jax.devices()[0].device_kind, start_train=j0_train,
                       start_fresh=j0_fresh, rows=rows), f, indent=1)
    _figures(rows, j0_fresh, Path(a.figures), a.tag, f"{a.scenario}, {a.duration:g} s, {a.seeds} seeds, "
             f"{jax.devices()[0].device_kind}")


def _figures(rows, j0, folder, tag, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    for what in ("rollouts", "seconds"):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for r in rows:
            line, = ax.plot(r[what], r["train"], lw=1, ls="--", alpha=0.7)
            ax.plot(r[what], r["fresh"], lw=1.6, color=line.get_color(), label=r["name"])
        ax.axhline(j0, color="grey", lw=0.8, ls=":", label="start (fresh)")
        ax.set(xscale="log", yscale="log", xlabel=what + (" (compile included)" if what == "seconds" else ""),
               ylabel="best-so-far J (solid: fresh seeds, dashed: training)", title=title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(folder / f"tuners_{tag}_{what}.png", dpi=110)
        plt.close(fig)


if __name__ == "__main__":
    main()
