"""The Monte Carlo program with the per-sample plant traced (as `coopctl montecarlo` runs it) against
the same program with what no draw moves compiled in (`rollout.Known`, as falsify runs it):

    python benchmarks/mc_known.py [--chunk 512] [--duration 1.0] [--which traced,known,arrays]

The robustness study (tuning/peel_off_robustness.toml) cut to `--duration` s, one chunk of
`--chunk` samples, the persistent compile cache as configured (COOPCTL_COMPILE_CACHE=0: off).
Prints one JSON object: per variant, the first call's seconds (compile and one chunk), a second
chunk's seconds and its sample-steps/s, and the largest relative difference of each metric of
the second chunk against `traced`. `arrays`: `known`'s program with what no draw moves passed
back as per-sample arrays of the same values, so that the model's own algebra folds nothing
(XLA still sees them as constants): is it that folding that moves the bits?
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import hic, load_scenario, montecarlo as mc, rollout, study
from coopctl.uncertainty import draw_sample

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--chunk", type=int, default=512)
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--which", default="traced,known")
    a = ap.parse_args()
    text = (ROOT / "tuning" / "peel_off_robustness.toml").read_text()
    for pat, new in ((r"(?m)^duration = [0-9.]+", f"duration = {a.duration}"),
                     (r"(?m)^settle = [0-9.]+", f"settle = {min(0.5, a.duration / 2)}")):
        text = re.sub(pat, new, text)
    path = Path(tempfile.mkdtemp()) / "study.toml"
    path.write_text(text)
    sc = load_scenario("peel_off")
    st = study.load(path, sc.n_arms)._replace(chunk=a.chunk)
    cfg = dataclasses.replace(sc.config, noise=st.noise)
    n, skip = rollout.n_steps_of(sc, st.duration), round(st.settle / sc.config.dt)
    params = rollout.cast(sc.params)
    g = rollout.cast(hic.Gains(*(np.atleast_2d(np.asarray(x)) for x in sc.gains)))
    w = rollout.cast(jnp.full((6,), st.w_motion))
    known = rollout.Known(sc.params)

    @jax.jit
    def compiled_in(idx):
        values, _, kn, bad = jax.vmap(lambda i: draw_sample(st.draws, params, st.seed, i))(idx)
        return values, mc._metrics(cfg, sc.plant, st.draws, n, skip, known, g, w, values, kn, bad, "xla")

    mixed = mc._mixed

    def as_arrays(p, values, draws, rep, c):  # `_mixed`'s tree, its Python floats made arrays (C * G,)
        size = c * g.M.shape[0]
        return jax.tree.map(lambda x: jnp.full((size,), x, rollout.float_dtype()) if isinstance(x, float) else x,
                            mixed(p, values, draws, rep, c))

    @jax.jit
    def arrays(idx):
        mc._mixed = as_arrays
        try:
            return compiled_in.__wrapped__(idx)
        finally:
            mc._mixed = mixed

    variants = {"traced": lambda i: mc._chunk(cfg, sc.plant, st.draws, n, skip, params, g, w, np.int32(st.seed), i, "xla"),
                "known": compiled_in, "arrays": arrays}
    idx = jnp.arange(a.chunk, dtype=jnp.int32)
    out, ref = {"chunk": a.chunk, "steps": n, "device": jax.devices()[0].device_kind}, None
    for name in a.which.split(","):
        t = time.perf_counter()
        jax.block_until_ready(variants[name](idx))
        first = time.perf_counter() - t
        t = time.perf_counter()
        _, m = jax.block_until_ready(variants[name](idx + a.chunk))
        run = time.perf_counter() - t
        m = {f: np.asarray(getattr(m, f), np.float64) for f in ("objective", "rms_force", "rms_depth", "internal_max")}
        ref = ref or m
        out[name] = {"first_s": round(first, 2), "chunk_s": round(run, 3), "sample_steps_per_s": a.chunk * n / run,
                     "max_rel_diff": {f: float(np.max(np.abs(m[f] - ref[f]) / np.maximum(np.abs(ref[f]), 1e-12))) for f in m}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
