"""A backend against the analytic plant (ideal impedances) on one scenario, same gains and noise.

    python benchmarks/backends.py --backend arms [--scenario peel_off_arms] [--duration 20] [--noise] [--out FILE.json]
    python benchmarks/backends.py --backend mjx --scenario peel_off --duration 20

Prints, for both runs, the force and depth tracking of `metrics.summary` and their tool-path
difference; for the arms backend also, per arm, the size of h~_i (the departure of the arm's
end-effector from eq. 7: RMS and max of its force and torque parts) and the joint-limit margin.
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
    ap.add_argument("--backend", choices=("mjx", "arms"), default="arms")
    ap.add_argument("--scenario", default="peel_off_arms")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    other = scn.with_backend(sc, a.backend)
    out = {"scenario": a.scenario, "backend": a.backend, "duration": a.duration, "noise": a.noise}
    runs = {}
    for backend, s in (("analytic", scn.with_backend(sc, "analytic")), (a.backend, other)):
        t0 = time.perf_counter()
        tr = coopctl.simulate(s, key=a.seed, duration=a.duration, noise=a.noise)
        runs[backend] = tr
        summ = metrics.summary(tr, np.asarray(sc.params.plan.selection), float(sc.params.plan.pos[1]))
        out[backend] = {"wall_s": round(time.perf_counter() - t0, 1), **summ}
        print(f"{backend:9s} {out[backend]['wall_s']:7.1f} s  " + "  ".join(
            f"{k} {v:.4g}" for k, v in summ.items() if isinstance(v, float)))
    if a.backend == "arms":
        out["per_arm"] = per_arm(other, runs["arms"])
    pa, pb = (np.asarray(runs[k].tool_pos_c, np.float64) for k in ("analytic", a.backend))
    out["max_tool_position_difference_m"] = float(np.abs(pa - pb).max())
    fa, fb = out["analytic"]["rms_force_error"], out[a.backend]["rms_force_error"]
    out["rms_force_error_relative_difference"] = (fb - fa) / fa
    print(f"max |tool position difference| {out['max_tool_position_difference_m']:.3g} m; "
          f"RMS force error {fa:.6g} N (analytic) vs {fb:.6g} N ({a.backend}), {(fb - fa) / fa:+.3g} relative")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(out, fh, indent=1)


def per_arm(sc, traj):
    """Per arm of an arms-backend run: |h~_i| force and torque (RMS, max), |h_i|, joint-limit margin."""
    import mujoco

    err = np.asarray(traj.arm_error, np.float64)  # (T, N, 6)
    rig = sc.params.mjx
    q = np.asarray(traj.joint_pos, np.float64)  # (T, N, 6)
    m = mujoco.MjModel.from_xml_path(sc.scene)
    joint_of = {int(adr): j for j, adr in enumerate(m.jnt_qposadr)}
    per = []
    for i, name in enumerate(rig.names):
        f, t = np.linalg.norm(err[:, i, :3], axis=-1), np.linalg.norm(err[:, i, 3:], axis=-1)
        lo_hi = np.array([m.jnt_range[joint_of[adr]] for adr in rig.qadr[i]])
        margin = float(np.min(np.minimum(q[:, i] - lo_hi[:, 0], lo_hi[:, 1] - q[:, i])))
        h = np.asarray(traj.arm_wrench, np.float64)[:, i]
        row = {"arm": name, "h_tilde_force_rms_N": float(np.sqrt(np.mean(f ** 2))), "h_tilde_force_max_N": float(f.max()),
               "h_tilde_torque_rms_Nm": float(np.sqrt(np.mean(t ** 2))), "h_tilde_torque_max_Nm": float(t.max()),
               "arm_force_rms_N": float(np.sqrt(np.mean(np.sum(h[:, :3] ** 2, -1)))),
               "joint_limit_margin_deg": float(np.degrees(margin))}
        per.append(row)
        print(f"{name}: |h~ force| RMS {row['h_tilde_force_rms_N']:.3g} N max {row['h_tilde_force_max_N']:.3g} N; "
              f"|h~ torque| RMS {row['h_tilde_torque_rms_Nm']:.3g} N m max {row['h_tilde_torque_max_Nm']:.3g} N m; "
              f"|h_i force| RMS {row['arm_force_rms_N']:.3g} N; joint-limit margin {row['joint_limit_margin_deg']:.1f} deg")
    return per


if __name__ == "__main__":
    main()
