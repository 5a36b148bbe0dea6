"""Figures of a run, matching the paper's Figures 7-14, plus a one-page overview."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from coopctl.files import atomic


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: Path) -> None:
    """Write a figure atomically (temporary name in the same folder, then rename)."""
    with atomic(path) as f:
        fig.savefig(f, format="png", dpi=110, bbox_inches="tight")


def _emit(fig, path: Path, written: list) -> None:
    """Save a figure, close it, and add its path to `written`."""
    save(fig, path)
    _plt().close(fig)
    written.append(path)


# The files each command's figures are written to (so a command can check them before it starts).
FIGURES = ("fig07_depth.png", "fig08_depth_error.png", "fig09_force_x.png", "fig10_force_error_x.png",
           "fig11_force_z.png", "fig12_force_error_z.png", "fig13_motion_xz.png", "fig14_path_xz.png", "overview.png")
TASK_FIGURES = ("task_pose.png", "task_force.png")  # a waypoints task's (`figures` with depth None)
SWEEP_FIGURES = ("objective_vs_gains.png", "heatmap.png")
TUNING_FIGURES = ("loss.png", "force_before_after.png")
MONTECARLO_FIGURES = ("metrics.png", "sensitivity.png")


def names(depth) -> tuple:
    """The files `figures` writes for a desired depth (None: a waypoints task)."""
    return TASK_FIGURES if depth is None else FIGURES


def task_figures(traj, outdir) -> list[Path]:
    """A waypoints task's figures: each position axis and each force axis (and each torque axis
    that is not zero throughout), desired against true, the steps where the axis is a force
    axis shaded; returns the paths."""
    plt = _plt()
    tr = {k: np.asarray(v) for k, v in traj._asdict().items()}
    t, force = tr["t"], tr["selection"] < 0.5
    written = []
    for name, title, actual, wanted, scale, unit, rows in (
            ("task_pose.png", "tool position in {C}: desired (dashed, motion axes) and true", tr["tool_pos_c"], tr["tool_pos_des_c"],
             1e3, "mm", range(3)),
            ("task_force.png", "tool wrench in {C}: desired (filtered) and true", tr["wrench_env_c"], tr["wrench_des_c"],
             1.0, "N, N m", [i for i in range(6) if i < 3 or tr["wrench_env_c"][:, i].any() or tr["wrench_des_c"][:, i].any()])):
        fig, axs = plt.subplots(len(rows), 1, figsize=(8, 1.6 * len(rows) + 0.8), sharex=True, squeeze=False)
        for ax, i in zip(axs[:, 0], rows):
            ax.fill_between(t, 0, 1, where=force[:, i], color="0.9", transform=ax.get_xaxis_transform(), lw=0)
            ax.plot(t, scale * actual[:, i], lw=0.8, label="true")
            want = np.where(force[:, i], np.nan, wanted[:, i]) if name == "task_pose.png" else wanted[:, i]
            ax.plot(t, scale * want, "k--", lw=0.8, label="desired")
            ax.set_ylabel(f"{('x', 'y', 'z', 'rx', 'ry', 'rz')[i]} ({unit})", fontsize=8)
            ax.grid(alpha=0.3)
        axs[0, 0].set_title(title + "; shaded: a force axis", fontsize=9)
        axs[0, 0].legend(fontsize=7, loc="best")
        axs[-1, 0].set_xlabel("t (s)")
        fig.tight_layout()
        _emit(fig, Path(outdir) / name, written)
    return written


REQUIREMENTS_FIGURE = "requirements.png"


def requirements_figure(checks: list, t, path) -> list[Path]:
    """Each requirement's signal against its envelope (`requirements.check`'s dicts), one row each,
    the steps that break it in red; returns the path."""
    plt = _plt()
    fig, axs = plt.subplots(len(checks), 1, figsize=(8, 1.7 * len(checks) + 0.8), sharex=True, squeeze=False)
    for ax, c in zip(axs[:, 0], checks):
        v, hi, lo = c["values"], c["upper"], c["lower"]
        bad = (v > hi) | (v < lo)  # NaN bounds compare false
        ax.plot(t, v, lw=0.8, label=c["signal"])
        for b, style in ((hi, "r-"), (lo, "r--")):
            if np.isfinite(b).any():
                ax.plot(t, b, style, lw=1.0)
        ax.plot(t[bad], v[bad], "r.", ms=2)
        ax.set_ylabel(f"{c['signal']}\n({c['unit']})", fontsize=7)
        ax.set_title(f"{c['name']} ({c['kind']}): {'met' if c['passed'] else 'BROKEN'}, worst margin "
                     f"{c['margin']:.4g} {c['unit']} at {c['at']:g} s", fontsize=8)
        ax.grid(alpha=0.3)
    axs[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    written = []
    _emit(fig, Path(path), written)
    return written


def figures(traj, depth, outdir, zoom: float = 5.0) -> list[Path]:
    """Write fig07..fig14 and overview.png for a `Trajectory` (depth None: `task_figures`); returns the paths."""
    if depth is None:
        return task_figures(traj, outdir)
    plt = _plt()
    tr = {k: np.asarray(v) for k, v in traj._asdict().items()}
    t, p = tr["t"], tr["tool_pos_c"]
    hd, he, hm = tr["wrench_des_c"], tr["wrench_env_c"], tr["wrench_env_meas_c"]
    outdir = Path(outdir)
    written = []

    def one(name, title, ylabel, draw, xlabel="t (s)"):
        fig, ax = plt.subplots(figsize=(7, 3.6))
        draw(ax)
        ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
        _emit(fig, outdir / name, written)

    z = t <= zoom

    def depth_zoom(ax):
        ax.plot(t[z], 1e3 * p[z, 1], label="tool y")
        ax.axhline(1e3 * depth, color="k", ls="--", lw=0.8, label="desired")

    one("fig07_depth.png", f"Fig. 7: depth regulation (first {zoom:g} s)", "depth y (mm)", depth_zoom)
    one("fig08_depth_error.png", "Fig. 8: depth error", "y - y_d (mm)",
        lambda ax: ax.plot(t, 1e3 * (p[:, 1] - depth)))
    for axis, i, nums in (("x", 0, ("09", "10")), ("z", 2, ("11", "12"))):
        def track(ax, i=i, axis=axis):
            ax.plot(t, hm[:, i], color="0.85", lw=0.4, label=f"measured h_e,{axis}")
            ax.plot(t, he[:, i], color="tab:orange", lw=0.6, alpha=0.8, label=f"true h_e,{axis}")
            ax.plot(t, hd[:, i], color="k", lw=1.4, label=f"desired h^d_{axis}")

        one(f"fig{nums[0]}_force_{axis}.png", f"Fig. {int(nums[0])}: force tracking in {axis}", "force (N)", track)
        one(f"fig{nums[1]}_force_error_{axis}.png", f"Fig. {int(nums[1])}: force error in {axis}",
            "h^d - h_e (N)", lambda ax, i=i: ax.plot(t, hd[:, i] - he[:, i]))

    def motion(ax):
        ax.plot(t, p[:, 0], label="x")
        ax.plot(t, p[:, 2], label="z")

    one("fig13_motion_xz.png", "Fig. 13: tool motion in x and z", "position in {C} (m)", motion)

    def path(ax):
        ax.plot(p[:, 0], p[:, 2])
        ax.set_aspect("equal", adjustable="datalim")

    one("fig14_path_xz.png", "Fig. 14: tool path on the surface", "z (m)", path, xlabel="x (m)")

    fig, axs = plt.subplots(2, 2, figsize=(12, 7.5))
    axs[0, 0].plot(t[z], 1e3 * p[z, 1])
    axs[0, 0].axhline(1e3 * depth, color="k", ls="--", lw=0.8)
    axs[0, 0].set(title=f"depth (mm), first {zoom:g} s", xlabel="t (s)")
    for i, axis in ((0, "x"), (2, "z")):
        axs[0, 1].plot(t, he[:, i], lw=0.5, alpha=0.5, label=f"he_{axis}")  # noisy: thin, underneath
        axs[0, 1].plot(t, hd[:, i], lw=1.5, zorder=3, label=f"hd_{axis}")
    axs[0, 1].set(title="force x, z: desired vs true (N)", xlabel="t (s)")
    axs[0, 1].legend(fontsize=8)
    motion(axs[1, 0])
    axs[1, 0].set(title="x and z (m)", xlabel="t (s)")
    axs[1, 0].legend(fontsize=8)
    path(axs[1, 1])
    axs[1, 1].set(title="x-z path (m)", xlabel="x", ylabel="z")
    for ax in axs.flat:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    _emit(fig, outdir / "overview.png", written)
    return written


SCATTER_MAX = 4000  # points a scatter panel draws


def sweep_figures(gain_sets, objective, ranges, outdir, grid: bool) -> list[Path]:
    """Objective against each swept gain, and a heat map for a 2-D grid."""
    plt = _plt()
    from coopctl.sweep import index

    outdir = Path(outdir)
    obj = np.asarray(objective)
    ok = np.isfinite(obj)
    shown = np.arange(len(obj))
    if len(obj) > SCATTER_MAX:  # a fixed subsample keeps the figure quick to draw and to read; the best is in it
        shown = np.sort(np.random.default_rng(0).choice(len(obj), SCATTER_MAX, replace=False))
        if ok.any():
            shown = np.union1d(shown, [int(np.nanargmin(np.where(ok, obj, np.nan)))])
    n = len(ranges)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, r in zip(axs.flat, ranges):
        gi, ai = index(r.name)
        x, y, good = gain_sets[shown, gi, ai], obj[shown], ok[shown]
        ax.scatter(x[good], y[good], s=6, alpha=0.5, rasterized=True)
        if (~good).any():
            ax.scatter(x[~good], np.full((~good).sum(), np.nanmax(obj) if ok.any() else 1.0), s=10, marker="x",
                       color="r", label="diverged", rasterized=True)
            ax.legend(fontsize=7)
        ax.set(xlabel=r.name, ylabel="objective J", xscale="log" if r.log else "linear")
        ax.xaxis.set_minor_formatter(plt.NullFormatter())
        if r.log:  # plain tick labels: mathtext 10^k labels take seconds to lay out on many panels
            ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.grid(alpha=0.3)
    for ax in list(axs.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle("objective (mean over seeds) against each swept gain"
                 + (f" ({len(shown):,} of {len(obj):,} gain sets shown)" if len(shown) < len(obj) else ""))
    h = 3.4 * rows  # inches: fixed margins (tight_layout takes seconds on a grid of 18 panels)
    fig.subplots_adjust(left=0.9 / (4.2 * cols), right=1 - 0.15 / (4.2 * cols), bottom=0.55 / h, top=1 - 0.75 / h,
                        wspace=0.35, hspace=0.5)
    written = []
    _emit(fig, outdir / "objective_vs_gains.png", written)
    if grid and n == 2:
        (r0, r1) = ranges
        z = obj.reshape(r0.n, r1.n)
        g0, a0 = index(r0.name)
        g1, a1 = index(r1.name)
        x0 = gain_sets[:, g0, a0].reshape(r0.n, r1.n)[:, 0]
        x1 = gain_sets[:, g1, a1].reshape(r0.n, r1.n)[0, :]
        fig, ax = plt.subplots(figsize=(6, 4.8))
        mesh = ax.pcolormesh(x1, x0, z, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="objective J")
        i = np.unravel_index(np.nanargmin(z), z.shape) if ok.any() else None
        if i is not None:
            ax.plot(x1[i[1]], x0[i[0]], "r*", ms=12, label="best")
            ax.legend(fontsize=8)
        ax.set(xlabel=r1.name, ylabel=r0.name, xscale="log" if r1.log else "linear",
               yscale="log" if r0.log else "linear", title="objective over the grid")
        _emit(fig, outdir / "heatmap.png", written)
    return written


def tuning_figures(history, before, after, outdir, chosen: float | None = None) -> list[Path]:
    """Loss curve, and force tracking on the run's force axes (x and z for the raster) before and
    after tuning (one fresh seed).
    `chosen` (robust CMA-ES with fresh draws): the history is each generation's best on its own
    plants, and `chosen` the returned point's J on the training plants, drawn as a line."""
    plt = _plt()
    outdir = Path(outdir)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    j = np.asarray([r.loss for r in history], float)
    what_j = "best training J" if chosen is None else "each generation's best J (its own plants)"
    for ax, what, label in ((axs[0], "rollouts", "rollouts"), (axs[1], "seconds", "seconds (search only)")):
        ax.plot([getattr(r, what) for r in history], j, marker=".", ms=3, label=what_j)
        ax.set(xlabel=label, title=f"{'best training J' if chosen is None else 'J'} against {what}")
        ax.grid(alpha=0.3, which="both")
        if chosen is not None:
            ax.axhline(chosen, color="k", ls="--", lw=1, label="chosen: the best mean, training plants")
    if chosen is not None:
        axs[0].legend(fontsize=8)
    if np.isfinite(j).any() and np.nanmin(j) > 0:
        axs[0].set_yscale("log")
        for f in (axs[0].yaxis.set_major_formatter, axs[0].yaxis.set_minor_formatter):  # plain numbers, not 1.3x10^1
            f(plt.FuncFormatter(lambda v, _: f"{v:g}"))
    axs[0].set_ylabel("objective J (training seeds)" if chosen is None else "objective J")
    fig.tight_layout()
    written = []
    _emit(fig, outdir / "loss.png", written)
    force = np.nonzero((np.asarray(before.selection) < 0.5).any(0))[0][:2]  # the run's force axes (a task's own)
    rows = [(int(i), ("x", "y", "z", "rx", "ry", "rz")[i]) for i in force] or [(0, "x"), (2, "z")]
    fig, axs = plt.subplots(len(rows), 2, figsize=(12, 3 * len(rows)), sharex=True, squeeze=False)
    for col, (name, tr) in enumerate((("before", before), ("after", after))):
        t = np.asarray(tr.t)
        hd, he = np.asarray(tr.wrench_des_c), np.asarray(tr.wrench_env_c)
        for row, (i, axis) in enumerate(rows):
            ax = axs[row, col]
            ax.plot(t, hd[:, i], label=f"desired h^d_{axis}")
            ax.plot(t, he[:, i], label=f"true h_e,{axis}", lw=0.8)
            ax.set(title=f"{name} tuning: force {axis}", ylabel="N")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    for ax in axs[-1]:
        ax.set_xlabel("t (s)")
    fig.tight_layout()
    _emit(fig, outdir / "force_before_after.png", written)
    return written


