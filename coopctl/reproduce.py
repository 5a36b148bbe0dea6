"""Re-run one recorded sample of a Monte Carlo or sweep folder with the program that made it, and compare.

Everything is read from the folder's `summary.json` and checked before use: the input files by
the SHA-256 the run recorded (their paths are stored resolved, so it works from any directory),
the gain sets by their digest, every count against bounds. The sample's whole chunk re-runs
through the same function the command ran (`montecarlo.run_blocks`, `sweep.evaluate`), in the
recorded dtype, so an untouched result reproduces bit for bit.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from coopctl import files, kernel, runs
from coopctl.errors import ConfigError

MAX_SEEDS = 1_000_000
MAX_ROWS = 50_000_000


class Outcome(NamedTuple):
    """What was compared: (quantity, recorded, re-run) rows, and the verdict."""

    what: str
    rows: list
    same: bool  # bit for bit
    worst: float  # largest |a - b| - atol, relative to |a| (0 when within atol)
    ok: bool
    notes: tuple = ()  # versions or platform that differ from the run's


def folder_of(result) -> Path:
    """The run folder of a `reproduce` argument: the folder, or the folder of a file in it."""
    p = Path(result)
    return p.parent if p.is_file() else p


def _summary(folder: Path) -> tuple[dict, dict, dict]:
    where = str(folder / "summary.json")
    doc = files.read_json(folder / "summary.json", "summary.json")
    run = doc.get("run")
    if not (isinstance(run, dict) and isinstance(run.get("identity"), dict) and isinstance(run.get("inputs"), dict)):
        raise ConfigError([(where, "run", "expected the record of a montecarlo or sweep run of this coopctl version")])
    return doc, run["identity"], run["inputs"]


def recorded_dtype(folder) -> str:
    """The dtype a recorded run computed in ("float32" or "float64")."""
    folder = folder_of(folder)
    _, ident, _ = _summary(folder)
    dt = ident.get("dtype")
    if dt not in ("float32", "float64"):
        raise ConfigError([(str(folder / "summary.json"), "run.identity.dtype", f"expected float32 or float64, got {dt!r}")])
    return dt


def _inputs(where: str, ident: dict, inputs: dict) -> dict:
    """The run's input files, each checked against the SHA-256 it had then."""
    out = {}
    for role, path in inputs.items():
        want = ident.get(f"file {role}")
        if not isinstance(path, str) or not isinstance(want, str):
            raise ConfigError([(where, f"run.inputs.{role}", "expected a path with its recorded SHA-256")])
        if not Path(path).is_file():
            raise ConfigError([(path, role, "the run's input is missing or not a regular file")])
        try:
            got = files.sha256(path)
        except OSError as e:
            raise ConfigError([(path, role, f"the run's input cannot be read: {e.strerror}")]) from None
        if got != want:
            raise ConfigError([(path, role, "the file changed since the run (its SHA-256 differs from the recorded one)")])
        out[role] = path
    return out


def _count(v, field: str, where: str, hi: int, lo: int = 1) -> int:
    """A whole number read from a file, in [lo, hi]."""
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError([(where, field, f"expected a whole number in [{lo:,}, {hi:,}], got {v!r}")])
    return v


def _setting(where, ident, name, kind, hi=None):
    v = ident.get(f"setting {name}")
    if kind == "count":
        return _count(v, f"run.identity.setting {name}", where, hi)
    if kind == "bool" and isinstance(v, bool):
        return v
    if kind == "real" and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    if kind == "str" and isinstance(v, str):
        return v
    raise ConfigError([(where, f"run.identity.setting {name}", f"expected a {kind}, got {v!r}")])


def _impl(where, ident) -> str:
    """The driver the run recorded (runs before drivers were recorded: XLA)."""
    v = ident.get("setting impl", "xla")
    if v not in kernel.IMPLS:
        raise ConfigError([(where, "run.identity.setting impl", f"expected one of {kernel.IMPLS}, got {v!r}")])
    return v


