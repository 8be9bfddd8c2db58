"""E7 figure: per fault case, the feature error over time with the fault window shaded and the
envelope's safety status as a coloured strip underneath (from ``traces/<case>.npz``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paper_figures.common import COLORS, load_results, pyplot, save, traces
from stereo6d.safety import SafetyStatus

#: Colour of each safety status in the strip (OK light grey; limits cool colours; holds warm).
STATUS_COLORS = {
    SafetyStatus.OK: "0.9",
    SafetyStatus.VELOCITY_LIMITED: "tab:cyan",
    SafetyStatus.TORQUE_LIMITED: "tab:blue",
    SafetyStatus.JOINT_LIMIT: "tab:purple",
    SafetyStatus.SLOWDOWN_SINGULARITY: "tab:olive",
    SafetyStatus.STOP_SINGULARITY: "tab:brown",
    SafetyStatus.HOLD_OUTLIER: "tab:pink",
    SafetyStatus.HOLD_VISION_TIMEOUT: "tab:orange",
    SafetyStatus.HOLD_FEATURES_LOST: "tab:red",
    SafetyStatus.HOLD_NONFINITE_MEASUREMENT: "k",
    SafetyStatus.HOLD_DEGENERATE: "tab:gray",
    SafetyStatus.HOLD_NONFINITE_COMMAND: "gold",
    SafetyStatus.HOLD_IMPLAUSIBLE_DEPTH: "maroon",
}


def plot_status_strip(ax, t: np.ndarray, status: np.ndarray) -> set[SafetyStatus]:
    """The safety status per control step as a coloured strip (one bar per run of equal statuses,
    so a long trace stays a few shapes).

    Parameters
    ----------
    t : (T,) s
    status : (T,) int codes of :class:`stereo6d.safety.SafetyStatus` (NaN: no controller step)

    Returns
    -------
    set of SafetyStatus
        The statuses drawn (for a shared legend).
    """
    codes = np.where(np.isfinite(status), status, SafetyStatus.OK).astype(int)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    edges = np.append(t, t[-1] + dt)
    starts = np.flatnonzero(np.diff(codes, prepend=codes[0] - 1))
    ends = np.append(starts[1:], len(codes))
    for code in np.unique(codes):
        runs = [(edges[a], edges[b] - edges[a]) for a, b in zip(starts, ends) if codes[a] == code]
        ax.broken_barh(runs, (0.0, 1.0), color=STATUS_COLORS[SafetyStatus(code)], lw=0)
    ax.set_yticks([])
    ax.set_ylim(0.0, 1.0)
    ax.set_xlim(edges[0], edges[-1])
    return {SafetyStatus(c) for c in np.unique(codes)}


def make_figures(results_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """``fault_cases.png/pdf``: one panel per case (reference first)."""
    from matplotlib.patches import Patch

    summary, config = load_results(results_dir)
    runs = traces(results_dir)
    tol = config.get("loop", {}).get("feature_tolerance_px")
    names = [n for n in ["reference", *summary.get("metrics", {}).get("cases", {})] if n in runs]
    if not names:
        return []
    plt = pyplot()
    ncols = 2
    nrows = (len(names) + ncols - 1) // ncols
    fig = plt.figure(figsize=(10, 2.3 * nrows + 0.8))
    grid = fig.add_gridspec(nrows, ncols, hspace=0.45, wspace=0.2, top=1.0 - 0.35 / nrows, bottom=0.5 / nrows)
    seen: set[SafetyStatus] = set()
    for i, name in enumerate(names):
        tr = runs[name]
        cell = grid[i // ncols, i % ncols].subgridspec(2, 1, height_ratios=[5, 1], hspace=0.05)
        ax, strip = fig.add_subplot(cell[0]), fig.add_subplot(cell[1])
        t, err = tr["t"], np.asarray(tr["feature_error_px"], float)
        ax.semilogy(t, np.where(err > 0, err, np.nan), color=COLORS[0], lw=1.0)
        if tol is not None:
            ax.axhline(tol, color="k", lw=0.6, ls="--")
        t0, t1 = (float(x) for x in tr.get("fault_window_s", (np.nan, np.nan)))
        if name != "reference" and np.isfinite(t0):
            if t1 > t0:
                ax.axvspan(t0, t1, color="0.85", zorder=0)
            else:
                ax.axvline(t0, color="0.5", lw=1.5, zorder=0)
        ax.set_xlim(t[0], t[-1])
        ax.set_ylabel("error [px]", fontsize=8)
        ax.set_title(name, fontsize=9, loc="left")
        ax.tick_params(labelsize=7)
        seen |= plot_status_strip(strip, t, np.asarray(tr["safety_status"], float))
        ax.set_xticks([])
        strip.tick_params(labelsize=7)
        if i + ncols >= len(names):
            strip.set_xlabel("t [s]", fontsize=8)
        else:
            strip.tick_params(labelbottom=False)
    handles = [Patch(color=STATUS_COLORS[s], label=s.name) for s in SafetyStatus if s in seen]
    handles.append(Patch(color="0.85", label="fault window"))
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=7, frameon=False)
    fig.suptitle("E7: feature error per fault case (dashed: tolerance), safety status strip below", fontsize=10, y=1.0)
    return save(fig, Path(out_dir) / "fault_cases")
