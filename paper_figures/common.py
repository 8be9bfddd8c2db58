"""Figure building blocks over saved results (never re-simulating), PNG + PDF, matplotlib Agg.

Trace columns these functions understand (written by :meth:`stereo6d.experiment.ResultsDir.save_run`;
a figure skips the panels whose columns a trace lacks):

=====================  ==============  ========================================================
column                 shape           meaning
=====================  ==============  ========================================================
``t``                  (T,) s          time of each control step
``uv``                 (T, V, N, 2)    pixels of the N points in each of the V views
                                       (:class:`stereo6d.experiment.LoggedPlant`)
``uv_desired``         (V, N, 2)       desired pixels (extra array)
``image_size``         (V, 2) px       width, height of each view (extra array)
``feature_error_px``   (T,)            largest point error over the views
``position_error_m``   (T,)            ground-truth position error (plotted in mm)
``rotation_error_deg`` (T,)            ground-truth rotation error
``dW``                 (T, 6)          6D visual error: x_s, y_s, z_s [px], alpha, beta, gamma [rad]
``tau``                (T, n) N m      joint torques
``T_b_cl``             (T, 4, 4)       rig (left camera) pose in the robot base frame
``cond``               (T,)            condition number of the matrix the controller inverted
=====================  ==============  ========================================================
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from stereo6d.experiment import load_trace

#: Colours of the 4 marker points (and of methods, in order).
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray")
VIEW_NAMES = ("left", "right")


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (figures are files, never windows)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save(fig, stem: str | Path) -> list[Path]:
    """Write ``fig`` as ``<stem>.png`` (150 dpi) and ``<stem>.pdf``, close it, return both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    fig.savefig(paths[0], dpi=150, bbox_inches="tight")
    fig.savefig(paths[1], bbox_inches="tight")
    pyplot().close(fig)
    return paths


def load_results(results_dir: str | Path) -> tuple[dict, dict]:
    """``(summary, resolved config)`` of a results folder."""
    root = Path(results_dir)
    summary = json.loads((root / "summary.json").read_text())
    config_path = root / "config.resolved.json"
    config = json.loads(config_path.read_text()) if config_path.exists() else {}
    return summary, config


