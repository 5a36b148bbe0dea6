"""The `coopctl` command line."""

from __future__ import annotations

import functools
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
    """Bad input: one line per problem on stderr, exit status 2, no traceback (unless --debug)."""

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

    return wrapper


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


def _progress():
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=False,
    )


@main.command()
@click.argument("scenario", default="peel_off")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), help="Seconds (default: the scenario's).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Noise seed.")
@click.option("--no-noise", is_flag=True, help="Turn every noise source off.")
@click.option("--gains", "gains_file", type=click.Path(dir_okay=False), help="Gains TOML (default: the scenario's).")
@click.option("--log-every", type=click.IntRange(min=1), default=1, show_default=True, help="Keep every k-th step.")
@click.option("--out", type=click.Path(dir_okay=False), help="Trajectory npz [default: runs/SCENARIO/run.npz].")
@click.option("--plots", type=click.Path(file_okay=False), help="Figure folder [default: beside --out].")
@click.option("--no-plots", is_flag=True, help="Write no figures.")
@_guard
def simulate(scenario, duration, seed, no_noise, gains_file, log_every, out, plots, no_plots):
    """Run SCENARIO (a TOML path or a bundled name; default: the paper's peel_off, 200 s)."""
    import jax

    from coopctl import files, gainfile, metrics, plots as figs, rollout, scenario as scn

    sc = scn.load_scenario(scenario)
    gains = gainfile.load_gains(gains_file) if gains_file else None
    n = rollout.n_steps_of(sc, duration)
    if n % log_every:
        raise ConfigError([("--log-every", "--log-every", f"expected a divisor of the step count {n}, got {log_every}")])
    out = Path(out or Path("runs") / sc.name / "run.npz")
    plots = None if no_plots else Path(plots or out.parent)
    dt = sc.config.dt
    t0 = time.perf_counter()
    with _progress() as bar:
        task = bar.add_task(f"simulate {sc.name}", total=n, info="compiling")

        def report(done, total):
            bar.update(task, completed=done, info=f"t = {done * dt:.1f} / {total * dt:.1f} s")

        traj = rollout.simulate(
            sc, gains, jax.random.key(seed), duration=duration, noise=not no_noise,
            log_every=log_every, progress=report,
        )
    wall = time.perf_counter() - t0
    files.save_npz(out, traj._asdict())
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
        files.save_json(plots / "summary.json", {"scenario": sc.source, "seed": seed, "noise": not no_noise,
                                                 "duration": n * dt, "metrics": summ})
        written.append(plots / "summary.json")
    err.print(f"{n:,} steps in {wall:.1f} s; wrote {out}" + (f" and {len(written) - 1} files in {plots}/" if plots else ""))
    if not summ["finite"]:
        err.print("[bold yellow]warning:[/] the run diverged (non-finite values in the trajectory)")
        sys.exit(1)


if __name__ == "__main__":
    main()
