"""Monte Carlo study files: which plant parameters are uncertain, how they are drawn, the limits.

A study TOML has a `[study]` table (samples, seed, duration, chunk, noise, settle, w_motion,
scenario), a `[limits]` table (a failure is a metric above its limit) and a `[perturb]` table
of `name = {dist = ..., ...}`. Every name, its unit and its shape are in `uncertainty.PARAMS`;
every distribution and its fields in `uncertainty.DISTS`; a distribution field may be a number
or a list as long as the parameter's last axis (per axis or per arm values). This module only
parses; the sampling model (`draw`, `from_normal`, `invalid`, `dims`) is `coopctl.uncertainty`'s,
named here too for the callers that still import it from here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from coopctl import files, requirements, rollout
from coopctl.errors import ConfigError, Problems
from coopctl.tomlfile import read_toml
from coopctl.uncertainty import (APPLY, DISTS, PARAMS, Draw, dims, draw, from_normal, invalid,  # noqa: F401  (callers)
                                 shape_of)


METRICS = ("objective", "rms_force", "rms_depth", "internal_max")
LIMIT_UNITS = {"objective": "1", "rms_force": "N", "rms_depth": "m", "internal_max": "N"}
STUDY_FIELDS = {  # field -> (default, kind)
    "scenario": ("peel_off", "str"),
    "samples": (1000, "count"),
    "seed": (0, "seed"),
    "duration": (10.0, "pos"),
    "chunk": (0, "seed"),  # samples per batch; 0: `policy.batch` for the device
    "noise": (True, "bool"),
    "settle": (0.0, "nonneg"),
    "w_motion": (1e3, "nonneg"),
}


class Study(NamedTuple):
    """A validated study: settings, limits {metric: value}, draws, and where it came from."""

    scenario: str
    samples: int
    seed: int
    duration: float
    chunk: int
    noise: bool
    settle: float
    w_motion: float
    limits: dict
    draws: tuple
    source: str = ""
    requirements: tuple = ()  # `coopctl.requirements.Requirement`s the study adds to its scenario's


def columns(draws, n_arms: int) -> list[str]:
    """Flat column names of the drawn values, e.g. `com_offset.x`, `arm_M_scale.1`, `grasp_pos_error.0.z`."""
    axes = {3: "xyz", 6: ("fx", "fy", "fz", "tx", "ty", "tz")}
    out = []
    for d in draws:
        shape = shape_of(d.name, n_arms)
        if not shape:
            out.append(d.name)
            continue
        for idx in np.ndindex(*shape):
            parts = [str(i) for i in idx[:-1]]
            last = shape[-1]
            is_arm = PARAMS[d.name].shape[-1] == "N"
            parts.append(str(idx[-1]) if is_arm or last not in axes else axes[last][idx[-1]])
            out.append(".".join([d.name, *parts]))
    return out


def _num(pb, field, v):
    """A finite float in the run's dtype, or None."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        pb.add(field, f"expected a finite number, got {v!r}")
        return None
    if rollout.out_of_range(float(v)):
        pb.add(field, rollout.out_of_range(float(v)))
        return None
    return float(v)


def _args(pb, field, v, length):
    """A distribution field: a number or a list of `length` numbers -> tuple of floats, or None."""
    if isinstance(v, list):
        if len(v) != length:
            pb.add(field, f"expected a number or a list of {length} numbers, got a list of {len(v)}")
            return None
        vals = [_num(pb, f"{field}[{i}]", x) for i, x in enumerate(v)]
        return None if None in vals else tuple(vals)
    x = _num(pb, field, v)
    return None if x is None else (x,)


def _lowest(dist, a) -> float:
    """The smallest value a distribution can take (lognormal: above 0, never 0)."""
    if dist in ("uniform", "truncnormal"):
        return min(a["low"])
    if dist == "constant":
        return min(a["value"])
    return 0.0 if dist == "lognormal" else -math.inf


