"""The `coopctl` command line."""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import os
import sys
import time
from pathlib import Path

import click
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from coopctl.errors import ConfigError

err = Console(stderr=True, soft_wrap=True)
console = Console()


class _Finite(click.FloatRange):
    """A number option in a range that is also finite (click's FloatRange lets NaN through)."""

    def convert(self, value, param, ctx):
        v = super().convert(value, param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return v


def _INT32(lo):
    """A whole-number option in [lo, 2^31 - 1]: counts and seeds live in int32 on the device."""
    from coopctl.rollout import INT32_MAX

    return click.IntRange(min=lo, max=INT32_MAX)


def _guard(fn):
    """Bad input: one line per problem on stderr, exit status 2, no traceback (unless --debug);
    Ctrl-C: a line saying how to resume, exit status 130."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = click.get_current_context()
        try:
            return fn(*args, **kwargs)
        except ConfigError as e:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            for f, field, msg in e.problems:
                err.print(f"[bold red]error:[/] {escape(str(f))}: [bold]{escape(str(field))}[/]: {escape(str(msg))}", highlight=False)
            ctx.exit(2)
        except KeyboardInterrupt:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            err.print("[yellow]interrupted[/]: the chunks saved so far are whole; run the same command with --resume "
                      "to go on (simulate, sweep, tune, montecarlo)")
            ctx.exit(130)
        except OSError as e:  # a file or folder the run could not use
            if ctx.obj and ctx.obj.get("debug"):
                raise
            where = e.filename or "coopctl"
            err.print(f"[bold red]error:[/] {escape(str(where))}: [bold]file[/]: {escape(str(e.strerror or e))}", highlight=False)
            ctx.exit(2)

    return wrapper


def _backend_option(fn):
    """`--backend analytic|mjx|arms` (overrides the scenario's `sim.backend`) and `--impl` on a command."""

    @click.option("--backend", type=click.Choice(["analytic", "mjx", "arms"]),
                  help="Physics of the plant: the analytic solve, mujoco.mjx on the free body, or mujoco.mjx on "
                       "the scene's articulated arms [default: the scenario's].")
    @click.option("--impl", type=click.Choice(["auto", "xla", "pallas"]), default="auto", show_default=True,
                  help="Driver of the closed loop: auto picks Pallas on a GPU and XLA elsewhere.")
    @functools.wraps(fn)
    def wrapper(*args, backend=None, impl="auto", **kwargs):
        click.get_current_context().obj.update(backend=backend, impl=impl)
        return fn(*args, **kwargs)

    return wrapper


def _batch(per: int) -> int:
    """Default chunk: `kernel.default_batch` sample runs, over `per` runs an item (seeds, gain sets)."""
    from coopctl import kernel

    return max(1, kernel.default_batch() // max(1, per))


def _impl(sc, needs: str = "", grad: str = "reverse") -> str:
    """The driver this command runs (`kernel.driver` of --impl), printed."""
    import jax

    from coopctl import kernel

    impl, why = kernel.driver(click.get_current_context().obj.get("impl", "auto"), sc.config.backend, grad, needs)
    dev = jax.devices()[0]
    err.print(f"driver: {impl} on {dev.platform} ({getattr(dev, 'device_kind', dev.platform)})"
              + (f"; Pallas cannot run {why}" if why and jax.default_backend() == "gpu" else ""), highlight=False)
    return impl


def _load(name):
    """Load a scenario and apply --backend."""
    from coopctl import scenario as scn

    sc = scn.load_scenario(name)
    backend = click.get_current_context().obj.get("backend")
    return scn.with_backend(sc, backend) if backend and backend != sc.config.backend else sc


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--x64", is_flag=True, help="Compute in float64 (JAX x64) instead of float32.")
@click.option("--debug", is_flag=True, help="Show tracebacks for bad input.")
@click.option("--max-steps", type=_Finite(min=1), help="Most sample-steps a command may start [1e11].")
@click.option("--max-memory", type=_Finite(min=0, min_open=True),
              help="Most memory a command may plan to use, GiB [half of this machine's, at most 64].")
@click.option("--max-disk", type=_Finite(min=0, min_open=True), help="Most disk a command may write, GiB [4].")
@click.option("--no-compile-cache", is_flag=True,
              help="Do not keep compiled programs between runs (JAX's persistent cache, in the user cache folder).")
@click.version_option(package_name="coopctl")
@click.pass_context
def main(ctx, x64, debug, max_steps, max_memory, max_disk, no_compile_cache):
    """Simulate, tune and stress-test cooperative force/position controllers."""
    from coopctl import runs

    lim = runs.default_limits()
    lim = lim._replace(**{k: v for k, v in (("sample_steps", max_steps), ("memory", max_memory and max_memory * runs.GIB),
                                           ("disk", max_disk and max_disk * runs.GIB)) if v})
    ctx.obj = {"debug": debug, "limits": lim}
    if x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    if not no_compile_cache and os.environ.get("COOPCTL_COMPILE_CACHE", "1") != "0":
        _compile_cache()


def _compile_cache():
    """JAX's persistent compilation cache in the user cache folder (a second run skips compiling)."""
    import jax

    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coopctl" / "jax"
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no cache folder: compile every time
    jax.config.update("jax_compilation_cache_dir", str(base))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


class _Lines:
    """Progress as plain lines, for logs (no terminal): one per update, at most every 5 s."""

    def __init__(self):
        self.tasks = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, description, total, completed=0, info=""):
        self.tasks[0] = dict(description=description, total=total, completed=completed, t0=time.perf_counter(), last=0.0)
        return 0

    def update(self, task, completed=None, advance=None, info="", total=None):
        t = self.tasks[task]
        t["total"] = t["total"] if total is None else total
        t["completed"] = completed if completed is not None else t["completed"] + (advance or 0)
        now = time.perf_counter() - t["t0"]
        if now - t["last"] >= 5.0 or t["completed"] >= t["total"]:
            t["last"] = now
            err.print(f"{t['description']}: {t['completed']}/{t['total']} {info} [{now:.0f} s]", highlight=False)


class _Ahead:
    """fn() on a daemon thread, so that its compiles overlap the caller's work (XLA compiles with the
    GIL released), under the caller's x64 setting (a `jax.enable_x64` context is the thread's own);
    `result()` waits for it and gives its value, or None where it failed or is still running: the
    caller then does that work itself, and meets any error there."""

    def __init__(self, fn):
        import threading

        import jax

        self._value, x64 = None, bool(jax.config.jax_enable_x64)

        def work():
            with contextlib.suppress(Exception), jax.enable_x64(x64):
                self._value = fn()

        self._thread = threading.Thread(target=work, name="coopctl-ahead", daemon=True)
        self._thread.start()

    def result(self, timeout=None):
        self._thread.join(timeout)
        return None if self._thread.is_alive() else self._value


def _progress():
    if not err.is_terminal:
        return _Lines()
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=False,
    )


@main.command()
@_backend_option
@click.argument("scenario", default="peel_off")
@click.option("--duration", type=_Finite(min=0, min_open=True), help="Seconds (default: the scenario's).")
@click.option("--seed", type=_INT32(0), default=0, show_default=True, help="Noise seed.")
@click.option("--no-noise", is_flag=True, help="Turn every noise source off.")
@click.option("--gains", "gains_file", type=click.Path(dir_okay=False), help="Gains TOML (default: the scenario's).")
@click.option("--log-every", type=click.IntRange(min=1), default=1, show_default=True, help="Keep every k-th step.")
@click.option("--out", type=click.Path(dir_okay=False), help="Trajectory npz [default: runs/SCENARIO/run.npz].")
@click.option("--plots", type=click.Path(file_okay=False), help="Figure folder [default: beside --out].")
@click.option("--no-plots", is_flag=True, help="Write no figures.")
@click.option("--chunk-steps", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Steps between saved chunks (in .coopctl/ beside --out), for --resume.")
@click.option("--resume", is_flag=True, help="Go on from the chunks a killed run of this same run left.")
@_guard
def simulate(scenario, duration, seed, no_noise, gains_file, log_every, out, plots, no_plots, chunk_steps, resume):
    """Run SCENARIO (a TOML path or a bundled name; default: the paper's peel_off, 200 s)."""
    import jax
    import numpy as np

    from coopctl import files, gainfile, metrics, plots as figs, rollout, runs

    sc = _load(scenario)
    _impl(sc, needs="a logged run of one sample")
    gains = gainfile.load_gains(gains_file) if gains_file else None
    n = rollout.n_steps_of(sc, duration)
    if n % log_every:
        raise ConfigError([("--log-every", "--log-every", f"expected a divisor of the step count {n}, got {log_every}")])
    out = Path(out or Path("runs") / sc.name / "run.npz")
    plots = None if no_plots else Path(plots or out.parent)
    dt = sc.config.dt
    row = rollout.row_bytes(sc, log_every)
    rows = n // log_every
    est = runs.check_work(_limits(), "simulate", sample_steps=n, memory=3 * rows * row + 2e8, disk=rows * row)
    inputs = runs.scenario_files(sc) | {"gains": gains_file}
    g_used = gains if gains is not None else sc.gains
    ident = runs.identity("simulate", inputs=inputs, arrays={"gains": list(g_used)},
                          settings={"backend": sc.config.backend, "seed": seed, "steps": n, "noise": not no_noise,
                                    "log_every": log_every, "chunk_steps": chunk_steps})
    targets = [plots / f for f in (*figs.FIGURES, "summary.json")] if plots else []
    if rows * row > runs.GIB:
        err.print(f"[yellow]note[/]: this run needs {est}")
    with runs.file_run(out, "simulate", ident, inputs, resume=resume, targets=targets,
                       folders=[plots] if plots else []) as run:
        start = _simulate_resume(run, sc) if resume else None
        t0 = time.perf_counter()
        with _progress() as bar:
            task = bar.add_task(f"simulate {sc.name}", total=n, info="compiling" if start is None else "resuming")
            if start is not None:
                bar.update(task, completed=start[0])
            count = [0 if start is None else len(start[2])]

            def report(done, total):
                bar.update(task, completed=done, info=f"t = {done * dt:.1f} / {total * dt:.1f} s")

            def save(done, state, part):
                arrays = {f"log_{f}": np.asarray(v) for f, v in part._asdict().items()}
                arrays |= {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
                run.save(f"chunk_{count[0]:05d}", arrays | {"done": np.asarray(done)})
                count[0] += 1

            traj = rollout.simulate(
                sc, gains, jax.random.key(seed), duration=duration, noise=not no_noise,
                log_every=log_every, progress=report, chunk_steps=chunk_steps, on_chunk=save, resume=start,
            )
        wall = time.perf_counter() - t0
        files.save_npz(out, traj._asdict())
        run.clear()
        summ = metrics.summary(traj, sc.params.plan.selection, float(sc.params.plan.pos[1]))
        div = metrics.divergence(traj, sc.params.init.pos)
        summ |= div
        if sc.metrics:  # the scenario asks for the study metrics of this run (e.g. a falsification's worst case)
            summ |= study_metrics(sc, g_used, seed, n * dt, not no_noise)
        table = Table(title=f"{sc.name}: {n * dt:g} s, seed {seed}, noise {'off' if no_noise else 'on'}")
        table.add_column("metric")
        table.add_column("value", justify="right")
        table.add_column("unit")
        for k, v in summ.items():
            u, scale = metrics.unit(k)
            table.add_row(k, f"{v * scale:.4g}" if isinstance(v, float) else str(v), u)
        console.print(table)
        written = [out]
        if plots is not None:
            written += figs.figures(traj, float(sc.params.plan.pos[1]), plots)
            files.save_json(plots / "summary.json", {
                "provenance": files.provenance(sc), "run": {"identity": ident, "inputs": run.inputs},
                "scenario": str(Path(sc.source).resolve()), "seed": seed, "noise": not no_noise,
                "trajectory": {"file": str(out.resolve()), "sha256": files.sha256(out)},
                "gains": {f: np.asarray(v).tolist() for f, v in zip("MDK", g_used)}, "duration": n * dt, "metrics": summ})
            written.append(plots / "summary.json")
    err.print(f"{n:,} steps in {wall:.1f} s; wrote {escape(str(out))}" + (f" and {len(written) - 1} files in {escape(str(plots))}/" if plots else ""))
    if div["diverged"]:
        why = "non-finite values" if div["nonfinite"] else (f"the object went past {_bounds()}")
        err.print(f"[bold yellow]warning:[/] the run diverged at t = {div['diverged_at']:g} s ({why}); its metrics are "
                  "not meaningful")
        sys.exit(1)


def study_metrics(sc, gains, seed: int, duration: float, noise: bool) -> dict:
    """The study metrics (`loss.Metrics`: J, RMS force and depth errors, largest internal force)
    of one rollout of seed `seed`, with the scenario's [metrics] settle and w_motion, on the engine."""
    import jax

    from coopctl import engine

    settle, w = sc.metrics
    m = engine.metrics(sc, gains, jax.random.key(seed)[None], duration=duration, weights=w, noise=noise,
                       impl="xla", skip=round(settle / sc.config.dt))
    return {f"study_{f}": (bool(x[0]) if x.dtype == bool else float(x[0])) for f, x in m._asdict().items()}


def _bounds() -> str:
    from coopctl import loss

    return f"the documented bounds ({loss.BOUND_POS:g} m from its start, or {loss.BOUND_SPEED:g} m/s or rad/s)"


def _limits():
    return click.get_current_context().find_root().obj["limits"]


def _existing(folder, patterns) -> list:
    """The files in `folder` that a command would write over (names matching `patterns`)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted({p for pat in patterns for p in folder.glob(pat)})


def _simulate_resume(run, sc):
    """(steps done, state, log parts) from the chunks a killed simulate left, or None to start afresh."""
    import jax

    from coopctl import rollout

    treedef = jax.tree.structure(rollout.initial_state(sc))
    keys = [f"log_{f}" for f in rollout.Log._fields] + [f"state_{i}" for i in range(treedef.num_leaves)] + ["done"]
    chunks = run.load_prefix(keys)
    _note_damaged(run)
    if not chunks:
        err.print("[yellow]note[/]: no saved chunks of this run; starting from the beginning")
        return None
    parts = [rollout.Log(*(jax.numpy.asarray(z[f"log_{f}"]) for f in rollout.Log._fields)) for z in chunks]
    leaves = [jax.numpy.asarray(chunks[-1][f"state_{i}"]) for i in range(treedef.num_leaves)]
    return int(chunks[-1]["done"]), jax.tree.unflatten(treedef, leaves), parts


def _note_damaged(run):
    for name in run.damaged:
        err.print(f"[yellow]note[/]: {escape(str(run.state / name))} was damaged or not this run's; recomputed")


@main.command()
@_backend_option
@click.argument("scenario", default="peel_off")
@click.option("--grid", "grid_spec", help="Grid: 'D.y=50:400:8:log,K.y=100:400:8' (lo:hi:points[:log|lin]).")
@click.option("--random", "n_random", type=_INT32(1), help="N random gain sets over the --range boxes.")
@click.option("--lhs", "n_lhs", type=_INT32(1), help="N Latin-hypercube gain sets over the --range boxes.")
@click.option("--range", "range_specs", multiple=True,
              help="For --random/--lhs: 'D.x=30:300:log' (lo:hi[:log|lin]); default every acting gain over [x/3, 3x], log.")
@click.option("--init", "init_file", type=click.Path(dir_okay=False), help="Gains TOML for the gains not swept.")
@click.option("--seeds", type=_INT32(1), default=4, show_default=True, help="Noise seeds per gain set (shared).")
@click.option("--seed", type=_INT32(0), default=0, show_default=True, help="Seed of the design and the noise.")
@click.option("--duration", type=_Finite(min=0, min_open=True), help="Seconds (default: the scenario's).")
@click.option("--no-noise", is_flag=True, help="Turn every noise source off.")
@click.option("--w-motion", type=_Finite(min=0), default=1e3, show_default=True, help="Motion-error weight, N/m.")
@click.option("--alpha", type=_Finite(min=0, max=1, min_open=True), default=0.1, show_default=True, help="CVaR level.")
@click.option("--chunk", type=_INT32(1), help="Gain sets per batch [65,536 sample runs on a GPU, 1,024 on a CPU, "
                                              "over --seeds].")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/sweep].")
@click.option("--resume", is_flag=True, help="Reuse the finished chunks in --out.")
@_guard
def sweep(scenario, grid_spec, n_random, n_lhs, range_specs, init_file, seeds, seed, duration, no_noise,
          w_motion, alpha, chunk, out, resume):
    """Run many target-impedance gain sets at once and rank them by the tuning objective."""
    import jax

    from coopctl import gainfile, loss, plots as figs, rollout, runs, sweep as sw

    modes = [(m, v) for m, v in (("grid", grid_spec), ("random", n_random), ("lhs", n_lhs)) if v is not None]
    if len(modes) != 1:
        raise ConfigError([("sweep", "--grid/--random/--lhs", "expected exactly one of them")])
    mode, arg = modes[0]
    sc = _load(scenario)
    base = gainfile.load_gains(init_file) if init_file else sc.gains
    if mode == "grid":
        if range_specs:
            raise ConfigError([("sweep", "--range", "goes with --random or --lhs; a grid carries its own ranges")])
        ranges = sw.parse(grid_spec, "--grid", grid=True)
    else:
        if arg < 1:
            raise ConfigError([(f"--{mode}", f"--{mode}", f"expected a positive number of gain sets, got {arg}")])
        ranges = (sw.parse(",".join(range_specs), "--range", grid=False) if range_specs
                  else sw.default_ranges(base, sc.params.plan.selection))
    n = rollout.n_steps_of(sc, duration)
    out = Path(out or Path("runs") / sc.name / "sweep")
    b = sw.size(ranges, mode, arg)
    chunk = min(chunk or _batch(seeds), b)
    est = runs.check_work(_limits(), "sweep", sample_steps=b * seeds * n,
                          memory=b * 400 + chunk * seeds * 20_000 + 2e8, disk=b * 500)
    gain_sets = sw.design(base, ranges, mode, arg, seed)
    impl = _impl(sc)
    keys = jax.random.split(jax.random.key(seed), seeds)
    n_chunks = -(-b // chunk)
    inputs = runs.scenario_files(sc) | {"init": init_file}
    ident = runs.identity("sweep", inputs=inputs, arrays={"gain_sets": gain_sets},
                          settings={"backend": sc.config.backend, "impl": impl, "mode": mode, "ranges": [r._asdict() for r in ranges],
                                    "seeds": seeds, "seed": seed, "steps": n, "noise": not no_noise,
                                    "w_motion": w_motion, "chunk": chunk})  # alpha: only the tables, made anew
    targets = ["results.csv", "best_gains.toml", "summary.json", *figs.SWEEP_FIGURES]
    err.print(f"{b:,} gain sets x {seeds} seeds x {n:,} steps in {n_chunks} chunk(s): {est}")
    parts = []
    with runs.folder_run(out, "sweep", ident, inputs, resume=resume, targets=targets) as run, _progress() as bar:
        task = bar.add_task("sweep", total=b, info="compiling")
        for c in range(n_chunks):
            sl = gain_sets[c * chunk:(c + 1) * chunk]
            z = run.load(f"chunk_{c:05d}", loss.Metrics._fields) if resume else None
            if z is not None:
                parts.append(loss.Metrics(*(z[f] for f in loss.Metrics._fields)))
                bar.update(task, advance=len(sl), info=f"chunk {c + 1}/{n_chunks} (resumed)")
                continue
            m = sw.evaluate(sc, sl, keys, chunk, duration=duration, weights=w_motion, noise=not no_noise, impl=impl)
            run.save(f"chunk_{c:05d}", m._asdict())
            parts.append(m)
            bar.update(task, advance=len(sl), info=f"chunk {c + 1}/{n_chunks}")
        _note_damaged(run)
        _sweep_finish(sc, out, mode, ranges, gain_sets, parts, seeds, seed, n, no_noise, w_motion, alpha, chunk, run)


def _sweep_finish(sc, out, mode, ranges, gain_sets, parts, seeds, seed, n, no_noise, w_motion, alpha, chunk, run):
    import numpy as np

    from coopctl import files, gainfile, hic, loss, plots as figs, sweep as sw

    b = len(gain_sets)
    m = loss.Metrics(*(np.concatenate(x) for x in zip(*parts)))
    stats, stable, core = sw.summarize(gain_sets, m, alpha, sc.params.plan.selection, sc.config.dt)
    files.save_csv(out / "results.csv", *sw.table(gain_sets, stats, stable))
    written = [out / "results.csv"]
    written += figs.sweep_figures(gain_sets, [r.objective_mean for r in stats], ranges, out, grid=mode == "grid")
    summary = core | {"scenario": str(Path(sc.source).resolve()), "mode": mode, "seeds": seeds, "seed": seed,
                      "duration": n * sc.config.dt, "steps": n, "noise": not no_noise, "w_motion": w_motion,
                      "alpha": alpha, "chunk": chunk, "backend": sc.config.backend,
                      "run": {"identity": run.identity, "inputs": run.inputs}, "ranges": [r._asdict() for r in ranges]}
    i_best, n_div = core["best_index"], core["diverged_gain_sets"]
    if i_best is not None:
        gainfile.save_gains(hic.Gains(*gain_sets[i_best]), out / "best_gains.toml",
                            meta={"source": "coopctl sweep", "scenario": sc.name, "objective_mean": stats[i_best].objective_mean})
        written.append(out / "best_gains.toml")
    files.save_json(out / "summary.json", summary | {"provenance": files.provenance(sc)})
    key = np.where(np.asarray([r.diverged for r in stats]) > 0, np.inf, np.nan_to_num(
        np.asarray([r.objective_mean for r in stats], float), nan=np.inf))
    order = np.argsort(key, kind="stable")[:10].tolist()  # diverged and NaN last
    t = Table(title=f"sweep of {sc.name}: best of {b} gain sets ({seeds} seeds, {n * sc.config.dt:g} s)")
    shown = ranges if len(ranges) <= 3 else []  # more gains than that: see results.csv
    for col in ("#", *[r.name for r in shown], "J mean", "J std", f"CVaR{alpha:g}", "RMS F (N)", "RMS depth (mm)", "diverged", "stable"):
        t.add_column(col, justify="right")
    for i in order[:10]:
        r = stats[i]
        vals = [f"{gain_sets[i][sw._index(x.name)]:.4g}" for x in shown]
        t.add_row(str(i), *vals, f"{r.objective_mean:.4g}", f"{r.objective_std:.3g}", f"{r.objective_cvar:.4g}",
                  f"{r.rms_force_error:.4g}", f"{1e3 * r.rms_depth_error:.3g}", f"{r.diverged}/{r.seeds}",
                  "yes" if stable.discrete[i] and stable.hurwitz[i] else "no" if not stable.hurwitz[i] else "no (dt)")
    console.print(t)
    if n_div:
        fl = summary["faults"]
        err.print(f"[yellow]{n_div} gain set(s) had diverged seeds ({fl['diverged']} samples: {fl['nonfinite']} non-finite, "
                  f"{fl['out_of_bounds']} out of bounds): flagged in results.csv, left out of the statistics[/]")
    for key, what in (("not_hurwitz_gain_sets", "outside the stable region of the target impedance (not Hurwitz)"),
                      ("discrete_unstable_gain_sets", f"unstable when stepped at dt = {sc.config.dt:g} s (semi-implicit Euler)")):
        if summary[key]:
            err.print(f"[yellow]{summary[key]} gain set(s) {what}: hurwitz / discrete_stable columns of results.csv[/]")
    err.print(f"wrote {len(written) + 1} files in {escape(str(out))}/")


@main.command()
@_backend_option
@click.argument("scenario", required=False)
@click.option("--recipe", type=click.Path(dir_okay=False), help="Tuning recipe TOML ([tune] table); options override it.")
@click.option("--init", "init_file", type=click.Path(dir_okay=False), help="Starting gains TOML (default: the scenario's).")
@click.option("--method", type=click.Choice(["auto", "adam", "cma", "hybrid"]),
              help="Search: gradient steps, CMA-ES, or both [auto: adam on a CPU, cma on a GPU].")
@click.option("--starts", type=_INT32(0), help="Gradient starts in one batch [0: 64 on a GPU, 1 on a CPU].")
@click.option("--steps", type=click.IntRange(min=1), help="Iterations (Adam steps or CMA-ES generations) [100].")
@click.option("--lr", type=_Finite(min=0, min_open=True), help="Adam's first step on log-gains [0.2].")
@click.option("--ftol", type=_Finite(min=0), help="Gradient steps stop once the best training J fell by at most this "
                                                 "fraction over the last `patience` steps (recipe field, 10; 0: run every "
                                                 "step) [0.001].")
@click.option("--clip", type=_Finite(min=0, min_open=True), help="Gradient global-norm clip [1.0].")
@click.option("--popsize", type=_INT32(2), help="CMA-ES population [96 on a GPU, 12 on a CPU].")
@click.option("--seconds", type=_Finite(min=0), help="Stop the search after this many seconds (0: no limit) [0].")
@click.option("--box", type=_Finite(min=1), help="Each gain stays within this factor of its start [100].")
@click.option("--margin", type=_Finite(min=0, min_open=True), help="Keep dt D/M and dt^2 K/M at most this [1].")
@click.option("--seeds", type=_INT32(1), help="Training seeds [16].")
@click.option("--eval-seeds", type=_INT32(1), help="Fresh seeds for choosing a start and for the final check [64].")
@click.option("--robustness", help="Study whose failure rates the report gives for the start and tuned gains, or 'none' "
                                   "[peel_off_robustness].")
@click.option("--robust-samples", type=_INT32(0), help="Its samples [0: 10,000 on a GPU, 1,000 on a CPU].")
@click.option("--study", "study_file", help="Robust tuning: each training seed runs on a plant drawn from this study's "
              "[perturb] (see --draws); its duration, settle and limits apply [none].")
@click.option("--draws", type=click.Choice(["auto", "fixed", "fresh"]),
              help="Robust tuning's plants: one fixed training set, or fresh ones each CMA-ES generation [auto: fresh "
                   "with CMA-ES, fixed with the gradient methods].")
@click.option("--objective", type=click.Choice(["auto", "mean", "failure"]),
              help="mean (CVaR with --alpha) of J, or a smooth 'any failure' rate against the study's limits [auto: "
                   "failure with --study].")
@click.option("--duration", type=_Finite(min=0, min_open=True), help="Seconds [20].")
@click.option("--grad", type=click.Choice(["reverse", "forward", "truncated"]), help="Gradient mode [reverse].")
@click.option("--window", type=click.IntRange(min=1), help="Truncated mode: steps between gradient stops [1000].")
@click.option("--alpha", type=_Finite(min=0, max=1, max_open=True), help="CVaR level (0: the mean) [0].")
@click.option("--w-motion", type=_Finite(min=0), help="Motion-error weight, N/m [1000].")
@click.option("--seed", type=_INT32(0), help="Seed of the training seeds, the starts and CMA-ES [0].")
@click.option("--checkpoint-every", type=click.IntRange(min=1), help="Iterations between checkpoints [5].")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/tune].")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint in --out.")
@_guard
def tune(scenario, recipe, init_file, method, starts, steps, lr, ftol, clip, popsize, seconds, box, margin, seeds, eval_seeds, robustness,
         robust_samples, study_file, draws, objective, duration, grad, window, alpha, w_motion, seed, checkpoint_every, out, resume):
    """Tune M_t, D_t, K_t on the force-tracking objective: multi-start Adam with step control
    (optax), CMA-ES (pycma), or a hybrid, inside a box and a discrete-stability margin."""
    import numpy as np

    from coopctl import gainfile, kernel, plots as figs, rollout, runs, tune as tn

    opts = tn.recipe_defaults()
    if recipe:
        opts.update(tn.load_recipe(recipe))
    given = dict(scenario=scenario, method=method, starts=starts, steps=steps, lr=lr, ftol=ftol, clip=clip, popsize=popsize,
                 seconds=seconds, box=box,
                 margin=margin, seeds=seeds, eval_seeds=eval_seeds, robustness=robustness, robust_samples=robust_samples,
                 duration=duration, grad=grad, window=window, alpha=alpha, study=study_file, draws=draws, objective=objective,
                 w_motion=w_motion, seed=seed, checkpoint_every=checkpoint_every)
    set_here = {k for k, v in given.items() if v is not None} | set(tn.load_recipe(recipe) if recipe else {})
    opts.update(tn.check_recipe({k: v for k, v in given.items() if v is not None}, "tune"))
    gpu = kernel.default_batch() > 1024
    st = None
    if opts["study"] != "none":
        from coopctl import study

        opts["study"] = str(study.resolve(opts["study"]))
        if opts["scenario"] == tn.RECIPE["scenario"][0] and "scenario" not in set_here:
            opts["scenario"] = study.scenario_of(opts["study"])
    if opts["objective"] == "auto":
        opts["objective"] = "failure" if opts["study"] != "none" else "mean"
    if opts["method"] == "auto":  # what won benchmarks/compare_tuners.py on each device (README); per-sample
        opts["method"] = "cma" if gpu or opts["study"] != "none" else "adam"  # plants: forward only (a gradient through them is slow)
    if not opts["starts"]:
        opts["starts"] = 64 if gpu else 1
    if not opts["popsize"]:
        opts["popsize"] = 96 if gpu else 12  # the budget benchmark's best of 12, 48, 96 on an H100 (README)
    if opts["method"] == "cma":
        opts["starts"] = 1
    if opts["draws"] == "auto":
        opts["draws"] = "fresh" if opts["study"] != "none" and opts["method"] == "cma" else "fixed"
    if opts["draws"] == "fresh" and (opts["study"] == "none" or opts["method"] != "cma"):
        raise ConfigError([("tune", "--draws", "fresh draws are built for robust CMA-ES: expected --study and "
                                               f"--method cma (or auto), got --method {opts['method']}"
                                               + ("" if opts["study"] != "none" else " and no --study"))])
    if not opts["robust_samples"]:
        opts["robust_samples"] = 10_000 if kernel.default_batch() > 1024 else 1_000
    if opts["robustness"] != "none":
        from coopctl import scenario as scn, study

        opts["robustness"] = str(study.resolve(opts["robustness"]))  # before any work: a bad file fails now
        rsc = scn.load_scenario(study.scenario_of(opts["robustness"]))
        study.steps(study.load(opts["robustness"], rsc.n_arms), rsc)
    sc = _load(opts["scenario"])
    if opts["study"] != "none":
        st = _tune_study(sc, opts, set_here)
    elif opts["objective"] == "failure":
        raise ConfigError([("tune", "--objective", "failure needs a study's [limits]: give --study")])
    start_gains = gainfile.load_gains(init_file) if init_file else sc.gains
    sel = sc.params.plan.selection
    tn.check_start(start_gains, sel, init_file or sc.source)
    x0 = tn.flat(tn.encode(start_gains, sel))
    b = tn.bounds(x0, sel, sc.config.dt, opts["box"], opts["margin"])
    if not np.allclose(tn.project(b, x0), x0):
        err.print(f"[yellow]the start is outside the margin (dt D/M, dt^2 K/M <= {opts['margin']:g}): "
                  f"{tn.margins(x0, sc.config.dt)}; it starts from its projection[/]")
    n = rollout.n_steps_of(sc, opts["duration"])
    out = Path(out or Path("runs") / sc.name / "tune")
    free = ("steps", "seconds", "ftol", "patience", "eval_seeds", "checkpoint_every", "robustness",
            "robust_samples")  # may change on a resume
    total, k = opts["steps"], opts["starts"]
    per_iter = max(k, opts["popsize"] if opts["method"] != "adam" else 0)
    runs.check_work(_limits(), "tune", sample_steps=(3 * total + 4) * per_iter * opts["seeds"] * n
                    + (k + 12) * opts["eval_seeds"] * n,  # the report's, twice (ahead): train, fresh, and 2 x 2 at dt/2
                    memory=per_iter * opts["seeds"] * n * 400 + (k * opts["seeds"] + opts["eval_seeds"]) * 20_000 + 2e8,
                    disk=1e6)
    keys, fresh, held = tn.seed_keys(opts["seed"], opts["seeds"], opts["eval_seeds"])
    weights = np.broadcast_to(np.asarray(opts["w_motion"], float), (6,))
    settings = tn.Settings(duration=opts["duration"], alpha=opts["alpha"] or None, grad=opts["grad"],
                           window=opts["window"], impl=_impl(sc, grad=opts["grad"]), objective=opts["objective"],
                           limits=tuple(sorted(st.limits.items())) if st else (),
                           skip=round(st.settle / sc.config.dt) if st else 0)
    opts["impl"] = settings.driver(st is not None)
    sets, draw = {}, None  # robust tuning: the plants of the training, held-out and fresh seeds (three streams
    if st is not None:     # of the study), and with --draws fresh, generation g's of stream base + 1,000,000 + g
        base = (st.seed + 7_000_003 + 3 * opts["seed"]) % 2 ** 31
        drawers = {n: tn.plant_drawer(sc, st, n) for n in {len(keys), len(held)}}  # one program a set size
        sets = {name: drawers[len(k)]((base + i) % 2 ** 31) for i, (name, k) in
                enumerate((("train", keys), ("held", held), ("fresh", fresh)))}
        if opts["draws"] == "fresh":
            draw = lambda g: drawers[len(keys)]((base + 1_000_000 + g) % 2 ** 31, tries=4)
    problem = tn.Problem(sc, keys, weights, settings, sets.get("train"), draw)
    search = tn.Options(**{f: opts[f] for f in tn.Options._fields if f in opts})
    inputs = runs.scenario_files(sc) | {"init": init_file, "recipe": recipe} | (
        {"study": opts["study"]} if st is not None else {})
    ident = runs.identity("tune", inputs=inputs, arrays={"start_gains": list(start_gains)},
                          settings={k: v for k, v in opts.items() if k not in (*free, "scenario")}  # its files are hashed
                          | {"backend": sc.config.backend})
    targets = ["gains.toml", "history.csv", "report.json", *figs.TUNING_FIGURES]
    with runs.folder_run(out, "tune", ident, inputs, resume=resume, targets=targets) as run:
        saved = None
        if resume:
            saved = run.load("checkpoint")
            if saved is None:
                what = f"{run.state / 'checkpoint.npz'} is damaged" if run.damaged else "no checkpoint was saved"
                raise ConfigError([(str(out), "--resume", f"{what}; run without --resume to start afresh")])
            saved = dict(saved)
            if int(saved["step"]) > total:
                raise ConfigError([(str(out), "--steps", f"the saved run is at step {int(saved['step'])}; expected "
                                                         f"--steps >= {int(saved['step'])} to resume it (or run without --resume)")])
            err.print(f"resuming at step {int(saved['step'])} of {total}")
        every = opts["checkpoint_every"]
        what = {"adam": f"{k} start(s)", "cma": f"population {opts['popsize']}",
                "hybrid": f"population {opts['popsize']}, then {k} start(s)"}[opts["method"]]
        ahead = []  # the report's compiles, once the search's own have ended (its first gradient step or generation)
        try:
            with _progress() as bar:
                task = bar.add_task(f"tune ({opts['method']}, {what})", total=total, completed=saved and int(saved["step"]) or 0,
                                    info="compiling")

                def report(rec, arrays):
                    if not ahead and (opts["method"] != "hybrid" or math.isfinite(rec.grad_norm)):
                        ahead.append(_Ahead(lambda: _tune_ahead(sc, opts, x0, keys, fresh, weights)))
                    bar.update(task, completed=rec.step + 1, info=f"J = {rec.loss:.4g}  {rec.rollouts:,} rollouts"
                                                                  + (f"  {rec.rejected} rejected" if rec.rejected else ""))
                    if (rec.step + 1) % every == 0 or rec.step + 1 == total:
                        run.save("checkpoint", arrays)

                res = tn.run(problem, b, x0, search, saved=saved, callback=report)
            if res.stopped == "converged":
                err.print(f"converged: the best training J fell by at most {100 * opts['ftol']:g}% over the last "
                          f"{opts['patience']} steps (step {len(res.history)} of {total}; --ftol 0 runs every step)")
            i, j_held = (0, None) if len(res.x) == 1 else tn.select(tn.Problem(sc, held, weights, settings, sets.get("held")), res)
            if j_held is not None:
                err.print(f"start {i} of {len(res.x)} chosen on {len(held)} held-out seeds (J {j_held[i]:.4g}; "
                          f"median of the starts {np.nanmedian(j_held):.4g})")
            robust = None if st is None else {
                name: {"start": float(f(tn.unflat(x0))), "tuned": float(f(tn.unflat(res.x[i])))}
                for name, f in ((n, tn.value_function(tn.Problem(sc, k, weights, settings, sets[n]), strict=False))
                                for n, k in (("train", keys), ("fresh", fresh)))}
            _tune_finish(sc, out, opts, res, i, j_held, x0, keys, fresh, weights, run, robust, ahead[0].result() if ahead else None)
        finally:  # never leave the thread inside XLA at exit
            for t in ahead:
                t.result(timeout=120)


def _tune_ahead(sc, opts, x0, keys, fresh, weights):
    """What the report needs compiled, done while the search runs (same shapes, the start gains in
    place of the tuned ones): `tune.report`'s programs, and the start's figure rollout (returned)."""
    from coopctl import rollout, tune as tn

    _, start_g, _ = tn.report(sc, opts, x0, x0, keys, fresh, weights)
    return rollout.simulate(sc, start_g, fresh[0], duration=opts["duration"])


def _tune_study(sc, opts, set_here):
    """The study of robust tuning, checked; its duration, w_motion (unless set) and limits apply."""
    from coopctl import study

    st = study.load(opts["study"], sc.n_arms)
    study.steps(st, sc)
    if not st.draws or all(d.dist == "constant" for d in st.draws):
        raise ConfigError([(st.source, "perturb", "robust tuning needs at least one random perturbation")])
    if opts["objective"] == "failure" and not st.limits:
        raise ConfigError([(st.source, "limits", "--objective failure needs at least one limit")])
    if sc.config.backend != "analytic":
        raise ConfigError([(sc.source, "sim.backend", "robust tuning draws plants of the analytic backend; expected \"analytic\"")])
    for k, v in (("duration", st.duration), ("w_motion", st.w_motion)):
        if k not in set_here:
            opts[k] = v
    if "robustness" not in set_here:
        opts["robustness"] = opts["study"]
    return st


def _tune_finish(sc, out, opts, res, i, j_held, x0, keys, fresh, weights, run, robust=None, before=None):
    import numpy as np

    from coopctl import files, gainfile, plots as figs, rollout, tune as tn

    err.print("evaluating on the training seeds and on fresh ones, and at dt/2")
    rep, start_g, tuned = tn.report(sc, opts, x0, res.x[i], keys, fresh, weights, res)
    if robust is not None:
        rep["robust_objective"] = robust | {"objective": opts["objective"], "study": opts["study"]}
        err.print(f"{opts['objective']} objective on the study's plants: training {robust['train']['start']:.4g} -> "
                  f"{robust['train']['tuned']:.4g}, fresh plants {robust['fresh']['start']:.4g} -> {robust['fresh']['tuned']:.4g}")
    rep["search"] |= {"method": opts["method"], "chosen": i, "train_j": res.j.tolist(),
                      "held_out_j": None if j_held is None else np.asarray(j_held).tolist()}
    if not all(rep["stability_after"].values()):
        err.print(f"[yellow]the tuned gains are outside the stable region: {rep['stability_after']}[/]")
    h = rep["dt_half"]
    if h["flagged"]:
        n = opts["eval_seeds"]
        if h["diverged_after"] or not np.isfinite(h["change"]):
            err.print(f"[yellow]at dt/2 the tuned gains diverge on {h['diverged_after']} of {n} fresh seeds (the start on "
                      f"{h['diverged_before']}); their J there, {h['fresh_after']:.4g}, leaves those out[/]")
        else:
            why = ("they lean on the step's error" if h["change"] > 0 else
                   "they do better at the finer step, so the step holds them back; they do not lean on its error")
            err.print(f"[yellow]at dt/2 (plant and controller both) the tuned gains' fresh-seed J changes by "
                      f"{100 * h['change']:+.1f}% (> 5%; the start's by {100 * h['change_before']:+.1f}%): {why}[/]")
    gainfile.save_gains(tuned, out / "gains.toml", meta={"source": "coopctl tune", "scenario": sc.name,
                                                         "objective_train": rep["train_after"],
                                                         "objective_fresh": rep["fresh_after"]})
    files.save_csv(out / "history.csv", *tn.history_table(res.history))
    if before is None:  # `_tune_ahead` failed
        before = rollout.simulate(sc, start_g, fresh[0], duration=opts["duration"])
    after = rollout.simulate(sc, tuned, fresh[0], duration=opts["duration"])
    figs.tuning_figures(res.history, before, after, out, float(res.j[i]) if opts["draws"] == "fresh" else None)
    t = Table(title=f"tune {sc.name} ({opts['method']}): {len(res.history)} iterations, {res.rollouts:,} rollouts in "
                    f"{res.seconds:.1f} s, {opts['seeds']} training seeds, {opts['duration']:g} s")
    for c in ("objective J", "start", "tuned", "change"):
        t.add_column(c, justify="right")
    for name, a, b in (("training seeds", rep["train_before"], rep["train_after"]),
                       (f"{opts['eval_seeds']} fresh seeds", rep["fresh_before"], rep["fresh_after"]),
                       ("fresh seeds at dt/2", rep["dt_half"]["fresh_before"], rep["dt_half"]["fresh_after"])):
        t.add_row(name, f"{a:.4g}", f"{b:.4g}", f"{100 * (b - a) / a:+.1f}%")
    t.add_row("dt/2 against dt", f"{100 * h['change_before']:+.1f}%", f"{100 * h['change']:+.1f}%", "")
    console.print(t)
    if opts["robustness"] != "none":
        err.print(f"Monte Carlo of both gain sets under {escape(str(opts['robustness']))} ({opts['robust_samples']:,} samples)")
        rb = rep["robustness"] = tn.robustness(opts["robustness"], start_g, tuned, opts["robust_samples"])
        t = Table(title=f"failure rates, {rb['samples']:,} samples of {Path(rb['study']).name} (95 % Wilson intervals)")
        for c in ("failure", "start", "tuned", "only start", "only tuned"):
            t.add_column(c, justify="right")
        cell = lambda r: f"{100 * r['p']:.2f}% [{100 * r['ci95'][0]:.2f}, {100 * r['ci95'][1]:.2f}]"
        for kind in rb["start"]:
            pr = rb["paired"].get(kind, {})
            t.add_row(kind, cell(rb["start"][kind]), cell(rb["tuned"][kind]), str(pr.get("only_a", "")), str(pr.get("only_b", "")))
        console.print(t)
    rep["robustness"] = rep.get("robustness")
    torques = rep["arm_torques"] = tn.arm_torques(sc, start_g, tuned, fresh[0], opts["duration"])
    if torques is None:
        err.print("no articulated arms in this scene: joint torques not checked")
    else:
        def told(r, name):
            if r["peak_at"] is None:
                return f"{name} diverged at {r['diverged_at']:g} s"
            return (f"{r['peak_over_limit']:.3g} at t = {r['peak_at']:g} s, past the limit on {100 * r['clipped_fraction']:.3g}% of "
                    f"the steps ({name}" + (f", diverged at {r['diverged_at']:g} s; the steps before" if r["diverged"] else "") + ")")

        err.print(f"articulated arms, peak joint torque / limit: {told(torques['start'], 'start')}; {told(torques['tuned'], 'tuned')}")
        tq = torques["tuned"]
        if tq["diverged"] or not tq["peak_over_limit"] <= 1:
            err.print("[yellow]on the articulated arms the tuned gains " + ("diverge" if tq["diverged"] else
                      "ask for more joint torque than the motors give (clipped)") + "[/]")
    files.save_json(out / "report.json", rep | {"provenance": files.provenance(sc),
                                                "run": {"identity": run.identity, "inputs": run.inputs}})
    mg = rep["margins_after"]
    err.print(f"margins: dt D/M {mg['dt_D_over_M']:.3g}, dt^2 K/M {mg['dt2_K_over_M']:.3g} (limit {opts['margin']:g}); "
              f"{res.rejected} step(s) rejected and retried smaller")
    err.print(f"wrote gains.toml, history.csv, report.json, loss.png, force_before_after.png in {escape(str(out))}/")


def _distributed(coordinator, num_processes, process_id):
    """Join a `jax.distributed` run (before any JAX computation); on CPU, collectives go through gloo."""
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if not any(given):
        return
    if not all(given):
        raise ConfigError([("montecarlo", "--coordinator/--num-processes/--process-id", "give all three or none")])
    if not 0 <= process_id < num_processes:
        raise ConfigError([("montecarlo", "--process-id", f"expected 0 <= id < {num_processes}, got {process_id}")])
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)


def _gain_sets(files_):
    """[(label, Gains)] from --gains files (labels: file stems, made unique)."""
    from coopctl import gainfile

    out = []
    for f in files_:
        label = Path(f).stem
        while label in [x for x, _ in out]:
            label += "'"
        out.append((label, gainfile.load_gains(f)))
    return out


@main.command()
@_backend_option
@click.argument("scenario", required=False)
@click.option("--study", "study_file", required=True, type=click.Path(dir_okay=False), help="Study TOML (see tuning/).")
@click.option("--samples", type=_INT32(1), help="Samples (default: the study's).")
@click.option("--gains", "gains_files", multiple=True, type=click.Path(dir_okay=False),
              help="Gains TOML; repeat to compare gain sets on the same samples (default: the scenario's).")
@click.option("--chunk", type=_INT32(1), help="Samples per batch (default: the study's); each chunk is saved.")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/montecarlo].")
@click.option("--resume", is_flag=True, help="Keep the finished chunks in --out and run the rest.")
@click.option("--worst", type=click.IntRange(min=0), default=0, show_default=True,
              help="Re-run the K worst samples (by J) with full logs: worst/sample_I.npz and figures.")
@click.option("--until-ci", type=_Finite(min=0, max=1, min_open=True), help="Stop once every failure rate's 95% interval "
              "is narrower than this (checked after each chunk); --samples is then the budget.")
@click.option("--estimator", type=click.Choice(["plain", "importance"]), default="plain", show_default=True,
              help="importance: sample a mean-shifted proposal found by the cross-entropy method, weight the samples.")
@click.option("--event", default="any", show_default=True,
              help="Importance sampling: the failure the proposal aims at ('any' or a limited metric).")
@click.option("--ce-samples", type=_INT32(10), default=1000, show_default=True,
              help="Importance sampling: samples per cross-entropy stage (at most 10 stages).")
@click.option("--coordinator", help="jax.distributed: host:port of process 0 (with --num-processes, --process-id).")
@click.option("--num-processes", type=click.IntRange(min=1), help="jax.distributed: number of processes.")
@click.option("--process-id", type=click.IntRange(min=0), help="jax.distributed: this process's rank.")
@_guard
def montecarlo(scenario, study_file, samples, gains_files, chunk, out, resume, worst, until_ci, estimator, event, ce_samples,
               coordinator, num_processes, process_id):
    """Robustness study: run the study's perturbed plants and report metric statistics and failure rates."""
    ctx = click.get_current_context()
    for name in ("event", "ce_samples"):
        if estimator != "importance" and ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE:
            opt = "--" + name.replace("_", "-")
            raise ConfigError([("montecarlo", opt, f"{opt} is an option of --estimator importance; add that or leave {opt} out")])
    _distributed(coordinator, num_processes, process_id)
    import jax
    import numpy as np

    from coopctl import files, hic, loss, montecarlo as mc, plots as figs, rollout, runs, study

    sc = _load(scenario or study.scenario_of(study_file))
    st = study.load(study_file, sc.n_arms)
    study.steps(st, sc)
    if sc.config.backend != "analytic":
        fixed = {"mass_scale", "inertia_scale", "com_offset", "grasp_pos_error", "grasp_rot_error", "arm_M_scale"}
        bad = [d.name for d in st.draws if d.name in fixed]
        if bad:
            raise ConfigError([(st.source, f"perturb.{bad[0]}", f"the {sc.config.backend} backend builds its bodies from the scene once; "
                                "perturb masses, inertias and grasp geometry with --backend analytic")])
    st = st._replace(samples=samples or st.samples, chunk=chunk or st.chunk or _batch(len(gains_files) or 1))
    importance = estimator == "importance"
    if importance:
        _check_importance(st, event, len(gains_files), coordinator)
        if worst:
            raise ConfigError([("montecarlo", "--worst", "re-runs plain samples; it does not combine with --estimator importance")])
    if until_ci is not None and coordinator:
        raise ConfigError([("montecarlo", "--until-ci", "stops one process's loop; run it without --coordinator")])
    impl = _impl(sc)
    steps = rollout.n_steps_of(sc, st.duration)
    sets = _gain_sets(gains_files) or [("scenario", sc.gains)]
    gains = hic.Gains(*(np.stack([np.asarray(getattr(g, f), np.float64) for _, g in sets]) for f in hic.Gains._fields))
    lead = jax.process_index() == 0
    out = Path(out or Path("runs") / sc.name / "montecarlo")
    n, c = st.samples, min(st.chunk, st.samples)
    n_chunks = -(-n // c)
    cols = len(study.columns(st.draws, sc.n_arms))
    ce = 10 * ce_samples if importance else 0  # the cross-entropy stages (at most 10)
    est = runs.check_work(_limits(), "montecarlo", sample_steps=(n + ce) * len(sets) * steps,
                          memory=(n + min(ce, ce_samples)) * (len(sets) * 60 + 8 * cols) + c * len(sets) * 20_000 + 2e8,
                          disk=n * (len(sets) * 150 + 25 * cols) + n_chunks * 4096)  # a chunk file takes 4 KiB at least
    inputs = runs.scenario_files(sc) | {"study": study_file} | {f"gains {l}": f for (l, _), f in zip(sets, gains_files)}
    ident = runs.identity("montecarlo", inputs=inputs, arrays={"gains": [np.stack(g) for _, g in sets]},
                          settings={"backend": sc.config.backend, "impl": impl, "samples": n, "chunk": c, "steps": steps}
                          | ({"estimator": estimator, "event": event, "ce_samples": ce_samples} if importance else {}))
    targets = ["samples.csv", "summary.json", *figs.MONTECARLO_FIGURES, *_worst_targets(out)]  # and the last run's worst samples
    run, refused = None, None
    if lead:
        try:
            run = runs.folder_run(out, "montecarlo", ident, inputs, resume=resume, targets=targets,
                                  folders=["worst"] if worst or (out / "worst").is_dir() else [])
            for d in (out / "worst").glob("sample_*") if (out / "worst").is_dir() else ():
                files.prune(d)  # a figure folder that the last run's files were removed from
        except ConfigError as e:
            refused = e
    if jax.process_count() > 1:  # every process stops when the lead refuses, instead of waiting in a collective
        from jax.experimental import multihost_utils

        if not int(multihost_utils.broadcast_one_to_all(np.int32(refused is None))) and not lead:
            raise ConfigError([(str(out), "--out", "process 0 refused this run (see its message)")])
    if refused is not None:
        raise refused
    if lead:
        err.print(f"{n:,} samples x {len(sets)} gain set(s) x {steps:,} steps in {n_chunks} chunk(s) of {c}, "
                  f"on {jax.device_count()} device(s), {jax.process_count()} process(es): {est}")
    t0 = time.perf_counter()
    with (run or contextlib.nullcontext()), (_progress() if lead else _Quiet()) as bar:
        shift, ce_log = (_shift(sc, st, gains, impl, event, ce_samples, run, bar) if importance else (None, None))
        task = bar.add_task("montecarlo", total=n, info="compiling")
        vals, mets = [None] * n_chunks, [None] * n_chunks
        extra = ["log_weight"] if importance else []
        keys = ["index", *(f"v_{d.name}" for d in st.draws), *extra, *(f"m_{f}" for f in loss.Metrics._fields)]
        have = np.zeros(n_chunks, bool)
        for k in range(n_chunks):
            z = run.load(f"chunk_{k:05d}", keys) if (lead and resume) else None
            if z is not None and np.array_equal(z["index"], np.arange(k * c, min(n, (k + 1) * c))):
                vals[k] = {d.name: z[f"v_{d.name}"] for d in st.draws} | {x: z[x] for x in extra}
                mets[k] = loss.Metrics(*(z[f"m_{f}"] for f in loss.Metrics._fields))
                have[k] = True
                bar.update(task, advance=len(z["index"]), info="resumed")
        if jax.process_count() > 1:  # every process runs the same blocks: the lead's view of what is saved
            from jax.experimental import multihost_utils

            have = np.array(multihost_utils.broadcast_one_to_all(have))  # a writable copy
        if lead:
            _note_damaged(run)
        group = jax.device_count()  # one chunk a device per call
        # Chunks are taken in order, and the stopping rule is checked where an unbroken run checks
        # it (after every `group` chunks): a resumed run keeps the same prefix, even past a lost chunk.
        done, stop, pos = 0, None, 0
        while True:
            while pos < n_chunks and have[pos] and stop is None:
                pos += 1
                if pos % group == 0 or pos == n_chunks:
                    stop = _stopped(vals, mets, st.limits, until_ci, np.arange(n_chunks) < pos, event)
            if stop is not None or pos == n_chunks:
                break
            part = list(itertools.islice(((k, np.arange(k * c, min(n, (k + 1) * c))) for k in range(pos, n_chunks) if not have[k]),
                                         group))
            for (k, idx), (v, m) in zip(part, mc.run_blocks(sc, st._replace(chunk=c), gains, [x for _, x in part], impl, shift)):
                m = loss.Metrics(*m)
                if lead:
                    run.save(f"chunk_{k:05d}", {"index": idx, **{f"v_{a}": b for a, b in v.items() if a not in ("log_weight", "z")},
                                                **{x: v[x] for x in extra}, **{f"m_{a}": b for a, b in m._asdict().items()}})
                vals[k], mets[k] = v, m
                have[k] = True
                done += len(idx)
            rate = done * steps * len(sets) / (time.perf_counter() - t0)
            bar.update(task, advance=sum(len(x) for _, x in part),
                       info=f"chunk {part[-1][0] + 1}/{n_chunks}, {rate:.3g} sample-steps/s")
        if lead:
            kept = list(range(pos))  # a prefix of the chunks: sample i is row i
            stopping = None if until_ci is None else {
                "rule": "every failure rate's 95% interval narrower than until_ci", "until_ci": until_ci,
                "interval": "normal, importance weights" if importance else "Wilson", "budget": n,
                "samples": int(sum(len(mets[k].objective) for k in kept)),
                "stopped_by": "width" if stop is not None else "budget",
                "widest": stop or _widest(vals, mets, st.limits, np.arange(n_chunks) < pos, event),
                "kinds": f"the {event} rate" if importance else "every failure rate of every gain set"}
            imp = None if not importance else {"event": event, "shift": shift.tolist(), "cross_entropy": ce_log,
                                                "ce_samples": ce_samples}
            _montecarlo_finish(sc, st._replace(samples=stopping["samples"] if stopping else n), study_file, out, sets, gains,
                               [vals[k] for k in kept], [mets[k] for k in kept], worst, run, t0, stopping, imp)


def _worst_targets(out: Path) -> list[str]:
    """What a last montecarlo run wrote under `out/worst` (`sample_I.npz` and the files of the
    `sample_I/` figure folders), relative to `out`; refuses a `worst` that is a symbolic link."""
    import re

    from coopctl import files

    w = out / "worst"
    if w.is_symlink() or (w.exists() and not w.is_dir()):
        raise ConfigError([(str(out), "--out", f"{w} is not a folder of its own (a link or a file); montecarlo keeps its "
                                               "worst samples there: move it away or choose another output")])
    if not w.is_dir():
        return []
    mine = [p for p in w.iterdir() if re.fullmatch(r"sample_\d+(\.npz)?", p.name) and not p.is_symlink()]
    found = [p for p in mine if p.is_file()] + [q for p in mine if p.is_dir() for q in p.iterdir() if q.is_file()]
    return [str(p.relative_to(out)) for p in found if files.owned(p)]


def _check_importance(st, event, n_gains, coordinator):
    """Importance sampling needs limits, one gain set, an event that names a limit, one process."""
    if not st.limits:
        raise ConfigError([(st.source, "limits", "--estimator importance needs at least one limit to aim at")])
    if event != "any" and event not in st.limits:
        raise ConfigError([("montecarlo", "--event", f"expected 'any' or one of the study's limits {sorted(st.limits)}, got {event!r}")])
    if n_gains > 1:
        raise ConfigError([("montecarlo", "--gains", "--estimator importance aims its proposal at one gain set; give one")])
    if coordinator:
        raise ConfigError([("montecarlo", "--coordinator", "--estimator importance runs in one process")])
    if not st.draws or all(d.dist == "constant" for d in st.draws):
        raise ConfigError([(st.source, "perturb", "--estimator importance needs at least one random perturbation")])


def _shift(sc, st, gains, impl, event, ce_samples, run, bar):
    """The importance-sampling mean shift (saved in the run, so a resume reuses it) and the
    cross-entropy log."""
    import json

    import numpy as np

    from coopctl import loss, montecarlo as mc, study

    z = run.load("shift", ["shift", "log"])
    if z is not None:
        return np.asarray(z["shift"], np.float64), json.loads(str(z["log"]))
    dim = study.dims(st.draws, sc.n_arms)
    task = bar.add_task("cross-entropy", total=10 * ce_samples, info="compiling")

    def sample(shift, stage):  # each stage its own stream (seed + 1 + stage); none of them enter the estimate
        s = st._replace(seed=(st.seed + 1 + stage) % 2 ** 31, chunk=min(st.chunk, ce_samples))
        v, m = mc.run_chunk(sc, s, gains, np.arange(ce_samples), impl, shift)
        bar.update(task, advance=ce_samples, info=f"stage {stage + 1}")
        return v["z"], v["log_weight"], loss.gain_set(m)

    shift, log = mc.cross_entropy(sample, dim, st.limits, event, ce_samples)
    bar.update(task, completed=10 * ce_samples, info=f"{len(log)} stage(s), |shift| {np.linalg.norm(shift):.3g}")
    run.save("shift", {"shift": shift, "log": np.asarray(json.dumps(log))})
    return shift, log


def _widest(vals, mets, limits, have, event=None) -> dict:
    """{kind: the widest 95 % interval over the gain sets} of the finished chunks' failure rates;
    importance-weighted chunks: only the `event` kind (the one their proposal aims at)."""
    import numpy as np

    from coopctl import loss, montecarlo as mc

    ks = [k for k in range(len(have)) if have[k]]
    if not ks:
        return {}
    m = loss.Metrics(*(np.concatenate(x) for x in zip(*[mets[k] for k in ks])))
    out = {}
    for j in range(m.objective.shape[1]):
        mj = loss.gain_set(m, j)
        if "log_weight" in vals[ks[0]]:
            r = mc.weighted_failures(mj, limits, np.concatenate([vals[k]["log_weight"] for k in ks]))
            r = {event: r[event]}
        else:
            r = mc.failures(mj, limits)
        for kind, d in r.items():
            out[kind] = max(out.get(kind, 0.0), mc.width(d["ci95"]))
    return out


def _stopped(vals, mets, limits, until_ci, have, event=None):
    """The interval widths where every one is below `until_ci` (the run stops), else None."""
    if until_ci is None:
        return None
    w = _widest(vals, mets, limits, have, event)
    return w if w and max(w.values()) < until_ci else None


def _montecarlo_finish(sc, st, study_file, out, sets, gains, vals, mets, worst, run, t0, stopping=None, imp=None):
    import dataclasses

    import numpy as np

    from coopctl import files, hic, montecarlo as mc, plots as figs, rollout

    log_w = np.concatenate([v["log_weight"] for v in vals]) if imp else None
    res = mc.summarize(sc, st, sets, vals, mets, log_w)
    summary = res.summary | {"estimator": "importance" if imp else "plain"} | ({"importance": imp} if imp else {}) | (
        {"stopping": stopping} if stopping else {}) | {"study": str(Path(study_file).resolve()), "scenario": str(Path(sc.source).resolve()),
                             "chunk": min(st.chunk, st.samples), "backend": sc.config.backend,
                             "run": {"identity": run.identity, "inputs": run.inputs}, "provenance": files.provenance(sc)}
    files.save_json(out / "summary.json", summary)
    files.save_csv(out / "samples.csv", *mc.samples_table(res))
    written = ["samples.csv", "summary.json"]
    written += [p.name for p in figs.montecarlo_figures(res.by, st.limits, summary["sensitivity"], out, log_w)]
    _print_study(res.per, list(res.by), summary.get("paired", {}), st.limits, imp is not None)
    for i in mc.worst(res, worst):
        params, key, _ = mc.sample_params(sc, st, i)
        one = dataclasses.replace(sc, params=params, config=dataclasses.replace(sc.config, noise=st.noise))
        traj = rollout.simulate(one, hic.Gains(*(np.asarray(x[0]) for x in gains)), key, duration=st.duration, noise=st.noise)
        files.save_npz(out / "worst" / f"sample_{i}.npz", traj._asdict())
        figs.figures(traj, float(sc.params.plan.pos[1]), out / "worst" / f"sample_{i}")
        written.append(f"worst/sample_{i}.npz")
    fl = summary["faults"]
    if fl["diverged"]:
        err.print(f"[yellow]{fl['diverged']} sample(s) diverged ({fl['nonfinite']} non-finite or not a valid plant, "
                  f"{fl['out_of_bounds']} out of bounds): counted as failures, left out of the metric statistics[/]")
    err.print(f"{st.samples:,} samples in {time.perf_counter() - t0:.1f} s; wrote {escape(str(', '.join(written[:4])))}"
              f"{' ...' if len(written) > 4 else ''} in {escape(str(out))}/")


@main.command()
@click.argument("scenario", required=False)
@click.option("--study", "study_file", required=True, type=click.Path(dir_okay=False),
              help="Study TOML whose [perturb] support is searched and whose [limits] are the target.")
@click.option("--gains", "gains_file", required=True, type=click.Path(dir_okay=False), help="Gains TOML under test.")
@click.option("--target", default="any", show_default=True,
              help="'any' (the worst limit), or a metric (objective, rms_force, rms_depth, internal_max).")
@click.option("--budget", type=_INT32(1), default=2000, show_default=True, help="Rollouts each method may spend.")
@click.option("--restarts", type=_INT32(1), default=8, show_default=True, help="Gradient restarts in one batch.")
@click.option("--lr", type=_Finite(min=0, min_open=True), default=0.3, show_default=True, help="Adam's step on y (z = 4 tanh y).")
@click.option("--methods", default="gradient,montecarlo,cma", show_default=True, help="Which searches to run, comma-separated.")
@click.option("--seed", type=_INT32(0), default=0, show_default=True, help="Seed of the starts, draws and noise seeds.")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/falsify].")
@_guard
def falsify(scenario, study_file, gains_file, target, budget, restarts, lr, methods, seed, out):
    """Search the study's support for the plant and noise seed that break a limit worst: gradient
    ascent from batched restarts, beside plain Monte Carlo and CMA-ES on the same budget."""
    import numpy as np

    from coopctl import falsify as fz, files, gainfile, hic, loss, plots as figs, runs, scenario as scn, study

    study_file = str(study.resolve(study_file))
    sc = _load(scenario or study.scenario_of(study_file))
    if sc.config.backend != "analytic":
        raise ConfigError([(sc.source, "sim.backend", "falsify differentiates the analytic plant; expected \"analytic\"")])
    st = study.load(study_file, sc.n_arms)
    study.steps(st, sc)
    gains = gainfile.load_gains(gains_file)
    flags = hic.stable(gains, sc.params.plan.selection, sc.config.dt)
    if not all(flags.values()):
        raise ConfigError([(gains_file, "gains", f"fails the stability flags {flags}: falsifying an unstable gain set "
                                                  "finds nothing a stable one would not")])
    chosen = list(dict.fromkeys(m.strip() for m in methods.split(",") if m.strip()))
    bad = [m for m in chosen if m not in fz.METHODS]
    if bad or not chosen:
        raise ConfigError([("falsify", "--methods", f"expected a comma-separated subset of {list(fz.METHODS)}, got {methods!r}")])
    s = fz.setup(sc, st, gains, target)
    impl = "xla"  # every search on the XLA driver with the unperturbed plant compiled in, as `simulate` re-runs it
    steps = s.n_steps
    held = min(restarts, budget) if "gradient" in chosen else 0  # restarts past the budget are not run
    est = runs.check_work(_limits(), "falsify", sample_steps=budget * len(chosen) * steps * 4, memory=2e8 + held * steps * 400,
                          disk=1e6)
    out = Path(out or Path("runs") / sc.name / "falsify")
    inputs = runs.scenario_files(sc) | {"study": study_file, "gains": gains_file}
    ident = runs.identity("falsify", inputs=inputs, arrays={"gains": list(gains)},
                          settings={"target": target, "budget": budget, "restarts": restarts, "lr": lr, "methods": chosen,
                                    "seed": seed, "impl": impl})
    err.print(f"falsify {escape(str(Path(gains_file).name))} on {escape(str(Path(study_file).name))}: {s.dim} perturbation numbers, target {target}, "
              f"{budget:,} rollouts a method of {steps:,} steps: {est}")
    with runs.folder_run(out, "falsify", ident, inputs, resume=False, targets=["worst.toml", "summary.json", "falsify.png"]) as run, \
            _progress() as bar:
        found = []
        for m in chosen:
            task = bar.add_task(m, total=budget, info="compiling")
            show = lambda n, best, task=task: bar.update(task, completed=n, info=f"best {best:.4g}")
            if m == "gradient":
                found.append(fz.gradient(s, budget, restarts, lr, seed, show))
            elif m == "montecarlo":
                found.append(fz.montecarlo(s, budget, seed, min(budget, _batch(1)), impl, show))
            else:
                found.append(fz.cma(s, budget, seed, 0, impl, show))
            bar.update(task, total=found[-1].spent, completed=found[-1].spent,
                       info="stopped: a rollout diverged" if found[-1].stopped == "diverged" else "budget spent")
        worst = max(found, key=lambda r: r.best)
        values = fz.values_of(s, worst.z, sc.n_arms)
        cmd = f"coopctl simulate worst.toml --seed {worst.seed}{'' if st.noise else ' --no-noise'}"
        text = fz.worst_toml(str(Path(sc.source).resolve()), st, gains, values, worst.seed,
                             f"The worst case that `coopctl falsify` found ({worst.method}, score {worst.best:.6g}).\n"
                             f"Re-run: {cmd}")
        with files.atomic(out / "worst.toml", "w") as f:
            f.write(text)
        again = study_metrics(scn.load_scenario(out / "worst.toml"), gains, worst.seed, st.duration, st.noise)
        m_again = loss.Metrics(*(np.asarray([again[f"study_{f}"]]) for f in loss.Metrics._fields))
        again["score"] = float(fz.violation(m_again, s.limits, target)[0])
        if (again["score"] >= 0) != (worst.best >= 0):
            err.print(f"[yellow]re-run from worst.toml, the score is {again['score']:.4g} against the search's {worst.best:.4g}: "
                      "so near the limit, rounding decides whether it is broken[/]")
        limited = target == "any" or target in st.limits
        summary = {
            "target": target, "limits": st.limits, "k_sigma": fz.K_SIGMA, "dims": s.dim, "budget": budget,
            "restarts": restarts, "seed": seed, "study": study_file, "gains": str(Path(gains_file).resolve()),
            "methods": {r.method: {"best": r.best, "violated": bool(limited and r.best >= 0),
                                   "rollouts_to_first_violation": r.first, "rollouts": r.spent, "stopped": r.stopped,
                                   "seconds": r.seconds,
                                   "noise_seed": r.seed, "z": r.z.tolist(),
                                   "values": {k: v.tolist() for k, v in fz.values_of(s, r.z, sc.n_arms).items()}}
                        for r in found},
            "worst": {"method": worst.method, "score": worst.best, "noise_seed": worst.seed, "command": cmd,
                      "values": {k: v.tolist() for k, v in values.items()}, "reproduced": again},
            "run": {"identity": run.identity, "inputs": run.inputs}, "provenance": files.provenance(sc),
        }
        files.save_json(out / "summary.json", summary)
        figs.falsify_figure(found, limited, out)
    t = Table(title=f"falsification: best score log(metric / limit) ({target}); >= 0 breaks a limit")
    for col in ("method", "best", "first violation at", "rollouts", "ended by", "seconds"):
        t.add_column(col, justify="right")
    for r in found:
        t.add_row(r.method, f"{r.best:.4g}", "-" if r.first is None else f"{r.first:,}", f"{r.spent:,}", r.stopped,
                  f"{r.seconds:.1f}")
    console.print(t)
    err.print(f"worst case ({worst.method}) in {escape(str(out))}/worst.toml; re-run it with: {escape(str(cmd))}")


@main.command()
@click.argument("result", type=click.Path(exists=True))
@click.option("--sample", "index", type=click.IntRange(min=0), default=0, show_default=True,
              help="Sample (montecarlo) or gain-set (sweep) index to re-run.")
@click.option("--rtol", type=_Finite(min=0), default=1e-5, show_default=True,
              help="Largest relative difference accepted (beyond --atol).")
@click.option("--atol", type=_Finite(min=0), default=1e-9, show_default=True,
              help="Absolute difference always accepted (SI units of each quantity).")
@_guard
def reproduce(result, index, rtol, atol):
    """Re-run one recorded sample of a montecarlo or sweep folder and check it matches (exit 1 if not)."""
    import jax

    from coopctl import reproduce as rp

    if rp.recorded_dtype(result) == "float64":
        jax.config.update("jax_enable_x64", True)
    res = rp.reproduce(result, index, rtol=rtol, atol=atol, limits=_limits())
    for note in res.notes:
        err.print(f"[yellow]note[/]: {escape(str(note))}")
    t = Table(title=f"reproduce: {res.what}")
    for col in ("quantity", "recorded", "re-run", "difference"):
        t.add_column(col, justify="right")
    for name, a, b in res.rows:
        t.add_row(name, repr(a), repr(b), "0" if a == b else f"{abs(a - b):.3g}")
    console.print(t)
    if res.same:
        err.print("[green]reproduced bit for bit[/]")
    elif res.ok:
        err.print(f"[green]reproduced within atol {atol:g} + rtol {rtol:g}[/] (largest relative excess {res.worst:.2e})")
    else:
        err.print(f"[bold red]not reproduced:[/] largest relative difference beyond atol {res.worst:.2e} > rtol {rtol:g}")
        raise SystemExit(1)


@main.command()
@click.argument("run_file", metavar="RUN.npz", type=click.Path(dir_okay=False))
@click.option("--scenario", help="Scenario of the run [default: the summary.json beside RUN.npz, else peel_off].")
@click.option("--scene", type=click.Path(exists=True, dir_okay=False),
              help="MJCF to draw instead of the scenario's (it must have the object's body and free joint).")
@click.option("--out", type=click.Path(), help="A folder of PNG frames, or FILE.mp4 (needs ffmpeg) [default: frames/ beside RUN.npz].")
@click.option("--every", type=click.IntRange(min=1), help="Logged rows between frames [at most 300 frames].")
@click.option("--fps", type=click.IntRange(min=1), default=30, show_default=True, help="Frames a second of the video.")
@click.option("--width", type=click.IntRange(min=16, max=4096), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16, max=4096), default=360, show_default=True)
@_guard
def render(run_file, scenario, scene, out, every, fps, width, height):
    """Draw a logged run offscreen with MuJoCo (object, arms where logged, block, the tool's path so far): PNG frames,
    a still of the final state (final.png), and a video where ffmpeg is on PATH."""
    import json
    import os
    import shutil
    import subprocess
    import tempfile

    import numpy as np

    from coopctl import files, render as rd, runs, scenario as scn

    run_path = Path(run_file)
    shapes = files.npz_shapes(run_path, "RUN.npz")
    want = {"obj_pos": 3, "obj_quat": 4, "tool_pos_c": 3}
    rows = shapes.get("obj_pos", ((0,), None))[0][0] if shapes.get("obj_pos", ((),))[0] else 0
    for k, w in want.items():
        shape, dtype = shapes.get(k, ((), None))
        if dtype is None or dtype.kind != "f" or shape != (rows, w) or rows < 1:
            raise ConfigError([(str(run_path), k, f"expected the trajectory of coopctl simulate: a float array of "
                                                  f"shape (rows, {w}) with rows >= 1, got {shape or 'none'}")])
    jp = shapes.get("joint_pos")
    with_arms = jp is not None and int(np.prod(jp[0])) > 0
    if with_arms and (len(jp[0]) != 3 or jp[0][0] != rows or jp[1].kind != "f"):
        raise ConfigError([(str(run_path), "joint_pos", f"expected a float array of shape ({rows}, arms, joints), got {jp[0]}")])
    size = sum(int(np.prod(s)) * d.itemsize for s, d in shapes.values())
    runs.check_work(_limits(), "render", sample_steps=rows, memory=2 * size)
    if scenario is None:
        summary = run_path.parent / "summary.json"
        doc = files.read_json(summary, "summary.json") if summary.is_file() else {}
        scenario = doc.get("scenario", "peel_off")
        if not isinstance(scenario, str) or not scenario:
            raise ConfigError([(str(summary), "scenario", f"expected a scenario name or path, got {scenario!r}")])
        made = doc.get("trajectory", {}).get("sha256") if isinstance(doc.get("trajectory"), dict) else None
        if doc and made != files.sha256(run_path):
            raise ConfigError([(str(summary), "trajectory", f"is the summary of another run than {run_path}; "
                                                            "give its scenario with --scenario")])
    sc = scn.load_scenario(scenario)
    scene = str(Path(scene).resolve()) if scene else sc.scene
    if with_arms and Path(scene) != Path(sc.scene).resolve():
        err.print(f"[yellow]note[/]: {escape(str(scene))} is not the run's scene; the arms are not drawn")
        with_arms = False
    if with_arms and sc.config.backend != "arms":
        sc = scn.with_backend(sc, "arms")
    video = out is not None and str(out).endswith(".mp4")
    if video and not shutil.which("ffmpeg"):
        raise ConfigError([("render", "--out", "writing .mp4 needs ffmpeg on PATH; give a folder to get PNG frames")])
    every = every or max(1, -(-rows // 300))
    if video:
        runs.check_outputs([Path(out), Path(out).with_suffix(".png")], {"RUN.npz": run_path, "scene": scene})
        frames = Path(tempfile.mkdtemp(prefix="frames_", dir=files.mkdir(Path(out).parent)))
    else:
        frames = Path(out or run_path.parent / "frames")
        if frames.exists() and not frames.is_dir():
            raise ConfigError([(str(frames), "--out", "is a file; expected a folder for PNG frames, or FILE.mp4")])
        old = _existing(frames, ("frame_*.png", "final.png"))
        runs.check_outputs(old, {"RUN.npz": run_path, "scene": scene})
        for f in old:  # coopctl's own frames of an earlier render (checked above)
            files.remove(f)
    spec = json.dumps({"run": str(run_path), "scene": scene, "object": sc.body, "out": str(frames), "every": every,
                       "width": width, "height": height, "surface_pos": np.asarray(sc.params.surface_pos).tolist(),
                       "surface_quat": np.asarray(sc.params.surface_quat).tolist(),
                       "arm_qadr": [list(r) for r in sc.plant.rig.qadr] if with_arms else None})
    tried = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else list(rd.PLATFORMS)
    err.print(f"rendering {len(rd.frame_rows(rows, every))} frames of {escape(str(run_path))} ({sc.name})")
    notes = []
    for gl in tried:
        p = subprocess.run([sys.executable, "-m", "coopctl.render", spec], env=dict(os.environ, MUJOCO_GL=gl),
                           capture_output=True, text=True)
        if p.returncode == rd.NO_GL:
            notes.append(f"{gl}: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else 'no context'}")
            continue
        if p.returncode != 0:
            if video:
                shutil.rmtree(frames)  # the temporary folder made above
            raise ConfigError([("render", gl, f"rendering failed: {p.stderr.strip()[-500:]}")])
        break
    else:
        if video:
            shutil.rmtree(frames)
        raise ConfigError([("render", "OpenGL", "no headless OpenGL could be started (" + "; ".join(notes) + "): install "
                            "EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL")])
    written = json.loads(p.stdout.strip().splitlines()[-1])
    if video:
        p = subprocess.run(["ffmpeg", "-y", "-loglevel", "error", "-framerate", str(fps), "-i",
                            str(frames / "frame_%05d.png"), "-pix_fmt", "yuv420p", str(frames / "video.mp4")],
                           capture_output=True, text=True)
        if p.returncode != 0:
            shutil.rmtree(frames)
            raise ConfigError([("render", "--out", f"ffmpeg failed: {p.stderr.strip()[-300:]}")])
        for src, dst in ((frames / "video.mp4", Path(out)), (frames / "final.png", Path(out).with_suffix(".png"))):
            with files.atomic(dst) as f, open(src, "rb") as g:
                shutil.copyfileobj(g, f)
        shutil.rmtree(frames)  # the temporary folder made above
        err.print(f"wrote {escape(str(out))} and {escape(str(Path(out).with_suffix('.png')))} (with {gl})")
    else:
        err.print(f"wrote {len(written) - 1} frames and final.png in {escape(str(frames))}/ (with {gl})")


class _Quiet(_Lines):
    """No progress (the processes of a distributed run other than the first)."""

    def update(self, task, completed=None, advance=None, info=""):
        pass


def _print_study(per, labels, paired, limits, weighted=False):
    from coopctl import plots as figs

    for l in labels:
        t = Table(title=f"metrics{'' if len(labels) == 1 else f' ({l})'}, samples that did not diverge")
        for col in ("metric", "mean", "95% CI of mean", "std", "q05", "q50", "q95"):
            t.add_column(col, justify="right")
        for name, d in per[l]["metrics"].items():
            u, s = figs.MC_UNITS[name]
            f = lambda x: f"{x * s:.4g}"
            t.add_row(u, f(d["mean"]), f"[{f(d['mean_ci95'][0])}, {f(d['mean_ci95'][1])}]", f(d["std"]),
                      f(d["q05"]), f(d["q50"]), f(d["q95"]))
        console.print(t)
        t = Table(title="failures (importance sampling: weighted rate, normal 95% interval, effective samples)"
                  if weighted else "failures (Wilson 95% interval)")
        for col in ("kind", "limit", "count", "rate", "95% CI", *(("ESS",) if weighted else ())):
            t.add_column(col, justify="right")
        for kind, d in per[l]["failures"].items():
            t.add_row(kind, f"{limits[kind]:g}" if kind in limits else "-", f"{d['count']}/{d['n']}", f"{d['p']:.4g}",
                      "none seen: no interval" if weighted and not d["count"] else f"[{d['ci95'][0]:.4g}, {d['ci95'][1]:.4g}]",
                      *((f"{d['ess']:.4g}",) if weighted else ()))
        console.print(t)
    for name, d in paired.items():
        t = Table(title=f"paired differences {name} (same samples)")
        for col in ("metric", "mean diff", "95% CI", "fraction better"):
            t.add_column(col, justify="right")
        for m in ("objective", "rms_force", "rms_depth", "internal_max"):
            u, s = figs.MC_UNITS[m]
            x = d[m]
            t.add_row(u, f"{x['mean'] * s:+.4g}", f"[{x['mean_ci95'][0] * s:+.4g}, {x['mean_ci95'][1] * s:+.4g}]",
                      f"{x['p_better']:.3f}")
        console.print(t)


if __name__ == "__main__":
    main()
