"""TOML input files: reading them, and checking their fields against a schema.

A schema is {section: {field: (default, kind)}}; `REQUIRED` as a default marks a required field.
Kinds: "str", "pos" (> 0), "nonneg" (>= 0), "real", "vec3", "vec6", "sel" (six 0/1), "names"
(distinct strings), "rows3" (a list of [x, y, z]), "arm" (left as read, checked by the caller),
or a tuple of the allowed values. Numbers are checked in the dtype the run computes in
(`rollout.out_of_range`).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from coopctl import rollout
from coopctl.errors import ConfigError
from coopctl.files import read_bytes

REQUIRED = object()  # the default of a required field


def read_toml(path: Path, what: str = "file") -> dict:
    """Parse a TOML file, turning every failure into a `ConfigError` that names the file."""
    raw = read_bytes(path, what)
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError([(str(path), what, f"is not UTF-8 text (byte {e.start})")]) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([(str(path), what, f"is not valid TOML: {e}")]) from None


def number(pb, field, v, kind):
    """A float from a TOML value, checked against kind (pos, nonneg, real); None if bad."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        pb.add(field, f"expected a number, got {v!r}")
        return None
    v = float(v)
    if not math.isfinite(v):
        pb.add(field, f"expected a finite number, got {v}")
    elif rollout.out_of_range(v):
        pb.add(field, rollout.out_of_range(v))
    elif kind == "pos" and v <= 0:
        pb.add(field, f"expected a positive number, got {v}")
    elif kind == "nonneg" and v < 0:
        pb.add(field, f"expected a number >= 0, got {v}")
    else:
        return v
    return None


def vector(pb, field, v, n, kind="real"):
    """A length-n float vector from a TOML list; None if bad."""
    if not isinstance(v, list) or len(v) != n:
        pb.add(field, f"expected a list of {n} numbers, got {v!r}")
        return None
    out = [number(pb, f"{field}[{i}]", x, kind) for i, x in enumerate(v)]
    return None if any(x is None for x in out) else np.array(out)


def _value(pb, field, v, kind):
    """One present field's value checked against its kind; None if bad."""
    if isinstance(kind, tuple):
        if v not in kind:
            pb.add(field, f"expected one of {list(kind)}, got {v!r}")
            v = None
    elif kind == "str":
        if not isinstance(v, str) or not v:
            pb.add(field, f"expected a non-empty string, got {v!r}")
            v = None
    elif kind == "names":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            pb.add(field, f"expected a list of site names, got {v!r}")
            v = None
        elif len(set(v)) != len(v):
            pb.add(field, f"expected distinct site names, got {v!r}")
            v = None
    elif kind in ("pos", "nonneg", "real"):
        v = number(pb, field, v, kind)
    elif kind == "vec3":
        v = vector(pb, field, v, 3)
    elif kind == "vec6":
        v = vector(pb, field, v, 6)
    elif kind == "sel":
        if not isinstance(v, list) or len(v) != 6 or any(
            isinstance(x, bool) or x not in (0, 1) for x in v
        ):
            pb.add(field, f"expected a list of six 0/1 values (1 motion, 0 force axis), got {v!r}")
            v = None
        else:
            v = np.array(v, float)
    elif kind == "rows3":
        if not isinstance(v, list) or not v:
            pb.add(field, f"expected a list of [x, y, z] rows, got {v!r}")
            v = None
        else:
            rows = [vector(pb, f"{field}[{i}]", r, 3) for i, r in enumerate(v)]
            v = None if any(r is None for r in rows) else np.stack(rows)
    return v


def check_fields(pb, doc, schema: dict, required: tuple = ()) -> dict:
    """Unknown and missing sections and fields, and value types; returns section -> field -> value
    (a default where the field is absent: a list default as a float array, None if required)."""
    out = {}
    if not isinstance(doc, dict):
        pb.add("(top)", "expected TOML tables")
        return out
    for sec in doc:
        if sec not in schema:
            pb.add(sec, f"unknown section; expected one of {sorted(schema)}")
    for sec, fields in schema.items():
        table = doc.get(sec)
        if table is None:
            if sec in required:
                pb.add(sec, "missing section")
            table = {}
        if not isinstance(table, dict):
            pb.add(sec, f"expected a table, got {table!r}")
            table = {}
        for key in table:
            if key not in fields:
                pb.add(f"{sec}.{key}", f"unknown field; expected one of {sorted(fields)}")
        vals = out.setdefault(sec, {})
        for key, (default, kind) in fields.items():
            field = f"{sec}.{key}"
            if key in table:
                vals[key] = _value(pb, field, table[key], kind)
            elif default is REQUIRED:
                pb.add(field, "missing field")
                vals[key] = None
            else:
                vals[key] = np.array(default, float) if isinstance(default, list) else default
    return out
