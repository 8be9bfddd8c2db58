"""E4: a moving target tracked with and without the Kalman feedforward of ``W_sd_dot`` (issue 6.3a,
6.3d), on the rendered PyBullet scene with the torque-level adaptive sliding-mode law.

Each case: the target moves along a scripted path (a line at constant speed, a circle, a smooth
random path), the task (the end-effector's pose relative to the target, taught from the image pair of
the start pose shifted by ``task.shift_m``) is tracked by :class:`stereo6d.target_tracking.TargetTracker`,
optionally with 30 % of the frames dropped (:class:`stereo6d.faults.DropFrames`). Metrics per case
over ``[t_motion + settle_s, end]``: the 6D visual error between ``W_s`` and ``W_sd`` (px, deg), the
ground-truth error of ``T_target_ee`` (mm, deg), the lag of the end-effector behind its desired
ground-truth position (s), and the same visual error without detection errors (``true_*``: the exact
projections of the true poses through the true rig, measured with the controller's nominal visual
space, :func:`stereo6d.target_tracking.true_task_errors`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stereo6d import schema, se3
from stereo6d.control.sliding_mode import SlidingModeController, SlidingModeGains
from stereo6d.detection import TARGET_COLOURS_RGB, DetectorSettings
from stereo6d.estimation import MotionModel, TargetFilterConfig
from stereo6d.experiment import LoggedPlant, Progress, ResultsDir, named_tables
from stereo6d.errors import ConfigError
from stereo6d.faults import DropFrames, FaultyPlant
from stereo6d.plants import CommandKind
from stereo6d import runner
from stereo6d.runner import LoopSettings
from stereo6d.target_tracking import (TargetTracker, TrackingController, estimate_lag, frame_samples, relative_pose_errors,
                                      true_task_errors)
from stereo6d.visual_space import VisualSpace


@dataclass(frozen=True)
class ConstantVelocityLine:
    """Target translated at constant velocity ``v_b`` (3,) [m/s] during ``[t_start, t_start + duration]``."""

    T_b_target: np.ndarray
    v_b: np.ndarray
    t_start: float
    duration: float

    def __call__(self, t: float) -> np.ndarray:
        s = min(max(t - self.t_start, 0.0), self.duration)
        return se3.make_T(self.T_b_target[:3, :3], self.T_b_target[:3, 3] + s * np.asarray(self.v_b, float))


class GroundTruthLog(LoggedPlant):
    """Adds the true end-effector pose ``T_b_ee`` (4, 4) and the target's pixels ``uv_target``
    (V, N, 2) of the latest frame to the plant's per-step log."""

    def log(self):
        record = super().log()
        record["T_b_ee"] = self.true_pose()
        if self._last is not None and self._last.target_views is not None:
            record["uv_target"] = np.stack([v.uv for v in self._last.target_views])
        return record


def target_motion(kind: str, cfg: dict, T_b_target0: np.ndarray, t_start: float, rng: np.random.Generator):
    from sim.target_motion import CircleTarget, SmoothRandomTarget, StaticTarget

    if kind == "static":
        return StaticTarget(T_b_target0)
    if kind == "line":
        v = float(cfg["line_speed_m_s"]) * np.asarray(cfg["line_direction_b"], float) / np.linalg.norm(cfg["line_direction_b"])
        return ConstantVelocityLine(T_b_target0, v, t_start, float(cfg["line_duration_s"]))
    if kind == "circle":
        return CircleTarget(T_b_target0, radius_m=float(cfg["circle_radius_m"]), period_s=float(cfg["circle_period_s"]),
                            normal_b=(1.0, 0.0, 0.0), t_start=t_start)
    if kind == "random":
        moving = SmoothRandomTarget(T_b_target0, rng, amplitude_m=float(cfg["random_amplitude_m"]),
                                    amplitude_rad=float(cfg["random_amplitude_rad"]),
                                    max_frequency_hz=float(cfg["random_max_frequency_hz"]))
        return lambda t: moving(max(t - t_start, 0.0))
    raise ValueError(f"target kind {kind!r}")


