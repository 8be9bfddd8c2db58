"""E5 figures from saved results: tracking errors with the rig transient shaded, the rig pose over
time (and the error of the law's rig estimate where it estimates it), image trajectories in both
cameras, and a GIF of the two rendered camera views."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from paper_figures.common import COLORS, plot_rig_pose, pyplot, save, traces, write_animation
from paper_figures.e4 import error_figure, image_figure
from stereo6d.visual_space import rig_orientation_errors


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    summary = json.loads((results_dir / "summary.json").read_text())
    transient = tuple(summary.get("rig_transient_s", ())) or None
    runs = traces(results_dir)
    config = json.loads((results_dir / "config.resolved.json").read_text())
    files = error_figure(runs, out_dir / "e5_errors", "E5: rig moved by hand (dashed: without detection errors)",
                         transient, threshold_px=config.get("rig", {}).get("recovered_px"))
    first = next(iter(runs.values()))
    estimated = {name: tr for name, tr in runs.items() if "R_V_b_hat" in tr}
    plt = pyplot()
    fig, axes = plt.subplots(1, 3 if estimated else 2, figsize=(15 if estimated else 10, 3.4))
    plot_rig_pose(axes[0], axes[1], first["t"], first["T_b_cl"], transient=transient)
    if estimated:
        ax = axes[2]
        for j, (name, tr) in enumerate(estimated.items()):
            err = np.degrees(rig_orientation_errors(tr["R_V_cl"], tr["T_b_cl"][:, :3, :3], tr["R_V_b_hat"]))
            ax.semilogy(tr["t"], err, color=COLORS[j % len(COLORS)], label=name)
        if transient is not None:
            ax.axvspan(*transient, color="0.85", zorder=0, label="rig moving")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("error of the law's rig estimate [deg]")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    files += save(fig, out_dir / "e5_rig_pose")
    for name, tr in runs.items():
        files += image_figure(name, tr, out_dir / f"e5_{name}_images")
    for path in sorted(results_dir.glob("frames_*.npz")):
        with np.load(path) as z:
            fps = 1.0 / (float(z["every"]) * float(z["vision_period_s"]))
            files.append(write_animation(z["left"], z["right"], out_dir / f"e5_{path.stem[7:]}.gif", fps=fps))
    return files