MC_UNITS = {"objective": ("J", 1.0), "rms_force": ("RMS force error (N)", 1.0),
            "rms_depth": ("RMS depth error (mm)", 1e3), "internal_max": ("max internal force (N)", 1.0)}


def distribution(x, diverged, log_w=None):
    """(sorted finite values, curve at each, histogram weights) of one metric (S,). Plain: the
    empirical CDF of the samples that did not diverge. With importance-sampling log weights (S,):
    the tail P(metric > x) = sum(w [x_i > x]) / S over all samples, diverged ones above every x,
    so that at a limit it is the weighted rate of `montecarlo.weighted_failures`."""
    x = np.asarray(x, np.float64)
    keep = ~np.asarray(diverged, bool) & np.isfinite(x)
    o = np.argsort(x[keep])
    if log_w is None:
        w = np.ones(int(keep.sum()))
        return x[keep][o], np.arange(1, w.size + 1) / max(w.size, 1), w
    lw = np.asarray(log_w, np.float64)
    w = np.exp(lw[keep]) / x.size
    above = np.exp(lw[np.asarray(diverged, bool)]).sum() / x.size
    behind = np.cumsum(w[o][::-1])[::-1]  # from the top down: no cancellation in the far tail
    return x[keep][o], np.append(behind[1:], 0.0) + above, w


