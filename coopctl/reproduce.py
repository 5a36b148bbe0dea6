"""Re-run one recorded sample of a Monte Carlo or sweep folder with the program that made it, and compare.

Everything is read from the folder's `summary.json` and checked before use: the input files by
the SHA-256 the run recorded (their paths are stored resolved, so it works from any directory),
the gain sets by their digest (gain schedules rebuilt from the records of summary.json, their
knots checked exactly against it), every count against bounds, the work against the limits. The
sample's whole chunk re-runs through the same function the command ran (`montecarlo.run_blocks`,
with the run's importance-sampling proposal if it had one; `sweep.evaluate`), in the recorded
dtype, so an untouched result reproduces bit for bit.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import numpy as np

from coopctl import (files, gainsched, hic, loss, montecarlo as mc, policy, rollout, runs, scenario as scn, schedule,
                     study, sweep as sw, work)
from coopctl.errors import ConfigError, Problems

MAX_SEEDS = 1_000_000
MAX_ROWS = 50_000_000
COMMANDS = ("montecarlo", "sweep")  # the commands whose folders `reproduce` re-runs


class Outcome(NamedTuple):
    """What was compared: (quantity, recorded, re-run) rows, and the verdict."""

    what: str
    rows: list
    same: bool  # bit for bit
    worst: float  # largest |a - b| - atol, relative to |a| (0 when within atol)
    ok: bool
    notes: tuple = ()  # versions or platform that differ from the run's
    estimate: str = ""  # the re-run's work (`work.Estimate`), checked against the limits before it started


class Plan(NamedTuple):
    """A checked re-run, not yet started: what it re-runs, its work estimate (text, within the
    limits), `rerun()` -> [(quantity, recorded, re-run)], and notes on versions that differ."""

    what: str
    estimate: str
    rerun: Callable[[], list]
    notes: tuple = ()


class _Run(NamedTuple):
    """What every re-run reads from a folder: its summary, identity, checked inputs, the scenario as
    the run had it (backend included), the step count, the limits and the version notes."""

    folder: Path
    where: str
    doc: dict
    ident: dict
    paths: dict
    sc: object
    steps: int
    limits: work.Limits
    notes: tuple


def folder_of(result) -> Path:
    """The run folder of a `reproduce` argument: the folder, or the folder of a file in it."""
    p = Path(result)
    return p.parent if p.is_file() else p


def _made_by(folder: Path) -> list[str]:
    """The coopctl commands whose runs wrote into `folder` (their `.coopctl/<command>/.../run.json`)."""
    mark = folder / files.MARK
    try:
        return sorted({p.relative_to(mark).parts[0] for p in mark.rglob("run.json")}) if mark.is_dir() else []
    except OSError:
        return []


def _not_ours(command: str) -> str:
    """What to say of a folder that another command made."""
    return (f"holds the results of a coopctl {command} run; reproduce re-runs one sample of a "
            f"{' or '.join(COMMANDS)} folder (the folder of its summary.json)")


def _summary(folder: Path) -> tuple[dict, dict, dict]:
    """A montecarlo or sweep folder's summary, identity and inputs; another command's folder named as such."""
    where = str(folder / "summary.json")
    other = [c for c in _made_by(folder) if c not in COMMANDS]
    if other and files.unreadable(folder / "summary.json"):  # a tune folder: report.json, no summary.json
        raise ConfigError([(str(folder), "reproduce", _not_ours(other[0]))])
    doc = files.read_json(folder / "summary.json", "summary.json")
    rec = doc.get("run")
    if not (isinstance(rec, dict) and isinstance(rec.get("identity"), dict) and isinstance(rec.get("inputs"), dict)):
        if other:
            raise ConfigError([(str(folder), "reproduce", _not_ours(other[0]))])
        raise ConfigError([(where, "run", "expected the record of a montecarlo or sweep run of this coopctl version")])
    command = rec["identity"].get("command")
    if command not in COMMANDS:
        raise ConfigError([(where, "run.identity.command", _not_ours(command) if isinstance(command, str) and command
                            else f"expected a montecarlo or sweep run, got {command!r}")])
    return doc, rec["identity"], rec["inputs"]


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
        reason = files.unreadable(path)
        if reason is not None:
            said = "is missing" if reason == "no such file" else reason
            raise ConfigError([(path, role, f"the run's input {said}")])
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
    if v not in policy.IMPLS:
        raise ConfigError([(where, "run.identity.setting impl", f"expected one of {policy.IMPLS}, got {v!r}")])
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


def _setup(folder: Path, limits: work.Limits | None) -> _Run:
    """The folder's record, checked: the dtype, the inputs by SHA-256, the scenario and what it loads."""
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
    if backend != sc.plant.name:
        sc = scn.with_backend(sc, backend)
    steps = _setting(where, ident, "steps", "count", rollout.INT32_MAX)
    notes = tuple(f"{k}: the run had {ident.get(k)}, this is {v}" for k, v in runs.versions().items() if ident.get(k) != v)
    return _Run(folder, where, doc, ident, paths, sc, steps, limits or work.default_limits(), notes)


