"""E4 figures from saved results: visual and ground-truth tracking errors over time with and without
the Kalman feedforward, and the image trajectories of every case in both cameras."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paper_figures.common import COLORS, VIEW_NAMES, plot_image_trajectories, pyplot, save, traces
from stereo6d.target_tracking import frame_samples, relative_pose_errors


def error_figure(runs: dict, stem: Path, title: str, transient: tuple[float, float] | None = None,
                 threshold_px: float | None = None) -> list[Path]:
    """Tracking error over time per run: visual position [px] (log scale; dashed: the same without
    detection errors, when saved), a dotted line at ``threshold_px``, and ground-truth relative
    position [mm] / rotation [deg]."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for i, (name, tr) in enumerate(runs.items()):
        c = COLORS[i % len(COLORS)]
        t_f, e = frame_samples(tr, "tracking_error_px")
        axes[0].semilogy(t_f, np.maximum(e, 1e-2), color=c, lw=1.0, label=name)
        if "true_tracking_error_px" in tr:
            axes[0].semilogy(tr["true_frame_t"], np.maximum(tr["true_tracking_error_px"], 1e-2), color=c, lw=0.8, ls="--")
        dp, dr = relative_pose_errors(tr["T_b_target"], tr["T_b_ee"], tr["T_target_ee_desired"])
        axes[1].plot(tr["t"], 1e3 * dp, color=c, lw=1.0, label=name)
        axes[2].plot(tr["t"], np.degrees(dr), color=c, lw=1.0, label=name)
    for ax, label in zip(axes, ("visual error |X_s - X_sd| [px]", "ground truth: position [mm]", "ground truth: rotation [deg]")):
        ax.set_xlabel("t [s]")
        ax.set_ylabel(label)
        if transient is not None:
            ax.axvspan(*transient, color="0.85", zorder=0)
    if threshold_px is not None:
        axes[0].axhline(threshold_px, color="k", lw=0.8, ls=":")
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, stem)


def image_figure(name: str, tr: dict, stem: Path) -> list[Path]:
    """End-effector (and target) image trajectories in both cameras with the image border."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for v, ax in enumerate(axes):
        plot_image_trajectories(ax, tr["uv"][:, v], uv_desired=tr["uv_desired"][v], image_size=tr["image_size"][v],
                                title=f"{VIEW_NAMES[v]} image: {name}")
        if "uv_target" in tr:
            for p in range(tr["uv_target"].shape[2]):
                ax.plot(tr["uv_target"][:, v, p, 0], tr["uv_target"][:, v, p, 1], color="0.5", lw=0.6, ls="--")
    fig.tight_layout()
    return save(fig, stem)


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    runs = traces(results_dir)
    out_dir = Path(out_dir)
    files: list[Path] = []
    for kind in ("line", "circle", "random"):
        group = {n: tr for n, tr in runs.items() if n.startswith(kind)}
        if group:
            files += error_figure(group, out_dir / f"e4_{kind}_errors", f"E4: {kind} target")
    for name, tr in runs.items():
        files += image_figure(name, tr, out_dir / f"e4_{name}_images")
    return files
