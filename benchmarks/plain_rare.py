"""Plain Monte Carlo of a study's objective J against one limit, on many samples, through the
engine `coopctl montecarlo` runs (`montecarlo.run_blocks`): the check of an importance-sampling
estimate of a rare event (benchmarks/README.md, "Robust tuning, falsification, rare failures").

    python benchmarks/plain_rare.py [--study tuning/peel_off_short_rare.toml] [--samples 4194304]
        [--limit 296.0 | --choose K] [--skip 100000] [--chunk 262144] [--impl auto] [--out FILE.json]

Samples 0..`--skip` - 1 chose the limit, so the estimate (Wilson 95 %) is over the rest; the
count among the first `--skip` is printed too. `--choose K` sets the limit itself from those
samples: halfway between their K-th and (K+1)-th largest J, rounded to 1e-3 (the 2.7e-6 event of
benchmarks/README.md: `--samples 33554432 --skip 2097152 --choose 8`, limit 346.043). The scenario's gains; a diverged sample fails.
Writes FILE.json and, beside it, the per-sample J (float32, +inf where diverged) as FILE_j.npz;
refuses to start if either exists.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

from coopctl import montecarlo as mc, policy, scenario as scn, stats, study


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default="tuning/peel_off_short_rare.toml")
    ap.add_argument("--samples", type=int, default=4_194_304)
    ap.add_argument("--limit", type=float, default=296.0)
    ap.add_argument("--choose", type=int, default=0, metavar="K", help="the limit between the K-th and (K+1)-th largest J of the first --skip")
    ap.add_argument("--skip", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=262_144)
    ap.add_argument("--impl", default="auto")
    ap.add_argument("--out", default="plain_rare.json")
    a = ap.parse_args()
    if a.skip > a.samples or (a.choose and not 0 < a.choose < a.skip):
        ap.error("expected --skip <= --samples and, with --choose K, 0 < K < --skip")
    npz = a.out.removesuffix(".json") + "_j.npz"
    if any(os.path.exists(f) for f in (a.out, npz)):
        sys.exit(f"{a.out} or {npz} exists; choose another --out (this script never overwrites)")
    t0 = time.time()
    path = study.resolve(a.study)
    sc = scn.load_scenario(study.scenario_of(path))
    n, c = a.samples, min(a.chunk, a.samples)
    st = study.load(path, sc.n_arms)._replace(samples=n, chunk=c)
    gains = type(sc.gains)(*(np.asarray(x)[None] for x in sc.gains))
    impl = policy.choose(None if a.impl == "auto" else a.impl)
    idx, js, blocks = np.arange(n), [], []
    for s in range(0, n, 4 * c):
        t1 = time.time()
        for _, m in mc.run_blocks(sc, st, gains, [idx[i:i + c] for i in range(s, min(s + 4 * c, n), c)], impl):
            js.append(np.where(np.asarray(m.diverged)[:, 0], np.inf, np.asarray(m.objective)[:, 0]))
        blocks.append([s, round(time.time() - t1, 3)])
        print(f"samples {s:,}..: {blocks[-1][1]} s", flush=True)
    j = np.concatenate(js)
    if a.choose:
        top = np.sort(j[:a.skip])[::-1]
        if not np.isfinite(top[a.choose]):
            sys.exit(f"--choose {a.choose}: {a.choose + 1} or more of the first {a.skip:,} samples diverged; no finite limit")
        mid = (top[a.choose] + top[a.choose - 1]) / 2
        a.limit = float(np.round(mid, 3) if top[a.choose] < np.round(mid, 3) < top[a.choose - 1] else mid)
    held = j[a.skip:]
    k = int((held > a.limit).sum())
    dev = jax.devices()[0]
    out = {"device": getattr(dev, "device_kind", dev.platform), "impl": impl, "study": str(path), "limit": a.limit, "choose": a.choose or None,
           "samples": n, "skip": a.skip, "count_first": int((j[:a.skip] > a.limit).sum()), "n": int(held.size),
           "count": k, "p": k / held.size, "ci95": list(stats.wilson(k, int(held.size))), "diverged": int(np.isinf(j).sum()),
           "blocks_s": blocks, "seconds": round(time.time() - t0, 2)}
    print(json.dumps(out))
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    np.savez_compressed(npz, j=j.astype(np.float32))


if __name__ == "__main__":
    main()
