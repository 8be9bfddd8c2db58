"""One target-tracking case on the PyBullet scene, as E4 (moving targets) and E5 (the rig moved by
hand) run it, and the config sections both studies share (:data:`TRACKING_SECTIONS`).

A case: the target moves along a scripted path (:func:`sim.scene.target_motion`), the task (the
end-effector's pose relative to the target, taught from the image pair of the start pose shifted by
``task.shift_m``) is tracked by :class:`stereo6d.target_tracking.TargetTracker` feeding the
torque-level sliding-mode law, optionally with frames dropped (:class:`stereo6d.faults.DropFrames`).
Metrics over ``[t_motion + settle_s, end]`` (:func:`run_tracking_case`): the 6D visual error between
``W_s`` and ``W_sd`` (px, deg), the ground-truth error of ``T_target_ee`` (mm, deg), the lag of the
end-effector behind its desired ground-truth position (s), and the same visual error without
detection errors (``true_*``: the exact projections of the true poses through the true rig, measured
with the controller's nominal visual space, :func:`stereo6d.target_tracking.true_task_errors`).
"""

from __future__ import annotations

import math

import numpy as np

from stereo6d import runner, schema, se3
from stereo6d.control.sliding_mode import GAINS_TABLE, SlidingModeController, SlidingModeGains, gains_with_overrides
from stereo6d.errors import ConfigError
from stereo6d.estimation import MotionModel, TargetFilterConfig
from stereo6d.experiment import GroundTruthLog, Progress, ResultsDir, named_tables
from stereo6d.faults import DropFrames, FaultyPlant
from stereo6d.metrics import rms
from stereo6d.runner import LoopSettings
from stereo6d.target_tracking import (
    TargetTracker,
    TrackingController,
    estimate_lag,
    frame_samples,
    relative_pose_errors,
    true_task_errors,
)
from stereo6d.visual_space import VisualSpace

from sim.plant import MAX_SUPERSAMPLING, default_T_b_target
from sim.scene import TARGET_MOTIONS, TARGETS, target_motion, tracking_plant
from sim.world import MARKERS

#: The sections of the target-tracking studies (E5 adds its own): ``scene`` (rates, length, the
#: rendered scene of :func:`sim.scene.tracking_plant`, ``only`` the cases to run), ``task``,
#: ``filter`` (:func:`filter_config`), ``targets`` (:data:`sim.scene.TARGET_MOTIONS`), ``gains``
#: (overrides of :class:`~stereo6d.control.sliding_mode.SlidingModeGains` for every case) and
#: ``cases`` (each with its own ``gains``).
TRACKING_SECTIONS = {
    "scene": schema.obj(
        {
            "control_period_s": schema.number(gt=0),
            "vision_period_s": schema.number(gt=0),
            "duration_s": schema.number(gt=0),
            "t_motion_s": schema.number(ge=0),
            "settle_s": schema.number(ge=0),
            "baseline_m": schema.number(gt=0, default=0.12),
            "supersampling": schema.integer(ge=1, le=MAX_SUPERSAMPLING, default=1),
            # half the side of the target's marker square [m] (sim.world.MarkerDesign's default; the
            # end-effector's marker keeps it)
            "target_half_side_m": schema.number(gt=0, default=0.04),
            # the markers rendered: colour spheres or printed fiducials (sim.world.scene_settings)
            "marker": schema.string(choices=MARKERS, default="spheres"),
            # render only the spheres' boxes of each region (sim.plant.VisionSettings.point_regions)
            "point_regions": schema.boolean(default=False),
            "only": schema.list_of(schema.string(), default=[]),
        },
        checks=(schema.ordered("control_period_s", "vision_period_s"), schema.ordered("t_motion_s", "duration_s", strict=True)),
    ),
    "task": schema.obj({"shift_m": schema.array((3,)), "start_duration_s": schema.number(ge=0)}),
    "filter": schema.obj(
        {
            "model": schema.string(choices=("cv", "ca")),
            "q_px": schema.number(gt=0),
            "q_rad": schema.number(gt=0),
            "pixel_sigma_px": schema.number(gt=0),
            "reset_after_gated": schema.integer(ge=1, default=5, nullable=True),
        }
    ),
    "targets": TARGET_MOTIONS,
    "gains": GAINS_TABLE,
    "cases": named_tables(
        schema.obj(
            {
                "target": schema.string(choices=TARGETS),
                "feedforward": schema.boolean(),
                "drop_probability": schema.number(ge=0, le=1, default=0.0),
                "animate": schema.boolean(default=False),
                "gains": GAINS_TABLE,
            }
        )
    ),
}


def filter_config(section: dict) -> TargetFilterConfig:
    """The target filter of a validated ``[filter]`` section."""
    model = MotionModel.CONSTANT_ACCELERATION if section["model"] == "ca" else MotionModel.CONSTANT_VELOCITY
    reset = section.get("reset_after_gated", TargetFilterConfig.reset_after_gated)
    return TargetFilterConfig(model=model, q_px=float(section["q_px"]), q_rad=float(section["q_rad"]), reset_after_gated=reset)


def case_gains(config: dict, case: dict | None = None) -> SlidingModeGains:
    """The library's gains with the study's ``[gains]`` overrides on top, then the case's own
    ``gains`` table (e.g. ``rate_source = "measured"``)."""
    return gains_with_overrides({**config.get("gains", {}), **(case or {}).get("gains", {})})


def selected_cases(config: dict) -> dict:
    """The ``[cases]`` tables named in ``scene.only`` (all when empty)."""
    cases = config["cases"]
    only = list(config["scene"].get("only", []))
    unknown = sorted(set(only) - set(cases))
    if unknown:
        raise ConfigError(f"scene.only: expected names of [cases] tables {sorted(cases)}, got unknown cases {unknown}")
    return {k: v for k, v in cases.items() if not only or k in only}


