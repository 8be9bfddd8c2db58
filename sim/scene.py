"""The PyBullet scenes of the studies, built from their config sections: the target-tracking scene
of E4 and E5 (rendered rig, target board and its scripted motion, the rig moved by hand), and the
torque-controlled arm of E3 and E6 (rendered or exact features, an unknown payload, the controller
with a wrong rig orientation). Each section's schema sits beside the function that reads it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stereo6d import runner, schema, se3
from stereo6d.control.sliding_mode import (
    GAINS_TABLE,
    SlidingModeController,
    SlidingModeVariant,
    from_trajectory,
    gains_with_overrides,
)
from stereo6d.detection import DetectorSettings
from stereo6d.errors import ConfigError
from stereo6d.plants import CommandKind, Observation
from stereo6d.trajectories import CircleTrajectory, SmoothStart
from stereo6d.visual_space import VisualSpace

from sim.plant import PyBulletPlant, VisionSettings, default_rig, default_T_b_cl, reused_plant
from sim.rig_motion import RigMove, RigSchedule
from sim.target_motion import CircleTarget, ConstantVelocityLine, SmoothRandomTarget, StaticTarget
from sim.world import MARKERS, MarkerDesign, scene_settings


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


def tracking_plant(scene: dict, target_motion, rig_motion=None, rig=None, *, reused: bool = False) -> PyBulletPlant:
    """The torque-controlled arm before the default rig (``scene.baseline_m``) and the target board
    (a marker of half side ``scene.target_half_side_m``; spheres or fiducials per ``scene.marker``)
    moving along ``target_motion``; images with ``scene.supersampling`` samples per pixel side
    (coverage-weighted centroids when > 1), only the spheres' boxes of each region rendered with
    ``scene.point_regions`` (:class:`sim.plant.VisionSettings`); the rig moved along ``rig_motion`` (a
    :class:`sim.rig_motion.RigSchedule`) when given; ``rig`` the pair instead of the default one (a
    :class:`~stereo6d.stereo.StereoRig`, or a :class:`sim.rig_motion.PairSchedule` whose cameras
    change); ``reused``: the process's plant of this scene, reset (:func:`sim.plant.reused_plant`:
    leave it open), instead of a new one."""
    if rig is None:
        rig = default_rig(baseline_m=float(scene.get("baseline_m", 0.12)))
    samples = int(scene.get("supersampling", 1))
    # anti-aliased images (several samples per pixel) carry the sub-pixel position in their edges' grey levels
    vision = VisionSettings(supersampling=samples, detector=DetectorSettings(centroid="coverage" if samples > 1 else "moments"),
                            point_regions=bool(scene.get("point_regions", False)))
    half_side = float(scene.get("target_half_side_m", MarkerDesign.half_side_m))
    world = scene_settings(str(scene.get("marker", "spheres")), half_side)
    make = reused_plant if reused else PyBulletPlant
    return make(CommandKind.JOINT_TORQUE, rig, rig_motion=rig_motion, target_motion=target_motion, vision=vision, world=world)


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


# ------------------------------------------------------------- the torque-controlled arm (E3, E6)
FEATURES = ("rendered", "exact")

#: ``[loop]`` of the arm studies: the rates [s] and where the features come from
#: (:func:`arm_plant`, :func:`loop_settings`).
ARM_LOOP = schema.obj(
    {
        "control_period_s": schema.number(gt=0),
        "vision_period_s": schema.number(gt=0),
        "latency_frames": schema.integer(ge=0),
        "features": schema.string(choices=FEATURES),
        # the markers rendered: colour spheres or printed fiducials (sim.world.scene_settings)
        "marker": schema.string(choices=MARKERS, default="spheres"),
    },
    checks=(schema.ordered("control_period_s", "vision_period_s"),),
)


def _nonzero_axis(a: np.ndarray, name: str) -> None:
    if not np.linalg.norm(a) > 0:
        raise ConfigError(f"{name}: expected a non-zero axis, got {a.tolist()}")


#: ``[controller]`` of the arm studies (:func:`smc_controller`): the initial parameter estimate, the
#: error of the assumed rig orientation, gain overrides.
ARM_CONTROLLER = schema.obj(
    {
        "theta_scale": schema.number(gt=0),
        "rig_error_deg": schema.number(ge=0, le=180),
        "rig_error_axis": schema.array((3,), checks=(_nonzero_axis,)),
        "gains": GAINS_TABLE,
    }
)


def measured_pose(plant: Any, space: VisualSpace, T_b_ee: np.ndarray) -> np.ndarray:
    """``W_s`` (6,) [px, rad] of the exact features the plant would give at ``T_b_ee`` (4, 4),
    measured in ``space`` (teach by showing)."""
    obs = plant.features_at(T_b_ee)
    return space.pose(obs.views[0].uv, obs.views[1].uv)


class StudyPlant:
    """The PyBullet plant as the arm studies use it: frames rendered and detected, or (``exact``) the
    exact projections of the true marker pose; ``log()`` adds ``W_true`` (6,) [px, rad], the visual
    pose of the exact features of the true pose measured with the nominal ``space`` (the error the
    controller would see without detection noise). Everything else is the wrapped plant's."""

    def __init__(self, plant: PyBulletPlant, exact: bool, space: VisualSpace):
        self._plant = plant
        self._exact = exact
        self._space = space

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    def observe(self) -> Observation:
        return self._plant.features_at(self._plant.true_pose()) if self._exact else self._plant.observe()

    def log(self) -> dict[str, np.ndarray]:
        return {"W_true": measured_pose(self._plant, self._space, self._plant.true_pose())}


