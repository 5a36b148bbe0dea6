"""Figures of a run, matching the paper's Figures 7-14, plus a one-page overview."""

from __future__ import annotations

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


def figures(traj, depth: float, outdir, zoom: float = 5.0) -> list[Path]:
    """Write fig07..fig14 and overview.png for a `Trajectory`; returns the paths."""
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
        save(fig, outdir / name)
        plt.close(fig)
        written.append(outdir / name)

    z = t <= zoom

    def depth_zoom(ax):
        ax.plot(t[z], 1e3 * p[z, 1], label="tool y")
        ax.axhline(1e3 * depth, color="k", ls="--", lw=0.8, label="desired")

    one("fig07_depth.png", f"Fig. 7: depth regulation (first {zoom:g} s)", "depth y (mm)", depth_zoom)
    one("fig08_depth_error.png", "Fig. 8: depth error", "y - y_d (mm)",
        lambda ax: ax.plot(t, 1e3 * (p[:, 1] - depth)))
    for axis, i, nums in (("x", 0, ("09", "10")), ("z", 2, ("11", "12"))):
        def track(ax, i=i, axis=axis):
            ax.plot(t, hm[:, i], color="0.8", lw=0.5, label=f"measured h_e,{axis}")
            ax.plot(t, hd[:, i], label=f"desired h^d_{axis}")
            ax.plot(t, he[:, i], label=f"true h_e,{axis}")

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
        axs[0, 1].plot(t, hd[:, i], label=f"hd_{axis}")
        axs[0, 1].plot(t, he[:, i], label=f"he_{axis}")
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
    save(fig, outdir / "overview.png")
    plt.close(fig)
    written.append(outdir / "overview.png")
    return written
