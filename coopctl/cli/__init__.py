"""The `coopctl` command line: options in, a library job (`coopctl.jobs`) called, its result shown."""

from __future__ import annotations

import functools
import math
import os
import sys

import click

from coopctl.cli import present
from coopctl.errors import ConfigError
from coopctl.rollout import INT32_MAX  # counts and seeds live in int32 on the device


class _Finite(click.FloatRange):
    """A number option in a range that is also finite (click's FloatRange lets NaN through)."""

    def convert(self, value, param, ctx):
        v = super().convert(value, param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return v


def _int32(lo):
    """A whole-number option in [lo, 2^31 - 1]."""
    return click.IntRange(min=lo, max=INT32_MAX)


def _guard(fn):
    """Bad input: one line per problem on stderr, exit status 2, no traceback (unless --debug);
    Ctrl-C: exit status 130, with how to go on where the command can resume."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = click.get_current_context()
        try:
            return fn(*args, **kwargs)
        except (ConfigError, KeyboardInterrupt, OSError) as e:
            if ctx.find_root().obj.get("debug"):
                raise
            ctx.exit(present.failure(e, "resume" in ctx.params, ctx.command.name == "falsify"))

    return wrapper


def _call(make, show=lambda res: None):
    """Run the job `make(coopctl.jobs)` -> (job, request) (imported here, so that --help loads no
    JAX) with this command line's limits and progress, `show` its result, then its warnings."""
    from coopctl import jobs

    job, request = make(jobs)
    shown = present.Shown()
    try:
        res = job(request, limits=click.get_current_context().find_root().obj["limits"], progress=shown)
        shown.close()
        show(res)
        return res
    finally:
        shown.close(warnings=True)


def _backend(fn):
    """`--backend` and `--impl` on a command."""
    fn = click.option("--impl", type=click.Choice(["auto", "xla", "pallas"]), default="auto", show_default=True,
                      help="Driver of the closed loop: auto picks Pallas on a GPU and XLA elsewhere.")(fn)
    return click.option("--backend", type=click.Choice(["analytic", "mjx", "arms"]), help="Physics of the plant: the "
                        "analytic solve, or mujoco.mjx on the free body or the articulated arms [the scenario's].")(fn)


DURATION = click.option("--duration", type=_Finite(min=0, min_open=True), help="Seconds (default: the scenario's).")
NO_NOISE = click.option("--no-noise", is_flag=True, help="Turn every noise source off.")
REQUIREMENTS = click.option("--requirements", type=click.Path(dir_okay=False), help="A TOML of [requirements] to add (docs/files.md, Requirements).")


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
    from coopctl import work

    ctx.obj = {"debug": debug, "limits": work.limits(max_steps, max_memory, max_disk)}
    if x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    if not no_compile_cache and os.environ.get("COOPCTL_COMPILE_CACHE", "1") != "0":
        from coopctl import policy

        policy.compile_cache()


@main.command()
@_backend
@click.argument("scenario", default="peel_off")
@DURATION
@click.option("--seed", type=_int32(0), default=0, show_default=True, help="Noise seed.")
@NO_NOISE
@click.option("--gains", "gains_file", type=click.Path(dir_okay=False), help="Gains TOML (default: the scenario's).")
@click.option("--log-every", type=click.IntRange(min=1), default=1, show_default=True, help="Keep every k-th step.")
@click.option("--out", type=click.Path(dir_okay=False), help="Trajectory npz [default: runs/SCENARIO/run.npz].")
@click.option("--plots", type=click.Path(file_okay=False), help="Figure folder [default: beside --out].")
@click.option("--no-plots", is_flag=True, help="Write no figures.")
@click.option("--chunk-steps", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Steps between saved chunks (in .coopctl/ beside --out), for --resume.")
@click.option("--resume", is_flag=True, help="Go on from the chunks a killed run of this same run left.")
@REQUIREMENTS
@_guard
def simulate(**kw):
    """Run SCENARIO (a TOML path or a bundled name; default: the paper's peel_off, 200 s)."""
    res = _call(lambda j: (j.simulate, j.SimulateRequest(**kw)), lambda r: present.simulate(r, kw["seed"], not kw["no_noise"]))
    if res.summary["diverged"]:
        sys.exit(1)


@main.command()
@_backend
@click.argument("scenario", default="peel_off")
@click.option("--grid", "grid_spec", help="Grid: 'D.y=50:400:8:log,K.y=100:400:8' (lo:hi:points[:log|lin]).")
@click.option("--random", "n_random", type=_int32(1), help="N random gain sets over the --range boxes.")
@click.option("--lhs", "n_lhs", type=_int32(1), help="N Latin-hypercube gain sets over the --range boxes.")
@click.option("--range", "range_specs", multiple=True,
              help="For --random/--lhs: 'D.x=30:300:log' (lo:hi[:log|lin]); default every acting gain over [x/3, 3x], log.")
@click.option("--init", "init_file", type=click.Path(dir_okay=False), help="Gains TOML for the gains not swept.")
@click.option("--seeds", type=_int32(1), default=4, show_default=True, help="Noise seeds per gain set (shared).")
@click.option("--seed", type=_int32(0), default=0, show_default=True, help="Seed of the design and the noise.")
@DURATION
@NO_NOISE
@click.option("--w-motion", type=_Finite(min=0), default=1e3, show_default=True, help="Motion-error weight, N/m.")
@click.option("--alpha", type=_Finite(min=0, max=1, min_open=True), default=0.1, show_default=True, help="CVaR level.")
@click.option("--chunk", type=_int32(1), help="Gain sets per batch [65,536 sample runs on a GPU, 1,024 on a CPU, over --seeds].")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/sweep].")
@click.option("--resume", is_flag=True, help="Reuse the finished chunks in --out.")
@_guard
def sweep(**kw):
    """Run many target-impedance gain sets at once and rank them by the tuning objective."""
    _call(lambda j: (j.sweep, j.SweepRequest(**kw)), lambda r: present.sweep(r, kw["alpha"]))


@main.command()
@_backend
@click.argument("scenario", required=False)
@click.option("--recipe", type=click.Path(dir_okay=False), help="Tuning recipe TOML ([tune] table); options override it.")
@click.option("--init", "init_file", type=click.Path(dir_okay=False), help="Starting gains TOML, constants or a "
              "schedule (default: the scenario's).")
@click.option("--schedule", help="Tune a gain schedule: phase (one set a phase), phase:K (K knots within each phase) or "
              "time:K (K knots over the horizon), tiled from constant gains [none].")
@click.option("--tau", type=_Finite(min=0, min_open=True), help="A tiled schedule's blend time constant, s [0.1].")
@click.option("--force", is_flag=True, help="Start from a schedule that breaks its stability condition.")
@click.option("--method", type=click.Choice(["auto", "adam", "cma", "hybrid", "lm"]),
              help="Search: Adam, CMA-ES, both, or Levenberg-Marquardt (lm) [auto: adam on a CPU, cma on a GPU].")
@click.option("--starts", type=_int32(0), help="Gradient starts in one batch [0: 1 on a CPU; on a GPU 64, or in forward mode and lm as many as fill 1,024 tangent lanes: 64 for constant gains, 2 at phase:8].")
@click.option("--steps", type=click.IntRange(min=1), help="Iterations (Adam steps or CMA-ES generations) [100].")
@click.option("--lr", type=_Finite(min=0, min_open=True), help="Adam's first step on log-gains [0.2].")
@click.option("--ftol", type=_Finite(min=0), help="Gradient steps stop once the best training J fell by at most this "
              "fraction over the last `patience` steps (recipe field, 10; 0: never) [0.001].")
@click.option("--clip", type=_Finite(min=0, min_open=True), help="Gradient global-norm clip [1.0].")
@click.option("--popsize", type=_int32(2), help="CMA-ES population [96 on a GPU, 12 on a CPU].")
@click.option("--separable/--full-covariance", default=None, help="CMA-ES, diagonal covariance (sep-CMA-ES) [full].")
@click.option("--seconds", type=_Finite(min=0), help="Stop the search after this many seconds (0: no limit) [0].")
@click.option("--box", type=_Finite(min=1), help="Each gain stays within this factor of its start [100].")
@click.option("--margin", type=_Finite(min=0, min_open=True), help="Keep dt D/M and dt^2 K/M at most this [1].")
@click.option("--seeds", type=_int32(1), help="Training seeds [16].")
@click.option("--eval-seeds", type=_int32(1), help="Fresh seeds for choosing a start and for the final check [64].")
@click.option("--robustness", help="Study whose failure rates the report gives for the start and tuned gains, or 'none' [peel_off_robustness].")
@click.option("--robust-samples", type=_int32(0), help="Its samples [0: 10,000 on a GPU, 1,000 on a CPU].")
@click.option("--study", "study_file", help="Robust tuning: each training seed runs on a plant drawn from this study's "
              "[perturb] (see --draws); its duration, settle and limits apply [none].")
@click.option("--draws", type=click.Choice(["auto", "fixed", "fresh"]),
              help="Robust tuning's plants: one fixed training set, or fresh ones each CMA-ES generation [auto: fresh "
              "with CMA-ES].")
@click.option("--objective", type=click.Choice(["auto", "mean", "failure"]),
              help="mean (CVaR with --alpha) of J, or a smooth 'any failure' rate of the study's limits [auto: failure "
              "with --study].")
@click.option("--duration", type=_Finite(min=0, min_open=True), help="Seconds [20].")
@click.option("--grad", type=click.Choice(["auto", "reverse", "forward", "truncated"]), help="Gradient mode [auto].")
@click.option("--window", type=click.IntRange(min=1), help="Truncated mode: steps between gradient stops [1000].")
@click.option("--alpha", type=_Finite(min=0, max=1, max_open=True), help="CVaR level (0: the mean) [0].")
@click.option("--w-motion", type=_Finite(min=0), help="Motion-error weight, N/m [1000].")
@click.option("--seed", type=_int32(0), help="Seed of the training seeds, the starts and CMA-ES [0].")
@click.option("--checkpoint-every", type=click.IntRange(min=1), help="Iterations between checkpoints [5].")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/tune].")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint in --out.")
@REQUIREMENTS
@_guard
def tune(**kw):
    """Tune M_t, D_t, K_t on the force-tracking objective: multi-start Adam with step control
    (optax), CMA-ES (pycma), or a hybrid, inside a box and a discrete-stability margin."""
    _call(lambda j: (j.tune, j.TuneRequest(**kw)), present.tune)


