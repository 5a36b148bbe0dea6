"""The analytic plant against the MJX backend on one scenario: tool position and force error.

    python benchmarks/mjx_vs_analytic.py --duration 20 [--noise] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import coopctl
from coopctl import scenario as scn


def rms_force(traj):
    e = (np.asarray(traj.wrench_des_c) - np.asarray(traj.wrench_env_c))[:, [0, 2]].astype(np.float64)
    return float(np.sqrt(np.mean(e ** 2)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="peel_off")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    runs = {}
    for backend in ("analytic", "mjx"):
        t0 = time.perf_counter()
        runs[backend] = coopctl.simulate(scn.with_backend(sc, backend), key=a.seed, duration=a.duration, noise=a.noise)
        print(f"{backend:9s} {time.perf_counter() - t0:6.1f} s (compile included)  RMS force error {rms_force(runs[backend]):.6g} N")
    pa, pb = (np.asarray(runs[k].tool_pos_c, np.float64) for k in ("analytic", "mjx"))
    fa, fb = rms_force(runs["analytic"]), rms_force(runs["mjx"])
    print(f"max |tool position difference| {np.abs(pa - pb).max():.3g} m; RMS force error relative difference {(fb - fa) / fa:+.3g}")


if __name__ == "__main__":
    main()
