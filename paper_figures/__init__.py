"""Paper figures, from saved results only (never re-simulating); PNG and PDF, matplotlib Agg.

``stereo6d figures RESULTS`` calls :func:`make_figures`, which dispatches on the study name in
``summary.json``: a study with an entry in :data:`FIGURES` gets its own figures, any other study the
generic ones (:func:`paper_figures.common.generic_figures`). A study's figure module exposes
``make_figures(results_dir: Path, out_dir: Path) -> list[Path]`` built from the panels of
:mod:`paper_figures.common`.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

#: Study name -> "module:function" of its figures.
FIGURES: dict[str, str] = {
    "e1_pi_rotation": "paper_figures.e1_pi_rotation:make_figures",
    "e2_monte_carlo": "paper_figures.e2:make_figures",
    "e3_smc": "paper_figures.e3:make_figures",
    "e4_moving_target": "paper_figures.e4:make_figures",
    "e5_rig_moved": "paper_figures.e5:make_figures",
    "e6_payload_chattering": "paper_figures.e6:make_figures",
    "e7_faults": "paper_figures.e7:make_figures",
    "e8_robustness": "paper_figures.e8:make_figures",
    "benchmark": "paper_figures.benchmark:make_figures",
}


def make_figures(results_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Figures of one results folder (default output: ``<results_dir>/figures``); returns the files."""
    results_dir = Path(results_dir)
    name = json.loads((results_dir / "summary.json").read_text())["name"]
    out_dir = Path(out_dir) if out_dir is not None else results_dir / "figures"
    target = FIGURES.get(name, "paper_figures.common:generic_figures")
    module, func = target.split(":")
    return list(getattr(importlib.import_module(module), func)(results_dir, out_dir))