def montecarlo_figures(metrics: dict, limits: dict, sens: dict, outdir, log_w=None) -> list[Path]:
    """Histogram and empirical CDF of each metric (one line per gain set, limits dashed), and a
    heat map of Spearman correlations (drawn parameter against metric, first gain set).

    metrics: {label: `loss.Metrics` of (S,)}; sens: {metric: {column: rho}}; log_w (S,):
    importance-sampling log weights: the histograms weight each proposal sample by its likelihood
    ratio to the study, and the CDFs become weighted tails (`distribution`).
    """
    plt = _plt()
    outdir = Path(outdir)
    names = list(MC_UNITS)
    fig, axs = plt.subplots(2, len(names), figsize=(4.0 * len(names), 6.4), squeeze=False)
    for j, name in enumerate(names):
        label_, scale = MC_UNITS[name]
        for label, m in metrics.items():
            x, cdf, w = distribution(np.asarray(getattr(m, name)) * scale, np.asarray(m.diverged, bool), log_w)
            if not x.size:
                continue
            axs[0, j].hist(x, bins=min(60, max(10, int(np.sqrt(x.size)))), weights=w, alpha=0.5, label=label)
            axs[1, j].plot(x, cdf, label=label)
        for ax in axs[:, j]:
            if name in limits:
                ax.axvline(limits[name] * scale, color="r", ls="--", lw=1, label="limit")
            ax.grid(alpha=0.3)
        axs[0, j].set(xlabel=label_, ylabel="samples" if log_w is None else "weighted fraction of samples")
        axs[1, j].set(xlabel=label_, **({"ylabel": "fraction <= x", "ylim": (0, 1)} if log_w is None else
                                        {"ylabel": "P(metric > x), weighted", "yscale": "log"}))
    axs[0, 0].legend(fontsize=7)
    fig.suptitle("Monte Carlo study: distribution of each metric (diverged samples left out)" if log_w is None else
                 "Monte Carlo study (importance sampling): each sample weighted by its likelihood ratio to the study; "
                 "the tail counts diverged samples above every x")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    written = []
    _emit(fig, outdir / "metrics.png", written)
    cols = list(next(iter(sens.values()), {}))  # the study's order
    if cols:
        z = np.array([[sens[m].get(c, np.nan) for m in names] for c in cols])
        fig, ax = plt.subplots(figsize=(1.6 * len(names) + 3, 0.28 * len(cols) + 1.6))
        im = ax.imshow(np.nan_to_num(z), cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
        for (r, c), v in np.ndenumerate(z):
            ax.text(c, r, "-" if np.isnan(v) else f"{v:+.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(names)), names, fontsize=8)
        ax.set_yticks(range(len(cols)), cols, fontsize=7)
        fig.colorbar(im, ax=ax, label="Spearman rank correlation")
        ax.set_title("sensitivity: drawn parameter against metric" + ("" if log_w is None else " (proposal samples)"))
        fig.tight_layout()
        _emit(fig, outdir / "sensitivity.png", written)
    return written


def falsify_figure(searches, limited: bool, outdir) -> list[Path]:
    """Best score found so far against rollouts, one line per method (`falsify.Search`); the
    limit (score 0) dashed where the target has one."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4))
    for s in searches:
        y = np.asarray(s.curve, float)
        ax.step(s.rollouts, np.where(np.isfinite(y), y, np.nan), where="post", marker="o", ms=3,
                label=s.method)  # markers: a search of one batch is a single point
        inf = np.isposinf(y)
        if inf.any():
            ax.plot(s.rollouts[np.argmax(inf)], np.nanmax(np.where(np.isfinite(y), y, np.nan), initial=0), "x", ms=9,
                    label=f"{s.method}: diverged")
    if limited:
        ax.axhline(0.0, ls="--", c="k", lw=0.8, label="limit")
    ax.set(xscale="log", xlabel="rollouts", ylabel="best log(metric / limit) so far", title="falsification")
    ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v:g}"))  # plain numbers, not 10^2
    ax.xaxis.set_minor_formatter(plt.FuncFormatter(  # and 2, 3, 5 of each decade only, so they never overlap
        lambda v, _: f"{v:g}" if v > 0 and round(v / 10 ** math.floor(math.log10(v))) in (2, 3, 5) else ""))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    written = []
    _emit(fig, Path(outdir) / "falsify.png", written)
    return written


def design_figure(design, summary: dict, outdir, top: int = 12) -> list[Path]:
    """A design-point search (`falsify.Design`, and its summary.json "design"): the nearest
    failure's |u| so far against rollouts, and the design point's direction cosines alpha_i (the
    `top` largest |alpha_i|; sum alpha_i^2 = 1: each axis's share of beta^2)."""
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 1.3]})
    y = np.asarray(design.search.curve, float)
    a.step(design.search.rollouts, np.where(np.isfinite(y), y, np.nan), where="post", marker="o", ms=3)
    a.set(xlabel="rollouts", ylabel="nearest failure |u| so far", title="design-point search")
    a.grid(alpha=0.3)
    imp = summary["direction_cosines"][:top]
    if imp:
        names, al = [r["axis"] for r in imp][::-1], np.asarray([r["alpha"] for r in imp][::-1])
        b.barh(names, al, color=np.where(al >= 0, "C3", "C0"))
        b.axvline(0.0, c="k", lw=0.6)
        b.tick_params(axis="y", labelsize=7)
    sorm = summary["pf_sorm"]
    b.set(xlabel="direction cosine alpha_i (u* / beta)", title=(
        f"beta = {summary['beta']:.4g}, Phi(-beta) = {summary['pf_form']:.3g}"
        + ("" if sorm is None else f", SORM {sorm:.3g}") if summary["failed"] else "no failure found"))
    fig.tight_layout()
    written = []
    _emit(fig, Path(outdir) / "falsify.png", written)
    return written