@main.command()
@_backend
@click.argument("scenario", required=False)
@click.option("--study", "study_file", required=True, type=click.Path(dir_okay=False), help="Study TOML (see tuning/).")
@click.option("--samples", type=_int32(1), help="Samples (default: the study's).")
@click.option("--gains", "gains_files", multiple=True, type=click.Path(dir_okay=False),
              help="Gains TOML; repeat to compare gain sets on the same samples (default: the scenario's).")
@click.option("--chunk", type=_int32(1), help="Samples per batch (default: the study's); each chunk is saved.")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/montecarlo].")
@click.option("--resume", is_flag=True, help="Keep the finished chunks in --out and run the rest.")
@click.option("--worst", type=click.IntRange(min=0), default=0, show_default=True,
              help="Re-run the K worst samples (by J) with full logs: worst/sample_I.npz and figures.")
@click.option("--until-ci", type=_Finite(min=0, max=1, min_open=True), help="Stop once every failure rate's 95% interval "
              "is narrower than this (checked after each chunk); --samples is then the budget.")
@click.option("--estimator", type=click.Choice(["plain", "importance"]), default="plain", show_default=True,
              help="importance: sample a mean-shifted proposal found by the cross-entropy method, weight the samples.")
@click.option("--event", help="Importance sampling: the failure the proposal aims at ('any' or a limited metric) [any].")
@click.option("--center", type=click.Choice(["ce", "design"]), help="Importance sampling: the proposal's centre, by "
              "cross-entropy or at falsify's design points (a mixture of the nearest 4) [ce].")
