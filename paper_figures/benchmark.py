"""Benchmark figures (``stereo6d benchmark``, :mod:`stereo6d.benchmark`), per suite: success rate by
group (the E2 suite's rotation bins) for every method, the failure classes of every method, and the
times to converge of the successful trials (from ``trials_<suite>_<method>.csv``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from paper_figures.common import COLORS, load_results, pyplot, save
from stereo6d.benchmark import FAILURES, trials_csv_name


#: The method under test's colour: none of the built-in methods' (:data:`COLORS`).
HIGHLIGHT_COLOR = "black"

#: Largest figure width [in]: at 150 dpi, 1800 px (a screen's width).
MAX_WIDTH_IN = 12.0


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    """Every benchmark figure of a results folder; returns the files written."""
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    summary, config = load_results(results_dir)
    highlight = config.get("benchmark", {}).get("method", "")
    written: list[Path] = []
    for suite, s in summary.get("metrics", {}).get("suites", {}).items():
        colors = method_colors(list(s["methods"]), highlight)
        written += _success_by_group(suite, s, highlight, colors, out_dir)
        written += _failures(suite, s, out_dir)
        written += _times(results_dir, suite, s, colors, out_dir)
    return written


def method_colors(names: list[str], highlight: str) -> dict[str, str]:
    """A colour per method: :data:`HIGHLIGHT_COLOR` for the method under test, :data:`COLORS` in
    turn for the others."""
    others = iter(COLORS * (1 + len(names) // len(COLORS)))
    return {name: HIGHLIGHT_COLOR if name == highlight else next(others) for name in names}


def _legend_outside(ax) -> None:
    # right of the axes: never over a 100 % bar
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _success_by_group(suite: str, s: dict, highlight: str, colors: dict[str, str], out_dir: Path) -> list[Path]:
    """Grouped bars: one group per suite group, one bar per method (the method under test in its own colour)."""
    plt = pyplot()
    key = f"success_rate_by_{s['group_key']}"
    names = list(s["methods"])
    groups = list(s["methods"][names[0]][key])
    fig, ax = plt.subplots(figsize=(min(MAX_WIDTH_IN, max(7.0, 0.25 * len(groups) * len(names) + 3.0)), 4.0))
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        m = s["methods"][name]
        x = np.arange(len(groups)) + (i - (len(names) - 1) / 2) * width
        ax.bar(x, [100.0 * m[key][g] for g in groups], width, color=colors[name],
               label=f"{name} ({100.0 * m['success_rate']:.0f}%)" + (" (tested)" if name == highlight else ""))
    ax.set_xticks(range(len(groups)), groups)
    ax.set_xlabel(s["group_key"])
    ax.set_ylabel("success rate [%]")
    ax.set_ylim(0, 105)
    ax.set_title(f"{suite} v{s['version']}: success by {s['group_key']} ({s['n_cases']} cases)")
    _legend_outside(ax)
    ax.grid(alpha=0.3, axis="y")
    return save(fig, out_dir / f"{suite}_success_by_group")


def _failures(suite: str, s: dict, out_dir: Path) -> list[Path]:
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator
    names = list(s["methods"])
    fig, ax = plt.subplots(figsize=(8.0, 3.6))
    bottom = np.zeros(len(names))
    for j, f in enumerate(FAILURES):
        counts = np.array([s["methods"][m]["failures"].get(f, 0) for m in names], float)
        if counts.any():
            ax.bar(range(len(names)), counts, bottom=bottom, label=f, color=COLORS[(j + 3) % len(COLORS)])
            bottom += counts
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of trials
    ax.set_ylabel(f"failed trials (of {s['n_cases']})")
    ax.set_title(f"{suite} v{s['version']}: failure classes")
    if bottom.any():
        _legend_outside(ax)
    else:
        ax.set_ylim(0, 1)
        ax.text(0.5, 0.5, "no failures", transform=ax.transAxes, ha="center")
    return save(fig, out_dir / f"{suite}_failures")


def _times(results_dir: Path, suite: str, s: dict, colors: dict[str, str], out_dir: Path) -> list[Path]:
    plt = pyplot()
    names, data = [], []
    for name in s["methods"]:
        path = results_dir / trials_csv_name(suite, name)
        rows = list(csv.DictReader(path.open())) if path.exists() else []
        times = [float(r["time_to_converge_s"]) for r in rows if r["success"] == "True" and r["time_to_converge_s"]]
        names.append(name)
        data.append([t for t in times if math.isfinite(t)])
    fig, ax = plt.subplots(figsize=(8.0, 3.6))
    boxes = ax.boxplot([d if d else [np.nan] for d in data], showfliers=True, patch_artist=True)
    for box, name in zip(boxes["boxes"], names):
        box.set(facecolor=colors[name], alpha=0.5)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("time to converge [s] (successful trials)")
    ax.set_title(f"{suite} v{s['version']}: time to converge")
    ax.grid(alpha=0.3, axis="y")
    return save(fig, out_dir / f"{suite}_time_to_converge")
