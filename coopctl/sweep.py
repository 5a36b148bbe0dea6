"""Gain sweeps: a grid, random or Latin-hypercube set of target impedances, all run at once.

A range names one gain and one axis, `D.y=50:400:8:log` (grid: lo:hi:points[:log|lin]) or
`K.rz=10:100:log` (random and LHS: lo:hi[:log|lin]). Axes are x y z rx ry rz in {C}.
Gains not named keep the scenario's (or --init's) value.

A gain schedule as the base (`gainsched.Schedule`): a swept gain takes its sampled value in
every set and knot of the schedule, and the gains not named keep the schedule's knots, so they
go on varying over the phases or time; each design point is then a schedule (`sets`). The
design's rows (B, 3, 6), which results.csv holds, carry the swept values and, for the gains not
swept, the geometric mean of their knots (`flat`; the value itself where every knot is equal).
Default ranges sweep every acting gain, which would leave no schedule: a schedule's sweep names
its ranges.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import jax
import numpy as np

from coopctl import engine, gainsched, hic, loss, rollout, stats
from coopctl.errors import ConfigError

AXES = ("x", "y", "z", "rx", "ry", "rz")
NAMES = tuple(f"{g}.{a}" for g in hic.Gains._fields for a in AXES)


class Range(NamedTuple):
    """One swept gain: name (`D.y`), bounds, grid points, log spacing."""

    name: str
    lo: float
    hi: float
    n: int
    log: bool


def parse(text: str, option: str, grid: bool) -> list[Range]:
    """Parse `NAME=lo:hi[:n][:log|lin], ...`; ConfigError naming `option` on bad input."""
    out, bad = [], []
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        err = lambda m: bad.append((option, part, m))
        if "=" not in part:
            err("expected NAME=lo:hi" + (":points" if grid else "") + "[:log|lin], e.g. D.y=50:400" + (":8" if grid else "") + ":log")
            continue
        name, spec = (s.strip() for s in part.split("=", 1))
        if name not in NAMES:
            err(f"unknown gain {name!r}; expected M, D or K and an axis (x y z rx ry rz), e.g. D.y")
            continue
        fields = spec.split(":")
        log = False
        if fields and fields[-1] in ("log", "lin"):
            log = fields.pop() == "log"
        want = 3 if grid else 2
        if len(fields) != want:
            err(f"expected {'lo:hi:points' if grid else 'lo:hi'}[:log|lin], got {spec!r}")
            continue
        try:
            lo, hi = float(fields[0]), float(fields[1])
            n = int(fields[2]) if grid else 0
        except ValueError:
            err(f"expected numbers, got {spec!r}")
            continue
        if not (math.isfinite(lo) and math.isfinite(hi)):
            err("expected finite bounds")
        elif rollout.out_of_range(lo) or rollout.out_of_range(hi):
            err(rollout.out_of_range(lo) or rollout.out_of_range(hi))
        elif not lo < hi:
            err(f"empty or inverted range: lo ({lo}) must be below hi ({hi})")
        elif grid and n < 2:
            err(f"expected at least 2 grid points, got {n}")
        elif log and lo <= 0:
            err(f"a log range needs positive bounds, got lo = {lo}")
        elif name[0] in "MD" and lo <= 0:
            err(f"{name[0]}_t must stay positive, got lo = {lo}")
        elif name[0] == "K" and lo < 0:
            err(f"K_t must stay >= 0, got lo = {lo}")
        elif any(r.name == name for r in out):
            err(f"{name} is given twice")
        else:
            out.append(Range(name, lo, hi, n, log))
    if bad:
        raise ConfigError(bad)
    if not out:
        raise ConfigError([(option, option, "expected at least one NAME=range")])
    return out


def default_ranges(gains: hic.Gains, selection, factor: float = 3.0) -> list[Range]:
    """Every gain that acts (M, D on every axis; K on motion axes), from value/factor to value*factor, log."""
    sel = np.asarray(selection) > 0.5
    out = []
    for g, vals in zip(hic.Gains._fields, gains):
        for i, a in enumerate(AXES):
            v = float(np.asarray(vals)[i])
            if g == "K" and not sel[i]:
                continue
            if v > 0:
                out.append(Range(f"{g}.{a}", v / factor, v * factor, 0, True))
    return out


def index(name: str) -> tuple[int, int]:
    """(gain row, axis) of a gain name such as "D.y" (`NAMES`)."""
    g, a = name.split(".")
    return hic.Gains._fields.index(g), AXES.index(a)


def _scale(r: Range, u):
    """Map u in [0, 1] onto the range."""
    if r.log:
        return np.exp(np.log(r.lo) + u * (np.log(r.hi) - np.log(r.lo)))
    return r.lo + u * (r.hi - r.lo)


def flat(g) -> np.ndarray:
    """A gain set as one (3, 6) row: constants as they are; a schedule's knots' geometric mean per
    gain (exactly the knots' value where they are all equal; 0 where one is 0)."""
    if not gainsched.is_schedule(g):
        return np.stack([np.asarray(x, np.float64) for x in g])
    k = np.stack([np.asarray(x, np.float64) for x in gainsched.knots(g)]).reshape(3, -1, 6)
    with np.errstate(divide="ignore"):
        mean = np.exp(np.mean(np.log(k), 1))
    return np.where(np.ptp(k, 1) == 0, k[:, 0], mean)


def sets(base, rows, names):
    """The gain sets of design rows (..., 3, 6): the rows themselves for constants; for a schedule
    `base`, schedules (leaves (..., P, K, 6)) of its knots with each gain in `names` set to the
    row's value in every set and knot."""
    rows = np.asarray(rows, np.float64)
    if not gainsched.is_schedule(base):
        return rows
    out = [np.broadcast_to(np.asarray(x, np.float64), rows.shape[:-2] + np.shape(x)).copy() for x in gainsched.knots(base)]
    for name in names:
        gi, ai = index(name)
        out[gi][..., ai] = rows[..., gi, ai][..., None, None]
    return gainsched.with_knots(base, hic.Gains(*out))


def design(base, ranges: list[Range], mode: str, n: int = 0, seed: int = 0) -> np.ndarray:
    """Design rows (B, 3, 6) (M, D, K) for `grid`, `random` or `lhs` over the ranges, the rest of
    each row `flat(base)`; `sets` makes them gain sets."""
    rng = np.random.default_rng(seed)
    if mode == "grid":
        axes = [_scale(r, np.linspace(0, 1, r.n)) for r in ranges]
        pts = np.array(list(itertools.product(*axes)))
    elif mode == "random":
        if n < 1:
            raise ConfigError([("--random", "--random", f"expected a positive number of gain sets, got {n}")])
        pts = np.stack([_scale(r, rng.random(n)) for r in ranges], 1)
    elif mode == "lhs":
        if n < 1:
            raise ConfigError([("--lhs", "--lhs", f"expected a positive number of gain sets, got {n}")])
        u = (np.stack([rng.permutation(n) for _ in ranges], 1) + rng.random((n, len(ranges)))) / n
        pts = np.stack([_scale(r, u[:, j]) for j, r in enumerate(ranges)], 1)
    else:
        raise ValueError(mode)
    out = np.broadcast_to(flat(base), (len(pts), 3, 6)).copy()
    for j, r in enumerate(ranges):
        gi, ai = index(r.name)
        out[:, gi, ai] = pts[:, j]
    return out


def size(ranges: list[Range], mode: str, n: int = 0) -> int:
    """How many gain sets `design` makes (computed before any is)."""
    return math.prod(r.n for r in ranges) if mode == "grid" else n


def evaluate(scenario, gain_sets, keys, chunk: int, *, duration=None, weights=loss.W_MOTION,
             noise=True, impl=None) -> loss.Metrics:
    """Metrics (B, S) of gain sets (B, 3, 6), or of schedules with leaves (B, P, K, 6) (`sets`),
    B <= `chunk`, every one against the S noise `keys`.

    The batch is padded to `chunk` gain sets (repeating the last), so every chunk of a sweep runs
    one compiled program; `reproduce` re-runs a gain set's chunk through this same function.
    """
    g = gain_sets if gainsched.is_schedule(gain_sets) else hic.Gains(*np.moveaxis(np.asarray(gain_sets), 1, 0))
    b = gainsched.batch_shape(g)[0]
    pad = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], chunk - b, 0)]), g)
    m = engine.metrics(scenario, pad, keys, duration=duration,
                       weights=np.broadcast_to(np.asarray(weights, float), (6,)), noise=noise, impl=impl)
    return loss.Metrics(*(np.asarray(x)[:b] for x in m))


