"""E5: the stereo rig moved by hand mid-task (issue 6.3b, 6.3c): a smooth rotation of the rig about a
point in front of it and a translation over ``rig.duration_s``, never told to the controller, with the
target static or moving as in E4. The task is relative to the target, so the end-effector should keep
its pose relative to the target (checked on ground truth). Metrics per case: the peak 6D visual error
from the start of the move on, the recovery time after the move ends (error back below
``rig.recovered_px`` for good), the ground-truth peak and final relative-pose errors, and the rig's
actual rotation and displacement. Downscaled rendered frames of both cameras (every
``animation.every`` frames) go to ``frames.npz`` for the animation.
"""

from __future__ import annotations

import numpy as np

from stereo6d import se3
from stereo6d.experiment import Progress, ResultsDir
from stereo6d.target_tracking import frame_samples, recovery_time, relative_pose_errors

from experiments.e4_moving_target import run_case, selected_cases


def _rig_schedule(rig_cfg: dict):
    from sim.plant import default_T_b_cl
    from sim.rig_motion import RigMove, RigSchedule

    move = RigMove(float(rig_cfg["t_start_s"]), float(rig_cfg["duration_s"]),
                   rotvec_b=np.radians(float(rig_cfg["rotation_deg"])) * np.asarray(rig_cfg["rotation_axis_b"], float),
                   translation_b=np.asarray(rig_cfg["translation_b_m"], float))
    return RigSchedule(default_T_b_cl(), [move], p_cl_pivot=rig_cfg["pivot_cl_m"])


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
            (roi_l, im_l), = plant.render_stereo(full=True)[0]
            (roi_r, im_r), = plant.render_stereo(full=True)[1]
            self.left.append(cv2.resize(np.asarray(im_l, np.uint8), self.size, interpolation=cv2.INTER_AREA))
            self.right.append(cv2.resize(np.asarray(im_r, np.uint8), self.size, interpolation=cv2.INTER_AREA))
        self.k += 1


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    rig_cfg = config["rig"]
    t_move0 = float(rig_cfg["t_start_s"])
    t_move1 = t_move0 + float(rig_cfg["duration_s"])
    threshold = float(rig_cfg["recovered_px"])
    anim = config["animation"]
    for name, case in selected_cases(config).items():
        grab = FrameGrabber(anim["every"], anim["width"], anim["height"]) if case.get("animate", False) else None
        metrics, tr = run_case(name, case, config, out, rng, progress, rig_motion=_rig_schedule(rig_cfg), on_frame=grab)
        t_f, e_px = frame_samples(tr, "tracking_error_px")
        after = t_f >= t_move0
        dp, dr = relative_pose_errors(tr["T_b_target"], tr["T_b_ee"], out_T_desired(out, name))
        t = tr["t"]
        T0, T1 = tr["T_b_cl"][0], tr["T_b_cl"][-1]
        metrics.update(
            peak_transient_px=float(np.nanmax(e_px[after])),
            recovery_time_s=recovery_time(t_f[after], e_px[after], t_move1, threshold),
            final_tracking_error_px=float(e_px[-1]),
            peak_gt_position_error_mm=float(1e3 * np.max(dp[t >= t_move0])),
            peak_gt_rotation_error_deg=float(np.degrees(np.max(dr[t >= t_move0]))),
            final_gt_position_error_mm=float(1e3 * dp[-1]),
            final_gt_rotation_error_deg=float(np.degrees(dr[-1])),
            rig_rotation_deg=float(np.degrees(np.linalg.norm(se3.log_so3(T0[:3, :3].T @ T1[:3, :3])))),
            rig_displacement_m=float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])),
        )
        out.metrics[name] = metrics
        if grab is not None and grab.left:
            out.write_npz(f"frames_{name}.npz", {"left": np.stack(grab.left), "right": np.stack(grab.right),
                                                 "every": np.array(grab.every), "vision_period_s": np.array(config["scene"]["vision_period_s"])})
    return {"metrics": out.metrics, "headline": [f"{n}.recovery_time_s" for n in config["cases"]],
            "rig_transient_s": [t_move0, t_move1]}


def out_T_desired(out: ResultsDir, name: str) -> np.ndarray:
    from stereo6d.experiment import load_trace

    return load_trace(out.path(f"traces/{name}.npz"))["T_target_ee_desired"]
