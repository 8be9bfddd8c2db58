"""Metrics of closed-loop traces that several studies use: error norms, convergence rates, RMS
errors, recovery and convergence times, torque chattering. Pure functions of arrays (and of the
runner's traces, :class:`stereo6d.runner.RunResult`); a study's summary is built from them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from stereo6d import se3
from stereo6d.runner import RunResult
from stereo6d.target_tracking import frame_samples, miscalibration_residual, recovery_time, relative_pose_errors
from stereo6d.visual_space import rig_orientation_errors


def rms(x: np.ndarray) -> float:
    """Root mean square of the finite entries of ``x`` (any shape, any unit); NaN when there are
    none (an empty window)."""
    return float(np.sqrt(np.nanmean(np.square(x)))) if np.size(x) else float("nan")


def camera_marker_distance(T_true: np.ndarray, P: np.ndarray, T_b_cl: np.ndarray | None) -> np.ndarray:
    """Distance (T,) [m] from the camera to the marker's centroid along a run (its excursion):
    eye-in-hand, ``T_true`` (T, 4, 4) is ``T_target_camera`` and ``P`` (N, 3) [m] the target's points
    in the target frame; eye-to-hand, ``T_true`` is ``T_b_ee``, ``P`` the marker in the end-effector
    frame and ``T_b_cl`` (4, 4) the left camera."""
    c = P.mean(axis=0)
    if T_b_cl is None:
        return np.linalg.norm(T_true[:, :3, 3] - c, axis=1)
    c_b = np.einsum("tij,j->ti", T_true[:, :3, :3], c) + T_true[:, :3, 3]
    return np.linalg.norm(c_b - T_b_cl[:3, 3], axis=1)


def time_to_converge(t: np.ndarray, err: np.ndarray, t_from: float, tol: float) -> float | None:
    """Time [s] after ``t_from`` from which ``err`` (T,) [px] stays below ``tol`` to the end (0 when it
    already does at ``t_from``); None when it is not below at the end. NaN (unmeasured) counts as
    above. It differs from :func:`stereo6d.target_tracking.recovery_time` in two ways: None (not
    inf) when the last sample is above, and samples before ``t_from`` count too (the first sample
    after the last excursion may lie after ``t_from``).

    Parameters
    ----------
    t : (T,) s
    err : (T,) px
    t_from : float, s
    tol : float, px
    """
    above = ~(err < tol)
    if above[-1]:
        return None
    last = np.flatnonzero(above)
    t_ok = t[last[-1] + 1] if len(last) else t[0]
    return max(0.0, float(t_ok) - t_from)


def rig_move_metrics(trace: Mapping[str, np.ndarray], t_move: tuple[float, float], t_late: float,
                     threshold_px: float, alpha: float, feedforward: bool) -> dict[str, float]:
    """How a target-tracking case rode out a move of the rig during ``t_move = (t0, t1)`` [s] (E5).

    From the move's start on: the peak tracking error [px], the recovery time after ``t1`` (error
    back below ``threshold_px`` for good, :func:`stereo6d.target_tracking.recovery_time`), each also
    without detection errors (``true_*``, the trace's ``true_tracking_error_px`` at the frames); the
    RMS error after ``t_late`` and the one the rig-rotation residual predicts
    (:func:`stereo6d.target_tracking.miscalibration_residual` with the law's ``alpha`` [1/s] and
    ``feedforward``); the ground-truth peak and final relative-pose errors; the rig's actual
    rotation and displacement over the run; and, when the law estimated the rig orientation (the
    trace holds ``R_V_b_hat``), the peak and final error of its estimate.

    Parameters
    ----------
    trace : mapping
        A saved trace of :func:`sim.tracking_case.run_tracking_case` (runner columns plus its extras).
    """
    t0, t1 = t_move
    t_f, e_px = frame_samples(trace, "tracking_error_px")
    after, late = t_f >= t0, t_f >= t_late
    e_true = trace["true_tracking_error_px"]  # at the same frames
    rows = np.asarray(trace["target_new_frame"], bool)
    residual = miscalibration_residual(trace["T_b_cl"][rows, :3, :3], trace["R_b_cl_assumed"], trace["R_V_cl"],
                                       trace["W_task_dot"][rows], alpha, feedforward)
    dp, dr = relative_pose_errors(trace["T_b_target"], trace["T_b_ee"], trace["T_target_ee_desired"])
    t = trace["t"]
    T_first, T_last = trace["T_b_cl"][0], trace["T_b_cl"][-1]
    metrics = dict(
        peak_transient_px=float(np.nanmax(e_px[after])),
        recovery_time_s=recovery_time(t_f[after], e_px[after], t1, threshold_px),
        final_tracking_error_px=float(e_px[-1]),
        # after the recovery window: what is left, and what the rig-rotation residual predicts
        rms_late_tracking_error_px=rms(e_px[late]),
        rms_predicted_residual_px=rms(residual[late]),
        # the same without detection errors: the end-effector's own error
        true_peak_transient_px=float(np.nanmax(e_true[after])),
        true_recovery_time_s=recovery_time(t_f[after], e_true[after], t1, threshold_px),
        true_rms_late_tracking_error_px=rms(e_true[late]),
        peak_gt_position_error_mm=float(1e3 * np.max(dp[t >= t0])),
        peak_gt_rotation_error_deg=float(np.degrees(np.max(dr[t >= t0]))),
        final_gt_position_error_mm=float(1e3 * dp[-1]),
        final_gt_rotation_error_deg=float(np.degrees(dr[-1])),
        rig_rotation_deg=float(np.degrees(np.linalg.norm(se3.log_so3(T_first[:3, :3].T @ T_last[:3, :3])))),
        rig_displacement_m=float(np.linalg.norm(T_last[:3, 3] - T_first[:3, 3])),
    )
    if "R_V_b_hat" in trace:
        err = np.degrees(rig_orientation_errors(trace["R_V_cl"], trace["T_b_cl"][:, :3, :3], trace["R_V_b_hat"]))
        metrics.update(peak_rig_estimate_error_deg=float(np.nanmax(err[t >= t0])), final_rig_estimate_error_deg=float(err[-1]))
    return metrics


# ------------------------------------------------------------------- the sliding-mode arm studies
def visual_error_norms(trace: Mapping[str, np.ndarray], true: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``t`` (T,) [s], position error norm (T,) [px] and largest angle error (T,) [deg] of a
    sliding-mode trace: of the measured ``W_s`` (``dW``), or with ``true`` of the exact features of
    the true pose (``W_true - W_sd``, angles wrapped)."""
    if true:
        dW = trace["W_true"] - trace["W_sd"]
        dW[:, 3:] = np.pi - np.remainder(np.pi - dW[:, 3:], 2.0 * np.pi)
    else:
        dW = trace["dW"]
    return trace["t"], np.linalg.norm(dW[:, :3], axis=1), np.degrees(np.abs(dW[:, 3:]).max(axis=1))


def convergence_rate(t: np.ndarray, e: np.ndarray, floor: float) -> float:
    """Slope [1/s] of ``-log e`` fitted (least squares) while ``e`` (T,) falls from 30 % of its
    initial value to ``floor`` (NaN when it never gets there); ``t`` (T,) [s]."""
    ok = np.isfinite(e)
    t, e = t[ok], e[ok]
    if len(e) < 3:
        return float("nan")
    i0 = int(np.argmax(e < 0.3 * e[0]))
    below = np.flatnonzero(e[i0:] < floor)
    i1 = i0 + (int(below[0]) if len(below) else len(e) - 1 - i0)
    if i1 - i0 < 5:
        return float("nan")
    return float(-np.polyfit(t[i0:i1], np.log(e[i0:i1]), 1)[0])


def regulation_metrics(result: RunResult, steady_window_s: float, floor_px: float, floor_deg: float) -> dict[str, float]:
    """Initial, final and steady (mean over the last ``steady_window_s`` [s]) errors of a regulation
    run, measured and true (:func:`visual_error_norms`), the steady mean offsets, the ground-truth
    final and steady errors, the convergence rates down to ``floor_px`` and ``floor_deg``
    (:func:`convergence_rate`) and the fraction of steps with a joint at its torque limit."""
    t, e_px, e_deg = visual_error_norms(result.trace)
    _, true_px, true_deg = visual_error_norms(result.trace, true=True)
    steady = t >= t[-1] - steady_window_s
    dW = result.trace["dW"][steady]
    return {
        "true_final_position_error_px": float(true_px[-1]),
        "true_final_orientation_error_deg": float(true_deg[-1]),
        "true_steady_position_error_px": float(np.nanmean(true_px[steady])),
        "true_steady_orientation_error_deg": float(np.nanmean(true_deg[steady])),
        "steady_mean_position_offset_px": float(np.linalg.norm(np.nanmean(dW[:, :3], axis=0))),
        "steady_mean_orientation_offset_deg": float(np.degrees(np.abs(np.nanmean(dW[:, 3:], axis=0)).max())),
        "initial_position_error_px": float(e_px[0]),
        "initial_orientation_error_deg": float(e_deg[0]),
        "final_position_error_px": float(e_px[-1]),
        "final_orientation_error_deg": float(e_deg[-1]),
        "steady_position_error_px": float(np.nanmean(e_px[steady])),
        "steady_orientation_error_deg": float(np.nanmean(e_deg[steady])),
        "final_position_error_mm": 1e3 * result.final("position_error_m"),
        "final_rotation_error_deg": result.final("rotation_error_deg"),
        "steady_position_error_mm": 1e3 * float(np.nanmean(result.trace["position_error_m"][steady])),
        "steady_rotation_error_deg": float(np.nanmean(result.trace["rotation_error_deg"][steady])),
        "convergence_rate_per_s": convergence_rate(t, e_px, floor_px),
        "convergence_rate_rot_per_s": convergence_rate(t, e_deg, floor_deg),
        "saturated_fraction": float(np.mean(result.trace["saturated"])),
    }


def tracking_metrics(result: RunResult, rms_from_s: float) -> dict[str, float]:
    """RMS (:func:`rms`) of the measured and true errors (:func:`visual_error_norms`) of a tracking
    run after ``rms_from_s`` [s], its largest position error there, and the fraction of steps with a
    joint at its torque limit."""
    t, e_px, e_deg = visual_error_norms(result.trace)
    _, true_px, true_deg = visual_error_norms(result.trace, true=True)
    window = t >= rms_from_s
    return {
        "true_rms_tracking_error_px": rms(true_px[window]),
        "true_rms_tracking_error_deg": rms(true_deg[window]),
        "rms_tracking_error_px": rms(e_px[window]),
        "rms_tracking_error_deg": rms(e_deg[window]),
        "max_tracking_error_px": float(np.nanmax(e_px[window])),
        "saturated_fraction": float(np.mean(result.trace["saturated"])),
    }


def torque_spectrum(t: np.ndarray, tau: np.ndarray, t_from: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided power spectrum of the joint torques ``tau`` (T, n) [N m] after ``t_from`` [s]:
    frequencies (F,) [Hz] and ``|FFT(tau - mean)|^2`` summed over joints (F,) [(N m)^2]; ``t`` (T,)
    uniformly spaced."""
    window = t >= t_from
    x = tau[window]
    dt = float(np.median(np.diff(t)))
    X = np.fft.rfft(x - x.mean(axis=0), axis=0)
    return np.fft.rfftfreq(len(x), dt), (np.abs(X) ** 2).sum(axis=1)


def chattering_metrics(result: RunResult, t_from: float, f_min: float) -> dict[str, float]:
    """The torque energy above ``f_min`` [Hz] after ``t_from`` [s] (:func:`torque_spectrum`), its
    fraction of the total, and the final errors (:func:`visual_error_norms`) of a run."""
    trace = result.trace
    f, power = torque_spectrum(trace["t"], trace["tau"], t_from)
    _, e_px, e_deg = visual_error_norms(trace)
    hf = float(power[f > f_min].sum())
    return {"torque_hf_energy": hf, "torque_hf_fraction": hf / float(power.sum()),
            "final_position_error_px": float(e_px[-1]), "final_orientation_error_deg": float(e_deg[-1])}