@click.option("--ce-samples", type=_int32(10), help="Importance sampling: samples a cross-entropy stage (10 at most) [1000].")
@click.option("--coordinator", help="jax.distributed: host:port of process 0 (with --num-processes, --process-id).")
@click.option("--num-processes", type=click.IntRange(min=1), help="jax.distributed: number of processes.")
@click.option("--process-id", type=click.IntRange(min=0), help="jax.distributed: this process's rank.")
@REQUIREMENTS
@_guard
def montecarlo(**kw):
    """Robustness study: run the study's perturbed plants and report metric statistics and failure rates."""
    _call(lambda j: (j.montecarlo, j.MonteCarloRequest(**kw)), lambda r: r is None or present.montecarlo(r))  # None: not the lead


@main.command()
@click.argument("scenario", required=False)
@click.option("--study", "study_file", required=True, type=click.Path(dir_okay=False),
              help="Study TOML whose [perturb] support is searched and whose [limits] are the target.")
@click.option("--gains", "gains_file", required=True, type=click.Path(dir_okay=False), help="Gains TOML under test.")
@click.option("--mode", type=click.Choice(["probable", "worst"]), default="probable", show_default=True, help="The most "
              "probable failure (FORM's design point, beta, SORM), or the worst case (gradient, Monte Carlo, CMA-ES).")
