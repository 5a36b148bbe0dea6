"""The `coopctl` command line."""

from __future__ import annotations

import functools
import shutil
import sys
import time
from pathlib import Path

import click
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from coopctl.errors import ConfigError

err = Console(stderr=True)
console = Console()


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
                err.print(f"[bold red]error:[/] {f}: [bold]{field}[/]: {msg}", highlight=False)
            ctx.exit(2)
        except KeyboardInterrupt:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            err.print("[yellow]interrupted[/]: the chunks saved so far are whole; run the same command with --resume "
                      "to go on (simulate, sweep, tune, montecarlo)")
            ctx.exit(130)

    return wrapper


def _backend_option(fn):
    """`--backend analytic|mjx|arms` on a command: overrides the scenario's `sim.backend`."""

    @click.option("--backend", type=click.Choice(["analytic", "mjx", "arms"]),
                  help="Physics of the plant: the analytic solve, mujoco.mjx on the free body, or mujoco.mjx on "
                       "the scene's articulated arms [default: the scenario's].")
    @functools.wraps(fn)
    def wrapper(*args, backend=None, **kwargs):
        click.get_current_context().obj["backend"] = backend
        return fn(*args, **kwargs)

    return wrapper


def _load(name):
    """Load a scenario and apply --backend."""
    from coopctl import scenario as scn

    sc = scn.load_scenario(name)
    backend = click.get_current_context().obj.get("backend")
    return scn.with_backend(sc, backend) if backend and backend != sc.config.backend else sc


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--x64", is_flag=True, help="Compute in float64 (JAX x64) instead of float32.")
@click.option("--debug", is_flag=True, help="Show tracebacks for bad input.")
@click.version_option(package_name="coopctl")
@click.pass_context
def main(ctx, x64, debug):
    """Simulate, tune and stress-test cooperative force/position controllers."""
    ctx.obj = {"debug": debug}
    if x64:
        import jax

        jax.config.update("jax_enable_x64", True)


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

    def update(self, task, completed=None, advance=None, info=""):
        t = self.tasks[task]
        t["completed"] = completed if completed is not None else t["completed"] + (advance or 0)
        now = time.perf_counter() - t["t0"]
        if now - t["last"] >= 5.0 or t["completed"] >= t["total"]:
            t["last"] = now
            err.print(f"{t['description']}: {t['completed']}/{t['total']} {info} [{now:.0f} s]", highlight=False)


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
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), help="Seconds (default: the scenario's).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Noise seed.")
@click.option("--no-noise", is_flag=True, help="Turn every noise source off.")
@click.option("--gains", "gains_file", type=click.Path(dir_okay=False), help="Gains TOML (default: the scenario's).")
@click.option("--log-every", type=click.IntRange(min=1), default=1, show_default=True, help="Keep every k-th step.")
@click.option("--out", type=click.Path(dir_okay=False), help="Trajectory npz [default: runs/SCENARIO/run.npz].")
@click.option("--plots", type=click.Path(file_okay=False), help="Figure folder [default: beside --out].")
@click.option("--no-plots", is_flag=True, help="Write no figures.")
@click.option("--chunk-steps", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Steps between saved chunks (OUT.chunks/), for --resume.")
@click.option("--resume", is_flag=True, help="Go on from the chunks a killed run left beside --out.")
@_guard
def simulate(scenario, duration, seed, no_noise, gains_file, log_every, out, plots, no_plots, chunk_steps, resume):
    """Run SCENARIO (a TOML path or a bundled name; default: the paper's peel_off, 200 s)."""
    import jax
    import numpy as np

    from coopctl import files, gainfile, metrics, plots as figs, rollout, scenario as scn

    sc = _load(scenario)
    gains = gainfile.load_gains(gains_file) if gains_file else None
    n = rollout.n_steps_of(sc, duration)
    if n % log_every:
        raise ConfigError([("--log-every", "--log-every", f"expected a divisor of the step count {n}, got {log_every}")])
    out = Path(out or Path("runs") / sc.name / "run.npz")
    plots = None if no_plots else Path(plots or out.parent)
    dt = sc.config.dt
    t0 = time.perf_counter()
    chunks = out.with_name(out.name + ".chunks")
    meta = {"scenario": sc.source, "scenario_sha256": files.sha256(sc.source), "backend": sc.config.backend,
            "gains": None if gains is None else [np.asarray(g).tolist() for g in gains], "seed": seed, "steps": n,
            "noise": not no_noise, "log_every": log_every, "chunk_steps": chunk_steps, "dtype": str(rollout.float_dtype())}
    start = _simulate_resume(chunks, meta, sc, resume)
    with _progress() as bar:
        task = bar.add_task(f"simulate {sc.name}", total=n, info="compiling" if start is None else "resuming")
        if start is not None:
            bar.update(task, completed=start[0])

        def report(done, total):
            bar.update(task, completed=done, info=f"t = {done * dt:.1f} / {total * dt:.1f} s")

        def save(done, state, part):
            k = len(list(chunks.glob("chunk_*.npz")))
            arrays = {f"log_{f}": np.asarray(v) for f, v in part._asdict().items()}
            arrays |= {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
            files.save_npz(chunks / f"chunk_{k:05d}.npz", arrays | {"done": np.asarray(done)})

        traj = rollout.simulate(
            sc, gains, jax.random.key(seed), duration=duration, noise=not no_noise,
            log_every=log_every, progress=report, chunk_steps=chunk_steps, on_chunk=save, resume=start,
        )
    wall = time.perf_counter() - t0
    files.save_npz(out, traj._asdict())
    shutil.rmtree(chunks, ignore_errors=True)
    summ = metrics.summary(traj, sc.params.plan.selection, float(sc.params.plan.pos[1]))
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
        files.save_json(plots / "summary.json", {"provenance": files.provenance(sc), "scenario": sc.source, "seed": seed, "noise": not no_noise,
                                                 "gains": {f: np.asarray(v).tolist() for f, v in zip("MDK", gains if gains is not None else sc.gains)},
                                                 "duration": n * dt, "metrics": summ})
        written.append(plots / "summary.json")
    err.print(f"{n:,} steps in {wall:.1f} s; wrote {out}" + (f" and {len(written) - 1} files in {plots}/" if plots else ""))
    if not summ["finite"]:
        err.print("[bold yellow]warning:[/] the run diverged (non-finite values in the trajectory)")
        sys.exit(1)


def _simulate_resume(chunks: Path, meta: dict, sc, resume: bool):
    """Start a chunked simulate: clear old chunks, or (resume) check them and return
    (steps done, state, log parts) to go on from; None to start afresh."""
    import json

    import jax
    import numpy as np

    from coopctl import files, rollout

    if not resume:
        shutil.rmtree(chunks, ignore_errors=True)
        files.save_json(chunks / "meta.json", meta)
        return None
    try:
        old = json.loads((chunks / "meta.json").read_text())
    except (OSError, ValueError):
        raise ConfigError([(str(chunks), "--resume", "no chunks of an interrupted run beside --out")]) from None
    meta = json.loads(json.dumps(meta))  # as it reads back
    if old != meta:
        diff = sorted(k for k in meta if old.get(k) != meta[k])
        raise ConfigError([(str(chunks / "meta.json"), "--resume", f"the interrupted run differs from this one in {diff}")])
    for f in chunks.glob(".*.tmp"):
        f.unlink()
    paths = sorted(chunks.glob("chunk_*.npz"))
    if not paths:
        return None
    treedef = jax.tree.structure(rollout.init(rollout.cast(sc.params)))
    parts = []
    for p in paths:
        with np.load(p) as z:
            parts.append(rollout.Log(*(jax.numpy.asarray(z[f"log_{f}"]) for f in rollout.Log._fields)))
    with np.load(paths[-1]) as z:  # the state after the last saved chunk
        done = int(z["done"])
        leaves = [jax.numpy.asarray(z[f"state_{i}"]) for i in range(treedef.num_leaves)]
    return done, jax.tree.unflatten(treedef, leaves), parts


def _weights(w):
    import numpy as np

    return np.broadcast_to(np.asarray(w, float), (6,))


def _write_csv(path, header, rows):
    import csv
    import io

    from coopctl import files

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    with files.atomic(path, "w") as f:
        f.write(buf.getvalue())


@main.command()
@_backend_option
@click.argument("scenario", default="peel_off")
@click.option("--grid", "grid_spec", help="Grid: 'D.y=50:400:8:log,K.y=100:400:8' (lo:hi:points[:log|lin]).")
@click.option("--random", "n_random", type=int, help="N random gain sets over the --range boxes.")
@click.option("--lhs", "n_lhs", type=int, help="N Latin-hypercube gain sets over the --range boxes.")
@click.option("--range", "range_specs", multiple=True,
              help="For --random/--lhs: 'D.x=30:300:log' (lo:hi[:log|lin]); default every acting gain over [x/3, 3x], log.")
@click.option("--init", "init_file", type=click.Path(dir_okay=False), help="Gains TOML for the gains not swept.")
@click.option("--seeds", type=click.IntRange(min=1), default=4, show_default=True, help="Noise seeds per gain set (shared).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the design and the noise.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), help="Seconds (default: the scenario's).")
@click.option("--no-noise", is_flag=True, help="Turn every noise source off.")
@click.option("--w-motion", type=click.FloatRange(min=0), default=1e3, show_default=True, help="Motion-error weight, N/m.")
@click.option("--alpha", type=click.FloatRange(min=0, max=1, min_open=True), default=0.1, show_default=True, help="CVaR level.")
@click.option("--chunk", type=click.IntRange(min=1), default=256, show_default=True, help="Gain sets per batch.")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/sweep].")
@click.option("--resume", is_flag=True, help="Reuse the finished chunks in --out.")
@_guard
def sweep(scenario, grid_spec, n_random, n_lhs, range_specs, init_file, seeds, seed, duration, no_noise,
          w_motion, alpha, chunk, out, resume):
    """Run many target-impedance gain sets at once and rank them by the tuning objective."""
    import jax
    import numpy as np

    from coopctl import files, gainfile, hic, loss, plots as figs, rollout, scenario as scn, sweep as sw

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
        gain_sets = sw.design(base, ranges, "grid")
    else:
        if arg < 1:
            raise ConfigError([(f"--{mode}", f"--{mode}", f"expected a positive number of gain sets, got {arg}")])
        ranges = (sw.parse(",".join(range_specs), "--range", grid=False) if range_specs
                  else sw.default_ranges(base, sc.params.plan.selection))
        gain_sets = sw.design(base, ranges, mode, arg, seed)
    n = rollout.n_steps_of(sc, duration)
    out = Path(out or Path("runs") / sc.name / "sweep")
    keys = jax.random.split(jax.random.key(seed), seeds)
    b = len(gain_sets)
    chunk = min(chunk, b)
    n_chunks = -(-b // chunk)
    err.print(f"{b:,} gain sets x {seeds} seeds x {n:,} steps = {b * seeds * n:,.0f} sample-steps in {n_chunks} chunk(s)")
    parts = []
    with _progress() as bar:
        task = bar.add_task("sweep", total=b, info="compiling")
        for c in range(n_chunks):
            sl = gain_sets[c * chunk:(c + 1) * chunk]
            path = out / "chunks" / f"chunk_{c:05d}.npz"
            if resume and path.is_file():
                with np.load(path) as z:
                    if (z["gains"].shape == sl.shape and np.array_equal(z["gains"], sl)
                            and all(f in z.files for f in loss.Metrics._fields)):
                        parts.append(loss.Metrics(*(z[f] for f in loss.Metrics._fields)))
                        bar.update(task, advance=len(sl), info=f"chunk {c + 1}/{n_chunks} (resumed)")
                        continue
            pad = np.concatenate([sl, np.repeat(sl[-1:], chunk - len(sl), 0)])  # one compiled shape
            m = loss.metrics(sc, hic.Gains(*np.moveaxis(pad, 1, 0)), keys, duration=duration,
                             weights=_weights(w_motion), noise=not no_noise, fast=True)
            m = loss.Metrics(*(np.asarray(x)[: len(sl)] for x in m))
            files.save_npz(path, {"gains": sl, **m._asdict()})
            parts.append(m)
            bar.update(task, advance=len(sl), info=f"chunk {c + 1}/{n_chunks}")
    m = loss.Metrics(*(np.concatenate(x) for x in zip(*parts)))
    stats = sw.rows(m, alpha)
    stable = hic.stability(hic.Gains(*np.moveaxis(gain_sets, 1, 0)), sc.params.plan.selection, sc.config.dt)
    header, body = sw.table(gain_sets, stats, stable)
    _write_csv(out / "results.csv", header, body)
    i_best = sw.best(gain_sets, stats)
    written = [out / "results.csv"]
    written += figs.sweep_figures(gain_sets, [r.objective_mean for r in stats], ranges, out, grid=mode == "grid")
    n_div = sum(r.diverged > 0 for r in stats)
    summary = {"scenario": sc.source, "mode": mode, "gain_sets": b, "seeds": seeds, "seed": seed,
               "duration": n * sc.config.dt, "noise": not no_noise, "w_motion": w_motion, "alpha": alpha,
               "ranges": [r._asdict() for r in ranges], "diverged_gain_sets": n_div, "best_index": i_best,
               "faults": _faults(m),
               "not_hurwitz_gain_sets": int(np.sum(~np.asarray(stable.hurwitz))),
               "discrete_unstable_gain_sets": int(np.sum(~np.asarray(stable.discrete)))}
    if i_best is not None:
        g = gain_sets[i_best]
        gainfile.save_gains(hic.Gains(*g), out / "best_gains.toml",
                            meta={"source": "coopctl sweep", "scenario": sc.name, "objective_mean": stats[i_best].objective_mean})
        written.append(out / "best_gains.toml")
        summary["best"] = stats[i_best]._asdict()
    files.save_json(out / "summary.json", summary | {"provenance": files.provenance(sc)})
    order = sorted(range(b), key=lambda i: (stats[i].diverged > 0, np.nan_to_num(stats[i].objective_mean, nan=np.inf)))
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
    err.print(f"wrote {len(written) + 1} files in {out}/")


@main.command()
@_backend_option
@click.argument("scenario", required=False)
@click.option("--recipe", type=click.Path(dir_okay=False), help="Tuning recipe TOML ([tune] table); options override it.")
@click.option("--init", "init_file", type=click.Path(dir_okay=False), help="Starting gains TOML (default: the scenario's).")
@click.option("--steps", type=click.IntRange(min=1), help="Optimiser steps [100].")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Adam step on log-gains [0.05].")
@click.option("--clip", type=click.FloatRange(min=0, min_open=True), help="Gradient global-norm clip [1.0].")
@click.option("--seeds", type=click.IntRange(min=1), help="Training seeds [16].")
@click.option("--eval-seeds", type=click.IntRange(min=1), help="Fresh seeds for the final check [64].")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), help="Seconds [20].")
@click.option("--grad", type=click.Choice(["reverse", "forward", "truncated"]), help="Gradient mode [reverse].")
@click.option("--window", type=click.IntRange(min=1), help="Truncated mode: steps between gradient stops [1000].")
@click.option("--alpha", type=click.FloatRange(min=0, max=1, max_open=True), help="CVaR level (0: the mean) [0].")
@click.option("--w-motion", type=click.FloatRange(min=0), help="Motion-error weight, N/m [1000].")
@click.option("--seed", type=click.IntRange(min=0), help="Seed of the training seeds [0].")
@click.option("--checkpoint-every", type=click.IntRange(min=1), help="Steps between checkpoints [5].")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/tune].")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint in --out.")
@_guard
def tune(scenario, recipe, init_file, steps, lr, clip, seeds, eval_seeds, duration, grad, window, alpha,
         w_motion, seed, checkpoint_every, out, resume):
    """Tune M_t, D_t, K_t by gradient descent (optax Adam) on the force-tracking objective."""
    import jax
    import numpy as np

    from coopctl import files, gainfile, loss, plots as figs, rollout, scenario as scn, tune as tn

    opts = tn.recipe_defaults()
    if recipe:
        opts.update(tn.load_recipe(recipe))
    given = dict(scenario=scenario, steps=steps, lr=lr, clip=clip, seeds=seeds, eval_seeds=eval_seeds,
                 duration=duration, grad=grad, window=window, alpha=alpha, w_motion=w_motion, seed=seed,
                 checkpoint_every=checkpoint_every)
    opts.update({k: v for k, v in given.items() if v is not None})
    sc = _load(opts["scenario"])
    start_gains = gainfile.load_gains(init_file) if init_file else sc.gains
    sel = sc.params.plan.selection
    tn.check_start(start_gains, sel, init_file or sc.source)
    n = rollout.n_steps_of(sc, opts["duration"])
    out = Path(out or Path("runs") / sc.name / "tune")
    key = jax.random.key(opts["seed"])
    keys = jax.random.split(key, opts["seeds"])
    fresh = jax.random.split(jax.random.fold_in(key, 1_000_003), opts["eval_seeds"])
    weights = _weights(opts["w_motion"])
    settings = tn.Settings(duration=opts["duration"], alpha=opts["alpha"] or None, grad=opts["grad"],
                           segment=opts["segment"] or None, window=opts["window"])
    problem = tn.Problem(sc, keys, weights, settings)
    theta0 = tn.encode(rollout.cast(start_gains), sel)
    opt = tn.optimizer(opts["lr"], opts["clip"])
    free = ("steps", "eval_seeds", "checkpoint_every")  # may change between a run and its resume
    meta = {k: (v if not isinstance(v, list) else tuple(v)) for k, v in opts.items() if k not in free} | {
        "init": repr(np.stack(start_gains).tolist()), "scenario_file": sc.source}
    ckpt = out / "checkpoint.npz"
    theta, opt_state, history, start = theta0, None, [], 0
    if resume:
        if not ckpt.is_file():
            raise ConfigError([(str(ckpt), "--resume", "no checkpoint to resume from")])
        start, theta, opt_state, history = tn.load_checkpoint(ckpt, theta0, opt, meta)
        err.print(f"resuming at step {start} of {opts['steps']}")
    every = opts["checkpoint_every"]
    total = opts["steps"]
    with _progress() as bar:
        task = bar.add_task(f"tune ({opts['grad']})", total=total, completed=start, info="compiling")

        def report(rec, th, st):
            history.append(rec)
            bar.update(task, completed=rec.step + 1, info=f"J = {rec.loss:.4g}  |g| = {rec.grad_norm:.3g}")
            if (rec.step + 1) % every == 0 or rec.step + 1 == total:
                tn.save_checkpoint(ckpt, rec.step + 1, th, st, history, meta)

        theta, opt_state, _ = tn.run(problem, theta, total, opt, opt_state=opt_state, start=start, callback=report)
    tuned = jax.tree.map(np.asarray, tn.decode(theta, sel, rollout.cast(sc.gains)))
    err.print("evaluating on the training seeds and on fresh ones")
    ev = lambda g, k: float(loss.objective(sc, g, k, duration=opts["duration"], weights=weights, alpha=opts["alpha"] or None))
    start_g = jax.tree.map(np.asarray, tn.decode(theta0, sel, rollout.cast(sc.gains)))
    report_ = {
        "train_before": ev(start_g, keys), "train_after": ev(tuned, keys),
        "fresh_before": ev(start_g, fresh), "fresh_after": ev(tuned, fresh),
        "steps": total, "settings": {k: v for k, v in opts.items()},
        "gains_before": {k: np.asarray(v).tolist() for k, v in start_g._asdict().items()},
        "gains_after": {k: np.asarray(v).tolist() for k, v in tuned._asdict().items()},
        "stability_after": _stability(tuned, sc),
    }
    if not all(report_["stability_after"].values()):
        err.print(f"[yellow]the tuned gains are outside the stable region: {report_['stability_after']}[/]")
    gainfile.save_gains(tuned, out / "gains.toml", meta={"source": "coopctl tune", "scenario": sc.name,
                                                         "objective_train": report_["train_after"],
                                                         "objective_fresh": report_["fresh_after"]})
    _write_csv(out / "history.csv", ["step", "loss", "grad_norm", *[f"{g}_{a}" for g in "MDK" for a in ("x", "y", "z", "rx", "ry", "rz")]],
               [[r.step, r.loss, r.grad_norm, *np.stack(r.gains).reshape(-1).tolist()] for r in history])
    files.save_json(out / "report.json", report_ | {"provenance": files.provenance(sc)})
    before = rollout.simulate(sc, start_g, fresh[0], duration=opts["duration"])
    after = rollout.simulate(sc, tuned, fresh[0], duration=opts["duration"])
    figs.tuning_figures(history, before, after, out)
    t = Table(title=f"tune {sc.name}: {total} steps, {opts['seeds']} training seeds, {opts['duration']:g} s")
    for c in ("objective J", "start", "tuned", "change"):
        t.add_column(c, justify="right")
    for name, a, b in (("training seeds", report_["train_before"], report_["train_after"]),
                       (f"{opts['eval_seeds']} fresh seeds", report_["fresh_before"], report_["fresh_after"])):
        t.add_row(name, f"{a:.4g}", f"{b:.4g}", f"{100 * (b - a) / a:+.1f}%")
    console.print(t)
    err.print(f"wrote gains.toml, history.csv, report.json, loss.png, force_before_after.png in {out}/")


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
@click.option("--samples", type=click.IntRange(min=1), help="Samples (default: the study's).")
@click.option("--gains", "gains_files", multiple=True, type=click.Path(dir_okay=False),
              help="Gains TOML; repeat to compare gain sets on the same samples (default: the scenario's).")