def _csv_rows(path: Path, start: int, stop: int, limit: int):
    """Header and rows [start, stop) of a CSV written by coopctl (at most `limit` rows read)."""
    try:
        with open(path, newline="") as f:
            r = csv.reader(f)
            header = next(r)
            out = []
            for i, row in enumerate(r):
                if i >= limit:
                    raise ConfigError([(str(path), "rows", f"has more than the {limit:,} rows the run recorded")])
                if start <= i < stop:
                    out.append(row)
                if i + 1 >= stop:
                    break
    except (OSError, StopIteration, csv.Error, UnicodeDecodeError) as e:
        raise ConfigError([(str(path), "csv", f"cannot be read as coopctl's table: {e}")]) from None
    return header, out


def _number(path, column, text):
    try:
        return float(text)
    except (TypeError, ValueError):
        raise ConfigError([(str(path), column, f"expected a number, got {text!r}")]) from None


def _compare(what, pairs, rtol, atol, notes=()) -> Outcome:
    same, worst = True, 0.0
    for _, a, b in pairs:
        both_nan = math.isnan(a) and math.isnan(b)
        same &= a == b or both_nan
        if not both_nan and a != b:
            excess = abs(a - b) - atol
            worst = max(worst, 0.0 if excess <= 0 else excess / max(abs(a), 1e-300) if math.isfinite(excess) else math.inf)
    return Outcome(what, pairs, same, worst, same or worst <= rtol, tuple(notes))