def add_payload(plant: PyBulletPlant, payload_kg: float) -> None:
    """Add ``payload_kg`` [kg] to the flange link of the *simulated* arm only (``changeDynamics``:
    mass raised, centre of mass kept, inertia scaled by the mass ratio)."""
    client, body, link = plant.arm.client, plant.arm.body, plant.arm.flange
    mass, _, inertia = client.getDynamicsInfo(body, link)[:3]
    scale = (mass + payload_kg) / mass
    client.changeDynamics(body, link, mass=mass + payload_kg, localInertiaDiagonal=[scale * i for i in inertia])


def arm_plant(loop: dict, *, payload_kg: float = 0.0,
              command_kind: CommandKind = CommandKind.JOINT_TORQUE) -> StudyPlant:
    """The PyBullet plant of the arm studies (default rig, home pose), with ``payload_kg`` [kg] on the
    simulated arm (:func:`add_payload`), exact or rendered features per ``loop.features`` of the
    markers ``loop.marker`` (:func:`sim.world.scene_settings`; a validated :data:`ARM_LOOP` section)."""
    plant = PyBulletPlant(command_kind, world=scene_settings(str(loop.get("marker", "spheres"))))
    if payload_kg > 0.0:
        add_payload(plant, payload_kg)
    features = loop["features"]
    if features not in FEATURES:
        raise ConfigError(f"loop.features: expected one of {FEATURES}, got {features!r}")
    return StudyPlant(plant, features == "exact", VisualSpace(plant.rig))


def trace_extra(loop: dict) -> dict[str, np.ndarray]:
    """Extra trace columns of an arm-study run: ``features_exact`` (whether the features were exact)."""
    return {"features_exact": np.array(loop["features"] == "exact")}


def loop_settings(loop: dict, duration_s: float) -> runner.LoopSettings:
    """The runner's settings of a run of ``duration_s`` [s] at the rates of ``[loop]``; features lost
    are held through (the controller holds the arm)."""
    dt = float(loop["control_period_s"])
    return runner.LoopSettings(control_period=dt, vision_period=float(loop["vision_period_s"]),
                               latency_frames=int(loop["latency_frames"]),
                               max_steps=int(round(duration_s / dt)), feature_tolerance_px=None,
                               on_features_lost="continue")


def assumed_rig_rotation(plant: Any, controller: dict) -> np.ndarray:
    """``R_b_cl`` (3, 3) the controller assumes: the true one rotated by ``controller.rig_error_deg``
    about ``controller.rig_error_axis`` (base axes)."""
    axis = np.asarray(controller["rig_error_axis"], float)
    angle = np.radians(float(controller["rig_error_deg"]))
    return se3.exp_so3(angle * axis / np.linalg.norm(axis)) @ plant.T_b_cl[:3, :3]


def smc_controller(plant: Any, controller: dict, desired,
                   variant: SlidingModeVariant = SlidingModeVariant.ADAPTIVE_SECOND_ORDER,
                   command_kind: CommandKind = CommandKind.JOINT_TORQUE) -> SlidingModeController:
    """The sliding-mode controller of a validated ``[controller]`` section (:data:`ARM_CONTROLLER`):
    nominal rig = the plant's intrinsics and baseline, rig orientation assumed wrong
    (:func:`assumed_rig_rotation`), the plant's own arm model (marker frame included) with
    ``Theta_hat(0) = controller.theta_scale * Theta``, the gains of ``controller.gains``, the plant's
    marker layout."""
    dynamics = plant.dynamics
    theta_hat0 = float(controller["theta_scale"]) * dynamics.theta
    gains = gains_with_overrides(controller.get("gains", {}), "controller.gains", variant=variant)
    return SlidingModeController(dynamics, VisualSpace(plant.rig), assumed_rig_rotation(plant, controller), desired,
                                 gains=gains, theta_hat0=theta_hat0, command_kind=command_kind, marker_points=plant.P_ee)


def circle_schema(**keys: dict) -> dict:
    """Spec of a circle-tracking table (:func:`circle_desired`, :func:`stereo6d.metrics.tracking_metrics`)
    with the extra ``keys``."""
    return schema.obj(
        {
            "duration_s": schema.number(gt=0),
            "radius_m": schema.number(gt=0),
            "frequency_hz": schema.number(gt=0),
            "angle_amplitude_deg": schema.array((3,)),
            "blend_s": schema.number(ge=0),
            "rms_from_s": schema.number(ge=0),
            **keys,
        },
        checks=(schema.ordered("rms_from_s", "duration_s", strict=True),),
    )


def circle_desired(plant: Any, section: dict):
    """The tracking trajectory of a circle-tracking table (:func:`circle_schema`) as a desired
    provider, blended in from the initial measured ``W_s``: a visual circle centred on the initial
    pose (radius ``rho radius_m`` px)."""
    space = VisualSpace(plant.rig)
    W0 = measured_pose(plant, space, plant.true_pose())
    radius_px = space.rho * float(section["radius_m"])
    amplitude = np.radians(np.asarray(section["angle_amplitude_deg"], float))
    f = float(section["frequency_hz"])
    # centre chosen so that the circle passes through the start at phase 0
    circle = CircleTrajectory(W0 - np.r_[radius_px, 0.0, 0.0, 0.0, 0.0, 0.0], radius_px, f, amplitude, f)
    return from_trajectory(SmoothStart(W0, circle, 0.0, float(section["blend_s"])))
