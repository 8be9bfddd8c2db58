"""E5: the stereo rig moved by hand mid-task (issue 6.3b, 6.3c): a smooth rotation of the rig about a
point in front of it and a translation over ``rig.duration_s``, never told to the controller, with the
target static or moving as in E4. The task is relative to the target, so the end-effector should keep
its pose relative to the target (checked on ground truth). Metrics per case: the peak 6D visual error
from the start of the move on, the recovery time after the move ends (error back below
``rig.recovered_px`` for good), each also without detection errors (``true_*``, see E4), the
ground-truth peak and final relative-pose errors, the rig's actual rotation and displacement, and for a
law that estimates the rig orientation (``rig_rotation = "estimated"``) the peak and final error of its
estimate. Downscaled rendered frames of both cameras (every
``animation.every`` frames) go to ``frames.npz`` for the animation.
"""

from __future__ import annotations

import numpy as np

from experiments.e4_moving_target import CONFIG_SCHEMA as E4_SCHEMA
from experiments.e4_moving_target import _nonzero, controller_gains, run_case, selected_cases, validate_config  # noqa: F401
from stereo6d import schema, se3
from stereo6d.experiment import Progress, ResultsDir
from stereo6d.target_tracking import (
    frame_samples,
    miscalibration_residual,
    recovery_time,
    relative_pose_errors,
)
from stereo6d.visual_space import rig_orientation_errors

#: E4's sections plus the rig motion and the animation (``validate_config`` is E4's, re-exported).
CONFIG_SCHEMA = {
    **E4_SCHEMA,
    "rig": schema.obj(
        {
            "t_start_s": schema.number(ge=0),
            "duration_s": schema.number(gt=0),
            "rotation_deg": schema.number(),
            "rotation_axis_cl": schema.array((3,), checks=(_nonzero,)),
            "pivot_cl_m": schema.array((3,)),
            "translation_cl_m": schema.array((3,)),
            "recovered_px": schema.number(gt=0),
            "recovery_window_s": schema.number(gt=0),
        }
    ),
    "animation": schema.obj({"every": schema.integer(ge=1), "width": schema.integer(gt=0), "height": schema.integer(gt=0)}),
}


def _rig_schedule(rig_cfg: dict):
    """The hand move: rotation axis and translation are given in the left-camera frame of the start
    pose (e.g. a twist about the optical axis while pulling the rig back), turned into base axes."""
    from sim.plant import default_T_b_cl
    from sim.rig_motion import RigMove, RigSchedule

    T_b_cl0 = default_T_b_cl()
    axis_cl = np.asarray(rig_cfg["rotation_axis_cl"], float)
    axis_cl = axis_cl / np.linalg.norm(axis_cl)
    move = RigMove(float(rig_cfg["t_start_s"]), float(rig_cfg["duration_s"]),
                   rotvec_b=np.radians(float(rig_cfg["rotation_deg"])) * (T_b_cl0[:3, :3] @ axis_cl),
                   translation_b=T_b_cl0[:3, :3] @ np.asarray(rig_cfg["translation_cl_m"], float))
    return RigSchedule(T_b_cl0, [move], p_cl_pivot=rig_cfg["pivot_cl_m"])


