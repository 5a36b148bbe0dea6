"""The Monte Carlo program of one chunk, lowered, compiled and run by hand: trace, compile and run
seconds of `montecarlo._chunk` on the robustness study cut to 2 s (4,096 samples).

    python benchmarks/mc_compile.py [default|noemit|O1] [CHUNK]

`noemit`: XLA's CPU fusion emitters off; `O1`: XLA backend optimisation level 1. Prints one JSON line.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import hic, load_scenario, montecarlo as mc, rollout, study

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = {"default": {}, "noemit": {"xla_cpu_use_fusion_emitters": False}, "O1": {"xla_backend_optimization_level": 1}}


def main() -> None:
    which = sys.argv[1] if len(sys.argv) > 1 else "default"
    chunk = int(sys.argv[2]) if len(sys.argv) > 2 else 1024
    text = (ROOT / "tuning" / "peel_off_robustness.toml").read_text()
    for pat, new in ((r"(?m)^samples = .*$", "samples = 4096"), (r"(?m)^duration = [0-9.]+", "duration = 2.0"),
                     (r"(?m)^settle = [0-9.]+", "settle = 0.5")):
        text = re.sub(pat, new, text)
    path = Path("/tmp/mc_compile_study.toml")
    path.write_text(text)
    sc = load_scenario("peel_off")
    st = study.load(path, sc.n_arms)._replace(chunk=chunk)
    cfg = dataclasses.replace(sc.config, noise=st.noise)
    n, skip = rollout.n_steps_of(sc, st.duration), round(st.settle / sc.config.dt)
    params = rollout.cast(sc.params)
    g = rollout.cast(hic.Gains(*(np.atleast_2d(np.asarray(x)) for x in sc.gains)))
    w = rollout.cast(jnp.full((6,), st.w_motion))
    idx = jnp.arange(chunk, dtype=jnp.int32)
    t = time.perf_counter()
    low = mc._chunk.lower(cfg, sc.plant, st.draws, n, skip, params, g, w, np.int32(0), idx, "xla", None)
    t_lower = time.perf_counter() - t
    t = time.perf_counter()
    c = low.compile(compiler_options=OPTIONS[which]) if OPTIONS[which] else low.compile()
    t_compile = time.perf_counter() - t
    runs = []
    for k in range(2):
        t = time.perf_counter()
        jax.block_until_ready(c(sc.plant, params, g, w, np.int32(0), idx + k * chunk, None))
        runs.append(time.perf_counter() - t)
    print(json.dumps({"options": which, "chunk": chunk, "steps": n, "trace_lower_s": round(t_lower, 2),
                      "compile_s": round(t_compile, 2), "run_s": [round(x, 2) for x in runs],
                      "sample_steps_per_s": chunk * n / runs[-1], "device": jax.devices()[0].device_kind}))


if __name__ == "__main__":
    main()
