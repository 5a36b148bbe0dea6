"""What the command line shows: progress on stderr (bars on a terminal, lines in a log) and the
result tables of each command."""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

err = Console(stderr=True, soft_wrap=True)
console = Console()
STYLES = {"info": "{}", "note": "[yellow]note[/]: {}", "warning": "[yellow]{}[/]"}


def say(text: str, kind: str = "info") -> None:
    """One line on stderr."""
    err.print(STYLES[kind].format(escape(str(text))), highlight=False)


def failure(e: BaseException, resumable: bool, keeps: bool) -> int:
    """Say why a command stopped; its exit status (2: bad input or a file it could not use, 130: Ctrl-C)."""
    if isinstance(e, KeyboardInterrupt):
        say("interrupted" + (": the chunks saved so far are whole; run the same command with --resume to go on"
                             if resumable else ": the last run's results are left as they were" if keeps else ""), "warning")
        return 130
    problems = e.problems if hasattr(e, "problems") else [(e.filename or "coopctl", "file", e.strerror or e)]
    for f, field, msg in problems:
        err.print(f"[bold red]error:[/] {escape(str(f))}: [bold]{escape(str(field))}[/]: {escape(str(msg))}",
                  highlight=False)
    return 2


class _Line:
    """A progress task as plain lines, for logs (no terminal): one per update, at most every 5 s."""

    def __init__(self, description, total, completed, info):
        self.d, self.total, self.done, self.t0, self.last = description, total, completed, time.perf_counter(), 0.0

    def update(self, completed=None, advance=None, info="", total=None):
        self.total = self.total if total is None else total
        self.done = completed if completed is not None else self.done + (advance or 0)
        now = time.perf_counter() - self.t0
        if now - self.last >= 5.0 or self.done >= self.total:
            self.last = now
            err.print(f"{self.d}: {self.done}/{self.total} {info} [{now:.0f} s]", highlight=False)


class _Bar(NamedTuple):
    bars: Progress
    id: int

    def update(self, completed=None, advance=None, info=None, total=None):
        info = {} if info is None else {"info": info}
        self.bars.update(self.id, completed=completed, advance=advance, total=total, **info)


class Shown:
    """`runner.Progress` on stderr: rich bars on a terminal, lines in a log; notes as lines."""

    def __init__(self):
        self.bars, self.later = None, []
        if err.is_terminal:
            self.bars = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                                 TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=False)
            self.bars.start()

    def task(self, description, total, completed=0, info=""):
        if self.bars is None:
            return _Line(description, total, completed, info)
        return _Bar(self.bars, self.bars.add_task(description, total=total, completed=completed, info=info))

    def note(self, text, kind="info"):
        if kind == "warning":  # said after the result, where a reader looks last
            self.later.append(text)
            return
        (self.bars.console.print if self.bars else err.print)(STYLES[kind].format(escape(str(text))), highlight=False)

    def close(self, warnings=False):
        if self.bars is not None:
            self.bars.stop()
        for text in self.later if warnings else ():
            say(text, "warning")
        self.later = [] if warnings else self.later


def table(title: str, columns, rows) -> None:
    """A rich table of strings on stdout."""
    t = Table(title=title)
    for c in columns:
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(*r)
    console.print(t)


def simulate(res, seed: int, noise: bool) -> None:
    from coopctl import logsummary, requirements

    rows = [(k, f"{v * scale:.4g}" if isinstance(v, float) else str(v), u)
            for (u, scale), (k, v) in ((logsummary.unit(k), (k, v)) for k, v in res.summary.items())]
    title = f"{res.name}: {res.steps * res.dt:g} s, seed {seed}, noise {'on' if noise else 'off'}"
    table(title, ("metric", "value", "unit"), rows)
    if res.requirements:
        table(*requirements.table(res.requirements))
    say(f"{res.steps:,} steps in {res.seconds:.1f} s; wrote {res.out}"
        + (f" and {len(res.written) - 1} files in {res.plots}/" if res.plots else ""))


