"""Figures of E3 (sliding-mode regulation and tracking on the PyBullet arm), from saved results only.

``regulation``: 6D visual errors over time in log scale with the fitted exponential rate, ground-truth
Cartesian errors [mm, deg], joint torques. ``tracking``: desired and measured visual pose components,
the tracking error, joint torques.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paper_figures.common import COLORS, load_results, plot_cartesian_errors, plot_joint_torques, pyplot, save, traces
from stereo6d.metrics import visual_error_norms


def plot_log_errors(ax, trace: dict, rate_per_s: float | None = None, label: str = "") -> None:
    """Position error [px] and largest angle error [deg] of the measured ``W_s`` (and of the exact
    features of the true pose, dashed, when traced) on a log axis, with the fitted exponential
    ``e(0) exp(-rate t)`` (dotted)."""
    t, e_px, e_deg = visual_error_norms(trace)
    ax.semilogy(t, e_px, color=COLORS[0], label=f"{label}position [px]")
    ax.semilogy(t, e_deg, color=COLORS[1], label=f"{label}angle [deg]")
    if "W_true" in trace:
        _, true_px, true_deg = visual_error_norms(trace, true=True)
        ax.semilogy(t, true_px, "--", color=COLORS[0], lw=0.8, label="true pose, position [px]")
        ax.semilogy(t, true_deg, "--", color=COLORS[1], lw=0.8, label="true pose, angle [deg]")
    if rate_per_s is not None and np.isfinite(rate_per_s):
        ax.semilogy(t, e_px[0] * np.exp(-rate_per_s * t), ":", color="k", label=f"fit: rate {rate_per_s:.2f} 1/s")
    ax.set_ylim(bottom=max(1e-3, 0.3 * np.nanmin(np.r_[e_px[-50:], e_deg[-50:]])))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("6D visual error")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)


def make_figures(results_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """``e3_regulation`` and ``e3_tracking`` (PNG + PDF) in ``out_dir``."""
    plt = pyplot()
    summary, _ = load_results(results_dir)
    runs = traces(results_dir)
    metrics = summary.get("metrics", {})
    features = metrics.get("features", "?")
    files: list[Path] = []
    if "regulation" in runs:
        tr = runs["regulation"]
        fig, axes = plt.subplots(1, 4, figsize=(17, 3.8), layout="constrained")
        plot_log_errors(axes[0], tr, metrics.get("regulation", {}).get("convergence_rate_per_s"))
        axes[0].set_title(f"regulation, 6D visual error ({features} features)")
        plot_cartesian_errors(axes[1], axes[2], tr["t"], tr["position_error_m"], tr["rotation_error_deg"])
        for ax in axes[1:3]:
            ax.set_yscale("log")
        axes[1].set_title("ground truth")
        plot_joint_torques(axes[3], tr["t"], tr["tau"])
        axes[3].set_ylabel("joint torque [N m]")
        axes[3].legend(fontsize=7, ncol=2)
        files += save(fig, Path(out_dir) / "e3_regulation")
    if "tracking" in runs:
        tr = runs["tracking"]
        t = tr["t"]
        fig, axes = plt.subplots(1, 4, figsize=(17, 3.8), layout="constrained")
        for j, name in enumerate(("x_s", "y_s", "z_s")):
            axes[0].plot(t, tr["W_sd"][:, j], "--", color=COLORS[j], lw=1.0)
            axes[0].plot(t, tr["W_s"][:, j], color=COLORS[j], lw=1.0, label=f"${name}$")
        axes[0].set_ylabel("visual position [px] (dashed: desired)")
        for j, name in enumerate(("alpha_s", "beta_s", "gamma_s")):
            axes[1].plot(t, np.degrees(np.unwrap(tr["W_sd"][:, 3 + j])), "--", color=COLORS[j], lw=1.0)
            axes[1].plot(t, np.degrees(np.unwrap(tr["W_s"][:, 3 + j])), color=COLORS[j], lw=1.0, label=f"$\\{name}$")
        axes[1].set_ylabel("visual angles [deg] (dashed: desired)")
        _, e_px, e_deg = visual_error_norms(tr)
        axes[2].plot(t, e_px, color=COLORS[0], label="position [px]")
        axes[2].plot(t, e_deg, color=COLORS[1], label="angle [deg]")
        axes[2].set_yscale("log")
        axes[2].set_title(f"RMS {metrics.get('tracking', {}).get('rms_tracking_error_px', float('nan')):.1f} px")
        plot_joint_torques(axes[3], t, tr["tau"])
        axes[3].set_ylabel("joint torque [N m]")
        for ax in axes:
            ax.set_xlabel("t [s]")
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
        files += save(fig, Path(out_dir) / "e3_tracking")
    return files