@click.option("--chunk", type=click.IntRange(min=1), help="Samples per batch (default: the study's); each chunk is saved.")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/montecarlo].")
@click.option("--resume", is_flag=True, help="Keep the finished chunks in --out and run the rest.")
@click.option("--worst", type=click.IntRange(min=0), default=0, show_default=True,
              help="Re-run the K worst samples (by J) with full logs: worst/sample_I.npz and figures.")
@click.option("--coordinator", help="jax.distributed: host:port of process 0 (with --num-processes, --process-id).")
@click.option("--num-processes", type=click.IntRange(min=1), help="jax.distributed: number of processes.")
@click.option("--process-id", type=click.IntRange(min=0), help="jax.distributed: this process's rank.")
@_guard
def montecarlo(scenario, study_file, samples, gains_files, chunk, out, resume, worst, coordinator, num_processes,
               process_id):
    """Robustness study: run the study's perturbed plants and report metric statistics and failure rates."""
    _distributed(coordinator, num_processes, process_id)
    import dataclasses
    import json

    import jax
    import numpy as np

    from coopctl import files, hic, loss, montecarlo as mc, plots as figs, rollout, scenario as scn, study

    sc = _load(scenario or study.scenario_of(study_file))
    st = study.load(study_file, sc.n_arms)
    if sc.config.backend != "analytic":
        fixed = {"mass_scale", "inertia_scale", "com_offset", "grasp_pos_error", "grasp_rot_error", "arm_M_scale"}
        bad = [d.name for d in st.draws if d.name in fixed]
        if bad:
            raise ConfigError([(st.source, f"perturb.{bad[0]}", f"the {sc.config.backend} backend builds its bodies from the scene once; "
                                "perturb masses, inertias and grasp geometry with --backend analytic")])
    st = st._replace(samples=samples or st.samples, chunk=chunk or st.chunk)
    steps = rollout.n_steps_of(sc, st.duration)
    sets = _gain_sets(gains_files) or [("scenario", sc.gains)]
    labels = [x for x, _ in sets]
    gains = hic.Gains(*(np.stack([np.asarray(getattr(g, f), np.float64) for _, g in sets]) for f in hic.Gains._fields))
    lead = jax.process_index() == 0
    out = Path(out or Path("runs") / sc.name / "montecarlo")
    meta = {"study": {k: v for k, v in st._asdict().items() if k not in ("source",)}, "study_file": files.sha256(study_file),
            "scenario": sc.source, "scenario_file": files.sha256(sc.source), "gains": {l: np.stack(g).tolist() for l, g in sets},
            "dtype": str(rollout.float_dtype())}
    meta = json.loads(json.dumps(meta, default=list))
    n, c = st.samples, min(st.chunk, st.samples)
    n_chunks = -(-n // c)
    chunks = out / "chunks"
    if resume:
        try:
            old = json.loads((out / "meta.json").read_text())
        except (OSError, ValueError):
            raise ConfigError([(str(out / "meta.json"), "--resume", "no readable study in --out to resume")]) from None
        if old != meta:
            diff = sorted(k for k in meta if old.get(k) != meta[k])
            raise ConfigError([(str(out / "meta.json"), "--resume", f"the study in --out differs from this one in {diff}")])
    elif lead:
        for f in chunks.glob("chunk_*.npz") if chunks.is_dir() else ():
            f.unlink()
        files.save_json(out / "meta.json", meta)
    if lead:  # temporary files of a killed run
        for f in chunks.glob(".chunk_*.tmp") if chunks.is_dir() else ():
            f.unlink()
    if lead:
        err.print(f"{n:,} samples x {len(sets)} gain set(s) x {steps:,} steps in {n_chunks} chunk(s) of {c}, "
                  f"on {jax.device_count()} device(s), {jax.process_count()} process(es)")
    t0 = time.perf_counter()
    with (_progress() if lead else _Quiet()) as bar:
        task = bar.add_task("montecarlo", total=n, info="compiling")
        todo = []
        vals, mets = [None] * n_chunks, [None] * n_chunks
        for k in range(n_chunks):
            idx = np.arange(k * c, min(n, (k + 1) * c))
            path = chunks / f"chunk_{k:05d}.npz"
            if resume and path.is_file():
                with np.load(path) as z:
                    if np.array_equal(z["index"], idx) and all(f"m_{f}" in z.files for f in loss.Metrics._fields):
                        vals[k] = {d.name: z[f"v_{d.name}"] for d in st.draws}
                        mets[k] = loss.Metrics(*(z[f"m_{f}"] for f in loss.Metrics._fields))
                        bar.update(task, advance=len(idx), info="resumed")
                        continue
            todo.append((k, idx))
        group = jax.device_count()  # one chunk a device per call
        done = 0
        for start in range(0, len(todo), group):
            part = todo[start:start + group]
            for (k, idx), (v, m) in zip(part, mc.run_blocks(sc, st._replace(chunk=c), gains, [x for _, x in part])):
                m = loss.Metrics(*m)
                if lead:
                    files.save_npz(chunks / f"chunk_{k:05d}.npz", {"index": idx, **{f"v_{a}": b for a, b in v.items()},
                                                                   **{f"m_{a}": b for a, b in m._asdict().items()}})
                vals[k], mets[k] = v, m
                done += len(idx)
            rate = done * steps * len(sets) / (time.perf_counter() - t0)
            bar.update(task, advance=sum(len(x) for _, x in part),
                       info=f"chunk {part[-1][0] + 1}/{n_chunks}, {rate:.3g} sample-steps/s")
    if not lead:
        return
    names = study.columns(st.draws, sc.n_arms)
    table = (np.concatenate([np.concatenate([v[d.name].reshape(len(v[d.name]), -1) for d in st.draws], 1) for v in vals])
             if st.draws else np.zeros((n, 0)))
    met = loss.Metrics(*(np.concatenate(x) for x in zip(*mets)))  # leaves (S, G)
    by = {l: loss.Metrics(*(x[:, j] for x in met)) for j, l in enumerate(labels)}
    per = {l: {"metrics": mc.metric_stats(m), "failures": mc.failures(m, st.limits)} for l, m in by.items()}
    base = labels[0]
    summary = {"samples": n, "study": str(study_file), "scenario": sc.source, "gains": labels, "limits": st.limits,
               "metrics": per[base]["metrics"], "failures": per[base]["failures"],
               "gain_stability": {l: _stability(g, sc) for l, g in sets},
               "faults": _faults(by[base]),
               "sensitivity": mc.sensitivity(table, names, by[base]), "units": dict(study.LIMIT_UNITS)}
    if len(labels) > 1:
        summary["by_gains"] = per
        summary["paired"] = {f"{l} - {base}": mc.paired(by[base], by[l], st.limits) for l in labels[1:]}
    files.save_json(out / "summary.json", summary | {"provenance": files.provenance(sc), "seed": st.seed})
    suffix = (lambda l: "") if len(labels) == 1 else (lambda l: f"@{l}")
    header = ["index", *names, *[f"{f}{suffix(l)}" for l in labels for f in loss.Metrics._fields]]
    idx_all = np.arange(n)
    cols = [idx_all[:, None], table] + [np.stack([np.asarray(getattr(by[l], f), np.float64) for f in loss.Metrics._fields], 1)
                                        for l in labels]
    rows = np.concatenate(cols, 1)
    nf = len(loss.Metrics._fields)
    flag_at = [loss.Metrics._fields.index(f) for f in ("diverged", "nonfinite")]
    int_cols = {0} | {len(names) + 1 + j * nf + k for j in range(len(labels)) for k in flag_at}
    _write_csv(out / "samples.csv", header,
               ([int(x) if i in int_cols else repr(float(x)) for i, x in enumerate(r)] for r in rows))
    written = ["samples.csv", "summary.json"]
    written += [p.name for p in figs.montecarlo_figures(by, st.limits, summary["sensitivity"], out)]
    _print_study(per, labels, summary.get("paired", {}), st.limits)
    if worst:
        j_all = np.where(np.asarray(by[base].diverged, bool), np.inf, np.asarray(by[base].objective))
        for i in np.argsort(-np.nan_to_num(j_all, nan=np.inf), kind="stable")[:worst]:
            params, key, _ = mc.sample_params(sc, st, int(i))
            one = dataclasses.replace(sc, params=params, config=dataclasses.replace(sc.config, noise=st.noise))
            g = hic.Gains(*(np.asarray(x[0]) for x in gains))
            traj = rollout.simulate(one, g, key, duration=st.duration, noise=st.noise)
            files.save_npz(out / "worst" / f"sample_{i}.npz", traj._asdict())
            figs.figures(traj, float(sc.params.plan.pos[1]), out / "worst" / f"sample_{i}")
            written.append(f"worst/sample_{i}.npz")
    fl = summary["faults"]
    if fl["diverged"]:
        err.print(f"[yellow]{fl['diverged']} sample(s) diverged ({fl['nonfinite']} non-finite, {fl['out_of_bounds']} out of "
                  "bounds): counted as failures, left out of the metric statistics[/]")
    err.print(f"{n:,} samples in {time.perf_counter() - t0:.1f} s; wrote {', '.join(written[:4])}"
              f"{' ...' if len(written) > 4 else ''} in {out}/")


@main.command()
@click.argument("result", type=click.Path(exists=True))
@click.option("--sample", "index", type=click.IntRange(min=0), default=0, show_default=True,
              help="Sample (montecarlo) or gain-set (sweep) index to re-run.")
@click.option("--rtol", type=click.FloatRange(min=0), default=1e-5, show_default=True,
              help="Largest relative difference accepted.")
@_guard
def reproduce(result, index, rtol):
    """Re-run one recorded sample of a montecarlo or sweep folder and check it matches (exit 1 if not)."""
    import csv
    import json

    import jax
    import numpy as np

    from coopctl import files, hic, loss, montecarlo as mc, scenario as scn, study, sweep as sw

    out = Path(result)
    out = out.parent if out.is_file() else out
    where = str(out / "summary.json")
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        raise ConfigError([(where, "summary.json", "expected the folder of a montecarlo or sweep run")]) from None
    prov = summary.get("provenance", {})
    for key, path in (("scenario_sha256", prov.get("scenario")), ("scene_sha256", prov.get("scene"))):
        if path and prov.get(key) and Path(path).is_file() and files.sha256(path) != prov[key]:
            raise ConfigError([(path, key, "the file changed since the run (its SHA-256 differs from the recorded one)")])
    sc = scn.load_scenario(summary["scenario"])
    if prov.get("backend", "analytic") != sc.config.backend:
        sc = scn.with_backend(sc, prov["backend"])

    def read_row(path):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if index >= len(rows):
            raise ConfigError([(str(path), "--sample", f"expected an index below {len(rows)}, got {index}")])
        return rows[index]

    if (out / "samples.csv").is_file() and "study" in summary:
        meta = json.loads((out / "meta.json").read_text())
        if files.sha256(summary["study"]) != meta["study_file"]:
            raise ConfigError([(summary["study"], "study", "the study file changed since the run")])
        st = study.load(summary["study"], sc.n_arms)
        n, chunk = summary["samples"], min(meta["study"]["chunk"], summary["samples"])
        st = st._replace(samples=n, chunk=chunk)
        row = read_row(out / "samples.csv")
        labels = summary["gains"]
        g = hic.Gains(*(np.stack([np.asarray(meta["gains"][l], np.float64)[j] for l in labels]) for j in range(3)))
        # The sample's whole block, as the run computed it: the same program, so the same bits.
        start = index // chunk * chunk
        (_, m), = mc.run_blocks(sc, st, g, [np.arange(start, min(n, start + chunk))])
        suffix = "" if len(labels) == 1 else f"@{labels[0]}"
        pairs = [(f, float(row[f + suffix]), float(np.asarray(getattr(m, f))[index - start, 0])) for f in loss.Metrics._fields]
        what = f"sample {index} of the study {summary['study']}"
    elif (out / "results.csv").is_file() and "mode" in summary:
        row = read_row(out / "results.csv")
        gains = np.array([float(row[n.replace(".", "_")]) for n in sw.NAMES]).reshape(3, 6)
        keys = jax.random.split(jax.random.key(summary["seed"]), summary["seeds"])
        m = loss.metrics(sc, hic.Gains(*(x[None] for x in gains)), keys, duration=summary["duration"],
                         weights=summary["w_motion"], noise=summary["noise"], fast=True)
        r = sw.rows(m, summary["alpha"])[0]
        pairs = [(f, float(row[f]), float(getattr(r, f))) for f in sw.Row._fields]
        what = f"gain set {index} of the sweep in {out}"
    else:
        raise ConfigError([(where, "summary.json", "expected a montecarlo folder (samples.csv) or a sweep folder (results.csv)")])
    t = Table(title=f"reproduce: {what}")
    for col in ("quantity", "recorded", "re-run", "relative difference"):
        t.add_column(col, justify="right")
    worst, same = 0.0, True
    for name, a, b in pairs:
        same &= (a == b) or (np.isnan(a) and np.isnan(b))
        rel = 0.0 if a == b else abs(a - b) / max(abs(a), 1e-30)
        worst = max(worst, rel if np.isfinite(rel) else np.inf)
        t.add_row(name, repr(a), repr(b), f"{rel:.2e}")
    console.print(t)
    if same:
        err.print("[green]reproduced bit for bit[/]")
    elif worst <= rtol:
        err.print(f"[green]reproduced within rtol {rtol:g}[/] (largest relative difference {worst:.2e})")
    else:
        err.print(f"[bold red]not reproduced:[/] largest relative difference {worst:.2e} > rtol {rtol:g}")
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

    from coopctl import render as rd, scenario as scn

    run_path = Path(run_file)
    try:
        with np.load(run_path) as z:
            keys = set(z.files)
            rows = len(z["obj_pos"]) if "obj_pos" in keys else 0
            with_arms = "joint_pos" in keys and z["joint_pos"].size > 0
    except (OSError, ValueError) as e:
        raise ConfigError([(str(run_path), "RUN.npz", f"cannot be read as a run of coopctl simulate: {e}")]) from None
    missing = [k for k in ("obj_pos", "obj_quat", "tool_pos_c") if k not in keys]
    if missing or rows < 1:
        raise ConfigError([(str(run_path), missing[0] if missing else "obj_pos",
                            "expected the trajectory of coopctl simulate (obj_pos, obj_quat, tool_pos_c), with rows")])
    if scenario is None:
        try:
            scenario = json.loads((run_path.parent / "summary.json").read_text()).get("scenario", "peel_off")
        except (OSError, ValueError):
            scenario = "peel_off"
    sc = scn.load_scenario(scenario)
    scene = str(Path(scene).resolve()) if scene else sc.scene
    if with_arms and Path(scene) != Path(sc.scene).resolve():
        err.print(f"[yellow]note[/]: {scene} is not the run's scene; the arms are not drawn")
        with_arms = False
    if with_arms and sc.config.backend != "arms":
        sc = scn.with_backend(sc, "arms")
    video = out is not None and str(out).endswith(".mp4")
    if video and not shutil.which("ffmpeg"):
        raise ConfigError([("render", "--out", "writing .mp4 needs ffmpeg on PATH; give a folder to get PNG frames")])
    frames = Path(tempfile.mkdtemp(prefix="frames_", dir=Path(out).parent)) if video else Path(out or run_path.parent / "frames")
    every = every or max(1, -(-rows // 300))
    spec = json.dumps({"run": str(run_path), "scene": scene, "object": sc.body, "out": str(frames), "every": every,
                       "width": width, "height": height, "surface_pos": np.asarray(sc.params.surface_pos).tolist(),
                       "surface_quat": np.asarray(sc.params.surface_quat).tolist(),
                       "arm_qadr": [list(r) for r in sc.params.mjx.qadr] if with_arms else None})
    tried = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else list(rd.PLATFORMS)
    err.print(f"rendering {len(rd.frame_rows(rows, every))} frames of {run_path} ({sc.name})")
    notes = []
    for gl in tried:
        p = subprocess.run([sys.executable, "-m", "coopctl.render", spec], env=dict(os.environ, MUJOCO_GL=gl),
                           capture_output=True, text=True)
        if p.returncode == rd.NO_GL:
            notes.append(f"{gl}: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else 'no context'}")
            continue
        if p.returncode != 0:
            raise ConfigError([("render", gl, f"rendering failed: {p.stderr.strip()[-500:]}")])
        break
    else:
        raise ConfigError([("render", "OpenGL", "no headless OpenGL could be started (" + "; ".join(notes) + "): install "
                            "EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL")])
    written = json.loads(p.stdout.strip().splitlines()[-1])
    if video:
        subprocess.run(["ffmpeg", "-y", "-loglevel", "error", "-framerate", str(fps), "-i", str(frames / "frame_%05d.png"),
                        "-pix_fmt", "yuv420p", str(out)], check=True)
        shutil.copy(frames / "final.png", Path(out).with_suffix(".png"))
        shutil.rmtree(frames)
        err.print(f"wrote {out} and {Path(out).with_suffix('.png')} (with {gl})")
    else:
        err.print(f"wrote {len(written) - 1} frames and final.png in {frames}/ (with {gl})")


def _faults(m) -> dict:
    """Counts of diverged samples, split into non-finite and out-of-bounds ones."""
    import numpy as np

    div, nonfin = np.asarray(m.diverged, bool), np.asarray(m.nonfinite, bool)
    return {"diverged": int(div.sum()), "nonfinite": int((div & nonfin).sum()), "out_of_bounds": int((div & ~nonfin).sum())}


def _stability(gains, sc) -> dict:
    """`hic.stability` of one gain set as {hurwitz, discrete_stable} booleans."""
    import numpy as np

    from coopctl import hic

    st = hic.stability(hic.Gains(*(np.asarray(x, np.float64) for x in gains)), sc.params.plan.selection, sc.config.dt)
    return {"hurwitz": bool(st.hurwitz), "discrete_stable": bool(st.discrete)}


class _Quiet(_Lines):
    """No progress (the processes of a distributed run other than the first)."""

    def update(self, task, completed=None, advance=None, info=""):
        pass


def _print_study(per, labels, paired, limits):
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
        t = Table(title="failures (Wilson 95% interval)")
        for col in ("kind", "limit", "count", "rate", "95% CI"):
            t.add_column(col, justify="right")
        for kind, d in per[l]["failures"].items():
            t.add_row(kind, f"{limits[kind]:g}" if kind in limits else "-", f"{d['count']}/{d['n']}", f"{d['p']:.4g}",
                      f"[{d['ci95'][0]:.4g}, {d['ci95'][1]:.4g}]")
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