class Row(NamedTuple):
    """Statistics of one gain set over its seeds (diverged seeds left out)."""

    objective_mean: float
    objective_std: float
    objective_cvar: float
    rms_force_error: float
    rms_depth_error: float
    max_internal_force: float
    diverged: int
    nonfinite: int
    seeds: int


def rows(m: loss.Metrics, alpha: float = 0.1) -> list[Row]:
    """Per gain set statistics from Metrics of shape (B, S) (diverged seeds left out; NaN where all
    did): the objective's mean, population std (`stats.std_ok`) and CVaR_alpha (`stats.cvar`)."""
    m = loss.Metrics(*(np.asarray(x) for x in m))
    ok = ~m.diverged
    some = ok.sum(1) > 0
    j = m.objective.astype(np.float64)
    nan = lambda x: np.where(some, x, np.nan).tolist()
    cols = [nan(stats.mean_ok(j, ok)), nan(stats.std_ok(j, ok)), nan(stats.cvar(j, alpha, ok)),
            nan(stats.mean_ok(m.rms_force, ok)), nan(stats.mean_ok(m.rms_depth, ok)), nan(stats.max_ok(m.internal_max, ok)),
            (~ok).sum(1).tolist(), (~ok & m.nonfinite).sum(1).tolist(), [ok.shape[1]] * ok.shape[0]]
    return [Row(*r) for r in zip(*cols)]