def _draw_spec(pb, name, spec, n_arms):
    """One `[perturb]` entry as a `Draw`, or None."""
    field = f"perturb.{name}"
    if name not in PARAMS:
        pb.add(field, f"unknown parameter; expected one of {sorted(PARAMS)}")
        return None
    if not isinstance(spec, dict):
        pb.add(field, f"expected a table such as {{dist = \"normal\", mean = 0.0, std = 0.01}}, got {spec!r}")
        return None
    p = PARAMS[name]
    dist = spec.get("dist")
    if dist not in DISTS:
        pb.add(f"{field}.dist", f"expected one of {list(DISTS)}, got {dist!r}")
        return None
    apply = spec.get("apply", "plant")
    if apply not in APPLY:
        pb.add(f"{field}.apply", f"expected one of {list(APPLY)}, got {apply!r}")
        return None
    if apply != "plant" and not p.model_too:
        pb.add(f"{field}.apply", f"{name} is a property of the plant only; expected \"plant\", got {apply!r}")
        return None
    unknown = set(spec) - {"dist", "apply", *DISTS[dist]}
    if unknown:
        pb.add(field, f"unknown field(s) {sorted(unknown)} for dist = {dist!r}; expected {list(DISTS[dist])} (and apply)")
    missing = [f for f in DISTS[dist] if f not in spec]
    if missing:
        pb.add(field, f"dist = {dist!r} needs {list(DISTS[dist])}; missing {missing}")
        return None
    shape = shape_of(name, n_arms)
    length = shape[-1] if shape else 1
    a = {f: _args(pb, f"{field}.{f}", spec[f], length) for f in DISTS[dist]}
    if any(v is None for v in a.values()):
        return None
    bad = len(pb.items)
    for f in ("std", "sigma"):
        if f in a and min(a[f]) <= 0:
            pb.add(f"{field}.{f}", f"expected a positive {f}, got {min(a[f])}")
    if "low" in a and any(lo >= hi for lo, hi in zip(np.broadcast_to(a["low"], length), np.broadcast_to(a["high"], length))):
        pb.add(f"{field}.low", f"expected low < high, got low = {list(a['low'])}, high = {list(a['high'])}")
    if dist == "lognormal" and min(a["median"]) <= 0:
        pb.add(f"{field}.median", f"expected a positive median, got {min(a['median'])}")
    if len(pb.items) > bad:
        return None
    lo = _lowest(dist, a)
    if p.support == "pos" and lo <= 0 and dist != "lognormal":
        pb.add(field, f"{name} must stay > 0, but dist = {dist!r} can reach {lo:g}; use a lognormal or bound it above 0 (uniform or truncnormal low > 0)")
        return None
    if p.support == "nonneg" and lo < 0:
        pb.add(field, f"{name} must stay >= 0, but dist = {dist!r} can reach {lo:g}; use a lognormal or bound it (low >= 0)")
        return None
    return Draw(name, dist, tuple(a[f] for f in DISTS[dist]), apply)