class FrameGrabber:
    """Keeps every ``every``-th vision frame of both cameras, rendered whole and downscaled to
    ``width x height`` (uint8 RGB)."""

    def __init__(self, every: int, width: int, height: int):
        self.every, self.size = int(every), (int(width), int(height))
        self.k = 0
        self.left: list[np.ndarray] = []
        self.right: list[np.ndarray] = []

    def __call__(self, plant) -> None:
        import cv2

        if self.k % self.every == 0:
            # one sample per pixel: the pictures are downscaled anyway
            ((_, im_l),), ((_, im_r),) = plant.render_stereo(full=True, supersampling=1)
            self.left.append(cv2.resize(np.asarray(im_l, np.uint8), self.size, interpolation=cv2.INTER_AREA))
            self.right.append(cv2.resize(np.asarray(im_r, np.uint8), self.size, interpolation=cv2.INTER_AREA))
        self.k += 1


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    from stereo6d.experiment import load_trace

    rig_cfg = config["rig"]
    t_move0 = float(rig_cfg["t_start_s"])
    t_move1 = t_move0 + float(rig_cfg["duration_s"])
    threshold = float(rig_cfg["recovered_px"])
    t_late = t_move1 + float(rig_cfg["recovery_window_s"])
    anim = config["animation"]
    for name, case in selected_cases(config).items():
        grab = FrameGrabber(anim["every"], anim["width"], anim["height"]) if case.get("animate", False) else None
        metrics, _ = run_case(name, case, config, out, rng, progress, rig_motion=_rig_schedule(rig_cfg), on_frame=grab)
        tr = load_trace(out.path(f"traces/{name}.npz"))
        alpha = controller_gains(config, case).alpha
        t_f, e_px = frame_samples(tr, "tracking_error_px")
        after, late = t_f >= t_move0, t_f >= t_late
        e_true = tr["true_tracking_error_px"]  # at the same frames
        rows = np.asarray(tr["target_new_frame"], bool)
        residual = miscalibration_residual(tr["T_b_cl"][rows, :3, :3], tr["R_b_cl_assumed"], tr["R_V_cl"],
                                           tr["W_task_dot"][rows], alpha, bool(case["feedforward"]))
        dp, dr = relative_pose_errors(tr["T_b_target"], tr["T_b_ee"], tr["T_target_ee_desired"])
        t = tr["t"]
        T0, T1 = tr["T_b_cl"][0], tr["T_b_cl"][-1]
        metrics.update(
            peak_transient_px=float(np.nanmax(e_px[after])),
            recovery_time_s=recovery_time(t_f[after], e_px[after], t_move1, threshold),
            final_tracking_error_px=float(e_px[-1]),
            # after the recovery window: what is left, and what the rig-rotation residual predicts
            rms_late_tracking_error_px=_rms(e_px[late]),
            rms_predicted_residual_px=_rms(residual[late]),
            # the same without detection errors: the end-effector's own error (E4's true_* columns)
            true_peak_transient_px=float(np.nanmax(e_true[after])),
            true_recovery_time_s=recovery_time(t_f[after], e_true[after], t_move1, threshold),
            true_rms_late_tracking_error_px=_rms(e_true[late]),
            peak_gt_position_error_mm=float(1e3 * np.max(dp[t >= t_move0])),
            peak_gt_rotation_error_deg=float(np.degrees(np.max(dr[t >= t_move0]))),
            final_gt_position_error_mm=float(1e3 * dp[-1]),
            final_gt_rotation_error_deg=float(np.degrees(dr[-1])),
            rig_rotation_deg=float(np.degrees(np.linalg.norm(se3.log_so3(T0[:3, :3].T @ T1[:3, :3])))),
            rig_displacement_m=float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])),
        )
        if "R_V_b_hat" in tr:  # how well the law's online estimate followed the rig (rig_rotation = "estimated")
            err = np.degrees(rig_orientation_errors(tr["R_V_cl"], tr["T_b_cl"][:, :3, :3], tr["R_V_b_hat"]))
            metrics.update(peak_rig_estimate_error_deg=float(np.nanmax(err[t >= t_move0])),
                           final_rig_estimate_error_deg=float(err[-1]))
        out.metrics[name] = metrics
        if grab is not None and grab.left:
            out.write_npz(f"frames_{name}.npz", {"left": np.stack(grab.left), "right": np.stack(grab.right),
                                                 "every": np.array(grab.every), "vision_period_s": np.array(config["scene"]["vision_period_s"])})
    return {"metrics": out.metrics,
            "headline": [f"{n}.{k}" for n in out.metrics for k in ("recovery_time_s", "true_recovery_time_s")],
            "rig_transient_s": [t_move0, t_move1]}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(np.square(x)))) if x.size else float("nan")