def _check(r: _Run, runs_: int, steps: int, rows: int = 0) -> str:
    """The work of re-running `runs_` sample runs of `steps` steps (and re-reading `rows` sweep rows),
    refused past the limits before anything starts; else the estimate, as text."""
    est = work.Estimate(runs_ * steps, work.BASE_MEMORY + runs_ * work.SAMPLE_MEMORY + rows * work.SWEEP_ROW_REPRODUCE)
    return work.check(r.limits, "reproduce", est)


def _schedule(r: _Run, rec, field: str):
    """A gain schedule rebuilt from its record (`gainsched.record`) at `field` of summary.json,
    checked against the scenario and the run's times, by and tau (`setting schedule`)."""
    try:
        s = gainsched.from_record(rec)
    except (TypeError, KeyError, ValueError):
        raise ConfigError([(r.where, field, "expected a gain schedule's record: M, D, K, times, by and tau")]) from None
    pb = Problems(r.where)
    gainsched.check(pb, s, schedule.phases(r.sc.config.schedule, r.sc.params.plan), r.steps * r.sc.config.dt, field, r.sc.config.dt)
    if pb:
        raise pb.error()
    if gainsched.static(s) != r.ident.get("setting schedule"):
        raise ConfigError([(r.where, field, "times, by or tau differ from the run's (run.identity.setting schedule)")])
    return s


def _gain_values(r: _Run) -> tuple[list, list]:
    """The Monte Carlo run's gain-set labels and gain sets: constants (3, 6), or schedules rebuilt
    from `gain_schedules`; their knots checked against the run's digest, exactly."""
    labels = r.doc.get("gains")
    if not (isinstance(labels, list) and labels and all(isinstance(l, str) for l in labels)):
        raise ConfigError([(r.where, "gains", f"expected the list of gain-set labels, got {labels!r}")])
    values, recs = r.doc.get("gain_values"), r.doc.get("gain_schedules", {})
    try:
        knots = [np.asarray(values[l], np.float64) for l in labels]
        ok = runs.array_digest(*knots) == r.ident.get("array gains")
    except (TypeError, KeyError, ValueError):
        ok = False
    if not ok:
        raise ConfigError([(r.where, "gain_values", "do not match the gain sets the run recorded")])
    if not (isinstance(recs, dict) and set(recs) <= set(labels)):
        raise ConfigError([(r.where, "gain_schedules", f"expected {{label: a schedule's record}} for labels of {labels}")])
    sets = []
    for label, k in zip(labels, knots):
        if label in recs:
            sets.append(_schedule(r, recs[label], f"gain_schedules.{label}"))
            if not np.array_equal(np.stack(gainsched.knots(sets[-1])), k):
                raise ConfigError([(r.where, f"gain_schedules.{label}", "its knots differ from gain_values' (the run's)")])
        elif k.shape == (3, 6):
            sets.append(hic.Gains(*k))
        else:
            raise ConfigError([(r.where, "gain_schedules", f"gain set {label!r} has knots {k.shape} but no schedule")])
    return labels, sets