def filter_config(cfg: dict) -> TargetFilterConfig:
    model = MotionModel.CONSTANT_ACCELERATION if cfg["model"] == "ca" else MotionModel.CONSTANT_VELOCITY
    reset = cfg.get("reset_after_gated", TargetFilterConfig.reset_after_gated)
    return TargetFilterConfig(model=model, q_px=float(cfg["q_px"]), q_rad=float(cfg["q_rad"]), reset_after_gated=reset)


_SCALAR_GAINS = {"alpha", "kappa", "gamma", "gamma_rot", "lam", "kd_scale", "gamma_theta",
                 "rate_q_px", "rate_q_rad", "rate_pixel_sigma_px", "rate_tau_s", "rig_tau_s"}
_OTHER_GAINS = {"rate_source", "filtered_pose", "rig_rotation"}  # validated by SlidingModeGains


def controller_gains(config: dict, case: dict | None = None) -> SlidingModeGains:
    """The library's gains with the study's ``[gains]`` overrides (optional table) on top, then the
    case's own ``gains`` table (e.g. ``rate_source = "measured"``)."""
    overrides = {**config.get("gains", {}), **(case or {}).get("gains", {})}
    known = _SCALAR_GAINS | _OTHER_GAINS
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigError(f"gains: unknown keys {unknown}; expected some of {sorted(known)}")
    return SlidingModeGains(**{k: float(v) if k in _SCALAR_GAINS else v for k, v in overrides.items()})


def run_case(name: str, case: dict, config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress,
             rig_motion=None, on_frame=None) -> tuple[dict, dict]:
    """One closed-loop run; returns (metrics, trace)."""
    from sim.plant import PyBulletPlant, VisionSettings, default_rig, default_T_b_target
    from sim.world import MarkerDesign, WorldSettings

    scene, task, flt = config["scene"], config["task"], config["filter"]
    dt, duration = float(scene["control_period_s"]), float(scene["duration_s"])
    t_motion = float(scene["t_motion_s"])
    motion = target_motion(case["target"], config["targets"], default_T_b_target(), t_motion, rng)
    rig = default_rig(baseline_m=float(scene.get("baseline_m", 0.12)))
    samples = int(scene.get("supersampling", 1))
    # anti-aliased images (several samples per pixel) carry the sub-pixel position in their edges' grey levels
    vision = VisionSettings(supersampling=samples, detector=DetectorSettings(centroid="coverage" if samples > 1 else "moments"))
    half_side = float(scene.get("target_half_side_m", MarkerDesign.half_side_m))
    world = WorldSettings(target_marker=MarkerDesign(TARGET_COLOURS_RGB, half_side_m=half_side))
    raw = PyBulletPlant(CommandKind.JOINT_TORQUE, rig, rig_motion=rig_motion, target_motion=motion, vision=vision, world=world)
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
    law = SlidingModeController(raw.dynamics, space, raw.T_b_cl[:3, :3], tracker, gains=controller_gains(config, case),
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
        "rms_tracking_error_px": float(np.sqrt(np.mean(e_px[keep] ** 2))),
        "rms_tracking_error_deg": float(np.sqrt(np.mean(e_deg[keep] ** 2))),
        "max_tracking_error_px": float(np.max(e_px[keep])),
        "true_rms_tracking_error_px": float(np.sqrt(np.nanmean(true_px[keep] ** 2))),
        "true_rms_tracking_error_deg": float(np.degrees(np.sqrt(np.nanmean(true_rad[keep] ** 2)))),
        "rms_gt_position_error_mm": float(1e3 * np.sqrt(np.mean(dp[w] ** 2))),
        "rms_gt_rotation_error_deg": float(np.degrees(np.sqrt(np.mean(dr[w] ** 2)))),
        "lag_s": estimate_lag(t[w], tr["T_b_ee"][w, :3, 3], p_desired[w], max_lag=0.5) if moving else 0.0,
        "frames": int(tracker.n_frames),
        "target_missed": int(tracker.n_missed),
        "target_gated": int(tracker.filter.n_gated),
        "frames_dropped": int(plant.counters.dropped) if isinstance(plant, FaultyPlant) else 0,
    }
    return metrics, tr


