"""Where a whole `coopctl montecarlo` command's time goes: one cold run of the job in this process
(the persistent compile cache off), each phase timed by wrapping the library function that does it,
beside the NumPy loop of benchmarks/numpy_step.py over the same sample-steps.

    python benchmarks/mc_breakdown.py [--samples 4096] [--duration 2] [--out results.json]

The study is tuning/peel_off_robustness.toml with its duration and samples replaced (settle kept
below the duration). Prints one JSON object: seconds per phase, the whole job, the sample-steps,
and the NumPy rate measured here in the same run (float64, noise off, `numpy_step.py`'s step).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()
ROOT = Path(__file__).resolve().parents[1]


def _study(folder: Path, samples: int, duration: float) -> Path:
    text = (ROOT / "tuning" / "peel_off_robustness.toml").read_text()
    text = re.sub(r"(?m)^samples = .*$", f"samples = {samples}", text)
    text = re.sub(r"(?m)^duration = [0-9.]+", f"duration = {duration}", text)
    text = re.sub(r"(?m)^settle = [0-9.]+", f"settle = {min(2.0, duration / 4)}", text)
    path = folder / "study.toml"
    path.write_text(text)
    return path


def _timed(module, name, table, key=None):
    """Wrap module.name so each call's wall time adds to table[key]; the first call also to key + ' (first)'."""
    fn = getattr(module, name)
    key = key or f"{module.__name__.split('.')[-1]}.{name}"

    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            dt = time.perf_counter() - t
            first = key + " (first call)"
            if first not in table:
                table[first] = dt
            table[key] = table.get(key, 0.0) + dt

    setattr(module, name, wrapper)


def _numpy_rate(batch: int, steps: int) -> float:
    """Sample-steps a second of benchmarks/numpy_step.py's vectorised NumPy step (float64, noise off)."""
    import numpy as np

    import coopctl

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import numpy_step

    sc = coopctl.load_scenario("peel_off")
    g = np.stack([np.asarray(x, np.float64) for x in sc.gains])
    loop = numpy_step.Loop(sc, np.moveaxis(np.repeat(g[None], batch, 0), 1, 0))
    t0 = time.perf_counter()
    for _ in range(steps):
        loop.step()
    return batch * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--numpy-steps", type=int, default=200)
    ap.add_argument("--out")
    a = ap.parse_args()
    t = {}
    t0 = time.perf_counter()
    import jax  # noqa: F401

    import coopctl
    from coopctl import files, jobs, montecarlo as mc, plots, runs, scenario, study

    t["import jax and coopctl"] = time.perf_counter() - t0
    for mod, name in ((mc, "run_blocks"), (mc, "summarize"), (plots, "montecarlo_figures"), (files, "save_csv"),
                      (files, "save_json"), (study, "load"), (scenario, "load_scenario"), (runs, "identity"),
                      (files, "provenance"), (mc, "samples_table")):
        _timed(mod, name, t)
    with tempfile.TemporaryDirectory() as tmp:
        path = _study(Path(tmp), a.samples, a.duration)
        t1 = time.perf_counter()
        res = jobs.montecarlo(jobs.MonteCarloRequest(str(path), out=str(Path(tmp) / "out")))
        t["job, whole"] = time.perf_counter() - t1
    steps = round(a.duration / coopctl.load_scenario("peel_off").config.dt)
    work = a.samples * steps
    np_rate = _numpy_rate(a.samples, a.numpy_steps)
    doc = {"samples": a.samples, "duration": a.duration, "sample_steps": work, "seconds": t,
           "since process start": time.perf_counter() - T_START, "numpy_rate": np_rate,
           "numpy_seconds_for_the_same_work": work / np_rate, "device": jax.devices()[0].device_kind,
           "failures": {k: v["p"] for k, v in res.summary["failures"].items()},
           "command": " ".join(sys.argv)}
    doc["speedup_over_numpy, job"] = doc["numpy_seconds_for_the_same_work"] / t["job, whole"]
    print(json.dumps(doc, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    os.environ.setdefault("COOPCTL_COMPILE_CACHE", "0")
    main()