def sweep(res, alpha: float) -> None:
    from coopctl import sweep as sw

    shown = res.ranges if len(res.ranges) <= 3 else []  # more gains than that: see results.csv
    s, st, rows = res.summary, res.stable, []
    for i, r, g in ((i, res.stats[i], res.gain_sets[i].reshape(-1)) for i in res.order):
        rows.append((str(i), *[f"{g[sw.NAMES.index(x.name)]:.4g}" for x in shown], f"{r.objective_mean:.4g}",
                     f"{r.objective_std:.3g}", f"{r.objective_cvar:.4g}", f"{r.rms_force_error:.4g}",
                     f"{1e3 * r.rms_depth_error:.3g}", f"{r.diverged}/{r.seeds}", "no" if not st.hurwitz[i] else
                     "no (dt)" if not st.discrete[i] else "no (KB)" if st.kb is not None and not st.kb[i] else "yes"))
    table(f"sweep of {res.name}: best of {s['gain_sets']} gain sets ({s['seeds']} seeds, {s['duration']:g} s)", ("#", *[
        r.name for r in shown], "J mean", "J std", f"CVaR{alpha:g}", "RMS F (N)", "RMS depth (mm)", "diverged", "stable"), rows)
    say(f"wrote {len(res.written)} files in {res.out}/")


def tune(res) -> None:
    from coopctl import requirements

    rep, o, h = res.report, res.options, res.report["dt_half"]
    rows = [(name, f"{a:.4g}", f"{b:.4g}", f"{100 * (b - a) / a:+.1f}%") for name, a, b in (
        ("training seeds", rep["train_before"], rep["train_after"]),
        (f"{o['eval_seeds']} fresh seeds", rep["fresh_before"], rep["fresh_after"]),
        ("fresh seeds at dt/2", h["fresh_before"], h["fresh_after"]))]
    rows.append(("dt/2 against dt", f"{100 * h['change_before']:+.1f}%", f"{100 * h['change']:+.1f}%", ""))
    table(f"tune {res.name} ({o['method']}): {len(res.search.history)} iterations, {res.search.rollouts:,} rollouts in "
          f"{res.search.seconds:.1f} s, {o['seeds']} training seeds, {o['duration']:g} s",
          ("objective J", "start", "tuned", "change"), rows)
    rb = rep.get("robustness")
    if rb:
        cell = lambda r: f"{100 * r['p']:.2f}% [{100 * r['ci95'][0]:.2f}, {100 * r['ci95'][1]:.2f}]"
        table(f"failure rates, {rb['samples']:,} samples of {Path(rb['study']).name} (95 % Wilson intervals)",
              ("failure", "start", "tuned", "only start", "only tuned"),
              [(k, cell(rb["start"][k]), cell(rb["tuned"][k]), str(rb["paired"].get(k, {}).get("only_a", "")),
                str(rb["paired"].get(k, {}).get("only_b", ""))) for k in rb["start"]])
    if rep.get("requirements"):
        table(*requirements.shares_table(rep["requirements"]))
    extra = ", gains.png" if "kb_margin_after" in rep else ""  # a schedule's figure
    say(f"wrote gains.toml, history.csv, report.json, loss.png, force_before_after.png{extra} in {res.out}/")
    if "kb_margin_after" in rep:
        say(f"schedule: Kronander-Billard margin {rep['kb_margin_before']:.3g} -> {rep['kb_margin_after']:.3g} (> 0 stable)")


