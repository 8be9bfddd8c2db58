"""Figures of E6 (unknown payload, chattering), from saved results only.

``e6_payload``: tracking errors over time (log) of the adaptive and the non-adaptive law with the
unknown payload, ``|Theta_hat|`` and joint torques. ``e6_chattering``: joint torques of this law and
the first-order sign law, and their power spectra with the ``f_min`` line.
"""

from __future__ import annotations

from pathlib import Path

from paper_figures.common import COLORS, load_results, pyplot, save, traces
from stereo6d.metrics import torque_spectrum, visual_error_norms

LABELS = {"adaptive": "adaptive 2nd-order SMC", "non_adaptive": "non-adaptive", "first_order": "1st-order sign SMC"}


def make_figures(results_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """``e6_payload`` and ``e6_chattering`` (PNG + PDF) in ``out_dir``."""
    plt = pyplot()
    summary, config = load_results(results_dir)
    runs = traces(results_dir)
    metrics = summary.get("metrics", {})
    files: list[Path] = []
    payload = {k.removeprefix("payload_"): v for k, v in runs.items() if k.startswith("payload_")}
    if payload:
        fig, axes = plt.subplots(1, 4, figsize=(17, 3.8), layout="constrained")
        for i, (name, tr) in enumerate(sorted(payload.items())):
            t, e_px, e_deg = visual_error_norms(tr)
            rms = metrics.get("payload", {}).get(name, {}).get("rms_tracking_error_px", float("nan"))
            axes[0].semilogy(t, e_px, color=COLORS[i], label=f"{LABELS.get(name, name)} (RMS {rms:.0f} px)")
            axes[1].semilogy(t, e_deg, color=COLORS[i], label=LABELS.get(name, name))
            axes[2].plot(t, tr["theta_hat_norm"], color=COLORS[i], label=LABELS.get(name, name))
            axes[3].plot(t, tr["tau"][:, 1], color=COLORS[i], lw=1.0, label=f"{LABELS.get(name, name)}, joint 2")
        axes[0].set_ylabel("visual position error [px]")
        axes[1].set_ylabel("largest visual angle error [deg]")
        axes[2].set_ylabel("$|\\hat\\Theta|$")
        axes[3].set_ylabel("torque [N m]")
        reduction = metrics.get("payload", {}).get("payload_rms_reduction", float("nan"))
        axes[0].set_title(f"unknown payload: RMS reduced by {100 * reduction:.0f} %")
        for ax in axes:
            ax.set_xlabel("t [s]")
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3, which="both")
        files += save(fig, Path(out_dir) / "e6_payload")
    chat = {k.removeprefix("chattering_"): v for k, v in runs.items() if k.startswith("chattering_")}
    if chat:
        section = config.get("chattering", {})
        t_from, f_min = float(section.get("t_from_s", 1.0)), float(section.get("f_min_hz", 20.0))
        fig, axes = plt.subplots(1, 3, figsize=(15, 3.8), layout="constrained")
        for i, (name, tr) in enumerate(sorted(chat.items())):
            label = LABELS.get(name, name)
            # the smooth law drawn over the chattering one
            z = 3 if name == "adaptive" else 2
            axes[0].plot(tr["t"], tr["tau"][:, 4], color=COLORS[i], lw=0.8, zorder=z, label=f"{label}, joint 5")
            axes[1].plot(tr["t"], tr["tau"][:, 1], color=COLORS[i], lw=0.8, zorder=z, label=f"{label}, joint 2")
            f, power = torque_spectrum(tr["t"], tr["tau"], t_from)
            axes[2].semilogy(f[1:], power[1:], color=COLORS[i], lw=0.8, label=label)
        axes[2].axvline(f_min, color="k", ls="--", lw=0.8, label=f"{f_min:g} Hz")
        ratio = metrics.get("chattering", {}).get("torque_hf_energy_ratio", float("nan"))
        axes[2].set_title(f"torque power after {t_from:g} s; > {f_min:g} Hz ratio {ratio:.3g}")
        axes[2].set_xlabel("f [Hz]")
        axes[2].set_ylabel("$\\sum_j |FFT(\\tau_j)|^2$ [(N m)$^2$]")
        for ax in axes[:2]:
            ax.set_xlabel("t [s]")
            ax.set_ylabel("torque [N m]")
        for ax in axes:
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3, which="both")
        files += save(fig, Path(out_dir) / "e6_chattering")
    return files