def traces(results_dir: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Every ``traces/<name>.npz`` of a results folder, by name (sorted)."""
    return {p.stem: load_trace(p) for p in sorted((Path(results_dir) / "traces").glob("*.npz"))}


# ------------------------------------------------------------------------------------ panels
def plot_image_trajectories(ax, uv: np.ndarray, *, uv_desired: np.ndarray | None = None,
                            image_size: Sequence[float] | None = None, title: str = "") -> None:
    """Pixel trajectories of the points in one image, with the image border.

    Parameters
    ----------
    ax : matplotlib Axes
    uv : (T, N, 2) px
        Point ``i`` at step ``k`` is ``uv[k, i]``; NaN rows (lost points) leave gaps.
    uv_desired : (N, 2) px, optional
        Drawn as crosses.
    image_size : (width, height) px, optional
        Border drawn from ``(-0.5, -0.5)`` to ``(width - 0.5, height - 0.5)`` (the pixel-centre
        convention of :class:`stereo6d.camera.PinholeCamera`).
    title : str
    """
    from matplotlib.patches import Rectangle

    uv = np.asarray(uv, float)
    for i in range(uv.shape[1]):
        c = COLORS[i % len(COLORS)]
        ax.plot(uv[:, i, 0], uv[:, i, 1], "-", color=c, lw=1.2)
        ax.plot(uv[0, i, 0], uv[0, i, 1], "o", color=c, ms=5, mfc="none")
        if uv_desired is not None:
            ax.plot(uv_desired[i, 0], uv_desired[i, 1], "x", color=c, ms=8, mew=2)
    if image_size is not None:
        w, h = float(image_size[0]), float(image_size[1])
        ax.add_patch(Rectangle((-0.5, -0.5), w, h, fill=False, ec="k", lw=1.0))
        finite = uv[np.isfinite(uv[..., 0])]
        lo = np.minimum(finite.min(axis=0), [-0.5, -0.5]) if len(finite) else np.array([-0.5, -0.5])
        hi = np.maximum(finite.max(axis=0), [w - 0.5, h - 0.5]) if len(finite) else np.array([w - 0.5, h - 0.5])
        # points far outside carry no information beyond "left the image": cap the view at one image
        # size beyond the border
        lo = np.maximum(lo, [-0.5 - w, -0.5 - h])
        hi = np.minimum(hi, [w - 0.5 + w, h - 0.5 + h])
        pad = 0.03 * (hi - lo)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(hi[1] + pad[1], lo[1] - pad[1])  # image rows grow downwards
    else:
        ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title(title)


def plot_visual_errors(ax_pos, ax_rot, t: np.ndarray, dW: np.ndarray) -> None:
    """The 6D visual error over time: position components [px] on ``ax_pos``, angles [deg] on
    ``ax_rot``.

    Parameters
    ----------
    t : (T,) s
    dW : (T, 6)
        ``(x_s, y_s, z_s)`` [px] and ``(alpha_s, beta_s, gamma_s)`` [rad] errors (method.md §2).
    """
    dW = np.asarray(dW, float)
    for j, name in enumerate(("x_s", "y_s", "z_s")):
        ax_pos.plot(t, dW[:, j], color=COLORS[j], label=f"$\\Delta {name}$")
    for j, name in enumerate(("alpha_s", "beta_s", "gamma_s")):
        ax_rot.plot(t, np.degrees(dW[:, 3 + j]), color=COLORS[j], label=f"$\\Delta\\{name}$")
    ax_pos.set_ylabel("visual position error [px]")
    ax_rot.set_ylabel("visual angle error [deg]")
    for ax in (ax_pos, ax_rot):
        ax.set_xlabel("t [s]")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.legend(fontsize=7, loc="upper right")


def plot_cartesian_errors(ax_pos, ax_rot, t: np.ndarray, position_error_m: np.ndarray,
                          rotation_error_deg: np.ndarray, label: str | None = None, color: str | None = None) -> None:
    """Ground-truth Cartesian errors over time: position [mm] on ``ax_pos``, rotation [deg] on
    ``ax_rot`` (log scale when the error spans decades, as converging runs do).

    Parameters
    ----------
    t : (T,) s
    position_error_m : (T,) m
    rotation_error_deg : (T,) deg
    """
    ax_pos.plot(t, 1e3 * np.asarray(position_error_m, float), label=label, color=color)
    ax_rot.plot(t, np.asarray(rotation_error_deg, float), label=label, color=color)
    ax_pos.set_ylabel("position error [mm]")
    ax_rot.set_ylabel("rotation error [deg]")
    for ax in (ax_pos, ax_rot):
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)


def plot_joint_torques(ax, t: np.ndarray, tau: np.ndarray) -> None:
    """Joint torques over time.

    Parameters
    ----------
    t : (T,) s
    tau : (T, n) N m
    """
    tau = np.asarray(tau, float)
    for j in range(tau.shape[1]):
        ax.plot(t, tau[:, j], color=COLORS[j % len(COLORS)], lw=1.0, label=f"$\\tau_{j + 1}$")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("joint torque [N m]")
    ax.legend(fontsize=7, ncol=3, loc="upper right")


def plot_rig_pose(ax_pos, ax_rot, t: np.ndarray, T_b_cl: np.ndarray,
                  transient: tuple[float, float] | None = None) -> None:
    """The rig (left camera) pose over time relative to its initial pose: displacement [mm] and
    rotation angle [deg] (about any axis), with the transient (the rig moving) shaded.

    Parameters
    ----------
    t : (T,) s
    T_b_cl : (T, 4, 4)
        Left-camera pose in the base frame at each step.
    transient : (t_start, t_end) s, optional
    """
    from scipy.spatial.transform import Rotation

    T_b_cl = np.asarray(T_b_cl, float)
    dp = T_b_cl[:, :3, 3] - T_b_cl[0, :3, 3]
    R_rel = np.einsum("ji,tjk->tik", T_b_cl[0, :3, :3], T_b_cl[:, :3, :3])
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(R_rel).as_rotvec(), axis=1))
    for j, name in enumerate("xyz"):
        ax_pos.plot(t, 1e3 * dp[:, j], color=COLORS[j], label=f"$\\Delta p_{name}$")
    ax_rot.plot(t, angle, color="k", label="rotation angle")
    ax_pos.set_ylabel("rig displacement [mm]")
    ax_rot.set_ylabel("rig rotation [deg]")
    for ax in (ax_pos, ax_rot):
        ax.set_xlabel("t [s]")
        if transient is not None:
            ax.axvspan(*transient, color="0.85", zorder=0, label="rig moving")
        ax.legend(fontsize=7, loc="upper left")


def plot_success_rates(ax, rates: Mapping[str, float], n_trials: int | None = None, title: str = "") -> None:
    """Success-rate bars, one per method, labelled with the percentage.

    Parameters
    ----------
    rates : mapping method -> fraction in [0, 1]
    n_trials : int, optional
        Shown in the axis label.
    """
    names = list(rates)
    values = [100.0 * float(rates[m]) for m in names]
    bars = ax.bar(range(len(names)), values, color=[COLORS[i % len(COLORS)] for i in range(len(names))])
    for b, v in zip(bars, values):
        ax.text(b.get_x() + b.get_width() / 2, v + 1.5, f"{v:.0f}%", ha="center", fontsize=8)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("success rate [%]" + (f" (n = {n_trials})" if n_trials else ""))
    ax.set_title(title)


def plot_condition_histograms(ax, conds: Mapping[str, np.ndarray], bins: int = 40) -> dict[str, np.ndarray]:
    """Histograms of condition numbers (log-spaced bins), one per method.

    Parameters
    ----------
    conds : mapping method -> (M,) condition numbers (non-finite values and values < 1 dropped)

    Returns
    -------
    dict
        Method -> counts per bin (bins,).
    """
    finite = {m: np.asarray(c, float)[np.isfinite(c)] for m, c in conds.items()}
    finite = {m: c[c >= 1.0] for m, c in finite.items() if np.any(c >= 1.0)}
    if not finite:
        return {}
    lo = min(c.min() for c in finite.values())
    hi = max(c.max() for c in finite.values())
    edges = np.logspace(np.log10(lo), np.log10(max(hi, lo * 1.01)), bins + 1)
    counts = {}
    for i, (m, c) in enumerate(finite.items()):
        counts[m] = ax.hist(c, bins=edges, histtype="step", lw=1.5, color=COLORS[i % len(COLORS)], label=m)[0]
    ax.set_xscale("log")
    ax.set_xlabel("condition number")
    ax.set_ylabel("count")
    ax.legend(fontsize=7)
    return counts


def write_animation(frames_l: np.ndarray, frames_r: np.ndarray, path: str | Path, fps: float = 10.0) -> Path:
    """A GIF of the two camera views side by side.

    Parameters
    ----------
    frames_l, frames_r : (T, H, W, 3) uint8
        Rendered left and right images.
    path : str or Path
        Output ``.gif``.
    fps : float
        Frames per second.
    """
    import imageio.v2 as imageio

    frames = np.concatenate([np.asarray(frames_l, np.uint8), np.asarray(frames_r, np.uint8)], axis=2)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
    return path


# ---------------------------------------------------------------------------------- composites
def trace_figure(trace: Mapping[str, np.ndarray], stem: str | Path, title: str = "") -> list[Path]:
    """The standard figure of one run from whatever its trace holds: image trajectories per view,
    6D visual errors, Cartesian errors, joint torques, rig pose. Returns the files written (none
    when the trace has no plottable column)."""
    t = np.asarray(trace.get("t", []), float)
    rows: list[str] = []
    if "uv" in trace and np.ndim(trace["uv"]) == 4:
        rows.append("images")
    if "dW" in trace:
        rows.append("visual")
    if "position_error_m" in trace and "rotation_error_deg" in trace:
        rows.append("cartesian")
    if "tau" in trace:
        rows.append("torques")
    if "T_b_cl" in trace:
        rows.append("rig")
    if not rows or len(t) == 0:
        return []
    plt = pyplot()
    fig, axes = plt.subplots(len(rows), 2, figsize=(9, 3.2 * len(rows)), squeeze=False)
    for r, kind in enumerate(rows):
        a, b = axes[r]
        if kind == "images":
            uv = np.asarray(trace["uv"], float)
            sizes = trace.get("image_size")
            desired = trace.get("uv_desired")
            for v, ax in enumerate((a, b)):
                if v < uv.shape[1]:
                    plot_image_trajectories(ax, uv[:, v], uv_desired=None if desired is None else desired[v],
                                            image_size=None if sizes is None else sizes[v], title=f"{VIEW_NAMES[v]} image")
                else:
                    ax.axis("off")
        elif kind == "visual":
            plot_visual_errors(a, b, t, trace["dW"])
        elif kind == "cartesian":
            plot_cartesian_errors(a, b, t, trace["position_error_m"], trace["rotation_error_deg"])
        elif kind == "torques":
            plot_joint_torques(a, t, trace["tau"])
            b.axis("off")
        else:
            plot_rig_pose(a, b, t, trace["T_b_cl"], transient=_transient(trace))
    fig.suptitle(f"{title} ({trace.get('status', '')})" if title else "")
    fig.tight_layout()
    return save(fig, stem)


def _transient(trace: Mapping[str, np.ndarray]) -> tuple[float, float] | None:
    w = trace.get("rig_transient_s")
    return (float(w[0]), float(w[1])) if w is not None and np.size(w) == 2 else None


def trial_records(results_dir: str | Path, subdir: str = "trials") -> list[dict]:
    """The finished trials of a sweep (``<results>/<subdir>/*.json``), sorted by id."""
    return [json.loads(p.read_text()) for p in sorted((Path(results_dir) / subdir).glob("*.json"))]


def per_method(records: list[dict], key: str) -> dict[str, np.ndarray]:
    """``result.methods[m][key]`` of every trial, per method ``m`` (trials lacking it skipped)."""
    out: dict[str, list[float]] = {}
    for r in records:
        for m, outcome in r["result"].get("methods", {}).items():
            if outcome.get(key) is not None:
                out.setdefault(m, []).append(float(outcome[key]))
    return {m: np.asarray(v) for m, v in out.items()}


def generic_figures(results_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """Figures of any study: :func:`trace_figure` of every saved trace, success-rate bars of
    ``metrics.success_rate``, and condition-number histograms of the trials' per-method
    ``cond_max`` (the largest condition number of each run)."""
    summary, _ = load_results(results_dir)
    out_dir = Path(out_dir)
    plt = pyplot()
    written: list[Path] = []
    for name, trace in traces(results_dir).items():
        written += trace_figure(trace, out_dir / name, title=name)
    rates = summary.get("metrics", {}).get("success_rate")
    if isinstance(rates, Mapping) and rates:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        plot_success_rates(ax, rates, summary["metrics"].get("n_trials"), title=summary.get("name", ""))
        written += save(fig, out_dir / "success_rates")
    conds = per_method(trial_records(results_dir), "cond_max")
    if conds:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        plot_condition_histograms(ax, conds)
        written += save(fig, out_dir / "condition_numbers")
    return written
