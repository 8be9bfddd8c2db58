"""E1 figures: per rotation angle, every method's left/right image trajectories, its camera-to-marker
distance (the depth excursion) and Cartesian errors; success rates and condition numbers of the
large-displacement trials."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from paper_figures.common import (
    COLORS,
    load_results,
    per_method,
    plot_cartesian_errors,
    plot_condition_histograms,
    plot_image_trajectories,
    plot_success_rates,
    pyplot,
    save,
    traces,
)


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    """Every E1 figure from a results folder; returns the files written."""
    summary, config = load_results(results_dir)
    plt = pyplot()
    methods = list(config["methods"])
    runs = traces(results_dir)
    written: list[Path] = []
    for angle in config["pi_rotation"]["angles_deg"]:
        tag = f"{float(angle):g}"
        chosen = {m: runs[f"pi_{m}_{tag}"] for m in methods if f"pi_{m}_{tag}" in runs}
        if not chosen:
            continue
        fig, axes = plt.subplots(3, len(chosen), figsize=(3.3 * len(chosen), 9.0), squeeze=False)
        for j, (m, tr) in enumerate(chosen.items()):
            for v in range(2):
                ax = axes[v, j]
                if v < tr["uv"].shape[1]:
                    plot_image_trajectories(ax, tr["uv"][:, v], uv_desired=tr["uv_desired"][v], image_size=tr["image_size"][v],
                                            title=f"{m}: {('left', 'right')[v] if tr['uv'].shape[1] == 2 else 'camera'}")
                else:
                    ax.axis("off")
            ax = axes[2, j]
            ax.semilogy(tr["t"], tr["distance_m"] / tr["distance_m"][0], color=COLORS[j])
            ax.set_xlabel("t [s]")
            ax.set_ylabel("distance / initial distance")
            ax.set_title(f"{m}: {tr['status']}")
            ax.grid(alpha=0.3)
        fig.suptitle(f"E1: marker rotated {tag} deg about the optical axis")
        fig.tight_layout()
        written += save(fig, out_dir / f"pi_rotation_{tag}_images")
        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
        for j, (m, tr) in enumerate(chosen.items()):
            plot_cartesian_errors(a, b, tr["t"], tr["position_error_m"], tr["rotation_error_deg"], label=m, color=COLORS[j])
        a.set_yscale("log")
        b.legend(fontsize=7)
        fig.suptitle(f"E1: Cartesian errors, {tag} deg about the optical axis")
        fig.tight_layout()
        written += save(fig, out_dir / f"pi_rotation_{tag}_errors")
    ld_path = Path(results_dir) / "large_displacement.json"
    if ld_path.exists():
        records = json.loads(ld_path.read_text())
        fig, (a, b) = plt.subplots(1, 2, figsize=(9.5, 3.4))
        plot_success_rates(a, summary["metrics"]["success_rate"], len(records), title="large displacements")
        plot_condition_histograms(b, per_method(records, "cond_max"))
        b.set_title("largest condition number per run")
        fig.tight_layout()
        written += save(fig, out_dir / "large_displacement")
        written += _success_vs_rotation(records, methods, out_dir)
    return written


def _success_vs_rotation(records: list[dict], methods: list[str], out_dir: Path) -> list[Path]:
    """Success (1) or failure (0) of each method against the initial rotation angle."""
    plt = pyplot()
    angle = np.array([r["result"]["rotation_deg"] for r in records])
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for j, m in enumerate(methods):
        ok = np.array([r["result"]["methods"][m]["success"] for r in records], float)
        ax.plot(angle, ok + 0.04 * (j - len(methods) / 2), "o", ms=4, color=COLORS[j], label=m)
    ax.set_yticks([0, 1], ["failed", "succeeded"])
    ax.set_xlabel("initial rotation [deg]")
    ax.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    return save(fig, out_dir / "large_displacement_success_vs_rotation")
