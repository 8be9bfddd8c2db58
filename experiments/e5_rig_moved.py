"""E5: the stereo rig moved by hand mid-task (issue 6.3b, 6.3c): a smooth rotation of the rig about a
point in front of it and a translation over ``rig.duration_s`` (:func:`sim.scene.hand_move`), never
told to the controller, with the target static or moving as in E4
(:func:`sim.tracking_case.run_tracking_case`). The task is relative to the target, so the
end-effector should keep its pose relative to the target (checked on ground truth). Metrics per case
(:func:`stereo6d.metrics.rig_move_metrics` beside E4's): the peak 6D visual error from the start of
the move on, the recovery time after the move ends (error back below ``rig.recovered_px`` for good),
each also without detection errors (``true_*``), the ground-truth peak and final relative-pose
errors, the rig's actual rotation and displacement, and for a law that estimates the rig orientation
(``rig_rotation = "estimated"``) the peak and final error of its estimate. Downscaled rendered frames
of both cameras (every ``animation.every`` frames) go to ``frames.npz`` for the animation.
"""

from __future__ import annotations

import numpy as np

from stereo6d import schema
from stereo6d.experiment import Progress, ResultsDir, load_trace
from stereo6d.metrics import rig_move_metrics

from sim.scene import HAND_MOVE_KEYS, FrameGrabber, hand_move
from sim.tracking_case import TRACKING_SECTIONS, case_gains, run_tracking_case, selected_cases, validate_tracking_config

#: E4's sections plus the rig motion and the animation.
CONFIG_SCHEMA = {
    **TRACKING_SECTIONS,
    "rig": schema.obj({**HAND_MOVE_KEYS, "recovered_px": schema.number(gt=0), "recovery_window_s": schema.number(gt=0)}),
    "animation": schema.obj({"every": schema.integer(ge=1), "width": schema.integer(gt=0, le=4096), "height": schema.integer(gt=0, le=4096)}),
}


def validate_config(config: dict) -> None:
    """Cross-section checks the schema cannot express (:func:`sim.tracking_case.validate_tracking_config`)."""
    validate_tracking_config(config)


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    rig_cfg = config["rig"]
    t_move0 = float(rig_cfg["t_start_s"])
    t_move1 = t_move0 + float(rig_cfg["duration_s"])
    t_late = t_move1 + float(rig_cfg["recovery_window_s"])
    anim = config["animation"]
    for name, case in selected_cases(config).items():
        grab = FrameGrabber(anim["every"], anim["width"], anim["height"]) if case.get("animate", False) else None
        metrics, _ = run_tracking_case(name, case, config, out, rng, progress, rig_motion=hand_move(rig_cfg), on_frame=grab)
        metrics.update(rig_move_metrics(load_trace(out.path(f"traces/{name}.npz")), (t_move0, t_move1), t_late,
                                        float(rig_cfg["recovered_px"]), case_gains(config, case).alpha,
                                        bool(case["feedforward"])))
        out.metrics[name] = metrics
        if grab is not None and grab.left:
            out.write_npz(f"frames_{name}.npz", {"left": np.stack(grab.left), "right": np.stack(grab.right),
                                                 "every": np.array(grab.every), "vision_period_s": np.array(config["scene"]["vision_period_s"])})
    return {"metrics": out.metrics,
            "headline": [f"{n}.{k}" for n in out.metrics for k in ("recovery_time_s", "true_recovery_time_s")],
            "rig_transient_s": [t_move0, t_move1]}