class Stability(NamedTuple):
    """Per gain set (B,): `hic.Stability`'s flags (of a schedule: of every knot), and a schedule's
    Kronander-Billard flag (`gainsched.stable`; None for constants)."""

    hurwitz: np.ndarray
    discrete: np.ndarray
    kb: np.ndarray | None = None


def stability(base, rows: np.ndarray, names, selection, dt: float) -> Stability:
    """`Stability` of the gain sets of design rows (B, 3, 6) (`sets`)."""
    if not gainsched.is_schedule(base):
        return Stability(*(np.asarray(x) for x in hic.stability(hic.Gains(*np.moveaxis(rows, 1, 0)), selection, dt)))
    flags = [gainsched.stable(sets(base, r, names), selection, dt) for r in rows]
    return Stability(*(np.array([f[k] for f in flags], bool) for k in ("hurwitz", "discrete_stable", "kb_stable")))


def table(gain_sets: np.ndarray, stats: list[Row], stable=None) -> tuple[list[str], np.ndarray, list[int]]:
    """CSV header, table and whole-number columns (`files.save_csv`): index, the 18 gains (the
    design rows), the statistics, and (given `Stability` of the gain sets) the `hurwitz` and
    `discrete_stable` flags (1 or 0), and `kb_stable` for schedules."""
    header = ["index", *[n.replace(".", "_") for n in NAMES], *Row._fields]
    cols = [np.arange(len(gain_sets))[:, None], np.asarray(gain_sets, np.float64).reshape(len(gain_sets), -1),
            np.asarray(stats, np.float64).reshape(len(gain_sets), len(Row._fields))]
    if stable is not None:
        kb = getattr(stable, "kb", None)
        header += ["hurwitz", "discrete_stable"] + (["kb_stable"] if kb is not None else [])
        cols.append(np.stack([np.asarray(stable.hurwitz), np.asarray(stable.discrete)] + ([kb] if kb is not None else []), -1))
    ints = [0] + [header.index(f) for f in ("diverged", "nonfinite", "seeds", "hurwitz", "discrete_stable", "kb_stable")
                  if f in header]
    return header, np.concatenate(cols, 1), ints


def best(gain_sets: np.ndarray, stats: list[Row]) -> int | None:
    """Index of the lowest mean objective among gain sets with no diverged seed."""
    cand = [(r.objective_mean, i) for i, r in enumerate(stats) if r.diverged == 0 and math.isfinite(r.objective_mean)]
    return min(cand)[1] if cand else None


def summarize(gain_sets: np.ndarray, m: loss.Metrics, alpha: float, selection, dt: float, base=None, names=()):
    """(per gain-set `Row`s, `Stability` of the gain sets, summary dict: counts of diverged and
    unstable gain sets, faults, the best gain set's index and row). `base` a schedule: the rows
    are its design rows, swept in `names` (`sets`)."""
    stats = rows(m, alpha)
    stable = stability(base, gain_sets, names, selection, dt)
    i_best = best(gain_sets, stats)
    summary = {"gain_sets": len(gain_sets), "diverged_gain_sets": sum(r.diverged > 0 for r in stats),
               "best_index": i_best, "faults": loss.faults(m),
               "not_hurwitz_gain_sets": int(np.sum(~stable.hurwitz)),
               "discrete_unstable_gain_sets": int(np.sum(~stable.discrete))}
    if stable.kb is not None:
        summary["kb_unstable_gain_sets"] = int(np.sum(~stable.kb))
    if i_best is not None:
        summary["best"] = stats[i_best]._asdict()
    return stats, stable, summary
