"""E8 figures from saved results: success maps (rig rotation x translation) per variant and target, each
cell with its Wilson 95 % interval and number of runs, the 90 deg bound drawn on the variant it is
about (``assumed``: the paper's law), the median recovery time on the same grid, the success rates of
the other rig motions with their intervals, and the worst run's image trajectories per variant."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from paper_figures.common import COLORS, VIEW_NAMES, plot_image_trajectories, pyplot, save
from stereo6d.experiment import load_trace

#: The model-rate law's bound [deg] on the nominal rig orientation: beyond it ``Q + Q^T`` is not
#: positive definite and ``J_img_hat`` turns the error away.
BOUND_DEG = 90.0
#: The variant the bound is about (the paper's law), and the order the variants are drawn in.
BOUND_VARIANT = "assumed"
VARIANT_ORDER = ("assumed", "assumed-measured", "estimated")


def _variants(cells: list[dict]) -> list[str]:
    names = {c["variant"] for c in cells}
    return sorted(names, key=lambda v: (VARIANT_ORDER.index(v) if v in VARIANT_ORDER else len(VARIANT_ORDER), v))


def _grid(cells: list[dict], variant: str, target: str, value: str):
    """``(rotations, translations, values (n_translations, n_rotations), cells)`` of the ``move``
    family's cells of one variant and target (NaN, None where no cell)."""
    mine = [c for c in cells if c["motion"] == "move" and c["variant"] == variant and c["target"] == target]
    rot = sorted({c["rig_rotation_deg"] for c in mine})
    tr = sorted({c["rig_translation_m"] for c in mine})
    out = np.full((len(tr), len(rot)), np.nan)
    where = np.full(out.shape, None, dtype=object)
    for c in mine:
        v = c[value]
        ij = tr.index(c["rig_translation_m"]), rot.index(c["rig_rotation_deg"])
        out[ij] = np.inf if v is None else v
        where[ij] = c
    return rot, tr, out, where


def cell_text(cell: dict | None, value: str, fmt: str) -> str:
    """A map cell's label: the value (a dash when infinite), for success rates with the Wilson
    interval, and the number of runs."""
    if cell is None:
        return ""
    v = cell[value]
    text = "-" if v is None or np.isinf(v) else fmt.format(v)
    if value == "success_rate" and cell.get("success_ci95") is not None:
        low, high = cell["success_ci95"]
        text += f"\n[{low:.2f}, {high:.2f}]"
    return text + f"\nn={cell['n']}"


def _bound_x(rotations: list[float]) -> float | None:
    """Column coordinate of BOUND_DEG on a grid of (sorted, unevenly spaced) rotation columns."""
    if not rotations or not rotations[0] <= BOUND_DEG <= rotations[-1]:
        return None
    return float(np.interp(BOUND_DEG, rotations, np.arange(len(rotations))))


def map_figure(cells: list[dict], value: str, stem: Path, title: str, label: str, vmax: float | None = None,
               fmt: str = "{:.2f}") -> list[Path]:
    """One heat map per variant (columns) and target (rows) of a cell value over the ``move`` grid,
    each cell labelled by :func:`cell_text`; infinite values (never recovered) in grey, marked with
    a dash; the 90 deg bound on :data:`BOUND_VARIANT`'s maps only."""
    plt = pyplot()
    variants = _variants(cells)
    targets = sorted({c["target"] for c in cells if c["motion"] == "move"}, key=("static", "line").index)
    if not variants or not targets:
        return []
    # constrained layout keeps the panel titles off the axis labels of the panel above
    fig, axes = plt.subplots(len(targets), len(variants), figsize=(4.6 * len(variants), 3.0 * len(targets) + 0.6),
                             squeeze=False, layout="constrained")
    cmap = plt.get_cmap("RdYlGn" if value == "success_rate" else "viridis_r").with_extremes(bad="0.75")
    image = None
    for i, target in enumerate(targets):
        for j, variant in enumerate(variants):
            ax = axes[i, j]
            rot, tr, grid, where = _grid(cells, variant, target, value)
            shown = np.ma.masked_invalid(grid)
            image = ax.imshow(shown, origin="lower", aspect="auto", cmap=cmap, vmin=0.0,
                              vmax=vmax if vmax is not None else np.nanmax(np.where(np.isfinite(grid), grid, np.nan), initial=1.0))
            for (r, c), cell in np.ndenumerate(where):
                ax.text(c, r, cell_text(cell, value, fmt), ha="center", va="center", fontsize=6)
            x = _bound_x(rot) if variant == BOUND_VARIANT else None
            if x is not None:
                ax.axvline(x, color="k", lw=1.5, ls="--")
                ax.text(x, -0.45, " 90 deg", fontsize=7, va="bottom")
            ax.set_xticks(range(len(rot)), [f"{r:g}" for r in rot])
            ax.set_yticks(range(len(tr)), [f"{t:g}" for t in tr])
            ax.set_xlabel("rig rotation [deg]")
            ax.set_ylabel("rig translation [m]")
            ax.set_title(f"{variant}, {target} target", fontsize=9)
    fig.colorbar(image, ax=axes, label=label, shrink=0.8)
    fig.suptitle(title)
    return save(fig, stem)