@click.option("--target", default="any", show_default=True,
              help="'any' (the worst limit), a metric (objective, rms_force, rms_depth, internal_max) or requirements.")
@click.option("--budget", type=_int32(1), help="Rollouts each search may spend [probable 200, worst 2000].")
@click.option("--restarts", type=_int32(1), default=8, show_default=True, help="Restarts in one batch (design or gradient).")
@click.option("--lr", type=_Finite(min=0, min_open=True), help="Worst mode: Adam's step [0.3].")
@click.option("--methods", help="Worst mode: searches to run, comma-separated [gradient,montecarlo,cma].")
@click.option("--seed", type=_int32(0), default=0, show_default=True, help="Seed of the starts, draws and noise seeds.")
@click.option("--out", type=click.Path(file_okay=False), help="Folder [default: runs/SCENARIO/falsify].")
@REQUIREMENTS
@_guard
def falsify(**kw):
    """Search the study's support for the most probable failure (the design point nearest the
    nominal plant in standard-normal space) or for the plant and noise seed that break a limit worst."""
    _call(lambda j: (j.falsify, j.FalsifyRequest(**kw)), lambda r: present.falsify(r, kw["target"]))


@main.command()
@click.argument("result", type=click.Path(exists=True))
@click.option("--sample", "index", type=click.IntRange(min=0), default=0, show_default=True,
              help="Sample (montecarlo) or gain-set (sweep) index to re-run.")
@click.option("--rtol", type=_Finite(min=0), default=1e-5, show_default=True, help="Largest relative difference accepted (beyond --atol).")
@click.option("--atol", type=_Finite(min=0), default=1e-9, show_default=True, help="Absolute difference always accepted (SI units of each quantity).")
@_guard
def reproduce(**kw):
    """Re-run one recorded sample of a montecarlo or sweep folder and check it matches (exit 1 if not)."""
    if not present.reproduce(_call(lambda j: (j.reproduce, j.ReproduceRequest(**kw))), kw["rtol"], kw["atol"]):
        raise SystemExit(1)


@main.command()
@click.argument("run_file", metavar="RUN.npz", type=click.Path(dir_okay=False))
@click.option("--scenario", help="Scenario of the run [default: the summary.json beside RUN.npz, else peel_off].")
@click.option("--scene", type=click.Path(exists=True, dir_okay=False),
              help="MJCF to draw instead of the scenario's (it must have the object's body and free joint).")
@click.option("--out", type=click.Path(), help="A folder of PNG frames, or FILE.mp4 (ffmpeg) [frames/ beside RUN.npz].")
@click.option("--every", type=click.IntRange(min=1), help="Logged rows between frames [at most 300 frames].")
@click.option("--fps", type=click.IntRange(min=1), default=30, show_default=True, help="Frames a second of the video.")
@click.option("--width", type=click.IntRange(min=16, max=4096), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16, max=4096), default=360, show_default=True)
@_guard
def render(**kw):
    """Draw a logged run offscreen with MuJoCo (object, arms where logged, block, the tool's path so far): PNG frames,
    a still of the final state (final.png), and a video where ffmpeg is on PATH."""
    res = _call(lambda j: (j.render, j.RenderRequest(**kw)))
    present.say(f"wrote {res.video} and {res.video.with_suffix('.png')} (with {res.gl})" if res.video else
        f"wrote {len(res.written) - 1} frames and final.png in {res.folder}/ (with {res.gl})")


if __name__ == "__main__":
    main()
