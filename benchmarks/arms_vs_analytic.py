"""The articulated arms (backend "arms") against the ideal impedances of the analytic plant.

    python benchmarks/arms_vs_analytic.py [--scenario peel_off_arms] [--duration 20] [--noise] [--out FILE.json]

Runs the scenario on both backends (same gains, same noise seed or noise off) and prints, per
arm, the size of h~_i (the departure of the arm's end-effector from eq. 7: RMS and max of its
force and torque parts), the steps with a joint torque at its limit, the joint-limit margin, and
for both runs the force and depth tracking of `metrics.summary` and their tool-path difference.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import coopctl
from coopctl import metrics, scenario as scn


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="peel_off_arms")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    arms_sc = scn.with_backend(sc, "arms")
    out = {"scenario": a.scenario, "duration": a.duration, "noise": a.noise, "arms": list(arms_sc.params.mjx.names)}
    runs = {}
    for backend, s in (("analytic", scn.with_backend(sc, "analytic")), ("arms", arms_sc)):
        t0 = time.perf_counter()
        tr = coopctl.simulate(s, key=a.seed, duration=a.duration, noise=a.noise)
        runs[backend] = tr
        summ = metrics.summary(tr, np.asarray(sc.params.plan.selection), float(sc.params.plan.pos[1]))
        out[backend] = {"wall_s": round(time.perf_counter() - t0, 1), **summ}
        print(f"{backend:9s} {out[backend]['wall_s']:7.1f} s  " + "  ".join(
            f"{k} {v:.4g}" for k, v in summ.items() if isinstance(v, float)))
    err = np.asarray(runs["arms"].arm_error, np.float64)  # (T, N, 6)
    rig = arms_sc.params.mjx
    q = np.asarray(runs["arms"].joint_pos, np.float64)  # (T, N, 6)
    import mujoco

    m = mujoco.MjModel.from_xml_path(arms_sc.scene)
    per = []
    for i, name in enumerate(rig.names):
        f, t = np.linalg.norm(err[:, i, :3], axis=-1), np.linalg.norm(err[:, i, 3:], axis=-1)
        lo_hi = np.array([[m.jnt_range[j] for j in range(m.njnt) if m.jnt_qposadr[j] == adr][0] for adr in rig.qadr[i]])
        margin = float(np.min(np.minimum(q[:, i] - lo_hi[:, 0], lo_hi[:, 1] - q[:, i])))
        h = np.asarray(runs["arms"].arm_wrench, np.float64)[:, i]
        row = {"arm": name, "h_tilde_force_rms_N": float(np.sqrt(np.mean(f ** 2))), "h_tilde_force_max_N": float(f.max()),
               "h_tilde_torque_rms_Nm": float(np.sqrt(np.mean(t ** 2))), "h_tilde_torque_max_Nm": float(t.max()),
               "arm_force_rms_N": float(np.sqrt(np.mean(np.sum(h[:, :3] ** 2, -1)))),
               "joint_limit_margin_deg": float(np.degrees(margin))}
        per.append(row)
        print(f"{name}: |h~ force| RMS {row['h_tilde_force_rms_N']:.3g} N max {row['h_tilde_force_max_N']:.3g} N; "
              f"|h~ torque| RMS {row['h_tilde_torque_rms_Nm']:.3g} N m max {row['h_tilde_torque_max_Nm']:.3g} N m; "
              f"|h_i force| RMS {row['arm_force_rms_N']:.3g} N; joint-limit margin {row['joint_limit_margin_deg']:.1f} deg")
    out["per_arm"] = per
    pa, pb = (np.asarray(runs[k].tool_pos_c, np.float64) for k in ("analytic", "arms"))
    out["max_tool_position_difference_m"] = float(np.abs(pa - pb).max())
    fa, fb = out["analytic"]["rms_force_error"], out["arms"]["rms_force_error"]
    out["rms_force_error_relative_difference"] = (fb - fa) / fa
    print(f"max |tool position difference| {out['max_tool_position_difference_m']:.3g} m; "
          f"RMS force error {fa:.4g} N (analytic) vs {fb:.4g} N (arms), {(fb - fa) / fa:+.3g} relative")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