def other_motions_figure(cells: list[dict], stem: Path) -> list[Path]:
    """Success rate of every cell outside the ``move`` grid, per variant, with its Wilson interval and
    number of runs."""
    others = [c for c in cells if c["motion"] != "move"]
    if not others:
        return []
    plt = pyplot()

    def label(c):
        size = {"zoom": f"x{c['zoom_factor']:g}", "tremor": f"{1e3 * c['rig_translation_m']:g} mm",
                "right_camera": f"{c['rig_rotation_deg']:g} deg"}.get(
            c["kind"], f"{c['rig_rotation_deg']:g} deg {c['rig_translation_m']:g} m")
        return f"{c['motion']} {size} {c['duration_s']:g} s, {c['target']}"

    names = list(dict.fromkeys(label(c) for c in others))
    variants = _variants(others)
    fig, ax = plt.subplots(figsize=(7.5, 0.28 * len(variants) / 2 * len(names) + 1.2))
    height = 0.8 / len(variants)
    for j, variant in enumerate(variants):
        mine = {label(c): c for c in others if c["variant"] == variant}
        y = np.arange(len(names)) + (j - (len(variants) - 1) / 2) * height
        rates = np.array([mine[n]["success_rate"] if n in mine else np.nan for n in names])
        ci = np.array([mine[n].get("success_ci95") or [np.nan, np.nan] if n in mine else [np.nan, np.nan] for n in names])
        ax.barh(y, rates, height=height, color=COLORS[j % len(COLORS)], label=variant,
                xerr=np.abs(np.stack([rates - ci[:, 0], ci[:, 1] - rates])), error_kw={"lw": 0.6, "capsize": 1.5})
        for yi, n in zip(y, names):
            if n in mine:
                ax.text(1.01, yi, f"n={mine[n]['n']}", va="center", fontsize=5, transform=ax.get_yaxis_transform())
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("success rate (bars: Wilson 95 % interval)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.06, 1.0))  # outside: bars at 1 ran under it
    ax.set_title("E8: durations, drift, tremor, one camera moved, zoom")
    fig.tight_layout()
    return save(fig, stem)


def worst_figure(tr: dict, info: dict, variant: str, stem: Path) -> list[Path]:
    """The worst run's end-effector (and, dashed, target) image trajectories in both cameras, and its
    ground-truth errors over time with the rig motion shaded."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    every = np.asarray(tr["fresh_frame"], bool)
    for v in range(2):
        ax = axes[v]
        plot_image_trajectories(ax, tr["uv"][every, v], uv_desired=tr["uv_desired"][v], image_size=tr["image_size"][v],
                                title=f"{VIEW_NAMES[v]} image")
        if "uv_target" in tr:
            for p in range(tr["uv_target"].shape[2]):
                ax.plot(tr["uv_target"][every, v, p, 0], tr["uv_target"][every, v, p, 1], color="0.5", lw=0.6, ls="--")
    ax = axes[2]
    ax.plot(tr["t"], 1e3 * tr["position_error_m"], color=COLORS[0], label="position [mm]")
    ax.plot(tr["t"], np.degrees(tr["rotation_error_rad"]), color=COLORS[1], label="rotation [deg]")
    ax.axvspan(*tr["t_motion"], color="0.85", zorder=0, label="rig moving")
    ax.set_yscale("log")
    ax.set_ylim(bottom=1e-2)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("ground-truth task error")
    ax.legend(fontsize=7)
    outcome = "success" if info.get("success") else f"failed ({info.get('failure')})"
    fig.suptitle(f"E8 worst run, {variant}: {info.get('id')} (peak {info.get('peak_error_mm', float('nan')):.0f} mm, {outcome})")
    fig.tight_layout()
    return save(fig, stem)


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    metrics = json.loads((results_dir / "summary.json").read_text())["metrics"]
    cells = metrics.get("cells", [])
    files = map_figure(cells, "success_rate", out_dir / "e8_success_maps",
                       "E8: success rate of rig moves [Wilson 95 %], n runs (dashed: the 90 deg bound of the paper's law)",
                       "success rate", vmax=1.0)
    files += map_figure(cells, "median_recovery_s", out_dir / "e8_recovery_maps",
                        "E8: median recovery time after the move (grey, -: half the runs or more never recovered)",
                        "median recovery time [s]", fmt="{:.1f}")
    files += other_motions_figure(cells, out_dir / "e8_other_motions")
    for variant, info in metrics.get("worst", {}).items():
        path = results_dir / "traces" / f"worst_{variant}.npz"
        if path.exists():
            files += worst_figure(load_trace(path), info, variant, out_dir / f"e8_worst_{variant}_images")
    return files
