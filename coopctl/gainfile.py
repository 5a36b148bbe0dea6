"""Gains files: TOML with a `[gains]` table of M, D, K (six numbers each, axes x y z rx ry rz in {C})."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coopctl import hic
from coopctl.errors import Problems
from coopctl.files import atomic
from coopctl.tomlfile import read_toml, vector


def load_gains(path) -> hic.Gains:
    """Read and validate a gains TOML file (the `[gains]` table of a scenario has the same form)."""
    path = Path(path)
    doc = read_toml(path, "gains")
    pb = Problems(str(path))
    table = doc.get("gains")
    if not isinstance(table, dict):
        pb.add("gains", "missing [gains] table with M, D, K")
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


def save_gains(gains: hic.Gains, path, meta: dict | None = None) -> None:
    """Write gains (diagonals (6,) of M_t, D_t, K_t) as TOML, atomically; `meta` adds a [meta] table."""
    lines = []
    if meta:
        lines.append("[meta]")
        for k, v in meta.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    lines.append("[gains]   # target impedance in {C}: x y z rx ry rz")
    for name, g in zip(hic.Gains._fields, gains):
        g = np.asarray(g, np.float64).reshape(-1)
        lines.append(f"{name} = [{', '.join(repr(float(x)) for x in g)}]")
    with atomic(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _toml_value(v):
    """A TOML literal of a bool, a number or a string."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