def _proposal(r: _Run, st: study.Study):
    """The importance-sampling mean shift (`study.dims`,), or the design points' mixture
    (centres (K, `study.dims`), log weights (K,)), the run drew its samples from; None for a
    plain run."""
    estimator = r.ident.get("setting estimator", "plain")
    if estimator == "plain":
        return None
    if estimator != "importance":
        raise ConfigError([(r.where, "run.identity.setting estimator", f"expected plain or importance, got {estimator!r}")])
    dim = study.dims(st.draws, r.sc.n_arms)
    imp = r.doc.get("importance")
    imp = imp if isinstance(imp, dict) else {}
    shift, log_w = imp.get("shift"), imp.get("log_weights")
    number = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    row = lambda v, n: isinstance(v, list) and len(v) == n and all(map(number, v))
    if r.ident.get("setting center") != "design":
        if not row(shift, dim):
            raise ConfigError([(r.where, "importance.shift", f"expected the proposal's mean shift: {dim} finite numbers")])
        return np.asarray(shift, np.float64)
    if not (isinstance(shift, list) and shift and all(row(v, dim) for v in shift)):
        raise ConfigError([(r.where, "importance.shift", f"expected the design points: lists of {dim} finite numbers")])
    if not row(log_w, len(shift)):
        raise ConfigError([(r.where, "importance.log_weights", f"expected {len(shift)} finite numbers, one a design point")])
    return np.asarray(shift, np.float64), np.asarray(log_w, np.float64)


def _montecarlo(r: _Run, index: int) -> Plan:
    """Sample `index` of a Monte Carlo folder: its chunk re-run as the study ran it."""
    where, ident = r.where, r.ident
    if "study" not in r.paths:
        raise ConfigError([(where, "run.inputs.study", "missing")])
    n = _setting(where, ident, "samples", "count", rollout.INT32_MAX)
    chunk = _setting(where, ident, "chunk", "count", n)
    labels, sets = _gain_values(r)
    if index >= n:
        raise ConfigError([(str(r.folder / "samples.csv"), "--sample", f"expected an index below {n}, got {index}")])
    est = _check(r, chunk * len(sets), r.steps)
    st = study.load(r.paths["study"], r.sc.n_arms)._replace(samples=n, chunk=chunk)
    if rollout.n_steps_of(r.sc, st.duration) != r.steps:
        raise ConfigError([(where, "steps", "the study's duration gives another step count than the run's")])
    shift = _proposal(r, st)
    start = index // chunk * chunk
    gains = gainsched.stack(sets, "gain_schedules")
    path = r.folder / "samples.csv"

    def rerun():
        (v, m), = mc.run_blocks(r.sc, st, gains, [np.arange(start, min(n, start + chunk))], _impl(where, ident), shift)
        header, row = _csv_rows(path, index, index + 1, n)
        suffix = "" if len(labels) == 1 else f"@{labels[0]}"
        got = dict(zip(header, row[0])) if row else {}
        pairs = []
        for f in loss.COLUMNS:
            if f + suffix not in got:
                raise ConfigError([(str(path), f + suffix, "missing column")])
            pairs.append((f, _number(path, f + suffix, got[f + suffix]), float(np.asarray(getattr(m, f))[index - start, 0])))
        if shift is not None:
            if "log_weight" not in got:
                raise ConfigError([(str(path), "log_weight", "missing column")])
            pairs.append(("log_weight", _number(path, "log_weight", got["log_weight"]),
                          float(np.asarray(v["log_weight"])[index - start])))
        return pairs

    return Plan(f"sample {index} of the study {r.paths['study']}", est, rerun, r.notes)


