"""E5 figures from saved results: tracking errors with the rig transient shaded, the rig pose over
time, image trajectories in both cameras, and a GIF of the two rendered camera views."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from paper_figures.common import plot_rig_pose, pyplot, save, traces, write_animation
from paper_figures.e4 import error_figure, image_figure


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    summary = json.loads((results_dir / "summary.json").read_text())
    transient = tuple(summary.get("rig_transient_s", ())) or None
    runs = traces(results_dir)
    config = json.loads((results_dir / "config.resolved.json").read_text())
    files = error_figure(runs, out_dir / "e5_errors", "E5: rig moved by hand (dashed: without detection errors)",
                         transient, threshold_px=config.get("rig", {}).get("recovered_px"))
    first = next(iter(runs.values()))
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    plot_rig_pose(axes[0], axes[1], first["t"], first["T_b_cl"], transient=transient)
    fig.tight_layout()
    files += save(fig, out_dir / "e5_rig_pose")
    for name, tr in runs.items():
        files += image_figure(name, tr, out_dir / f"e5_{name}_images")
    for path in sorted(results_dir.glob("frames_*.npz")):
        with np.load(path) as z:
            fps = 1.0 / (float(z["every"]) * float(z["vision_period_s"]))
            files.append(write_animation(z["left"], z["right"], out_dir / f"e5_{path.stem[7:]}.gif", fps=fps))
    return files
