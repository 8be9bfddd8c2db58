"""Metrics of closed-loop traces that several studies use: error norms, convergence rates, RMS
errors, recovery and convergence times, torque chattering. Pure functions of arrays (and of the
runner's traces, :class:`stereo6d.runner.RunResult`); a study's summary is built from them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from stereo6d import se3
from stereo6d.target_tracking import frame_samples, miscalibration_residual, recovery_time, relative_pose_errors
from stereo6d.visual_space import rig_orientation_errors


def rms(x: np.ndarray) -> float:
    """Root mean square of the finite entries of ``x`` (any shape, any unit); NaN when there are
    none (an empty window)."""
    return float(np.sqrt(np.nanmean(np.square(x)))) if np.size(x) else float("nan")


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