def montecarlo(res) -> None:
    from coopctl import plots as figs

    s = res.summary
    for label in res.study.by:
        study(res.study.per[label], label if len(res.study.by) > 1 else None, res.limits, res.importance)
    for name, d in s.get("paired", {}).items():
        table(f"paired differences {name} (same samples)", ("metric", "mean diff", "95% CI", "fraction better"), [
            (u, f"{x['mean'] * k:+.4g}", f"[{x['mean_ci95'][0] * k:+.4g}, {x['mean_ci95'][1] * k:+.4g}]", f"{x['p_better']:.3f}")
            for (u, k), x in ((figs.MC_UNITS[m], d[m]) for m in ("objective", "rms_force", "rms_depth", "internal_max"))])
    w = res.written
    say(f"{s['samples']:,} samples in {res.seconds:.1f} s; wrote {', '.join(w[:4])}{' ...' * (len(w) > 4)} in {res.out}/")


def study(per, label, limits, weighted) -> None:
    from coopctl import plots as figs

    f = lambda x, s: f"{x * s:.4g}"
    rows = [(u, f(d["mean"], s), f"[{f(d['mean_ci95'][0], s)}, {f(d['mean_ci95'][1], s)}]", *(f(d[q], s) for q in ("std", "q05", "q50", "q95")))
            for (u, s), d in ((figs.MC_UNITS[name], d) for name, d in per["metrics"].items())]
    table(f"metrics{'' if label is None else f' ({label})'}, samples that did not diverge",
          ("metric", "mean", "95% CI of mean", "std", "q05", "q50", "q95"), rows)
    rows = [(kind, f"{limits[kind]:g}" if kind in limits else "-", f"{d['count']}/{d['n']}", f"{d['p']:.4g}",
             "none seen: no interval" if weighted and not d["count"] else f"[{d['ci95'][0]:.4g}, {d['ci95'][1]:.4g}]",
             *((f"{d['ess']:.4g}",) if weighted else ())) for kind, d in per["failures"].items()]
    cols = ("kind", "limit", "count", "rate", "95% CI") + (("ESS",) if weighted else ())
    table("failures (importance sampling: weighted rate, interval, effective samples)" if weighted else
          "failures (Wilson 95% interval)", cols, rows)


def falsify(res, target) -> None:
    if d := res.summary.get("design"):  # --mode probable
        sorm = "-" if d["pf_sorm"] is None else f"{d['pf_sorm']:.3g}"
        axes = ", ".join(f"{r['axis']} {r['alpha']:+.2f}" for r in d["direction_cosines"][:4])
        table(f"most probable failure (beta = |u|; SORM {sorm}; {res.worst.spent:,} + {d['sorm_rollouts']} rollouts, {d['stopped']})",
              ("beta", "Phi(-beta)", "largest direction cosines alpha = u / beta"),
              [(f"{p['beta']:.4g}", f"{p['pf_form']:.3g}", axes if i == 0 else "") for i, p in enumerate(d["points"])])
        return say(f"design point in {res.out}/worst.toml; re-run it with: {res.command}" if d["failed"] else
                   f"no failure within {d['reach']} on {res.worst.spent:,} rollouts", "info" if d["failed"] else "warning")
    table(f"falsification: best score log(metric / limit) ({target}); >= 0 breaks a limit",
          ("method", "best", "first violation at", "rollouts", "ended by", "seconds"),
          [(r.method, f"{r.best:.4g}", "-" if r.first is None else f"{r.first:,}", f"{r.spent:,}", r.stopped,
            f"{r.seconds:.1f}") for r in res.found])
    say(f"worst case ({res.worst.method}) in {res.out}/worst.toml; re-run it with: {res.command}")


def reproduce(res, rtol, atol) -> bool:
    for note in res.notes:
        say(note, "note")
    table(f"reproduce: {res.what}", ("quantity", "recorded", "re-run", "difference"),
          [(name, repr(a), repr(b), "0" if a == b else f"{abs(a - b):.3g}") for name, a, b in res.rows])
    err.print("[green]reproduced bit for bit[/]" if res.same else
              f"[green]reproduced within atol {atol:g} + rtol {rtol:g}[/] (largest relative excess {res.worst:.2e})" if res.ok
              else f"[bold red]not reproduced:[/] largest relative difference beyond atol {res.worst:.2e} > rtol {rtol:g}")
    return res.ok
