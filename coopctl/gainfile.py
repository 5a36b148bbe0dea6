"""Gains files: TOML with a `[gains]` table of M, D, K (six numbers each, axes x y z rx ry rz in {C}),
or a gain schedule (`coopctl.gainsched`):

    [schedule]
    by = "phase"            # one set of knots a phase of the task schedule; "time": one set over t
    times = [0.0, 1.5]      # s, the knot times, from each phase's start ("time": from t = 0)
    tau = 0.05              # s, the blend's time constant
    [[schedule.phase]]      # one table a phase, in phase order ("time": one table)
    M = [[...6...], [...6...]]   # one row of 6 a knot
    D = [...]
    K = [...]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coopctl import gainsched, hic
from coopctl.errors import Problems
from coopctl.files import atomic
from coopctl.tomlfile import read_toml, vector


def load_gains(path, phases: int | None = None, duration: float | None = None, dt: float = 0.0):
    """Read and validate a gains TOML file: `hic.Gains` of (6,) leaves (the `[gains]` table of a
    scenario has the same form), or a `gainsched.Schedule` (checked against `phases` of the task
    schedule, the horizon `duration` s and the step `dt` s where given)."""
    path = Path(path)
    doc = read_toml(path, "gains")
    pb = Problems(str(path))
    if "schedule" in doc:
        return _load_schedule(doc, pb, phases, duration, dt)
    table = doc.get("gains")
    if not isinstance(table, dict):
        pb.add("gains", "missing [gains] table with M, D, K (or a [schedule] table)")
        raise pb.error()
    for key in table:
        if key not in hic.Gains._fields:
            pb.add(f"gains.{key}", "unknown field; expected M, D, K")
    for key in doc:
        if key not in ("gains", "meta"):
            pb.add(key, "unknown section; expected [gains] (and optionally [meta])")
    vals = []
    for key in hic.Gains._fields:
        if key not in table:
            pb.add(f"gains.{key}", "missing field")
            vals.append(None)
        else:
            vals.append(vector(pb, f"gains.{key}", table[key], 6))
    if pb:
        raise pb.error()
    gains = hic.Gains(*vals)
    hic.check_gains(pb, gains)
    if pb:
        raise pb.error()
    return gains


def _load_schedule(doc, pb, phases, duration, dt) -> gainsched.Schedule:
    """The `[schedule]` table of a gains file, checked."""
    for key in doc:
        if key not in ("schedule", "meta"):
            pb.add(key, "unknown section; a schedule file has [schedule] (and optionally [meta])")
    t = doc["schedule"]
    if not isinstance(t, dict):
        pb.add("schedule", "expected a table")
        raise pb.error()
    for key in t:
        if key not in ("by", "times", "tau", "phase"):
            pb.add(f"schedule.{key}", "unknown field; expected by, times, tau, [[schedule.phase]]")
    times = t.get("times", [0.0])
    if not isinstance(times, list) or not times or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                           for x in times):
        pb.add("schedule.times", f"expected a list of knot times in s, got {times!r}")
    tau = t.get("tau", gainsched.TAU)
    if isinstance(tau, bool) or not isinstance(tau, (int, float)):
        pb.add("schedule.tau", f"expected a positive number of seconds, got {tau!r}")
    rows = t.get("phase")
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
        pb.add("schedule.phase", "expected [[schedule.phase]] tables, one a phase, each with M, D, K")
    if pb:
        raise pb.error()
    vals = {n: [] for n in hic.Gains._fields}
    for p, row in enumerate(rows):
        for key in row:
            if key not in hic.Gains._fields:
                pb.add(f"schedule.phase[{p}].{key}", "unknown field; expected M, D, K")
        for n in hic.Gains._fields:
            knots = row.get(n)
            if not isinstance(knots, list) or len(knots) != len(times):
                pb.add(f"schedule.phase[{p}].{n}", f"expected {len(times)} rows of 6 numbers, one a knot time, got {knots!r}")
                continue
            vals[n].append([vector(pb, f"schedule.phase[{p}].{n}[{k}]", v, 6) for k, v in enumerate(knots)])
    if pb:
        raise pb.error()
    sched = gainsched.from_record(vals | {"times": times, "by": t.get("by", "phase"), "tau": float(tau)})
    gainsched.check(pb, sched, phases if phases is not None else len(rows), duration, dt=dt)
    if pb:
        raise pb.error()
    return sched


def save_gains(gains, path, meta: dict | None = None) -> None:
    """Write gains (diagonals (6,) of M_t, D_t, K_t, or a `gainsched.Schedule`) as TOML,
    atomically; `meta` adds a [meta] table."""
    lines = []
    if meta:
        lines.append("[meta]")
        for k, v in meta.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    row = lambda g: f"[{', '.join(repr(float(x)) for x in np.asarray(g, np.float64).reshape(-1))}]"
    if gainsched.is_schedule(gains):
        by = "one set of knots a phase, times from its start" if gains.by == "phase" else "times from t = 0"
        lines += ["[schedule]   # target impedance in {C}: x y z rx ry rz; " + by,
                  f'by = "{gains.by}"', f"times = {row(gains.times)}   # s", f"tau = {float(gains.tau)!r}   # s, blend",
                  ""]
        for p in range(gains.shape[0]):
            lines.append(f"[[schedule.phase]]   # phase {p}" if gains.by == "phase" else "[[schedule.phase]]")
            for name in hic.Gains._fields:
                knots = np.asarray(getattr(gains, name), np.float64)[p]
                lines.append(f"{name} = [{', '.join(row(k) for k in knots)}]")
            lines.append("")
        with atomic(path, "w") as f:
            f.write("\n".join(lines).rstrip() + "\n")
        return
    lines.append("[gains]   # target impedance in {C}: x y z rx ry rz")
    for name, g in zip(hic.Gains._fields, gains):
        lines.append(f"{name} = {row(g)}")
    with atomic(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _toml_value(v):
    """A TOML literal of a bool, a number or a string."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