def validate_tracking_config(config: dict) -> None:
    """Cross-section checks the schema cannot express: ``scene.only`` names cases; the study's gains
    with every case's on top build (selected or not: the whole file is valid)."""
    selected_cases(config)
    for case in config["cases"].values():
        case_gains(config, case)


def run_tracking_case(name: str, case: dict, config: dict, out: ResultsDir, rng: np.random.Generator,
                      progress: Progress, rig_motion=None, on_frame=None) -> tuple[dict, dict]:
    """One closed-loop case (module docstring); saves ``traces/<name>.npz`` and returns (metrics,
    trace). ``rig_motion``: the rig's motion (:func:`sim.scene.hand_move`), none for a still rig;
    ``on_frame(plant)`` is called at each fresh vision frame."""
    scene, task, flt = config["scene"], config["task"], config["filter"]
    dt, duration = float(scene["control_period_s"]), float(scene["duration_s"])
    t_motion = float(scene["t_motion_s"])
    motion = target_motion(case["target"], config["targets"], default_T_b_target(), t_motion, rng)
    raw = tracking_plant(scene, motion, rig_motion)
    plant = raw
    if float(case.get("drop_probability", 0.0)) > 0:
        plant = FaultyPlant(raw, [DropFrames(probability=float(case["drop_probability"]))], rng)
    logged = GroundTruthLog(plant)
    space = VisualSpace(raw.rig)
    T_b_ee0 = raw.true_pose()
    T_b_ee_desired = se3.make_T(T_b_ee0[:3, :3], T_b_ee0[:3, 3] + np.asarray(task["shift_m"], float))
    desired_obs = raw.features_at(T_b_ee_desired)
    tracker = TargetTracker.teach_by_showing(space, desired_obs, filter_config=filter_config(flt),
                                             feedforward=bool(case["feedforward"]),
                                             start_duration=float(task["start_duration_s"]),
                                             pixel_sigma_px=float(flt["pixel_sigma_px"]))
    law = SlidingModeController(raw.dynamics, space, raw.T_b_cl[:3, :3], tracker, gains=case_gains(config, case),
                                marker_points=raw.P_ee)
    settings = LoopSettings(dt, int(round(duration / dt)), vision_period=float(scene["vision_period_s"]),
                            feature_tolerance_px=None, on_features_lost="continue")
    with progress.bar(settings.max_steps, name) as bar:
        def on_step(k, record):
            bar.update(1)
            if on_frame is not None and record.get("fresh_frame"):
                on_frame(raw)
        result = runner.run(logged, TrackingController(law, tracker), settings, on_step=on_step)
    T_target_ee_desired = se3.inv(default_T_b_target()) @ T_b_ee_desired
    tr = result.trace
    t_f, e_px = frame_samples(tr, "tracking_error_px")
    rows = np.searchsorted(tr["t"], t_f - 1e-9)  # the step at each frame's capture time
    true_px, true_rad = true_task_errors(space, tracker.offset, raw.rig, tr["T_b_cl"][rows], tr["T_b_ee"][rows],
                                         tr["T_b_target"][rows], raw.P_ee, raw.P_target)
    outcome = out.save_run(name, result, extra={
        "true_frame_t": t_f,
        "true_tracking_error_px": true_px,
        "true_tracking_error_deg": np.degrees(true_rad),
        "uv_desired": np.stack([v.uv for v in desired_obs.views]),
        "image_size": np.array([[c.width, c.height] for c in (raw.rig.left, raw.rig.right)]),
        "T_target_ee_desired": T_target_ee_desired,
        "R_b_cl_assumed": raw.T_b_cl[:3, :3] if rig_motion is None else rig_motion(0.0)[:3, :3],
        "R_V_cl": space.frame.R_V_cl,
    })
    raw.close()
    window_from = t_motion + float(scene["settle_s"])
    # a line target stops at its end: the stop is a new transient, not tracking
    window_to = t_motion + float(config["targets"]["line_duration_s"]) if case["target"] == "line" else math.inf
    _, e_deg = frame_samples(tr, "tracking_error_deg")
    keep = (t_f >= window_from) & (t_f <= window_to) & np.isfinite(e_px)
    dp, dr = relative_pose_errors(tr["T_b_target"], tr["T_b_ee"], T_target_ee_desired)
    t = tr["t"]
    w = (t >= window_from) & (t <= window_to)
    p_desired = np.einsum("tij,j->ti", tr["T_b_target"], np.append(T_target_ee_desired[:3, 3], 1.0))[:, :3]
    moving = case["target"] != "static"
    metrics = {
        **outcome,
        "rms_tracking_error_px": rms(e_px[keep]),
        "rms_tracking_error_deg": rms(e_deg[keep]),
        "max_tracking_error_px": float(np.max(e_px[keep])),
        "true_rms_tracking_error_px": rms(true_px[keep]),
        "true_rms_tracking_error_deg": float(np.degrees(rms(true_rad[keep]))),
        "rms_gt_position_error_mm": 1e3 * rms(dp[w]),
        "rms_gt_rotation_error_deg": float(np.degrees(rms(dr[w]))),
        "lag_s": estimate_lag(t[w], tr["T_b_ee"][w, :3, 3], p_desired[w], max_lag=0.5) if moving else 0.0,
        "frames": int(tracker.n_frames),
        "target_missed": int(tracker.n_missed),
        "target_gated": int(tracker.filter.n_gated),
        "frames_dropped": int(plant.counters.dropped) if isinstance(plant, FaultyPlant) else 0,
    }
    return metrics, tr