SCHEDULE_FIGURE = "gains.png"


def schedule_figure(traj, gains, margin, selection, outpath) -> list[Path]:
    """A scheduled run: the force along x and z, the gains applied against time (log scale; D on
    every axis, K on motion axes), and Kronander-Billard's margin over time (> 0 stable).
    gains (T, 18) (M, D, K) and margin (T,) from `gainsched.series` and `gainsched.kb_series`."""
    plt = _plt()
    t = np.asarray(traj.t)
    hd, he = np.asarray(traj.wrench_des_c), np.asarray(traj.wrench_env_c)
    motion = np.asarray(selection) > 0.5
    names = ("x", "y", "z", "rx", "ry", "rz")
    fig, axs = plt.subplots(4, 1, figsize=(9, 9.5), sharex=True)
    for i, c in ((0, "C0"), (2, "C1")):
        axs[0].plot(t, hd[:, i], color=c, ls="--", lw=1, label=f"desired h^d_{names[i]}")
        axs[0].plot(t, he[:, i], color=c, lw=0.8, label=f"true h_e,{names[i]}")
    axs[0].set(ylabel="N", title="force tracking")
    for j in range(6):
        axs[1].plot(t, gains[:, 6 + j] / gains[:, j], label=f"D/M {names[j]}")
        if motion[j]:
            axs[2].plot(t, gains[:, 12 + j] / gains[:, j], label=f"K/M {names[j]}")
    axs[1].set(ylabel="D_t / M_t (1/s)", yscale="log", title="gains applied (the schedule through its blend)")
    axs[2].set(ylabel="K_t / M_t (1/s^2)", yscale="log")
    axs[3].plot(t, margin, color="k", lw=1)
    axs[3].axhline(0, color="r", lw=0.8)
    axs[3].set(ylabel="margin", xlabel="t (s)", title="Kronander-Billard margin over time (> 0: stable)")
    for ax in axs:
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, ncol=3, loc="best")
    fig.tight_layout()
    written = []
    _emit(fig, Path(outpath), written)
    return written