def selected_cases(config: dict) -> dict:
    """The ``[cases]`` tables named in ``scene.only`` (all when empty)."""
    cases = config["cases"]
    only = list(config["scene"].get("only", []))
    unknown = sorted(set(only) - set(cases))
    if unknown:
        raise ConfigError(f"scene.only: unknown cases {unknown}; defined: {sorted(cases)}")
    return {k: v for k, v in cases.items() if not only or k in only}


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    for name, case in selected_cases(config).items():
        out.metrics[name], _ = run_case(name, case, config, out, rng, progress)
    m = out.metrics
    derived = {}
    for kind in ("line", "circle", "random"):
        if f"{kind}_ff" in m and f"{kind}_no_ff" in m:
            derived[f"{kind}_ff_error_reduction"] = 1.0 - m[f"{kind}_ff"]["rms_tracking_error_px"] / m[f"{kind}_no_ff"]["rms_tracking_error_px"]
    if "line_ff_drop30" in m and "line_ff" in m:
        derived["drop30_error_ratio"] = m["line_ff_drop30"]["rms_tracking_error_px"] / m["line_ff"]["rms_tracking_error_px"]
    m["derived"] = derived
    return {"metrics": m, "headline": [f"derived.{k}" for k in derived]}


def _nonzero(a, name):
    if not np.linalg.norm(a) > 0:
        raise ConfigError(f"{name}: expected a non-zero direction, got {a.tolist()}")


TARGETS = ("static", "line", "circle", "random")

#: The study's config sections (checked before anything runs; E5 extends it).
CONFIG_SCHEMA = {
    "scene": schema.obj(
        {
            "control_period_s": schema.number(gt=0),
            "vision_period_s": schema.number(gt=0),
            "duration_s": schema.number(gt=0),
            "t_motion_s": schema.number(ge=0),
            "settle_s": schema.number(ge=0),
            "baseline_m": schema.number(gt=0, default=0.12),
            "supersampling": schema.integer(ge=1, default=1),
            # half the side of the target's marker square [m] (sim.world.MarkerDesign's default; the
            # end-effector's marker keeps it)
            "target_half_side_m": schema.number(gt=0, default=0.04),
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
    "targets": schema.obj(
        {
            "line_speed_m_s": schema.number(ge=0),
            "line_direction_b": schema.array((3,), checks=(_nonzero,)),
            "line_duration_s": schema.number(gt=0),
            "circle_radius_m": schema.number(gt=0),
            "circle_period_s": schema.number(gt=0),
            "random_amplitude_m": schema.number(ge=0),
            "random_amplitude_rad": schema.number(ge=0),
            "random_max_frequency_hz": schema.number(gt=0),
        }
    ),
    # SlidingModeGains overrides; validate_config names an unknown gain
    "gains": schema.obj({}, extra=True, default={}),
    "cases": named_tables(
        schema.obj(
            {
                "target": schema.string(choices=TARGETS),
                "feedforward": schema.boolean(),
                "drop_probability": schema.number(ge=0, le=1, default=0.0),
                "animate": schema.boolean(default=False),
                "gains": schema.obj({}, extra=True, default={}),
            }
        )
    ),
}


def validate_config(config: dict) -> None:
    """Cross-section checks the schema cannot express: ``scene.only`` names cases, the gains exist."""
    for case in selected_cases(config).values():
        controller_gains(config, case)
