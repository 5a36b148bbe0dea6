"""A backend against the analytic plant (ideal impedances) on one scenario, same gains and noise.

    python benchmarks/backends.py --backend arms [--scenario peel_off_arms] [--duration 20] [--noise] [--out FILE.json]
    python benchmarks/backends.py --backend mjx --scenario peel_off --duration 20

Prints, for both runs, the force and depth tracking of `metrics.summary` and their tool-path
difference; for the arms backend also, per arm, the size of h~_i (the departure of the arm's
end-effector from eq. 7: RMS and max of its force and torque parts), the joint-limit margin and
the peak joint torque against its limit; with --figure, a plot of force error and |h~_i| in time.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import coopctl
from coopctl import logsummary, scenario as scn


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", choices=("mjx", "arms"), default="arms")
    ap.add_argument("--scenario", default="peel_off_arms")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    ap.add_argument("--figure", help="PNG: force error of both runs, and for arms |h~_i| and torque use in time")
    a = ap.parse_args()
    sc = coopctl.load_scenario(a.scenario)
    other = scn.with_backend(sc, a.backend)
    out = {"scenario": a.scenario, "backend": a.backend, "duration": a.duration, "noise": a.noise}
    runs = {}
    for backend, s in (("analytic", scn.with_backend(sc, "analytic")), (a.backend, other)):
        t0 = time.perf_counter()
        tr = coopctl.simulate(s, key=a.seed, duration=a.duration, noise=a.noise)
        runs[backend] = tr
        summ = logsummary.summary(tr, np.asarray(sc.params.plan.selection), float(sc.params.plan.pos[1]))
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
    if a.figure:
        figure(other, runs, a.backend, a.figure)


def figure(sc, runs, backend, path):
    """Force error (x, z) of both runs; for arms, each arm's |h~_i| force and its peak torque / limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = backend == "arms"
    fig, axs = plt.subplots(3 if arms else 1, 1, figsize=(9, 8 if arms else 3.2), sharex=True, squeeze=False)
    axs = axs[:, 0]
    for k, style in (("analytic", "-"), (backend, "--")):
        tr = runs[k]
        e = np.asarray(tr.wrench_des_c, np.float64) - np.asarray(tr.wrench_env_c, np.float64)
        for i, ax_name in ((0, "x"), (2, "z")):
            axs[0].plot(tr.t, e[:, i], style, lw=1, label=f"{k} {ax_name}")
    axs[0].set_ylabel("h^d - h_e (N)")
    axs[0].legend(ncol=4, fontsize=8)
    axs[0].set_title(f"{sc.name}: {backend} against the ideal impedances")
    if arms:
        tr = runs["arms"]
        rig = sc.plant.rig
        limit = np.asarray(rig.model.actuator_ctrlrange)[np.asarray(rig.act), 1]
        err = np.linalg.norm(np.asarray(tr.arm_error, np.float64)[..., :3], axis=-1)
        use = (np.abs(np.asarray(tr.joint_torque, np.float64)) / limit).max(-1)
        for i, name in enumerate(rig.names):
            axs[1].plot(tr.t, err[:, i], lw=1, label=name)
            axs[2].plot(tr.t, use[:, i], lw=1, label=name)
        axs[1].set_ylabel("|h~_i| force (N)")
        axs[1].legend(fontsize=8)
        axs[2].set_ylabel("max |tau| / limit")
        axs[2].set_ylim(0, 1.05)
        axs[2].axhline(1.0, color="k", lw=0.5)
    axs[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def per_arm(sc, traj):
    """Per arm of an arms-backend run: |h~_i| force and torque (RMS, max), |h_i|, joint-limit and torque margins."""
    import mujoco

    err = np.asarray(traj.arm_error, np.float64)  # (T, N, 6)
    rig = sc.plant.rig
    q = np.asarray(traj.joint_pos, np.float64)  # (T, N, 6)
    m = mujoco.MjModel.from_xml_path(sc.scene)
    joint_of = {int(adr): j for j, adr in enumerate(m.jnt_qposadr)}
    limit = m.actuator_ctrlrange[np.asarray(rig.act), 1]  # (N, 6) N m
    per = []
    for i, name in enumerate(rig.names):
        f, t = np.linalg.norm(err[:, i, :3], axis=-1), np.linalg.norm(err[:, i, 3:], axis=-1)
        lo_hi = np.array([m.jnt_range[joint_of[adr]] for adr in rig.qadr[i]])
        margin = float(np.min(np.minimum(q[:, i] - lo_hi[:, 0], lo_hi[:, 1] - q[:, i])))
        h = np.asarray(traj.arm_wrench, np.float64)[:, i]
        use = np.abs(np.asarray(traj.joint_torque, np.float64)[:, i]) / limit[i]  # (T, 6)
        row = {"arm": name, "h_tilde_force_rms_N": float(np.sqrt(np.mean(f ** 2))), "h_tilde_force_max_N": float(f.max()),
               "h_tilde_torque_rms_Nm": float(np.sqrt(np.mean(t ** 2))), "h_tilde_torque_max_Nm": float(t.max()),
               "arm_force_rms_N": float(np.sqrt(np.mean(np.sum(h[:, :3] ** 2, -1)))),
               "joint_limit_margin_deg": float(np.degrees(margin)),
               "torque_peak_fraction_of_limit": float(use.max()), "steps_clipped": int(np.sum(np.any(use >= 1, -1)))}
        per.append(row)
        print(f"{name}: |h~ force| RMS {row['h_tilde_force_rms_N']:.3g} N max {row['h_tilde_force_max_N']:.3g} N; "
              f"|h~ torque| RMS {row['h_tilde_torque_rms_Nm']:.3g} N m max {row['h_tilde_torque_max_Nm']:.3g} N m; "
              f"|h_i force| RMS {row['arm_force_rms_N']:.3g} N; joint-limit margin {row['joint_limit_margin_deg']:.1f} deg; "
              f"peak torque {row['torque_peak_fraction_of_limit']:.0%} of its limit, {row['steps_clipped']} steps clipped")
    return per


if __name__ == "__main__":
    main()
