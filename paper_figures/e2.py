"""E2 figures: success rates (overall, by nearest rotation axis, on the 180 deg optical-axis turns),
success and failure classes by rotation bin, the image trajectories of an IBVS local minimum beside
6D on the same trial (``local_minimum.npz``), the canonical tasks, the condition numbers of
``J_img`` against the stacked 16x6 ``J_x``, every method's per-trial outcomes against 6D's on the
same trials, and the measured 6D-vs-PBVS comparison (``paths.npz``, the ``metrics.paths`` of
:func:`experiments.monte_carlo.paths_study`). :func:`readme_tables` gives the README's tables of a
full run's summary (``python -m paper_figures.e2 RESULTS``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from paper_figures.common import (
    COLORS,
    load_results,
    plot_condition_histograms,
    plot_image_trajectories,
    plot_success_rates,
    pyplot,
    save,
)

AXES = ("x", "y", "z")
#: The reference method of the side-by-side outcomes.
REFERENCE = "6d"


def make_figures(results_dir: Path, out_dir: Path) -> list[Path]:
    """Every E2 figure from a results folder; returns the files written (a part whose saved results
    are missing is skipped)."""
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    summary, _ = load_results(results_dir)
    metrics = summary.get("metrics", {})
    written: list[Path] = []
    if metrics.get("methods"):
        written += _success_rates(metrics, out_dir)
        if all("success_rate_by_rotation_deg" in v for v in metrics["methods"].values()):
            written += _by_rotation(metrics, out_dir)
    if (results_dir / "local_minimum.npz").exists() and metrics.get("local_minimum_example"):
        written += _local_minimum(results_dir / "local_minimum.npz", metrics["local_minimum_example"], out_dir)
    if metrics.get("canonical"):
        written += _canonical(metrics["canonical"], out_dir)
    if (results_dir / "conditioning.npz").exists():
        written += _conditioning(results_dir / "conditioning.npz", out_dir)
    rows = {m: _read_csv(results_dir / f"trials_{m}.csv") for m in metrics.get("methods", {})
            if (results_dir / f"trials_{m}.csv").exists()}
    if REFERENCE in rows and len(rows) > 1:
        written += _outcomes(rows, out_dir)
    if (results_dir / "paths.npz").exists() and "paths" in metrics:
        written += _paths(results_dir / "paths.npz", metrics["paths"], out_dir)
    if (results_dir / "rendered.csv").exists() and (metrics.get("rendered") or {}).get("n_trials"):
        written += _rendered(_read_csv(results_dir / "rendered.csv"), metrics["rendered"], out_dir)
    return written


# ------------------------------------------------------------------------------ rendered subset
def _rendered(rows: list[dict], rendered: dict, out_dir: Path) -> list[Path]:
    """The rendered subset: each method's success with its 95 % interval (resolution and fixed
    thresholds), and 6D against PBVS trial by trial (final position and rotation errors, log
    scales, the thresholds drawn, failures marked)."""
    plt = pyplot()
    methods = list(rendered["methods"])
    fig, ax = plt.subplots(figsize=(7.0, 3.6), layout="constrained")
    x = np.arange(len(methods))
    for offset, key, label in ((-0.17, "", "resolution thresholds"), (0.17, "_fixed_thresholds", "fixed 5 mm / 1 deg")):
        rates = np.array([100.0 * rendered["methods"][m][f"success_rate{key}"] for m in methods])
        ci = np.array([[100.0 * c for c in rendered["methods"][m][f"success_ci95{key}"]] for m in methods])
        ax.bar(x + offset, rates, 0.32, label=label, color=[COLORS[k % len(COLORS)] for k in range(len(methods))],
               alpha=1.0 if not key else 0.45, edgecolor="k", linewidth=0.5)
        ax.errorbar(x + offset, rates, yerr=[rates - ci[:, 0], ci[:, 1] - rates], fmt="none", ecolor="k", capsize=3, lw=0.8)
    ax.set_xticks(x, methods)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success [%] (95 % Wilson interval)")
    ax.set_title(f"Rendered arm, {rendered['n_trials']} trials: success (solid: at the marker's resolution, "
                 f"{1e3 * rendered['thresholds']['position_m']:.1f} mm / {rendered['thresholds']['rotation_deg']:.2f} deg)", fontsize=9)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(facecolor="0.35", edgecolor="k", label="at the marker's resolution"),
                       Patch(facecolor="0.35", alpha=0.45, edgecolor="k", label="fixed 5 mm / 1 deg")],
              loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    written = save(fig, out_dir / "rendered_success")
    plt.close(fig)

    by = {(r["id"], r["method"]): r for r in rows}
    ids = sorted({r["id"] for r in rows})
    # each 6D law against PBVS; the file name of the velocity-level law's figure is kept
    for method, name in (("6d", "rendered_6d_vs_pbvs"), ("6d-smc", "rendered_6d_smc_vs_pbvs")):
        if all((i, m) in by for i in ids for m in (method, "pbvs")):
            written += _versus_pbvs(plt, by, ids, method, rendered["thresholds"], out_dir / name)
    return written


def _versus_pbvs(plt, by: dict, ids: list[str], method: str, th: dict, path: Path) -> list[Path]:
    """``method`` against PBVS trial by trial: final position and rotation errors on log scales,
    the success thresholds drawn, each trial coloured by its start rotation."""
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 4.2), layout="constrained")
    for ax, key, scale, limit, unit in ((axes[0], "final_position_error_m", 1e3, 1e3 * th["position_m"], "mm"),
                                        (axes[1], "final_rotation_error_deg", 1.0, th["rotation_deg"], "deg")):
        a = np.array([scale * by[i, method][key] for i in ids])
        b = np.array([scale * by[i, "pbvs"][key] for i in ids])
        angle = np.array([by[i, method]["angle_deg"] for i in ids])
        floor = 1e-3 * limit
        sc = ax.scatter(np.maximum(a, floor), np.maximum(b, floor), c=angle, cmap="viridis", vmin=0, vmax=180, s=14)
        lo, hi = floor, max(np.nanmax(a), np.nanmax(b), limit) * 2
        ax.plot([lo, hi], [lo, hi], color="0.6", lw=0.8)
        ax.axvline(limit, color="r", lw=0.8, ls="--")
        ax.axhline(limit, color="r", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{method}: final error [{unit}]")
        ax.set_ylabel(f"pbvs: final error [{unit}]")
        n_only = int(np.sum((a < limit) & (b >= limit)))
        n_pbvs_only = int(np.sum((b < limit) & (a >= limit)))
        ax.set_title(f"{key.split('_')[1]}: below threshold {method} only {n_only}, pbvs only {n_pbvs_only}", fontsize=9)
    fig.colorbar(sc, ax=axes, label="start rotation [deg]")
    written = save(fig, path)
    plt.close(fig)
    return written


def _read_csv(path: Path) -> list[dict]:
    def value(text: str):
        if text in ("True", "False"):
            return text == "True"
        if text == "":
            return math.nan  # a time to converge of a run that did not converge
        try:
            return float(text)
        except ValueError:
            return text

    with path.open(newline="") as f:
        return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(f)]


# ------------------------------------------------------------------------------ success rates
def _success_rates(metrics: dict, out_dir: Path) -> list[Path]:
    plt = pyplot()
    methods = metrics["methods"]
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(12, 3.4), gridspec_kw={"width_ratios": [1, 1.6, 1]})
    plot_success_rates(a, {m: v["success_rate"] for m, v in methods.items()}, metrics.get("n_trials"), title="all trials")
    width = 0.8 / len(methods)
    for j, (m, v) in enumerate(methods.items()):
        rates = [100.0 * v["success_rate_by_axis"].get(ax, math.nan) for ax in AXES]
        b.bar(np.arange(3) + (j - (len(methods) - 1) / 2) * width, rates, width, color=COLORS[j % len(COLORS)], label=m)
    b.set_xticks(range(3), [f"about {ax}" for ax in AXES])
    b.set_ylim(0, 125)
    b.set_ylabel("success rate [%]")
    b.set_title("by the left-camera axis nearest the rotation axis")
    b.legend(fontsize=7, ncol=len(methods), loc="upper center")
    half = {m: v["success_rate_half_turn_optical_axis"] for m, v in methods.items() if v.get("success_rate_half_turn_optical_axis") is not None}
    n_half = next(iter(methods.values())).get("n_half_turn_optical_axis")
    if half:
        plot_success_rates(c, half, n_half, title="exact 180 deg about the optical axis")
    else:
        c.axis("off")
    fig.suptitle("E2: success (final pose within 1 mm and 0.1 deg) under random calibration errors, general rotations")
    fig.tight_layout()
    return save(fig, out_dir / "success_rates")


# ----------------------------------------------------------------------- by rotation, failures
#: Failure classes (stereo6d.diagnosis.FAILURE_CLASSES) and their colours in the stacked bars.
FAILURE_COLORS = {"local_minimum": "tab:red", "features_lost": "tab:orange", "diverged": "tab:purple", "max_steps": "tab:gray",
                  "invalid_command": "black"}


def _by_rotation(metrics: dict, out_dir: Path) -> list[Path]:
    """Success rate per rotation bin (geodesic start-goal angle) per method, and every method's
    failures by class."""
    plt = pyplot()
    methods = metrics["methods"]
    bins = list(next(iter(methods.values()))["success_rate_by_rotation_deg"])
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4), gridspec_kw={"width_ratios": [1.6, 1]})
    width = 0.8 / len(methods)
    for j, (m, v) in enumerate(methods.items()):
        rates = [100.0 * (v["success_rate_by_rotation_deg"][k] if v["success_rate_by_rotation_deg"][k] is not None else math.nan)
                 for k in bins]
        a.bar(np.arange(len(bins)) + (j - (len(methods) - 1) / 2) * width, rates, width, color=COLORS[j % len(COLORS)], label=m)
    n_bins = next(iter(methods.values())).get("n_by_rotation_deg", {})
    a.set_xticks(range(len(bins)), [f"{k} deg\n(n = {n_bins.get(k, '?')})" for k in bins], fontsize=8)
    a.set_ylim(0, 118)
    a.set_ylabel("success rate [%]")
    a.set_title("by the rotation between start and goal")
    a.legend(fontsize=7, ncol=4, loc="upper center")
    bottom = np.zeros(len(methods))
    for cls, color in FAILURE_COLORS.items():
        counts = np.array([v["failures"].get(cls, 0) for v in methods.values()], float)  # results from before a class existed
        b.bar(range(len(methods)), counts, bottom=bottom, color=color, label=cls.replace("_", " "))
        bottom += counts
    b.set_xticks(range(len(methods)), list(methods), rotation=25, ha="right", fontsize=8)
    b.set_ylabel(f"failed trials (of {metrics.get('n_trials')})")
    b.set_title("failures by class (stereo6d.diagnosis)")
    b.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, out_dir / "success_by_rotation")


def _local_minimum(path: Path, example: dict, out_dir: Path) -> list[Path]:
    """The image trajectories (both cameras) of the example's failed method and of 6D on the same
    trial, with their feature errors and command norms."""
    plt = pyplot()
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    m = example["method"]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8), gridspec_kw={"width_ratios": [1, 1, 1.1]})
    for i, name in enumerate((m, "6d")):
        for j, side in enumerate(("l", "r")):
            # zoomed on the marker (a 640 x 480 image holds it in a small part)
            plot_image_trajectories(axes[i, j], arrays[f"{name}.uv_{side}"], uv_desired=arrays[f"uv_{side}_desired"],
                                    title=f"{name}: {'left' if side == 'l' else 'right'} image")
        ax = axes[i, 2]
        t = arrays[f"{name}.t"]
        ax.semilogy(t, np.maximum(arrays[f"{name}.feature_error_px"], 1e-6), label="feature error [px]")
        ax.semilogy(t, np.maximum(arrays[f"{name}.command_norm"], 1e-12), label="|command| [m/s, rad/s]")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"{name}: error and command")
    fig.suptitle(f"E2: trial {example['trial']} ({example['angle_deg']:.0f} deg between start and goal): "
                 f"{m} comes to rest in a local minimum, 6D converges (circles: start, crosses: goal)")
    fig.tight_layout()
    return save(fig, out_dir / "local_minimum")


def _canonical(canonical: dict, out_dir: Path) -> list[Path]:
    """The canonical tasks: time to converge and largest feature excursion per task and method
    (a cross: not successful)."""
    plt = pyplot()
    tasks = list(canonical)
    methods = list(next(iter(canonical.values())))
    fig, axes = plt.subplots(1, 2, figsize=(14, 0.45 * len(tasks) + 2.2))
    for ax, key, label in ((axes[0], "time_to_converge_s", "time to converge [s]"),
                           (axes[1], "path_length_ratio", "centroid path length / straight line")):
        data = np.array([[canonical[t][m][key] if canonical[t][m]["success"] and canonical[t][m][key] is not None else math.nan
                          for m in methods] for t in tasks], float)
        im = ax.imshow(data, cmap="viridis", aspect="auto")
        for i, t in enumerate(tasks):
            for j, m in enumerate(methods):
                if not canonical[t][m]["success"]:
                    ax.text(j, i, "x", ha="center", va="center", color="tab:red", fontsize=10)
                elif math.isfinite(data[i, j]):
                    ax.text(j, i, f"{data[i, j]:.2f}", ha="center", va="center", color="w", fontsize=7)
        ax.set_xticks(range(len(methods)), methods, rotation=25, ha="right", fontsize=8)
        ax.set_yticks(range(len(tasks)), tasks, fontsize=8)
        ax.set_title(label)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle("E2: canonical tasks (Gans, Hutchinson & Corke), exact rig (x: not successful; blank: no straight line)")
    fig.tight_layout()
    return save(fig, out_dir / "canonical_tasks")


def _pct(v) -> str:
    return "—" if v is None else f"{100.0 * v:.0f}"


def readme_tables(summary: dict) -> str:
    """Markdown of a run's E2 tables: success rate [%] by rotation bin and failures by class per
    method, the canonical tasks (success, time to converge, feature excursion, path ratio), the
    rendered subset."""
    m = summary["metrics"]
    methods = m["methods"]
    bins = list(next(iter(methods.values()))["success_rate_by_rotation_deg"])
    n_bins = next(iter(methods.values())).get("n_by_rotation_deg", {})
    lines = [(f"Success rate [%] by the rotation between start and goal ({m['n_trials']} trials; trials per bin in brackets), "
              "and the failures by class:"), "",
             "| method | all | " + " | ".join(f"{b}° ({n_bins.get(b, '?')})" for b in bins)
             + " | 180° optical axis | local min. | features lost | diverged | max steps |",
             "|---|" + "---|" * (len(bins) + 6)]
    for name, v in methods.items():
        f = v["failures"]
        lines.append(f"| `{name}` | {_pct(v['success_rate'])} | " + " | ".join(_pct(v["success_rate_by_rotation_deg"][b]) for b in bins)
                     + f" | {_pct(v.get('success_rate_half_turn_optical_axis'))} | {f['local_minimum']} | {f['features_lost']} | "
                       f"{f['diverged']} | {f['max_steps']} |")
    canonical = m.get("canonical") or {}
    if canonical:
        names = list(next(iter(canonical.values())))
        lines += ["", ("Canonical tasks (exact rig): time to converge [s] / largest feature excursion from the image centre [px] / "
                       "centroid path over the straight line (✗: not successful):"), "",
                  "| task | " + " | ".join(f"`{n}`" for n in names) + " |", "|---|" + "---|" * len(names)]
        for task, per in canonical.items():
            cells = []
            for n in names:
                r = per[n]
                if not r["success"]:
                    cells.append(f"✗ ({r['failure'] or r['status']})")
                else:
                    ratio = "—" if r["path_length_ratio"] is None else f"{r['path_length_ratio']:.2f}"
                    cells.append(f"{r['time_to_converge_s']:.2f} / {r['feature_excursion_px']:.0f} / {ratio}")
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
    rendered = m.get("rendered") or {}
    if rendered.get("n_trials"):
        th = rendered.get("thresholds")
        which = (f"converged in the image (< {th['feature_px']:g} px) and within {1e3 * th['position_m']:.1f} mm and "
                 f"{th['rotation_deg']:.2f} deg (the marker's resolution), and within the fixed {1e3 * th['fixed_position_m']:g} mm "
                 f"and {th['fixed_rotation_deg']:g} deg") if th else "the final errors within the study's thresholds"
        lines += ["", (f"Rendered subset on the xArm6 ({rendered['n_trials']} trials, rendered images and detection): success [%] "
                       f"with its 95 % interval ({which}), median / largest final position error [mm] and rotation error [deg]:"), "",
                  "| method | success | success, fixed thresholds | position error | rotation error |", "|---|---|---|---|---|"]
        for n, r in rendered["methods"].items():
            ci = r.get("success_ci95")
            fixed = r.get("success_rate_fixed_thresholds")
            cell = _pct(r["success_rate"]) + (f" ({_pct(ci[0])}–{_pct(ci[1])})" if ci else "")
            fixed_cell = (_pct(fixed) + f" ({_pct(r['success_ci95_fixed_thresholds'][0])}–{_pct(r['success_ci95_fixed_thresholds'][1])})"
                          if fixed is not None else "—")
            lines.append(f"| `{n}` | {cell} | {fixed_cell} | {1e3 * r['median_final_position_error_m']:.2f} / "
                         f"{1e3 * r['max_final_position_error_m']:.2f} | {r['median_final_rotation_error_deg']:.2f} / "
                         f"{r['max_final_rotation_error_deg']:.2f} |")
        if all("failures" in r for r in rendered["methods"].values()):
            classes = [c for c in next(iter(rendered["methods"].values()))["failures"]
                       if any(r["failures"][c] for r in rendered["methods"].values())]
            lines += ["", "Failure classes on the arm (trials):", "", "| method | " + " | ".join(c.replace("_", " ") for c in classes)
                      + " | largest error growth [mm] | fastest joint [x its limit] | runs over a speed limit (by > 1 %) | least abs(cos beta_s) |",
                      "|---|" + "---|" * (len(classes) + 4)]

            def cell(r, key, fmt):
                return "—" if r.get(key) is None else format(r[key], fmt)

            for n, r in rendered["methods"].items():
                lines.append(f"| `{n}` | " + " | ".join(str(r["failures"][c]) for c in classes)
                             + f" | {1e3 * r['max_final_error_growth_m']:.1f} | {cell(r, 'max_joint_speed_ratio', '.2f')} | "
                               f"{cell(r, 'n_over_speed_limit', 'd')} | {cell(r, 'min_abs_cos_beta_s', '.2f')} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------- conditioning
def _conditioning(path: Path, out_dir: Path) -> list[Path]:
    plt = pyplot()
    with np.load(path) as z:
        cond_img, cond_stacked, theta_s = z["cond_img"], z["cond_stacked"], z["theta_s"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    labels = ("6D $J_{img}$ (6x6)", "stacked stereo $J_x$ (16x6)")
    plot_condition_histograms(a, {labels[0]: cond_img, labels[1]: cond_stacked}, bins=60)
    a.set_title(f"condition numbers over {len(cond_img)} marker poses in view")
    beta = np.degrees(np.abs(theta_s[:, 1]))
    for j, (label, cond) in enumerate(zip(labels, (cond_img, cond_stacked))):
        b.semilogy(beta, cond, ".", ms=2, alpha=0.4, color=COLORS[j], label=label)
    b.set_xlabel(r"$|\beta_s|$ [deg] (ZYX pitch of the visual frame)")
    b.set_ylabel("condition number")
    b.set_title(r"against the pitch $|\beta_s|$ of the sampled poses")
    b.legend(fontsize=7, markerscale=4)
    b.grid(alpha=0.3)
    fig.tight_layout()
    return save(fig, out_dir / "condition_numbers")


# ---------------------------------------------------------------------------------- outcomes
def _outcomes(rows: dict[str, list[dict]], out_dir: Path) -> list[Path]:
    """Per trial: each method's time to converge and depth excursion against 6D's on the same trial,
    coloured by the initial rotation angle; trials where features left an image ringed in red."""
    plt = pyplot()
    ref = {r["id"]: r for r in rows[REFERENCE]}
    others = [m for m in rows if m != REFERENCE]
    fig, axes = plt.subplots(2, len(others), figsize=(4.6 * len(others), 7.6), squeeze=False)
    scatter = None
    for j, m in enumerate(others):
        pairs = [(ref[r["id"]], r) for r in rows[m] if r["id"] in ref]
        angle = np.array([r["angle_deg"] for _, r in pairs])
        left = np.array([bool(r["features_left_image"]) for _, r in pairs])
        for i, (key, label, scale) in enumerate((("time_to_converge_s", "time to converge [s]", 1.0),
                                                 ("depth_excursion_m", "depth excursion [mm]", 1e3))):
            ax = axes[i, j]
            x = scale * np.array([a[key] for a, _ in pairs], float)
            y = scale * np.array([b[key] for _, b in pairs], float)
            scatter = ax.scatter(x, y, c=angle, cmap="viridis", vmin=0, vmax=180, s=10)
            if left.any():
                ax.scatter(x[left], y[left], s=60, facecolors="none", edgecolors="tab:red", lw=1.2,
                           label=f"features left an image ({int(left.sum())})")
                ax.legend(fontsize=7, loc="upper left")
            finite = np.concatenate([x[np.isfinite(x)], y[np.isfinite(y)]])
            if len(finite):
                lo, hi = finite.min(), finite.max()
                ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
            ax.set_xlabel(f"{REFERENCE}: {label}")
            ax.set_ylabel(f"{m}: {label}")
            ax.grid(alpha=0.3)
        axes[0, j].set_title(f"{m} vs {REFERENCE} ({len(pairs)} trials)")
    fig.colorbar(scatter, ax=axes, label="initial rotation [deg]", shrink=0.6)
    fig.suptitle("E2: per-trial outcomes side by side (dashed: equal)")
    written = save(fig, out_dir / "outcomes_vs_6d")

    fig, axes = plt.subplots(1, len(rows), figsize=(3.4 * len(rows), 3.2), sharey=True, squeeze=False)
    for j, (m, rs) in enumerate(rows.items()):
        ax = axes[0, j]
        for k, axis in enumerate(AXES):
            sel = [r for r in rs if r["axis"] == axis]
            ax.plot([r["angle_deg"] for r in sel], [1e3 * r["depth_excursion_m"] for r in sel], "o", ms=3,
                    color=COLORS[k], alpha=0.6, label=f"about {axis}")
        ax.set_title(m)
        ax.set_xlabel("initial rotation [deg]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("depth excursion [mm]")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return written + save(fig, out_dir / "depth_excursion_vs_rotation")


# --------------------------------------------------------------------------------- 6D vs PBVS
def _paths(path: Path, paths: dict, out_dir: Path) -> list[Path]:
    plt = pyplot()
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    trials = paths["trials"]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    for i, (tid, rec) in enumerate(trials.items()):
        color = COLORS[i % len(COLORS)]
        label = f"{tid}: {rec['angle_deg']:.0f} deg about {rec['axis']}"
        # (a) centroid paths: 6D line, PBVS markers, depth (distance along the camera's view) vs time
        c6, cp = arrays[f"{tid}.calibrated.6d.c_b"], arrays[f"{tid}.calibrated.pbvs.c_b"]
        c0, t = arrays[f"{tid}.c_b_desired"], arrays[f"{tid}.calibrated.t"]
        axes[0, 0].plot(t, 1e3 * np.linalg.norm(c6 - c0, axis=1), "-", color=color, label=label)
        axes[0, 0].plot(t[::25], 1e3 * np.linalg.norm(cp - c0, axis=1)[::25], "o", ms=4, mfc="none", color=color)
        for cal, style in (("calibrated", "-"), ("miscalibrated", "--")):
            t = arrays[f"{tid}.{cal}.t"]
            # while both run: afterwards the one still running moves by its residual error
            n = int(arrays[f"{tid}.{cal}.n_common"])
            d = np.maximum(arrays[f"{tid}.{cal}.centroid_distance_m"][:n], 1e-18)
            axes[0, 1].semilogy(t[:n], d, style, color=color, lw=1.0)
            axes[0, 2].plot(t, arrays[f"{tid}.{cal}.angle_between_deg"], style, color=color, lw=1.0)
        # (b) rotation paths against the geodesic
        for j, cal in enumerate(("calibrated", "miscalibrated")):
            t = arrays[f"{tid}.{cal}.t"]
            for m, style in (("6d", "-"), ("pbvs", ":")):
                axes[1, j].plot(t, arrays[f"{tid}.{cal}.{m}.geodesic_deviation_deg"], style, color=color, lw=1.3)
    axes[0, 0].set_ylabel("centroid distance to goal [mm]")
    axes[0, 0].set_title("(a) centroid paths: 6d (line), pbvs (circles), exact rig")
    axes[0, 0].legend(fontsize=7)
    axes[0, 1].set_ylabel("|c_6d - c_pbvs| [m] (floored at 1e-18)")
    axes[0, 1].set_title("(a) 6d-pbvs centroid distance while both run\n(solid: exact rig, dashed: drawn calibration errors)")
    axes[0, 2].set_ylabel("angle between the two orientations [deg]")
    axes[0, 2].set_title("(b) 6d-pbvs orientation difference")
    for j, cal in enumerate(("exact rig", "drawn calibration errors")):
        axes[1, j].set_ylabel("angle from the geodesic [deg]")
        axes[1, j].set_title(f"(b) rotation path off the geodesic, {cal}\n(6d solid, pbvs dotted)")
    for ax in axes.flat:
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    _model_panel(axes[1, 2], paths["summary"]["model"])
    fig.suptitle("E2: 6D against stereo PBVS on the same trials")
    fig.tight_layout()
    return save(fig, out_dir / "sixd_vs_pbvs")


def _model_panel(ax, model: dict) -> None:
    """(c) the largest final position error per marker model and goal kind (log scale)."""
    goals = (("taught_miscalibrated", "goal taught, drawn calibration"), ("metric_calibrated", "metric goal, exact rig"),
             ("metric_miscalibrated", "metric goal, drawn calibration"))
    names = list(model)
    width = 0.8 / len(goals)
    for j, (goal, label) in enumerate(goals):
        x = [i for i, n in enumerate(names) if goal in model[n]]
        y = [1e3 * model[names[i]][goal]["max_final_position_error_m"] for i in x]
        bars = ax.bar(np.array(x) + (j - 1) * width, y, width, color=COLORS[j + 4], label=label)
        for b, n in zip(bars, x):
            rot = model[names[n]][goal]["max_final_rotation_error_deg"]
            ax.text(b.get_x() + b.get_width() / 2, b.get_height() * 1.3, f"{rot:.2g}°", ha="center", fontsize=6, rotation=90)
    ax.set_yscale("log")
    top = max(model[n][g]["max_final_position_error_m"] for n in names for g in model[n])
    ax.set_ylim(top=1e3 * top * 300)
    ax.set_xticks(range(len(names)), names, rotation=25, ha="right", fontsize=7)
    ax.set_ylabel("largest final position error [mm]\n(labels: rotation error)")
    ax.set_title("(c) marker model given to PBVS (6D uses none)")
    ax.axhline(1.0, color="k", lw=0.6, ls="--")
    ax.legend(fontsize=6, loc="upper right")
    ax.set_xlabel("")


if __name__ == "__main__":
    import json
    import sys

    print(readme_tables(json.loads((Path(sys.argv[1]) / "summary.json").read_text())), end="")
