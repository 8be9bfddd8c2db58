"""The PyBullet scenes of the studies, built from their config sections: the target-tracking scene
of E4 and E5 (rendered rig, target board and its scripted motion, the rig moved by hand), and the
torque-controlled arm of E3 and E6 (rendered or exact features, an unknown payload, the controller
with a wrong rig orientation). Each section's schema sits beside the function that reads it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stereo6d import schema
from stereo6d.detection import TARGET_COLOURS_RGB, DetectorSettings
from stereo6d.errors import ConfigError
from stereo6d.plants import CommandKind

from sim.plant import PyBulletPlant, VisionSettings, default_rig, default_T_b_cl
from sim.rig_motion import RigMove, RigSchedule
from sim.target_motion import CircleTarget, ConstantVelocityLine, SmoothRandomTarget, StaticTarget
from sim.world import MarkerDesign, WorldSettings


def _nonzero(a: np.ndarray, name: str) -> None:
    if not np.linalg.norm(a) > 0:
        raise ConfigError(f"{name}: expected a non-zero direction, got {a.tolist()}")


# ------------------------------------------------------------------- the target-tracking scene
TARGETS = ("static", "line", "circle", "random")

#: ``[targets]``: the parameters of the scripted target motions (:func:`target_motion`).
TARGET_MOTIONS = schema.obj(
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
)


def target_motion(kind: str, section: dict, T_b_target0: np.ndarray, t_start: float, rng: np.random.Generator):
    """The target's motion ``t -> T_b_target`` (4, 4) of ``kind`` (one of :data:`TARGETS`) with the
    parameters of a validated ``[targets]`` section (:data:`TARGET_MOTIONS`), starting at
    ``t_start`` [s] from ``T_b_target0``; ``rng`` draws the random path."""
    if kind == "static":
        return StaticTarget(T_b_target0)
    if kind == "line":
        direction = np.asarray(section["line_direction_b"], float)
        v = float(section["line_speed_m_s"]) * direction / np.linalg.norm(section["line_direction_b"])
        return ConstantVelocityLine(T_b_target0, v, t_start, float(section["line_duration_s"]))
    if kind == "circle":
        return CircleTarget(T_b_target0, radius_m=float(section["circle_radius_m"]),
                            period_s=float(section["circle_period_s"]), normal_b=(1.0, 0.0, 0.0), t_start=t_start)
    if kind == "random":
        moving = SmoothRandomTarget(T_b_target0, rng, amplitude_m=float(section["random_amplitude_m"]),
                                    amplitude_rad=float(section["random_amplitude_rad"]),
                                    max_frequency_hz=float(section["random_max_frequency_hz"]))
        return lambda t: moving(max(t - t_start, 0.0))
    raise ConfigError(f"target: expected one of {list(TARGETS)}, got {kind!r}")


def tracking_plant(scene: dict, target_motion, rig_motion=None) -> PyBulletPlant:
    """The torque-controlled arm before the default rig (``scene.baseline_m``) and the target board
    (a marker of half side ``scene.target_half_side_m``) moving along ``target_motion``; images with
    ``scene.supersampling`` samples per pixel side (coverage-weighted centroids when > 1); the rig
    moved along ``rig_motion`` (a :class:`sim.rig_motion.RigSchedule`) when given."""
    rig = default_rig(baseline_m=float(scene.get("baseline_m", 0.12)))
    samples = int(scene.get("supersampling", 1))
    # anti-aliased images (several samples per pixel) carry the sub-pixel position in their edges' grey levels
    vision = VisionSettings(supersampling=samples, detector=DetectorSettings(centroid="coverage" if samples > 1 else "moments"))
    half_side = float(scene.get("target_half_side_m", MarkerDesign.half_side_m))
    world = WorldSettings(target_marker=MarkerDesign(TARGET_COLOURS_RGB, half_side_m=half_side))
    return PyBulletPlant(CommandKind.JOINT_TORQUE, rig, rig_motion=rig_motion, target_motion=target_motion, vision=vision,
                         world=world)


#: ``[rig]`` keys of a hand move of the rig (:func:`hand_move`).
HAND_MOVE_KEYS = {
    "t_start_s": schema.number(ge=0),
    "duration_s": schema.number(gt=0),
    "rotation_deg": schema.number(),
    "rotation_axis_cl": schema.array((3,), checks=(_nonzero,)),
    "pivot_cl_m": schema.array((3,)),
    "translation_cl_m": schema.array((3,)),
}


def hand_move(section: dict) -> RigSchedule:
    """The rig moved by hand (keys :data:`HAND_MOVE_KEYS`): a smooth rotation of ``rotation_deg``
    about ``rotation_axis_cl`` through ``pivot_cl_m`` and a translation ``translation_cl_m`` over
    ``[t_start_s, t_start_s + duration_s]``, axes and translation given in the left-camera frame of
    the start pose (e.g. a twist about the optical axis while pulling the rig back), turned into
    base axes."""
    T_b_cl0 = default_T_b_cl()
    axis_cl = np.asarray(section["rotation_axis_cl"], float)
    axis_cl = axis_cl / np.linalg.norm(axis_cl)
    move = RigMove(float(section["t_start_s"]), float(section["duration_s"]),
                   rotvec_b=np.radians(float(section["rotation_deg"])) * (T_b_cl0[:3, :3] @ axis_cl),
                   translation_b=T_b_cl0[:3, :3] @ np.asarray(section["translation_cl_m"], float))
    return RigSchedule(T_b_cl0, [move], p_cl_pivot=section["pivot_cl_m"])


class FrameGrabber:
    """Keeps every ``every``-th vision frame of both cameras, rendered whole and downscaled to
    ``width x height`` (uint8 RGB); call it with the plant at each fresh frame."""

    def __init__(self, every: int, width: int, height: int):
        self.every, self.size = int(every), (int(width), int(height))
        self.k = 0
        self.left: list[np.ndarray] = []
        self.right: list[np.ndarray] = []

    def __call__(self, plant: Any) -> None:
        import cv2

        if self.k % self.every == 0:
            # one sample per pixel: the pictures are downscaled anyway
            ((_, im_l),), ((_, im_r),) = plant.render_stereo(full=True, supersampling=1)
            self.left.append(cv2.resize(np.asarray(im_l, np.uint8), self.size, interpolation=cv2.INTER_AREA))
            self.right.append(cv2.resize(np.asarray(im_r, np.uint8), self.size, interpolation=cv2.INTER_AREA))
        self.k += 1
