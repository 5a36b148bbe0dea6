"""Does a tuning run ever end in NaN? K independent Adam runs in one batch, each from a random
start and with its own step size, up to `--lr-factor` times the default.

    python benchmarks/no_nan.py [--runs 20] [--steps 40] [--lr-factor 10] [--scenario peel_off_short]
        [--duration 5] [--seeds 4] [--method adam|lm] [--out FILE.json]

`--method lm`: K Levenberg-Marquardt starts in one batch (`tune.run`, the default damping, trust
times `--lr-factor`), the same starts; it prints each start's final J and whether any J it kept
was not finite.

Run k starts at a point of a scrambled Sobol design over a factor 3 about the scenario's gains
(k = 0: the gains themselves) with step size lr_k, geometrically spaced from the default to
`--lr-factor` times it (lr_max twice that). Each start keeps its own step control
(`tune.adam_step`), so the runs do not interact. It prints, per run, its step size, final
training J, accepted and rejected steps, and whether any recorded J was not finite.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

import coopctl
from coopctl import tune


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="peel_off_short")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr-factor", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--method", default="adam", choices=["adam", "lm"])
    ap.add_argument("--out")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    sel = sc.params.plan.selection
    keys = jax.random.split(jax.random.key(0), a.seeds)
    x0 = tune.flat(tune.encode(sc.gains, sel))
    b = tune.bounds(x0, sel, sc.config.dt)
    pb = tune.Problem(sc, keys, 1e3, tune.Settings(duration=a.duration))
    opt = tune.Options()
    if a.method == "lm":
        return _lm(a, sc, pb, b, x0, opt)
    lr = opt.lr * np.geomspace(1.0, a.lr_factor, a.runs)
    vg = tune._vg(pb)
    t0 = time.perf_counter()
    st = tune.adam_init(pb, b, tune.starts(b, x0, a.runs, 3.0, a.seed), opt.lr, opt.clip, vg)._replace(lr=lr.copy())
    js = [st.j]
    for _ in range(a.steps):
        st = tune.adam_step(b, st, vg, clip=opt.clip, lr_max=2 * lr, tol=opt.tol)
        js.append(st.j)
    js = np.stack(js)
    bad = ~np.isfinite(js)
    print(f"{a.runs} runs x {a.steps} steps in {time.perf_counter() - t0:.0f} s, {jax.devices()[0].device_kind}")
    print(f"{'run':>4} {'lr':>7} {'J start':>9} {'J end':>9} {'accepted':>9} {'rejected':>9} {'non-finite J':>13}")
    for k in range(a.runs):
        print(f"{k:>4} {lr[k]:>7.3f} {js[0, k]:>9.3f} {js[-1, k]:>9.3f} {st.accepted[k]:>9} {st.rejected[k]:>9} "
              f"{int(bad[:, k].sum()):>13}")
    print(f"runs ending in NaN: {int(bad[-1].sum())} of {a.runs}; any non-finite J kept: {int(bad.any())}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(args=vars(a), device=jax.devices()[0].device_kind, lr=lr.tolist(), j=js.tolist(),
                           accepted=st.accepted.tolist(), rejected=st.rejected.tolist(),
                           margins=[tune.margins(x, sc.config.dt) for x in st.x]), f, indent=1)


def _lm(a, sc, pb, b, x0, opt):
    t0 = time.perf_counter()
    trust = opt.trust * a.lr_factor
    res = tune.run(pb, b, x0, opt._replace(method="lm", starts=a.runs, steps=a.steps, ftol=0.0, trust=trust, spread=3.0,
                                           seed=a.seed))  # the same Sobol starts as Adam's runs
    print(f"{a.runs} lm starts x {a.steps} steps (trust {trust:g}) in {time.perf_counter() - t0:.0f} s, "
          f"{jax.devices()[0].device_kind}; best J per step finite: {all(np.isfinite(r.loss) for r in res.history)}")
    for k, j in enumerate(res.j):
        print(f"{k:>4} J end {j:>9.3f}")
    print(f"starts ending in NaN: {int((~np.isfinite(res.j)).sum())} of {a.runs}; rejected {res.rejected}, "
          f"accepted {res.accepted}")


if __name__ == "__main__":
    main()
