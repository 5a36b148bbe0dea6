"""Summary numbers of a logged run (host side, NumPy): force tracking, depth response, internal wrench."""

from __future__ import annotations

import numpy as np

from coopctl import loss

AXES = ("x", "y", "z", "rx", "ry", "rz")


def depth_response(t, y, target, band=0.02):
    """(settling time s, overshoot m, value at 1.5 s) of a depth step toward `target`.

    Settling time is the first time after which |y - target| stays within band * |target|.
    """
    err = np.abs(y - target)
    outside = np.nonzero(err > band * abs(target))[0]
    if len(outside) == 0:
        settle = float(t[0])
    elif outside[-1] + 1 < len(t):
        settle = float(t[outside[-1] + 1])
    else:
        settle = float("nan")
    over = float(np.max(y) - target) if target >= 0 else float(target - np.min(y))
    i15 = np.searchsorted(t, 1.5)
    at15 = float(y[i15]) if i15 < len(t) else float("nan")
    return settle, max(over, 0.0), at15


def summary(traj, selection, depth) -> dict:
    """Summary of a `Trajectory` (arrays, time first): a flat dict of floats, SI units.

    selection (6,): 1 motion axis, 0 force axis; depth: desired tool y in {C} (m), or None for
    a task whose desired pose and selection move (waypoints): then each axis's RMS force error
    is over the steps where it is a force axis, and the position error on the motion axes
    against the logged desired position replaces the depth response.
    """
    tr = {k: np.asarray(v, np.float64) for k, v in traj._asdict().items()}
    t = tr["t"]
    ferr = tr["wrench_des_c"] - tr["wrench_env_c"]
    out = {}
    if depth is None:
        force = tr["selection"] < 0.5
        for i in np.nonzero(force.any(0))[0]:
            out[f"rms_force_error_{AXES[i]}"] = float(np.sqrt(np.mean(ferr[force[:, i], i] ** 2)))
        if force.any():
            out["rms_force_error"] = float(np.sqrt(np.mean(ferr[force] ** 2)))
        perr = np.linalg.norm(np.where(force[:, :3], 0.0, tr["tool_pos_c"] - tr["tool_pos_des_c"]), axis=1)  # motion axes
        out["rms_position_error"] = float(np.sqrt(np.mean(perr ** 2)))
        out["max_position_error"] = float(np.max(perr))
    else:
        sel = np.asarray(selection) > 0.5
        force_axes = [i for i in range(6) if not sel[i]]
        for i in force_axes:
            out[f"rms_force_error_{AXES[i]}"] = float(np.sqrt(np.mean(ferr[:, i] ** 2)))
        if force_axes:
            out["rms_force_error"] = float(np.sqrt(np.mean(ferr[:, force_axes] ** 2)))
        y = tr["tool_pos_c"][:, 1]
        settle, over, at15 = depth_response(t, y, depth)
        out["rms_depth_error"] = float(np.sqrt(np.mean((y - depth) ** 2)))
        out["depth_at_1.5s"] = at15
        out["depth_settling_time"] = settle
        out["depth_overshoot"] = over
    out["max_internal_force"] = float(np.max(tr["internal_force"]))
    out["max_internal_torque"] = float(np.max(tr["internal_torque"]))
    xz = tr["tool_pos_c"][:, [0, 2]]
    out["path_length_xz"] = float(np.sum(np.linalg.norm(np.diff(xz, axis=0), axis=1)))
    out["phase_switches"] = int(np.count_nonzero(np.diff(tr["phase"])))
    out["finite"] = bool(all(np.all(np.isfinite(v)) for v in tr.values()))
    return out


def divergence(traj, init_pos) -> dict:
    """Whether a logged run diverged, by the rule of the one guard (`loss.beyond`, `loss.code`:
    non-finite, or `loss.BOUND_POS` m from the start or `loss.BOUND_SPEED` m/s or rad/s), its
    result (`loss.RESULTS`) and the first time it diverged."""
    tr = {k: np.asarray(v, np.float64) for k, v in traj._asdict().items()}
    rows = len(tr["t"])
    nonfin = np.zeros(rows, bool)
    for v in tr.values():
        if v.size:
            nonfin |= ~np.isfinite(v.reshape(rows, -1)).all(1)
    with np.errstate(invalid="ignore"):
        out = loss.beyond(np.abs(tr["obj_pos"] - np.asarray(init_pos, np.float64)).max(1), np.abs(tr["obj_twist"]).max(1))
    codes = loss.code(nonfin, out, np)
    first = int(np.argmax(codes != loss.OK)) if (codes != loss.OK).any() else None
    return {"result": loss.RESULTS[loss.OK if first is None else int(codes[first])], "diverged": first is not None,
            "nonfinite": bool(nonfin.any()), "out_of_bounds": bool(out.any()),
            "diverged_at": None if first is None else float(tr["t"][first])}


UNITS = {
    "rms_force_error": ("N", 1.0), "rms_depth_error": ("mm", 1e3), "depth_at_1.5s": ("mm", 1e3),
    "depth_settling_time": ("s", 1.0), "depth_overshoot": ("mm", 1e3),
    "rms_position_error": ("mm", 1e3), "max_position_error": ("mm", 1e3),
    "max_internal_force": ("N", 1.0), "max_internal_torque": ("N m", 1.0),
    "path_length_xz": ("m", 1.0), "phase_switches": ("", 1.0), "finite": ("", 1.0),
    "study_rms_force": ("N", 1.0), "study_rms_depth": ("mm", 1e3), "study_internal_max": ("N", 1.0),
}


def unit(name: str):
    """(unit label, scale) for printing a summary entry."""
    if name.startswith("rms_force_error"):
        return UNITS["rms_force_error"]
    return UNITS.get(name, ("", 1.0))