def reproduce(folder, index: int, rtol: float = 1e-5, atol: float = 1e-9, limits: runs.Limits | None = None) -> Outcome:
    """Re-run sample (Monte Carlo) or gain set (sweep) `index` of a recorded folder and compare it,
    quantity by quantity, within `atol + rtol |recorded|`. Call in the recorded dtype (`recorded_dtype`)."""
    import jax

    from coopctl import hic, loss, montecarlo as mc, rollout, scenario as scn, study, sweep as sw

    folder = folder_of(folder)
    where = str(folder / "summary.json")
    doc, ident, inputs = _summary(folder)
    dtype = recorded_dtype(folder)
    if str(np.dtype(rollout.float_dtype())) != dtype:
        raise ConfigError([(where, "dtype", f"the run computed in {dtype}; re-run it in the same dtype"
                                            f"{' (coopctl --x64 reproduce ...)' if dtype == 'float64' else ''}")])
    command = ident.get("command")
    paths = _inputs(where, ident, inputs)
    if "scenario" not in paths:
        raise ConfigError([(where, "run.inputs.scenario", "missing")])
    sc = scn.load_scenario(paths["scenario"])
    now = runs.identity(command, inputs=runs.scenario_files(sc), settings={})
    changed = [k for k in now if k.startswith("file ") and ident.get(k) != now[k]]
    if changed:  # what the scenario loads now (its `extends`, its MJCF) is not what the run loaded
        raise ConfigError([(paths["scenario"], changed[0][5:], "the file the scenario loads now differs from the run's")])
    backend = _setting(where, ident, "backend", "str")
    if backend != sc.config.backend:
        sc = scn.with_backend(sc, backend)
    steps = _setting(where, ident, "steps", "count", rollout.INT32_MAX)
    limits = limits or runs.default_limits()
    notes = [f"{k}: the run had {ident.get(k)}, this is {v}" for k, v in runs.versions().items() if ident.get(k) != v]
    if command == "montecarlo":
        if "study" not in paths:
            raise ConfigError([(where, "run.inputs.study", "missing")])
        n = _setting(where, ident, "samples", "count", rollout.INT32_MAX)
        chunk = _setting(where, ident, "chunk", "count", n)
        labels = doc.get("gains")
        if not (isinstance(labels, list) and labels and all(isinstance(l, str) for l in labels)):
            raise ConfigError([(where, "gains", f"expected the list of gain-set labels, got {labels!r}")])
        if index >= n:
            raise ConfigError([(str(folder / "samples.csv"), "--sample", f"expected an index below {n}, got {index}")])
        values = doc.get("gain_values")
        try:
            sets = [np.asarray(values[l], np.float64) for l in labels]
            ok = all(g.shape == (3, 6) for g in sets) and runs.array_digest(*sets) == ident.get("array gains")
        except (TypeError, KeyError, ValueError):
            ok = False
        if not ok:
            raise ConfigError([(where, "gain_values", "do not match the gain sets the run recorded")])
        st = study.load(paths["study"], sc.n_arms)._replace(samples=n, chunk=chunk)
        if rollout.n_steps_of(sc, st.duration) != steps:
            raise ConfigError([(where, "steps", "the study's duration gives another step count than the run's")])
        start = index // chunk * chunk
        runs.check_work(limits, "reproduce", sample_steps=chunk * len(sets) * steps, memory=chunk * len(sets) * 20_000)
        gains = hic.Gains(*(np.stack([g[j] for g in sets]) for j in range(3)))
        (_, m), = mc.run_blocks(sc, st, gains, [np.arange(start, min(n, start + chunk))], _impl(where, ident))
        path = folder / "samples.csv"
        header, row = _csv_rows(path, index, index + 1, n)
        suffix = "" if len(labels) == 1 else f"@{labels[0]}"
        got = dict(zip(header, row[0])) if row else {}
        pairs = []
        for f in loss.Metrics._fields:
            if f + suffix not in got:
                raise ConfigError([(str(path), f + suffix, "missing column")])
            pairs.append((f, _number(path, f + suffix, got[f + suffix]), float(np.asarray(getattr(m, f))[index - start, 0])))
        return _compare(f"sample {index} of the study {paths['study']}", pairs, rtol, atol, notes)
    if command == "sweep":
        b = _count(doc.get("gain_sets"), "gain_sets", where, MAX_ROWS)
        chunk = _setting(where, ident, "chunk", "count", max(b, 1))
        seeds = _setting(where, ident, "seeds", "count", MAX_SEEDS)
        seed = _count(ident.get("setting seed"), "run.identity.setting seed", where, rollout.INT32_MAX, lo=0)
        noise = _setting(where, ident, "noise", "bool")
        w_motion = _setting(where, ident, "w_motion", "real")
        alpha = doc.get("alpha")  # the tables' CVaR level: not part of the chunks, so not of the identity
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha <= 1:
            raise ConfigError([(where, "alpha", f"expected a CVaR level in (0, 1], got {alpha!r}")])
        if not 1 <= seeds or index >= b:
            raise ConfigError([(str(folder / "results.csv"), "--sample", f"expected an index below {b}, got {index}")])
        path = folder / "results.csv"
        header, body = _csv_rows(path, 0, b, b)
        cols = [n.replace(".", "_") for n in sw.NAMES]
        if len(body) != b or any(c not in header for c in cols):
            raise ConfigError([(str(path), "rows", f"expected {b} gain sets with the columns {cols}")])
        at = [header.index(c) for c in cols]
        gain_sets = np.array([[_number(path, header[j], r[j]) for j in at] for r in body]).reshape(b, 3, 6)
        if runs.array_digest(gain_sets) != ident.get("array gain_sets"):
            raise ConfigError([(str(path), "gains", "the gain sets differ from the ones the run recorded")])
        start = index // chunk * chunk
        runs.check_work(limits, "reproduce", sample_steps=chunk * seeds * steps, memory=chunk * seeds * 20_000 + b * 200)
        keys = jax.random.split(jax.random.key(seed), seeds)
        m = sw.evaluate(sc, gain_sets[start:start + chunk], keys, chunk, duration=steps * sc.config.dt,
                        weights=w_motion, noise=noise, impl=_impl(where, ident))
        r = sw.rows(m, alpha)[index - start]
        rec = dict(zip(header, body[index]))
        pairs = [(f, _number(path, f, rec.get(f)), float(getattr(r, f))) for f in sw.Row._fields]
        return _compare(f"gain set {index} of the sweep in {folder}", pairs, rtol, atol, notes)
    raise ConfigError([(where, "run.identity.command", f"expected a montecarlo or sweep run, got {command!r}")])