def _sweep_schedule(r: _Run) -> tuple:
    """A schedule sweep's base schedule (from summary.json's `schedule`, its knots checked against
    the run's digest) and swept gains; (None, []) for a sweep of constants."""
    if ("setting schedule" in r.ident) != ("array schedule" in r.ident):
        raise ConfigError([(r.where, "run.identity", "records a schedule's settings or knots without the other")])
    if "setting schedule" not in r.ident:
        return None, []
    base = _schedule(r, r.doc.get("schedule"), "schedule")
    if runs.array_digest(np.stack(gainsched.knots(base))) != r.ident.get("array schedule"):
        raise ConfigError([(r.where, "schedule", "its knots differ from the schedule the run recorded")])
    ranges = r.ident.get("setting ranges")
    names = [x.get("name") for x in ranges] if isinstance(ranges, list) and all(isinstance(x, dict) for x in ranges) else []
    if not names or not all(n in sw.NAMES for n in names):
        raise ConfigError([(r.where, "run.identity.setting ranges", f"expected the swept gains, each one of {sw.NAMES}")])
    return base, names


def _sweep(r: _Run, index: int) -> Plan:
    """Gain set `index` of a sweep folder: its chunk re-run as the sweep ran it."""
    where, ident, doc = r.where, r.ident, r.doc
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
        raise ConfigError([(str(r.folder / "results.csv"), "--sample", f"expected an index below {b}, got {index}")])
    est = _check(r, chunk * seeds, r.steps, rows=b)  # before results.csv's rows are read
    path = r.folder / "results.csv"
    header, body = _csv_rows(path, 0, b, b)
    cols = [n.replace(".", "_") for n in sw.NAMES]
    if len(body) != b or any(c not in header for c in cols):
        raise ConfigError([(str(path), "rows", f"expected {b} gain sets with the columns {cols}")])
    at = [header.index(c) for c in cols]
    gain_sets = np.array([[_number(path, header[j], row[j]) for j in at] for row in body]).reshape(b, 3, 6)
    if runs.array_digest(gain_sets) != ident.get("array gain_sets"):
        raise ConfigError([(str(path), "gains", "the gain sets differ from the ones the run recorded")])
    base, names = _sweep_schedule(r)
    start = index // chunk * chunk

    def rerun():
        keys = jax.random.split(jax.random.key(seed), seeds)
        m = sw.evaluate(r.sc, sw.sets(base, gain_sets[start:start + chunk], names), keys, chunk,
                        duration=r.steps * r.sc.config.dt, weights=w_motion, noise=noise, impl=_impl(where, ident))
        row = sw.rows(m, alpha)[index - start]
        rec = dict(zip(header, body[index]))
        return [(f, _number(path, f, rec.get(f)), float(getattr(row, f))) for f in sw.Row._fields]

    return Plan(f"gain set {index} of the sweep in {r.folder}", est, rerun, r.notes)


def prepare(folder, index: int, limits: work.Limits | None = None) -> Plan:
    """Check the re-run of sample (Monte Carlo) or gain set (sweep) `index` of a recorded folder,
    its work against `limits` included, without starting it. Call in the recorded dtype (`recorded_dtype`)."""
    r = _setup(folder_of(folder), limits)
    return (_montecarlo if r.ident.get("command") == "montecarlo" else _sweep)(r, index)


def run(plan: Plan, rtol: float = 1e-5, atol: float = 1e-9) -> Outcome:
    """Start a `prepare`d re-run and compare it, quantity by quantity, within `atol + rtol |recorded|`."""
    return _compare(plan.what, plan.rerun(), rtol, atol, plan.notes)._replace(estimate=plan.estimate)


def reproduce(folder, index: int, rtol: float = 1e-5, atol: float = 1e-9, limits: work.Limits | None = None) -> Outcome:
    """Re-run sample (Monte Carlo) or gain set (sweep) `index` of a recorded folder and compare it,
    quantity by quantity, within `atol + rtol |recorded|` (`prepare`, then `run`). Call in the
    recorded dtype (`recorded_dtype`)."""
    return run(prepare(folder, index, limits), rtol, atol)
