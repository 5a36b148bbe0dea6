"""The compliant contact (`environment` model `wall`) against its closed forms, noise off, float64.

The paper's scene, its gains, on a plane {C} tilted by `--tilt` rad about its x axis, the tool
pressing along the normal with a constant desired force F on the force axis y (docs/model.md,
"Environment"). At rest a force axis obeys h^d_j = h_e,j, so:
- pressing: the normal force equals F and the penetration equals F / k_w;
- sliding, with x a force axis too and h^d_x = F_t: the tool slides at the speed V that solves
  F_t = mu F V / sqrt(V^2 + v_s^2) + D_x V (the friction plus the target damping).

    python benchmarks/contact.py [--tilt 0.4] [--duration 8]
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np
from scipy.optimize import brentq

import coopctl
from coopctl import quat

F, F_T, K_W, C_W, MU = 20.0, 10.0, 2e4, 300.0, 0.3


def run(tilt: float, slide: bool, duration: float) -> dict:
    """Simulate pressing (or sliding) on the tilted plane; the steady values and their closed forms."""
    sc = coopctl.load_scenario("peel_off")
    turn = np.array([np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0])
    sel = np.array([0.0 if slide else 1.0, 0, 1, 1, 1, 1])
    p = sc.params
    back = quat.conj(turn)  # the desired pose, the initial tool's, in the tilted {C}
    params = p._replace(
        surface_quat=np.asarray(quat.mul(p.surface_quat, turn)),
        plan=p.plan._replace(pos=np.asarray(quat.rotate(back, p.plan.pos)), quat=np.asarray(quat.mul(back, p.plan.quat)),
                             wrench=np.array([F_T if slide else 0.0, F, 0, 0, 0, 0]), selection=sel),
        material=p.material._replace(k_w=np.float64(K_W), c_w=np.float64(C_W), mu=np.float64(MU)))
    s = dataclasses.replace(sc, config=dataclasses.replace(sc.config, environment="wall", schedule="constant"),
                            params=params)
    with jax.enable_x64(True):
        tr = coopctl.simulate(s, sc.gains, duration=duration, noise=False)
    he, pos, tw = (np.asarray(x)[-1] for x in (tr.wrench_env_c, tr.tool_pos_c, tr.tool_twist_c))
    out = {"normal force (N)": (he[1], F), "penetration (m)": (pos[1], F / K_W)}
    if slide:
        v_s, d_x = float(p.material.v_s), float(sc.gains.D[0])
        speed = brentq(lambda v: MU * F * v / np.hypot(v, v_s) + d_x * v - F_T, 0.0, F_T / d_x)
        out["sliding speed (m/s)"] = (tw[0], speed)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tilt", type=float, default=0.4, help="the plane's tilt about {C}'s x axis, rad")
    ap.add_argument("--duration", type=float, default=8.0, help="simulated time, s")
    a = ap.parse_args()
    print(f"{'case':<10} {'quantity':<22} {'simulated':>14} {'closed form':>14} {'rel. error':>11}")
    for slide in (False, True):
        for name, (sim, exact) in run(a.tilt, slide, a.duration).items():
            print(f"{'sliding' if slide else 'pressing':<10} {name:<22} {sim:>14.6g} {exact:>14.6g} {sim / exact - 1:>11.2e}")


if __name__ == "__main__":
    main()