def _setting(pb, field, v, kind):
    """One `[study]` field checked against its kind."""
    if kind == "str":
        if not isinstance(v, str) or not v:
            pb.add(field, f"expected a scenario name or path, got {v!r}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            pb.add(field, f"expected true or false, got {v!r}")
        return v
    if kind in ("count", "seed"):
        ok = isinstance(v, int) and not isinstance(v, bool) and (v >= 1 if kind == "count" else v >= 0) and v <= rollout.INT32_MAX
        if not ok:
            pb.add(field, f"expected an integer {'>= 1' if kind == 'count' else '>= 0'} and <= {rollout.INT32_MAX:,}, got {v!r}")
        return v
    x = _num(pb, field, v)
    if x is not None and ((kind == "pos" and x <= 0) or (kind == "nonneg" and x < 0)):
        pb.add(field, f"expected a number {'> 0' if kind == 'pos' else '>= 0'}, got {x:g}")
    return x


def parse(doc: dict, n_arms: int, source: str = "study") -> Study:
    """Validate a parsed study TOML for a scene of `n_arms` arms; `ConfigError` lists every problem."""
    pb = Problems(source)
    for sec in set(doc) - {"study", "limits", "perturb", "requirements"}:
        pb.add(sec, "unknown section; expected [study], [limits], [perturb] and [requirements]")
    st = doc.get("study", {})
    if not isinstance(st, dict):
        pb.add("study", "expected a table")
        st = {}
    for k in set(st) - set(STUDY_FIELDS):
        pb.add(f"study.{k}", f"unknown field; expected one of {sorted(STUDY_FIELDS)}")
    vals = {k: _setting(pb, f"study.{k}", st.get(k, d), kind) for k, (d, kind) in STUDY_FIELDS.items()}
    limits = doc.get("limits", {})
    lim = {}
    if not isinstance(limits, dict):
        pb.add("limits", "expected a table of metric = limit")
        limits = {}
    for k, v in limits.items():
        if k not in METRICS:
            pb.add(f"limits.{k}", f"unknown metric; expected one of {list(METRICS)} (divergence is always a failure)")
            continue
        x = _num(pb, f"limits.{k}", v)
        if x is not None and x <= 0:
            pb.add(f"limits.{k}", f"expected a positive limit in {LIMIT_UNITS[k]}, got {x:g}")
        lim[k] = x
    per = doc.get("perturb", {})
    if not isinstance(per, dict):
        pb.add("perturb", "expected a table of name = {dist = ..., ...}")
        per = {}
    draws = [_draw_spec(pb, name, spec, n_arms) for name, spec in per.items()]
    if isinstance(vals["settle"], float) and isinstance(vals["duration"], float) and vals["settle"] >= vals["duration"]:
        pb.add("study.settle", f"expected less than study.duration ({vals['duration']:g} s), got {vals['settle']:g}")
    if pb:
        raise pb.error()
    order = list(PARAMS)
    draws = tuple(sorted(draws, key=lambda d: order.index(d.name)))
    reqs = requirements.parse(doc["requirements"], source) if "requirements" in doc else ()
    return Study(limits=lim, draws=draws, source=source, requirements=reqs, **vals)


def steps(st: Study, scenario) -> tuple[int, int]:
    """(steps, settling steps) of the study's horizon at the scenario's dt; refuses a duration
    that is no whole step or a settle that leaves no step to measure."""
    dt = scenario.config.dt
    try:
        n = rollout.n_steps_of(scenario, st.duration)
    except ConfigError as e:
        raise ConfigError([(st.source, "study.duration", m) for _, _, m in e.problems]) from None
    skip = round(st.settle / dt)
    if skip >= n:
        raise ConfigError([(st.source, "study.settle", f"{st.settle:g} s rounds to {skip:,} steps of {dt:g} s, and study.duration "
                                                        f"to {n:,}: expected at least one step after the settle")])
    return n, skip


STUDY_DIRS = (Path(__file__).parent / "tuning", Path(__file__).parent.parent / "tuning")


def resolve(name_or_path) -> Path:
    """A study file: an existing path, or the name of a bundled one (`peel_off_robustness`)."""
    return files.find(name_or_path, STUDY_DIRS, "study", "--study")


def load(path, n_arms: int) -> Study:
    """Read and validate a study TOML file."""
    path = files.check_readable(path, "--study")
    doc = read_toml(path, "study")
    if not doc:
        raise ConfigError([(str(path), "study", "the file is empty; expected [study], [limits] and [perturb] tables")])
    return parse(doc, n_arms, str(path))


def scenario_of(path) -> str:
    """The `study.scenario` of a study file, resolved next to it when it is a relative path."""
    path = files.check_readable(path, "--study")
    st = read_toml(path, "study").get("study", {})
    name = st.get("scenario", STUDY_FIELDS["scenario"][0]) if isinstance(st, dict) else "peel_off"
    if not isinstance(name, str):
        raise ConfigError([(str(path), "study.scenario", f"expected a scenario name or a scenario TOML path, got {name!r}")])
    if isinstance(name, str) and (name.endswith(".toml") or "/" in name) and not Path(name).is_absolute():
        cand = path.parent / name
        if cand.is_file():
            return str(cand)
    return name
