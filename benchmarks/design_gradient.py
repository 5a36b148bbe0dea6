"""The design search's gradient (`falsify._ascent`, reverse mode through checkpoints) against forward
mode (one tangent a lane: 49 lanes a restart, `jax.jvp` of the batch), on the robustness study cut
to 2 s (49 perturbation numbers, 8 restarts): trace, compile and two calls, in this interpreter, and
the program's multiplies as lowered and as compiled (after XLA's fusion, which duplicates cheap
producers into their consumers).

    python benchmarks/design_gradient.py {reverse,forward} [--options '{"xla_...": ...}'] [--save G.npy]

Run each mode in a fresh interpreter on a fresh cache (`XDG_CACHE_HOME=$(mktemp -d)`); `--save`
writes the gradient, and a second run given `--against G.npy` prints the largest difference over
the largest |component| of G.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import falsify, loss, montecarlo as mc, policy, rollout, scenario as scn, study

ROOT = Path(__file__).resolve().parents[1]


def setup(duration: float = 2.0, settle: float = 0.5):
    text = (ROOT / "tuning" / "peel_off_robustness.toml").read_text()
    name = re.search(r'(?m)^scenario\s*=\s*"([^"]+)"', text).group(1)
    for key, val in (("scenario", json.dumps(str(Path(scn.load_scenario(name).source).resolve()))),
                     ("duration", repr(duration)), ("settle", repr(settle))):
        text = re.sub(rf"(?m)^{key}\s*=.*$", f"{key} = {val}", text, count=1)
    path = Path(tempfile.mkdtemp()) / "study.toml"
    path.write_text(text)
    sc = scn.load_scenario(study.scenario_of(path))
    return falsify.setup(sc, study.load(path, sc.n_arms), sc.gains)


def lanes(cfg, plant, draws, n_steps, skip, params, gains, weights, limits, target, y, seeds):
    """(scores (R,), d score / dy (R, dim)) in forward mode: restart r's lanes r*dim .. r*dim + dim - 1."""
    r, d = y.shape
    keys = jax.vmap(jax.random.key)(jnp.repeat(seeds, d))

    def v_of(yl):
        _, m = mc.evaluate_z(cfg, plant, draws, n_steps, skip, params, gains, weights, yl, keys, "xla")
        return falsify.violation(loss.gain_set(m), limits, target)

    v, dv = jax.jvp(v_of, (jnp.repeat(y, d, axis=0),), (jnp.tile(jnp.eye(d, dtype=y.dtype), (r, 1)),))
    return v.reshape(r, d)[:, 0], jnp.where(jnp.isfinite(dv), dv, 0.0).reshape(r, d)  # as `_ascent_step`


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("reverse", "forward"))
    ap.add_argument("--options", default="{}", help="XLA compiler options (JSON) beside the mode's own")
    ap.add_argument("--restarts", type=int, default=8)
    ap.add_argument("--save")
    ap.add_argument("--against")
    a = ap.parse_args()
    s = setup()
    y = jnp.asarray(np.random.default_rng(0).normal(size=(a.restarts, s.dim)) * 0.3, rollout.float_dtype())
    seeds = jnp.full((a.restarts,), 7, jnp.int32)
    args = (s.cfg, s.plant, s.draws, s.n_steps, s.skip, s.params, s.gains, s.weights, s.limits, s.target, y, seeds)
    base = policy.plant_gradient_options() if a.mode == "reverse" else policy.tangent_options()
    opts = base | json.loads(a.options)
    if a.mode == "reverse":
        f = falsify._ascent_jit(tuple(opts.items()))
        call = lambda: f(*args, False)[:2]
        lower = lambda: f.lower(*args, False)
    else:
        f = jax.jit(lanes, static_argnames=falsify._STATIC[:-1], compiler_options=opts or None)
        call = lambda: f(*args)
        lower = lambda: f.lower(*args)
    t0 = time.perf_counter()
    low = lower()
    t1 = time.perf_counter()
    hlo = low.compile().as_text()
    t2 = time.perf_counter()
    calls = []
    for _ in range(2):
        t = time.perf_counter()
        v, g = jax.block_until_ready(call())
        calls.append(round(time.perf_counter() - t, 2))
    row = {"mode": a.mode, "options": opts, "dim": s.dim, "steps": s.n_steps, "restarts": a.restarts,
           "trace_s": round(t1 - t0, 1), "compile_s": round(t2 - t1, 1), "calls_s": calls,
           "multiplies": {"in": low.as_text().count("stablehlo.multiply"), "compiled": hlo.count(" multiply(")}}
    if a.save:
        np.save(a.save, np.asarray(g))
    if a.against:
        ref = np.load(a.against)
        row["max_diff_over_max_abs"] = float(np.max(np.abs(np.asarray(g) - ref)) / np.max(np.abs(ref)))
    print(json.dumps(row))


if __name__ == "__main__":
    main()
