"""A `waypoints` task from data: `[[schedule.segments]]` tables in a scenario, or a CSV file
(`segments = "task.csv"`, relative to the scenario), read and checked here into
`schedule.Segments` (float64 NumPy). Each row is one segment, in {C}:

    t        s, from the task's start: when the segment's pose is reached (and, without an end
             plane, when it ends); strictly increasing. Its profile takes t_k - t_(k-1) from
             the segment's own start.
    x y z    m, the target tool position
    rx ry rz rad, the target orientation: a rotation vector in {C} applied to the initial tool
             orientation (default 0)
    fx fy fz mx my mz   N, N m, the desired wrench on the force axes (default 0; zero on motion axes)
    sx sy sz srx sry srz  1 motion axis, 0 force axis (default 1)
    px py pz nx ny nz   an end plane, a point and a normal (default none): the segment ends
             when the measured tool crosses it, (p - c) . n >= 0

In a TOML table the groups are lists: `t`, `pos`, `rot`, `wrench`, `selection`, `plane_point`,
`plane_normal`.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from coopctl import rollout, schedule

MAX_SEGMENTS = 64  # each segment adds a select per desired quantity to every step
GROUPS = {  # TOML key: (CSV columns, default)
    "t": (("t",), None),
    "pos": (("x", "y", "z"), None),
    "rot": (("rx", "ry", "rz"), 0.0),
    "wrench": (("fx", "fy", "fz", "mx", "my", "mz"), 0.0),
    "selection": (("sx", "sy", "sz", "srx", "sry", "srz"), 1.0),
    "plane_point": (("px", "py", "pz"), None),
    "plane_normal": (("nx", "ny", "nz"), None),
}
AXES = ("x", "y", "z", "rx", "ry", "rz")


def empty() -> schedule.Segments:
    """No segments (the other kinds' plans)."""
    z = lambda k: np.zeros((0, k)) if k else np.zeros(0)
    return schedule.Segments(z(0), z(3), z(4), z(3), z(6), z(6), z(3), z(3))


def _cell(pb, field, v, text: bool = False):
    """A CSV cell's text (`text`) or a TOML number as a float, or None (and a problem)."""
    try:
        x = float(v) if (text and isinstance(v, str)) or (isinstance(v, (int, float)) and not isinstance(v, bool)) else None
    except ValueError:
        x = None
    if x is None:
        pb.add(field, f"expected a number, got {v!r}")
        return None
    why = "not finite" if not math.isfinite(x) else rollout.out_of_range(x)
    if why:
        pb.add(field, f"expected a finite number in the run's range, got {v!r} ({why})")
        return None
    return x


def _from_csv(pb, path: Path) -> list[tuple] | None:
    """(label, {group: list of numbers}) rows from a CSV file with a header row (row 1 the first after it)."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # a spreadsheet's byte-order mark is read away
            table = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        pb.add("schedule.segments", f"cannot read {path}: {e}")
        return None
    if not table:
        pb.add("schedule.segments", f"{path} is empty: expected a header row and one row a segment")
        return None
    head = [h.strip() for h in table[0]]
    twice = sorted({h for h in head if head.count(h) > 1})
    if twice:
        pb.add(f"schedule.segments ({path.name})", f"columns {twice} appear more than once")
        return None
    known = {c for cols, _ in GROUPS.values() for c in cols}
    for h in head:
        if h not in known:
            pb.add(f"schedule.segments ({path.name}) column {h!r}", f"unknown column; expected some of {sorted(known)}")
    groups = {}
    for g, (cols, default) in GROUPS.items():
        missing = [c for c in cols if c not in head]
        if len(missing) < len(cols) or (default is None and not g.startswith("plane")):
            if missing:
                pb.add(f"schedule.segments ({path.name})", f"missing column(s) {missing}: {g} needs {list(cols)}")
                return None
            groups[g] = cols
    rows = []
    for r, line in enumerate(table[1:], start=1):
        if not any(c.strip() for c in line):
            continue
        if len(line) != len(head):
            pb.add(f"schedule.segments ({path.name}) row {r}", f"expected {len(head)} cells as the header, got {len(line)}")
            continue
        cells = dict(zip(head, (c.strip() for c in line)))
        row = {}
        for g, cols in groups.items():
            if not any(cells[c] for c in cols) and (GROUPS[g][1] is not None or g.startswith("plane")):
                continue  # the group's cells left empty in this row: its default
            row[g] = [_cell(pb, f"schedule.segments ({path.name}) row {r} column {c}", cells[c], text=True) for c in cols]
        rows.append((f"schedule.segments ({path.name}) row {r}", row))
    return rows


def _from_toml(pb, tables) -> list[tuple] | None:
    """(label, {group: list of numbers}) rows from `[[schedule.segments]]` tables."""
    rows = []
    for k, tab in enumerate(tables):
        if not isinstance(tab, dict):
            pb.add(f"schedule.segments[{k}]", f"expected a table, got {tab!r}")
            continue
        row = {}
        for key, v in tab.items():
            if key not in GROUPS:
                pb.add(f"schedule.segments[{k}].{key}", f"unknown field; expected some of {list(GROUPS)}")
                continue
            n = len(GROUPS[key][0])
            vals = [v] if n == 1 and not isinstance(v, list) else v
            if not isinstance(vals, list) or len(vals) != n:
                pb.add(f"schedule.segments[{k}].{key}", f"expected {'a number' if n == 1 else f'a list of {n} numbers'}, got {v!r}")
                continue
            row[key] = [_cell(pb, f"schedule.segments[{k}].{key}", x) for x in vals]
        rows.append((f"schedule.segments[{k}]", row))
    return rows


def _checked(pb, rows, dt: float) -> list[dict]:
    """Every (label, row) complete and consistent; the rows."""
    out, t_prev, rot_prev = [], 0.0, [0.0] * 3
    for label, row in rows:
        if any(x is None for v in row.values() for x in v):
            continue
        for g in ("t", "pos"):
            if g not in row:
                pb.add(label, f"missing {g}")
        if "t" not in row or "pos" not in row:
            continue
        t = row["t"][0]
        if t <= t_prev:
            pb.add(f"{label}.t", f"expected a time after {t_prev:g} s (the row before's, or the start), got {t:g}: "
                                 "waypoints out of order")
        elif t - t_prev < dt * (1 - 1e-9):
            pb.add(f"{label}.t", f"expected at least one step of sim.dt ({dt:g} s) after {t_prev:g} s, got {t:g}")
        t_prev = max(t, t_prev)
        rot = row.get("rot", [0.0] * 3)
        if "plane_normal" in row and rot != rot_prev:
            pb.add(f"{label}.rot", f"a segment that ends on its plane keeps the orientation: expected the row before's "
                                   f"{rot_prev}, got {rot}")
        rot_prev = rot
        sel = np.asarray(row.get("selection", [1.0] * 6))
        if not np.all((sel == 0) | (sel == 1)):
            pb.add(f"{label}.selection", f"expected six 0/1 (1 motion axis, 0 force axis), got {sel.tolist()}")
        wrench = np.asarray(row.get("wrench", [0.0] * 6))
        on_motion = [a for a, s, w in zip(AXES, sel, wrench) if s == 1 and w != 0]
        if on_motion:
            pb.add(f"{label}.wrench", f"nonzero on motion axes {on_motion} (selection 1): a wrench acts on force axes")
        has_point, has_normal = "plane_point" in row, "plane_normal" in row
        if has_point != has_normal:
            pb.add(label, "an end plane needs both plane_point and plane_normal")
        elif has_normal and np.linalg.norm(row["plane_normal"]) < 1e-12:
            pb.add(f"{label}.plane_normal", f"expected a nonzero normal, got {row['plane_normal']}")
        out.append(row)
    return out


def csv_path(spec, base: Path) -> str:
    """The resolved CSV file a `segments` setting names ("" for tables)."""
    return str((base / spec).resolve()) if isinstance(spec, str) else ""


def load(pb, spec, base: Path, quat0, dt: float) -> schedule.Segments | None:
    """`schedule.Segments` from `segments` (a CSV path relative to `base`, or a list of tables),
    starting from the initial tool orientation quat0 (4,) in {C}, each at least a step of dt
    long; None (and problems) if bad."""
    if isinstance(spec, str):
        path = Path(csv_path(spec, base))
        rows, field = _from_csv(pb, path), f"schedule.segments ({path.name})"
    elif isinstance(spec, list):
        rows, field = _from_toml(pb, spec), "schedule.segments"
    else:
        pb.add("schedule.segments", f"expected a CSV file name or [[schedule.segments]] tables, got {spec!r}")
        return None
    if rows is None:
        return None
    if not rows:
        pb.add(field, "expected at least one segment")
        return None
    if len(rows) > MAX_SEGMENTS:
        pb.add(field, f"expected at most {MAX_SEGMENTS} segments, got {len(rows)}")
        return None
    checked = _checked(pb, rows, dt)
    if pb or len(checked) != len(rows):
        return None
    return _segments(checked, np.asarray(quat0, float))


def _mul(a, b) -> np.ndarray:
    """Hamilton product (float64 NumPy)."""
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def _exp(phi) -> np.ndarray:
    """The unit quaternion of rotation vector phi (float64 NumPy)."""
    th = np.linalg.norm(phi)
    return np.concatenate([[math.cos(th / 2)], (math.sin(th / 2) / th if th > 1e-15 else 0.5) * phi])


def _log(q) -> np.ndarray:
    """The rotation vector of a unit quaternion (NumPy, the shorter way round)."""
    q = q if q[0] >= 0 else -q
    v = np.linalg.norm(q[1:])
    return np.zeros(3) if v < 1e-15 else 2.0 * math.atan2(v, q[0]) * q[1:] / v


def _segments(rows, quat0) -> schedule.Segments:
    """Segments from checked rows: each turns from the orientation the one before aims at."""
    fields = {f: [] for f in schedule.Segments._fields}
    t_prev, q = 0.0, quat0
    for row in rows:
        target = np.asarray(row["pos"], float)
        q_target = _mul(_exp(np.asarray(row.get("rot", [0.0] * 3), float)), quat0)
        normal = np.asarray(row.get("plane_normal", [0.0] * 3), float)
        fields["duration"].append(row["t"][0] - t_prev)
        fields["target"].append(target)
        fields["quat"].append(q)
        fields["rot"].append(_log(_mul(q_target, q * np.array([1.0, -1, -1, -1]))))
        fields["wrench"].append(np.asarray(row.get("wrench", [0.0] * 6), float))
        fields["selection"].append(np.asarray(row.get("selection", [1.0] * 6), float))
        fields["point"].append(np.asarray(row.get("plane_point", [0.0] * 3), float))
        fields["normal"].append(normal / np.linalg.norm(normal) if normal.any() else normal)
        t_prev, q = row["t"][0], q_target
    return schedule.Segments(*(np.asarray(fields[f], float) for f in schedule.Segments._fields))
