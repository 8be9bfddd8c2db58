"""The PyBullet plant: the simulated arm, markers, target and moving stereo rig behind the library's
plant protocol (:class:`stereo6d.plants.Plant`).

* ``apply(command, dt)`` holds a joint torque (re-applied before every ``stepSimulation`` call:
  PyBullet clears torques after each), a joint-velocity servo target, or an end-effector twist (a
  position-controlled robot: resolved rate ``q_dot = J_R^+ u`` through damped least squares on the
  marker Jacobian, recomputed at every call, fed to the joint-velocity servo), and advances the
  physics by ``dt / physics_dt`` steps, as internal substeps of one call where that is bitwise the
  same (:meth:`sim.world.World.substeps`); the rig schedule and target trajectory are then evaluated at
  the new time.
* ``observe()`` renders both cameras (TinyRenderer) and detects both markers with
  :mod:`stereo6d.detection` (colour spheres) or :mod:`stereo6d.fiducial` (the fiducial scene,
  :func:`sim.world.fiducial_settings`). By default each camera renders only regions of interest around the
  markers' current projections (grown by the sphere's image radius and a margin), through
  off-centre projections whose pixels are exactly those of the full camera (tested), and the
  detected centroids are offset back to full-image pixels. This changes cost, not pixels: the
  scene holds no other marker colour, and a region grows to hold each whole sphere. Each region is
  rendered without the arm's links and the spheres that cannot change its detections
  (``_culling``); with ``vision.point_regions`` only boxes around the spheres are
  (:class:`VisionSettings`).
* Kept from frame to frame (exactly what computing them again gives): what depends only on poses
  that are the same read-only arrays as before (a static rig: ``RigSchedule`` at rest; a static
  target: ``StaticTarget``), i.e. the view matrices and the target's projections and regions, and
  the detections of a region rendered byte for byte as before (``detect_in_regions`` ``memo``).
* ``vision.camera_processes``: each camera is rendered and detected in a process of its own
  (:class:`sim.camera_process.CameraProcess`) with its own copy of the scene, sending back only
  the detections; the two cameras then render at once on two cores. Same detections as full frames
  rendered in process (tested). Costs about 1 s to start (two interpreters importing the stack).
* ``true_pose()`` is ``T_b_ee`` of the marker frame: the forward kinematics (pinocchio, the
  simulated arm's URDF) of the simulated joint positions, which PyBullet reports exactly. PyBullet's
  own link state agrees to its precision (about 1e-7: its quaternions are unit to 1e-7 only; tested).
  The same computation gives the marker Jacobian of the resolved rate at that step. ``log()`` adds the
  rig pose ``T_b_cl`` and the target pose ``T_b_target`` to each trace row.
* ``timing`` (:class:`PlantTiming`) accumulates where the plant's wall time goes, for the benchmarks.
* :meth:`PyBulletPlant.reset` starts a new run on the same world (arm, motors, substeps, rig, target,
  markers, caches), bit for bit the run of a new plant (tested); :func:`reused_plant` keeps one plant
  per scene in a process, so that a sweep worker builds its world, models and detector once.
"""

from __future__ import annotations

import functools
import os
import pickle
import time as _time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import pinocchio as pin

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import all_finite, as_array
from stereo6d.detection import DetectorSettings
from stereo6d.dynamics import load_arm
from stereo6d.errors import ConfigError
from stereo6d.linalg import dls_solve
from stereo6d.plants import CommandKind, JointState, Observation, View
from stereo6d.stereo import StereoRig

from sim.camera_process import CameraProcess, detect_in_regions, make_detector
from sim.render import (NEAR_M, Lighting, Roi, box_within, render_parts, render_view, roi_around, sphere_image_bounds,
                        view_from_T_w_c)
from sim.rig_motion import RigSchedule
from sim.target_motion import StaticTarget
from sim.world import MarkerDesign, World, WorldSettings

#: Fixed cost of one rendering call expressed in pixels of region (TinyRenderer with the low-poly arm:
#: about 1 ms a call whatever its size, and ~60 ns a pixel in an empty region, several times more
#: where the arm's triangles cover it). Two regions are merged when the union costs less.
ROI_CALL_COST_PX = 16000

#: Damping [m] of the resolved-rate inverse (EE_TWIST): negligible away from singularities.
RESOLVED_RATE_DAMPING = 1e-3

_FLOAT = np.dtype(float)

#: Joint configuration [rad] with the marker 0.45 m in front of the base at 0.35 m height, facing +x.
Q_HOME = np.array([0.0, -0.2137, -0.7542, -np.pi, 0.6029, 0.0])


#: Samples per pixel side at most: the rendered image grows with its square (at 8, a 640 x 480
#: camera renders 5120 x 3840 pixels, 79 MB a channel set), and beyond it a typo exhausts memory.
MAX_SUPERSAMPLING = 8


@dataclass(frozen=True)
class VisionSettings:
    """Rendering and detection.

    Attributes
    ----------
    use_roi : bool
        Render regions of interest (pixel-exact) instead of full frames.
    roi_margin_px : float, px
        Added around each sphere's projected disc.
    cull_arm_links : bool
        Leave out of each region's rendering the arm's links that cannot change its detections
        (:meth:`PyBulletPlant.observe`; with ``WorldSettings.low_poly_visuals`` only).
    cull_boards : bool
        With ``cull_arm_links`` and one sample per pixel: leave a sphere marker's board out of a
        camera's renderings when it can hide no sphere of either marker (the camera and every other
        sphere on the spheres' side of its plane). Only board pixels change then (board grey to what
        lies behind it, never a marker colour), so the detections stay bit for bit (tested); with
        more samples the board's grey enters the spheres' anti-aliased edges, and it is kept.
        Measured over 3 E2 trials (point regions): 13 % of their CPU.
    camera_processes : bool
        Render and detect each camera in a process of its own (see the module docstring); read once,
        when the plant is made. Measured on 2 cores shared with other jobs (load average 0.6-1.3),
        the rendered loop of :func:`rendered_loop_timing` ran 1.4-2.4x real time this way against
        1.83-1.87x in process, and the processes take ~1 s to start: off by default.
    detector : DetectorSettings
    lighting : Lighting
    supersampling : int
        Samples per pixel side (:mod:`sim.render`): 1 renders each pixel once; ``s > 1`` renders
        ``s^2`` samples per pixel and averages them to the camera's pixels (anti-aliased edges; use
        with ``DetectorSettings(centroid="coverage")``). Measured on the default scene: the
        noise of ``z_s`` over sub-millimetre end-effector poses fell from 2.7 px (1, moments) to
        0.52 px (2, coverage); rendering a stereo pair costs about 2.7x as much at 2.
    point_regions : bool
        Sphere markers only: render of each region only a box around each sphere's image (its exact
        bounds, :func:`sim.render.sphere_image_bounds`, grown by ``roi_margin_px``), the rest left
        as background (:func:`sim.render.render_parts`). The detector reads only the spheres'
        pixels and those within its coverage reach of them (:mod:`stereo6d.detection`), all inside
        the boxes, so what changes is cost, and the renderer's rounding: a box's pixels are those of
        the whole region but for about one pixel in a hundred boxes, one grey level off (off-centre
        projections of other sizes round TinyRenderer's arithmetic differently), and a link behind
        a box's spheres (their own depths, not the whole marker's) is left out of it. Measured over
        the frames of an E2 trial (1 sample) and of E8 runs (2 x 2): at 1 sample 3,518 of 3,520 views
        detected bit for bit (the others within 0.04 px: one edge pixel), at 2 x 2 1,116 of 1,320
        (the others within 4e-4 px); ``observe()`` 1.6x and 3.5x cheaper (CPU, alternated frame by
        frame). Off by default; E2 and E8 set it (E3-E6 compare markers, fiducials included, and render
        whole regions).
    """

    use_roi: bool = True
    roi_margin_px: float = 4.0
    cull_arm_links: bool = True
    cull_boards: bool = True
    camera_processes: bool = False
    detector: DetectorSettings = field(default_factory=DetectorSettings)
    lighting: Lighting = field(default_factory=Lighting)
    supersampling: int = 1
    point_regions: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.supersampling, int) and 1 <= self.supersampling <= MAX_SUPERSAMPLING):
            raise ConfigError(f"VisionSettings.supersampling: expected an integer from 1 to {MAX_SUPERSAMPLING}, "
                              f"got {self.supersampling!r}")


def default_rig(f_px: float = 800.0, baseline_m: float = 0.12, width: int = 640, height: int = 480) -> StereoRig:
    """A rectified pair of ``width x height`` cameras, focal length ``f_px`` [px], principal point at
    the image centre, baseline ``baseline_m`` [m] (``rho = f/B = 6.7e3`` px/m by default)."""
    cam = PinholeCamera(f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0, width, height)
    return StereoRig.rectified(cam, baseline_m)


def default_T_b_cl() -> np.ndarray:
    """Left camera 1 m in front of the home marker pose, looking back at the workspace."""
    return se3.look_at([1.45, 0.05, 0.6], [0.45, 0.08, 0.32])


def default_T_b_target() -> np.ndarray:
    """The target board beside the home marker pose, facing the rig (+x)."""
    return se3.make_T(np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), [0.42, 0.22, 0.25])


class MarkerKinematics:
    """Pose and Jacobian of the end-effector marker frame from joint positions, one forward pass for
    both (pinocchio ``computeFrameJacobian``), without re-validating the simulator's own arrays.

    Parameters
    ----------
    urdf_path : str
        The simulated arm's file (:attr:`sim.robot.Arm.urdf_path`).
    flange_link : str
        Name of the flange link.
    T_flange_ee : (4, 4)
        Marker frame in the flange frame.
    """

    def __init__(self, urdf_path: str, flange_link: str, T_flange_ee: np.ndarray):
        model = pin.buildModelFromUrdf(urdf_path)
        flange = model.getFrameId(flange_link)
        parent = model.frames[flange]
        self._frame = model.addFrame(pin.Frame("ee_marker", parent.parentJoint, flange,
                                               parent.placement * pin.SE3(T_flange_ee), pin.FrameType.OP_FRAME))
        self.model, self._data = model, model.createData()
        self._J = np.zeros((6, model.nv))

    def update(self, q: np.ndarray) -> np.ndarray:
        """Kinematics at ``q`` (n,) [rad] (float array): returns ``T_b_ee`` (4, 4); :meth:`jacobian`
        is then that of ``q``."""
        # the Jacobian pass places the joints too; the frame's placement as returned (indexing
        # data.oMf costs three times as much)
        self._J = pin.computeFrameJacobian(self.model, self._data, q, self._frame, pin.LOCAL_WORLD_ALIGNED)
        return pin.updateFramePlacement(self.model, self._data, self._frame).homogeneous

    def jacobian(self) -> np.ndarray:
        """Geometric Jacobian ``J_R`` (6, n) of the marker frame at the last :meth:`update`: ``(v, omega)
        = J_R q_dot``, ``v`` the velocity of the marker origin, both in the base frame (pinocchio
        ``LOCAL_WORLD_ALIGNED``)."""
        return self._J


@dataclass
class PlantTiming:
    """Where a plant's wall time went since it was made [s] (``time.perf_counter``).

    Attributes
    ----------
    frames : int
        ``observe()`` calls.
    observe_s : float
        Wall time inside ``observe()``.
    render_s : float
        Wall time during which at least one camera was rendering (TinyRenderer and the conversion of
        its buffer, not the setting up of the call): the union of the rendering intervals of both
        cameras.
    render_calls_s : float
        Sum of the rendering calls' durations over both cameras (equals ``render_s`` in process).
    detect_s : float
        Sum of the detections' durations over both cameras.
    camera_processes_cpu_s : float
        CPU time of the camera processes (0 without them).
    apply_s, physics_s : float
        Wall time inside ``apply()``, and inside its ``stepSimulation`` calls (with the torques,
        re-applied before each call in torque mode).
    physics_steps : int
    """

    frames: int = 0
    observe_s: float = 0.0
    render_s: float = 0.0
    render_calls_s: float = 0.0
    detect_s: float = 0.0
    camera_processes_cpu_s: float = 0.0
    apply_s: float = 0.0
    physics_s: float = 0.0
    physics_steps: int = 0


def union_length(intervals: list[tuple[float, float]]) -> float:
    """Total length [s] of the union of time intervals ``(start, end)`` [s]."""
    total, end = 0.0, -np.inf
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _close_all(closeables: list) -> None:
    for c in closeables:
        c.close()


class PyBulletPlant:
    """The simulated eye-to-hand setup as a :class:`stereo6d.plants.Plant`.

    Parameters
    ----------
    command_kind : CommandKind
        ``JOINT_TORQUE`` [N m], ``JOINT_VELOCITY`` [rad/s] or ``EE_TWIST`` (velocity of the marker
        centre and angular velocity, base frame [m/s, rad/s]), (6,).
    rig : StereoRig or callable, optional
        True intrinsics, image sizes and ``T_cl_cr``, or ``t -> StereoRig`` when they change during
        the run (:class:`sim.rig_motion.PairSchedule`: one camera moved alone, a zoom); default
        :func:`default_rig`. Never shown to the controller (``plant.rig`` is the pair now).
    rig_motion : callable or (4, 4), optional
        ``t -> T_b_cl(t)`` (e.g. :class:`sim.rig_motion.RigSchedule`), or a fixed pose; default
        :func:`default_T_b_cl`. Never shown to the controller.
    target_motion : callable, optional
        ``t -> T_b_target(t)`` (see :mod:`sim.target_motion`); default a static target at
        :func:`default_T_b_target`.
    q0 : (6,) rad
        Initial joint positions (at rest).
    world : WorldSettings
    vision : VisionSettings
        ``vision.use_roi`` may be switched later; the detector is built from ``vision.detector`` and
        the camera processes (``vision.camera_processes``) are started once.

    Notes
    -----
    ``true_pose()`` and ``joint_state()`` are cached per physics step: move the arm through
    :meth:`apply` only (not ``plant.arm.reset``) once the run has started. With camera processes,
    change the scene's looks through ``plant.world.add_box`` only (the processes copy new boxes);
    physics changes (``changeDynamics``) do not concern them. Close the plant (:meth:`close`, or use
    it as a context manager); camera processes left open are stopped when it is garbage collected
    or at exit.
    """

    def __init__(self, command_kind: CommandKind = CommandKind.JOINT_TORQUE, rig: StereoRig | None = None, *,
                 rig_motion: Callable[[float], np.ndarray] | np.ndarray | None = None,
                 target_motion: Callable[[float], np.ndarray] | None = None,
                 q0: np.ndarray = Q_HOME, world: WorldSettings = WorldSettings(), vision: VisionSettings = VisionSettings()):
        self.vision = vision
        self.world = World(world)
        self.arm = self.world.arm
        #: The arm's rigid-body model (same file as the simulated arm), marker frame at ``T_flange_ee``.
        self.dynamics = load_arm(self.arm.urdf_path, world.T_flange_ee)
        self._kinematics = MarkerKinematics(self.arm.urdf_path, self.arm.flange_link, world.T_flange_ee)
        self.P_ee = world.ee_marker.P_marker
        self.P_target = world.target_marker.P_marker
        # homogeneous rows (N, 4): camera coordinates of both cameras in one product
        self._points_h = {name: np.column_stack([P, np.ones(len(P))]) for name, P in (("ee", self.P_ee), ("target", self.P_target))}
        self.detector = make_detector(world, vision.detector)
        self._radius = {"ee": world.ee_marker.reach_m, "target": world.target_marker.reach_m}
        self._spheres = isinstance(world.ee_marker, MarkerDesign)  # both markers are of one kind
        # the sphere markers with a board: name -> its plane's offset below the marker frame [m]
        self._board_depth = {name: d.sphere_radius_m + d.board_gap_m for name, d in (("ee", world.ee_marker), ("target", world.target_marker))
                             if isinstance(d, MarkerDesign) and d.board_gap_m > 0}
        self._command_shape = (self.arm.n_joints,)
        self._step_plans: dict[float, tuple[int, int]] = {}  # dt -> (physics steps, substeps per call)
        self._camera_processes: list[CameraProcess] = []
        try:
            self._begin(command_kind, rig, rig_motion, target_motion, q0)
        except BaseException:
            self.world.close()
            raise
        if vision.camera_processes:
            self._camera_processes = [CameraProcess(world, cam, vision.detector, vision.lighting, vision.supersampling)
                                      for cam in self._cameras()]
        # stops the processes of a plant dropped without close(), or still open at exit
        self._stop_camera_processes = weakref.finalize(self, _close_all, list(self._camera_processes))
        for p in self._camera_processes:
            p.wait_ready()

    def reset(self, command_kind: CommandKind = CommandKind.JOINT_TORQUE, rig: StereoRig | None = None, *,
              rig_motion: Callable[[float], np.ndarray] | np.ndarray | None = None,
              target_motion: Callable[[float], np.ndarray] | None = None, q0: np.ndarray = Q_HOME) -> None:
        """Start a new run on this plant's world and vision settings: the plant ``PyBulletPlant(
        command_kind, rig, rig_motion=..., target_motion=..., q0=..., world=..., vision=...)`` would be
        (arm at rest at ``q0``, its motors, physics substeps, time 0, rig, target, markers, caches and
        timing as new; the occluders removed), without building the world, the models and the
        detector again. Runs from it equal those of a fresh plant bit for bit (tested). Changes made
        to the simulated arm's dynamics (``changeDynamics``) are not undone.

        Raises
        ------
        ConfigError
            The plant runs camera processes (they hold scenes and cameras of their own).
        """
        if self._camera_processes:
            raise ConfigError("PyBulletPlant.reset: a plant with vision.camera_processes cannot be reset "
                              "(the processes keep their scene and cameras); make a new plant")
        self.world.remove_occluders()
        self._begin(command_kind, rig, rig_motion, target_motion, q0)

    def _begin(self, command_kind, rig, rig_motion, target_motion, q0) -> None:
        """The state of a run at its start (:meth:`reset`; the parameters of the class)."""
        if command_kind not in (CommandKind.JOINT_TORQUE, CommandKind.JOINT_VELOCITY, CommandKind.EE_TWIST):
            raise ConfigError(f"PyBulletPlant: expected a joint_torque, joint_velocity or ee_twist command, got {command_kind.value}")
        if self.vision.point_regions and not isinstance(self.world.settings.ee_marker, MarkerDesign):
            raise ConfigError("VisionSettings.point_regions: expected sphere markers (a fiducial is detected whole), got "
                              f"{type(self.world.settings.ee_marker).__name__}")
        self.command_kind = command_kind
        self._pair_schedule = rig if callable(rig) else None
        if self._pair_schedule is not None and self.vision.camera_processes:
            raise ConfigError("PyBulletPlant: a rig whose cameras change (rig callable) needs "
                              "vision.camera_processes = False (the processes keep their camera)")
        self.rig = rig(0.0) if callable(rig) else (rig or default_rig())
        if rig_motion is None or not callable(rig_motion):
            rig_motion = RigSchedule(default_T_b_cl() if rig_motion is None else rig_motion)
        self.rig_motion = rig_motion
        self.target_motion = target_motion or StaticTarget(default_T_b_target())
        self.world.set_substeps(1)
        self.arm.reset(as_array(q0, "q0", (self.arm.n_joints,)))
        if command_kind is CommandKind.JOINT_TORQUE:
            self.arm.torque_mode()
        else:
            self.arm.set_velocity(np.zeros(self.arm.n_joints))
        self._steps = 0
        self._pose_cache: tuple[int, np.ndarray] = (-1, np.eye(4))  # T_b_ee at a step, Jacobian ready
        self._joint_cache: tuple[int, JointState | None] = (-1, None)
        self._rig_cache: tuple = (None, None, None)  # T_b_cl, the pair, their frames
        self._log_cache: tuple = (None, None, None)  # T_b_cl, T_b_target, the log of both
        self._projection_cache: dict[str, tuple] = {}
        self._detection_memos: tuple[dict, dict] = ({}, {})  # per camera, see detect_in_regions
        self.T_b_cl = self.rig_motion(0.0)
        self.timing = PlantTiming()

    # ------------------------------------------------------------------ protocol
    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self._steps * self.world.settings.physics_dt

    def joint_state(self) -> JointState:
        """Joint positions and velocities now (cached per physics step)."""
        if self._joint_cache[0] != self._steps:  # the runner asks every control step, apply() too
            self._joint_cache = (self._steps, JointState(*self.arm.joint_state()))
        return self._joint_cache[1]

    def apply(self, command: np.ndarray, dt: float) -> None:
        """Hold ``command`` (6,) for ``dt`` [s], a whole number of physics steps."""
        # a float array of the right shape only needs its finiteness checked (the controller's, at every
        # control step); anything else is converted, or rejected, by as_array
        if not (type(command) is np.ndarray and command.shape == self._command_shape and command.dtype == _FLOAT
                and all_finite(command)):
            command = as_array(command, "command", self._command_shape)
        plan = self._step_plans.get(dt)
        if plan is None:
            n = round(dt / self.world.settings.physics_dt)
            if n < 1 or abs(n * self.world.settings.physics_dt - dt) > 1e-9:
                raise ConfigError(f"apply: expected dt a multiple of physics_dt = {self.world.settings.physics_dt} s, got {dt}")
            plan = self._step_plans[dt] = (n, self.world.substeps(n))
        n, k = plan
        t0 = _time.perf_counter()
        self.world.set_substeps(k)
        if self.command_kind is CommandKind.JOINT_TORQUE:
            t1 = t0
            for _ in range(n // k):
                self.arm.set_torque(command)  # PyBullet holds it over a call's substeps, then clears it
                self.world.step()
        else:
            if self.command_kind is CommandKind.EE_TWIST:
                self.true_pose()  # the kinematics at this step, once (the runner has asked already)
                command = dls_solve(self._kinematics.jacobian(), command, RESOLVED_RATE_DAMPING)
            self.arm.set_velocity(command, k)
            t1 = _time.perf_counter()
            for _ in range(n // k):
                self.world.step()
        t2 = _time.perf_counter()
        self._steps += n
        self.T_b_cl = self.rig_motion(self.time)
        if self._pair_schedule is not None:
            self.rig = self._pair_schedule(self.time)
        self.timing.physics_s += t2 - t1
        self.timing.physics_steps += n
        self.timing.apply_s += _time.perf_counter() - t0

    def true_pose(self) -> np.ndarray:
        """Ground-truth ``T_b_ee`` (4, 4) of the end-effector marker frame (module docstring)."""
        if self._pose_cache[0] != self._steps:  # the runner asks every control step, observe() and apply() too
            self._pose_cache = (self._steps, self._kinematics.update(self.joint_state().q))
        return self._pose_cache[1]

    def true_target_pose(self) -> np.ndarray:
        """Ground-truth ``T_b_target`` (4, 4) now."""
        return self.target_motion(self.time)

    def log(self) -> dict[str, np.ndarray]:
        """Per-step trace columns: the rig pose ``T_b_cl`` and target pose ``T_b_target`` (4, 4) (one
        mapping while both are the same read-only arrays: the runner converts it once for the steps
        that share it)."""
        T_b_cl, T_b_target = self.T_b_cl, self.true_target_pose()
        cached_cl, cached_target, logged = self._log_cache
        if T_b_cl is cached_cl and T_b_target is cached_target:
            return logged
        logged = {"T_b_cl": T_b_cl, "T_b_target": T_b_target}
        if not (T_b_cl.flags.writeable or T_b_target.flags.writeable):
            self._log_cache = (T_b_cl, T_b_target, logged)
        return logged

    def features_at(self, T_b_ee: np.ndarray) -> Observation:
        """Exact projections of the markers with the end-effector at ``T_b_ee`` (4, 4) and the target
        and rig where they are now (no rendering)."""
        cams = self._projections(T_b_ee, self.true_target_pose())
        return Observation(self.time, tuple(View(*p["ee"][:2]) for p in cams), tuple(View(*p["target"][:2]) for p in cams))

    def observe(self) -> Observation:
        """Render both cameras and detect both markers now."""
        t0 = _time.perf_counter()
        prepared = self._prepare(full=False)
        if self._camera_processes:
            T_b_ee, T_b_target, q = self.true_pose(), self.true_target_pose(), self.joint_state().q
            for p, T_b_c, (rois, parts) in zip(self._camera_processes, self._camera_poses(), prepared):
                p.request((q, T_b_ee, T_b_target, T_b_c, rois, parts, self.world.occluder_boxes[p.occluders_sent:]))
                p.occluders_sent = len(self.world.occluder_boxes)
            replies = [p.reply() for p in self._camera_processes]
            for p, r in zip(self._camera_processes, replies):
                self.timing.camera_processes_cpu_s += r[3] - p.cpu_s
                p.cpu_s = r[3]
        else:
            views = self._rig_frames()[1]
            client, detector, lighting = self.world.client, self.detector, self.vision.lighting
            cull = self._culling()
            replies = [detect_in_regions(client, detector, cam, None, rois, lighting, view, memo, self.vision.supersampling,
                                         None if cull is None else functools.partial(cull, i), parts)
                       for i, (cam, view, (rois, parts), memo) in enumerate(zip(self._cameras(), views, prepared,
                                                                                self._detection_memos))]
        intervals = [span for r in replies for span in r[1]]
        self.timing.frames += 1
        self.timing.render_s += union_length(intervals)
        self.timing.render_calls_s += sum(b - a for a, b in intervals)
        self.timing.detect_s += sum(r[2] for r in replies)
        found = [r[0] for r in replies]
        self.timing.observe_s += _time.perf_counter() - t0
        return Observation(self.time, tuple(f["ee"] for f in found), tuple(f["target"] for f in found))

    # ------------------------------------------------------------------ images
    def render_stereo(self, full: bool = False, supersampling: int | None = None) -> list[list[tuple[Roi, np.ndarray]]]:
        """The images ``observe()`` detects on: per camera a list of ``(roi, rgb)`` (one full image
        when ``full`` or when regions of interest are off; only the parts of each region that
        ``vision.point_regions`` renders, the rest background), rendered with ``supersampling``
        samples per pixel side (default: the vision settings'; 1 is much cheaper for pictures),
        nothing left out."""
        samples = self.vision.supersampling if supersampling is None else supersampling
        world, lighting = self.world, self.vision.lighting
        world.show_arm_links()
        for name in ("ee", "target"):
            world.show_marker_points(name)
            world.show_marker_board(name)
        out = []
        for cam, view, (rois, parts) in zip(self._cameras(), self._rig_frames()[1], self._prepare(full)):
            out.append([(roi, render_view(world.client, cam, view, roi, lighting, supersampling=samples) if parts is None
                         else render_parts(world.client, cam, view, roi, parts[k], lighting, supersampling=samples))
                        for k, (roi, _) in enumerate(rois)])
        return out

    def close(self) -> None:
        """Stop the camera processes and disconnect the simulator (idempotent)."""
        self._stop_camera_processes()
        self._camera_processes = []
        self.world.close()

    @property
    def camera_processes(self) -> tuple[CameraProcess, ...]:
        """The running camera processes (left, right), empty without them or once closed."""
        return tuple(self._camera_processes)

    def __enter__(self) -> "PyBulletPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _cameras(self) -> tuple[PinholeCamera, PinholeCamera]:
        return self.rig.left, self.rig.right

    def _camera_poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self.T_b_cl, self.T_b_cl @ self.rig.T_cl_cr

    def _rig_frames(self) -> tuple[np.ndarray, list[list[float]]]:
        """``T_c_b`` (6, 4), the top rows of ``T_cl_b`` then of ``T_cr_b``, and the cameras' view
        matrices, for the rig pose now (kept while it is the same read-only array and the pair the
        same object)."""
        T_b_cl, rig = self.T_b_cl, self.rig
        if self._rig_cache[0] is not T_b_cl or self._rig_cache[1] is not rig:
            T_cl_b = se3.inv(T_b_cl)
            T_c_b = np.concatenate([T_cl_b[:3], (rig.T_cr_cl @ T_cl_b)[:3]])
            views = [view_from_T_w_c(T_b_c, check=False) for T_b_c in self._camera_poses()]
            self._rig_cache = (T_b_cl if not T_b_cl.flags.writeable else None, rig, (T_c_b, views))
            return T_c_b, views
        return self._rig_cache[2]

    def _marker_projections(self, name: str, T_b_m: np.ndarray) -> list[tuple]:
        """Per camera: exact ``(uv (N, 2), visible (N,), Z (N,), region, bounds)`` [px, -, m] of marker
        ``name`` at pose ``T_b_m`` (4, 4), ``region`` the :class:`Roi` to render it in (None when a
        point is behind the camera or nothing is in the image), ``bounds`` the image bounds of its
        spheres (N lists ``[u_lo, u_hi, v_lo, v_hi]`` [px], :func:`sim.render.sphere_image_bounds`;
        None for a fiducial). Kept while the marker and rig poses are the same read-only arrays (a
        static target in a static rig) and the pair the same object."""
        key = (self.T_b_cl, T_b_m, self.vision, self.rig)
        cached = self._projection_cache.get(name)
        if cached is not None and all(a is b for a, b in zip(cached[0], key)):
            return cached[1]
        T_c_b, _ = self._rig_frames()
        # both cameras in one product: (N, 6), left then right camera coordinates
        P_c = self._points_h[name] @ (T_c_b @ T_b_m).T
        out = []
        for cam, P in zip(self._cameras(), (P_c[:, :3], P_c[:, 3:])):
            uv, visible = cam.project_visible(P)
            Z = P[:, 2]
            z_min = min(Z.tolist())
            region = None  # a point behind the camera: the marker cannot be measured whole
            if z_min > 0:
                radius_px = max(cam.fx, cam.fy) * self._radius[name] / z_min
                region = roi_around(cam, uv, radius_px + self.vision.roi_margin_px)
            bounds = sphere_image_bounds(cam, P, self._radius[name]).tolist() if self._spheres else None
            out.append((uv, visible, Z, region, bounds))
        if not (self.T_b_cl.flags.writeable or T_b_m.flags.writeable):
            for uv, visible, *_ in out:
                # shared by the observations made from them
                uv.flags.writeable = visible.flags.writeable = False
            self._projection_cache[name] = (key, out)
        return out

    def _projections(self, T_b_ee: np.ndarray, T_b_target: np.ndarray) -> list[dict[str, tuple]]:
        """Per camera, per marker: :meth:`_marker_projections`."""
        ee, target = self._marker_projections("ee", T_b_ee), self._marker_projections("target", T_b_target)
        return [{"ee": e, "target": t} for e, t in zip(ee, target)]

    def _prepare(self, full: bool) -> list[tuple[list[tuple[Roi, list[str]]], list[list[Roi]] | None]]:
        """Place the arm and the markers for rendering; per camera the regions to render with the
        markers to look for in each, and the parts of each region to render (None: all of them;
        see :func:`sim.camera_process.detect_in_regions`)."""
        T_b_ee, T_b_target = self.true_pose(), self.true_target_pose()
        self.world.place_arm(self.joint_state().q)
        self.world.place_markers(T_b_ee, T_b_target)
        cams = self._projections(T_b_ee, T_b_target)
        self._prepared_projections, self._prepared_poses = cams, {"ee": T_b_ee, "target": T_b_target}
        out = []
        for cam, proj in zip(self._cameras(), cams):
            rois = self._rois(cam, proj, full)
            out.append((rois, self._parts(rois, proj) if self.vision.point_regions and not full and self.vision.use_roi else None))
        return out

    def _culling(self) -> Callable[[int, Roi, list[str]], None] | None:
        """For the frame :meth:`_prepare` placed: ``cull(camera, roi, names)`` draws, for the rendering
        of region ``roi`` of camera ``camera`` (0 left, 1 right) where markers ``names`` are looked
        for, only the arm's links and the markers' spheres that can change what is detected there;
        None when culling is off (``vision.cull_arm_links``).

        A sphere is left out when its image (:func:`sim.render.sphere_image_bounds`) lies outside
        the region grown by 2 px, where it draws no pixel. So is a link (with
        ``WorldSettings.low_poly_visuals`` only) whose bounding box
        (:meth:`sim.world.World.arm_link_boxes`) lies wholly in front of the camera and projects
        outside the region (grown by 2 px), or lies wholly farther from the camera than every point
        of those markers (their points' depths plus their reach), where it hides none of their
        pixels: only pixels that are no marker's change (arm grey to background white; neither is a
        marker colour). A marker's board is left out as ``vision.cull_boards`` says
        (:meth:`_free_boards`)."""
        if not self.vision.cull_arm_links:
            return None
        free_boards = self._free_boards()
        links = self.world.settings.low_poly_visuals
        if links:
            boxes = self.world.arm_link_boxes()
            # the 8 corners of every box, homogeneous (L * 8, 4), in both cameras (L, 8, 6)
            corners = boxes[:, [[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0], [1, 1, 1]], [0, 1, 2]]
            P_h = np.concatenate([corners.reshape(-1, 3), np.ones((corners.shape[0] * 8, 1))], axis=1)
            P_c = (P_h @ self._rig_frames()[0].T).reshape(len(boxes), 8, 6)
        per_camera = []
        for i, cam in enumerate(self._cameras()):
            projections = self._prepared_projections[i]
            spheres = {name: p[4] for name, p in projections.items() if p[4] is not None}
            if not links:
                per_camera.append((None, spheres))
                continue
            P = P_c[:, :, 3 * i:3 * i + 3]
            Z = P[:, :, 2]
            in_front = Z.min(axis=1) > NEAR_M
            Zs = np.where(in_front[:, None], Z, 1.0)
            u, v = cam.fx * P[:, :, 0] / Zs + cam.cx, cam.fy * P[:, :, 1] / Zs + cam.cy
            far = {name: float(p[2].max()) + self._radius[name] for name, p in projections.items()}
            per_camera.append(((Z.min(axis=1), in_front, u.min(axis=1), u.max(axis=1), v.min(axis=1), v.max(axis=1), far),
                               spheres))
        # the spheres' depths plus their reach, per camera and marker
        sphere_far = [{name: (p[2] + self._radius[name]).tolist() for name, p in projections.items()}
                      for projections in self._prepared_projections]
        per_sphere = self.vision.point_regions

        def cull(camera: int, roi: Roi, names: list[str]) -> None:
            for name, free in free_boards[camera].items():
                self.world.show_marker_board(name, not free)
            arm, spheres = per_camera[camera]
            u0, v0, u1, v1 = roi.u0 - 2, roi.v0 - 2, roi.u0 + roi.width + 1, roi.v0 + roi.height + 1
            far_shown = -np.inf
            for name, bounds in spheres.items():
                shown = [not (u_hi < u0 or u_lo > u1 or v_hi < v0 or v_lo > v1) for u_lo, u_hi, v_lo, v_hi in bounds]
                self.world.show_marker_points(name, shown)
                far_shown = max([far_shown] + [z for z, s in zip(sphere_far[camera][name], shown) if s])
            if arm is not None:
                z_near, in_front, u_lo, u_hi, v_lo, v_hi, far = arm
                outside = in_front & ((u_hi < u0) | (u_lo > u1) | (v_hi < v0) | (v_lo > v1))
                behind = z_near > (far_shown if per_sphere else max(far[n] for n in names))
                self.world.show_arm_links((~(outside | behind)).tolist())

        return cull

    def _free_boards(self) -> list[dict[str, bool]]:
        """Per camera, per sphere marker with a board: whether the board, in the frame :meth:`_prepare`
        placed, can hide no sphere of either marker: the camera centre on the spheres' side of the
        board's plane (``z = -r - gap`` of the marker frame; its own spheres lie on that side) and
        every sphere of the other marker wholly on it. Then no line of sight to a sphere crosses the
        plane. All False unless ``vision.cull_boards`` at one sample per pixel."""
        if not (self.vision.cull_boards and self.vision.supersampling == 1):
            return [dict.fromkeys(self._board_depth, False) for _ in range(2)]
        poses = self._prepared_poses
        centres = [T_b_c[:3, 3] for T_b_c in self._camera_poses()]
        out: list[dict[str, bool]] = [{}, {}]
        for name, depth in self._board_depth.items():
            T = poses[name]
            normal = T[:3, 2]
            offset = float(normal @ T[:3, 3]) - depth  # the plane: normal . x = offset
            other = "target" if name == "ee" else "ee"
            spheres_clear = bool(np.all((self._points_h[other] @ poses[other][:3].T) @ normal - offset > self._radius[other]))
            for i, c in enumerate(centres):
                out[i][name] = spheres_clear and float(normal @ c) > offset
        return out

    def _rois(self, camera: PinholeCamera, projections: dict[str, tuple], full: bool) -> list[tuple[Roi, list[str]]]:
        if full or not self.vision.use_roi:
            return [(Roi(0, 0, camera.width, camera.height), list(projections))]
        rois = [(p[3], [name]) for name, p in projections.items() if p[3] is not None]
        if len(rois) == 2:
            (a, na), (b, nb) = rois
            u = a.union(b)
            if u.area - a.area - b.area < ROI_CALL_COST_PX:
                rois = [(u, na + nb)]
        return rois

    def _parts(self, rois: list[tuple[Roi, list[str]]], projections: dict[str, tuple]) -> list[list[Roi]]:
        """``vision.point_regions``: per region, a box around the image of every sphere of either
        marker that reaches into it (its bounds grown by ``vision.roi_margin_px``, clipped to the
        region): every pixel a colour is seen in, whichever markers the region looks for."""
        bounds = [b for p in projections.values() for b in p[4]]
        margin = self.vision.roi_margin_px
        return [[box for box in (box_within(b, margin, roi) for b in bounds) if box is not None] for roi, _ in rois]

# ------------------------------------------------------------------------------- plants kept
#: Plants kept by :func:`reused_plant` in this process, by their world and vision settings (oldest
#: first); at most :data:`REUSED_PLANTS` (about 100 MB each, mostly the scene's meshes).
_REUSED: dict[bytes, PyBulletPlant] = {}
REUSED_PLANTS = 2
if hasattr(os, "register_at_fork"):
    # a forked sweep worker builds its own plants: the parent's PyBullet clients are copies it must not drive
    os.register_at_fork(after_in_child=_REUSED.clear)


def reused_plant(command_kind: CommandKind = CommandKind.JOINT_TORQUE, rig: StereoRig | None = None, *,
                 rig_motion: Callable[[float], np.ndarray] | np.ndarray | None = None,
                 target_motion: Callable[[float], np.ndarray] | None = None, q0: np.ndarray = Q_HOME,
                 world: WorldSettings = WorldSettings(), vision: VisionSettings = VisionSettings()) -> PyBulletPlant:
    """The plant ``PyBulletPlant(command_kind, rig, ...)`` of these arguments, made from the plant this
    process keeps for the same ``world`` and ``vision`` settings (:meth:`PyBulletPlant.reset`) when it
    has one, else new and then kept: a sweep worker's runs of one scene pay the world, the models and
    the detector once. Runs equal those of a fresh plant bit for bit (tested).

    The plant belongs to the process: use it for one run at a time, leave it open (a closed one is
    replaced), and change no dynamics on it; :func:`release_plants` closes them all.

    Raises
    ------
    ConfigError
        ``vision.camera_processes`` (such a plant cannot be reset), or what :class:`PyBulletPlant`
        raises.
    """
    if vision.camera_processes:
        raise ConfigError("reused_plant: expected vision.camera_processes = False (a plant with camera processes "
                          "cannot be reset)")
    key = pickle.dumps((world, vision))
    plant = _REUSED.pop(key, None)
    if plant is None or plant.world.closed:
        if len(_REUSED) >= REUSED_PLANTS:
            _REUSED.pop(next(iter(_REUSED))).close()
        plant = PyBulletPlant(command_kind, rig, rig_motion=rig_motion, target_motion=target_motion, q0=q0,
                              world=world, vision=vision)
    else:
        try:
            plant.vision = vision
            plant.reset(command_kind, rig, rig_motion=rig_motion, target_motion=target_motion, q0=q0)
        except BaseException:
            plant.close()
            raise
    _REUSED[key] = plant  # the newest last
    return plant


def release_plants() -> None:
    """Close the plants :func:`reused_plant` keeps."""
    while _REUSED:
        _REUSED.popitem()[1].close()


# ------------------------------------------------------------------------------- benchmarks
def _bench_frames(full: bool, n: int) -> float:
    from stereo6d.bench import median_us

    with PyBulletPlant() as plant:
        return median_us(lambda: plant.render_stereo(full=full), n=n, warmup=3) / 1e3


def bench_render_stereo_ms() -> float:
    """Median wall time [ms] to render both 640x480 cameras as the plant does: pixel-exact regions of
    interest around the two markers, home scene. Key ``render_stereo_ms``."""
    return _bench_frames(False, 50)


def bench_render_stereo_full_ms() -> float:
    """Median wall time [ms] to render two whole 640x480 frames of the home scene (low-poly arm).
    Key ``render_stereo_full_ms``."""
    return _bench_frames(True, 10)


def bench_detect_ms() -> float:
    """Median wall time [ms] to detect both markers in both whole 640x480 images of the home scene.
    Key ``detect_ms``."""
    from stereo6d.bench import median_us

    plant = PyBulletPlant()
    try:
        images = [cam[0][1] for cam in plant.render_stereo(full=True)]
        return median_us(lambda: [plant.detector.detect(image) for image in images], n=100, warmup=5) / 1e3
    finally:
        plant.close()


class _TimedController:
    """A controller whose ``step`` calls are timed (wall, ``seconds``), otherwise the controller itself
    to the runner (its ``constant_between_frames`` declaration included)."""

    def __init__(self, controller):
        self.controller, self.command_kind, self.seconds = controller, controller.command_kind, 0.0
        self.constant_between_frames = getattr(controller, "constant_between_frames", False)

    def initial_state(self, obs, joints):
        return self.controller.initial_state(obs, joints)

    def step(self, *args):
        t0 = _time.perf_counter()
        out = self.controller.step(*args)
        self.seconds += _time.perf_counter() - t0
        return out


def rendered_loop_timing(duration_s: float = 3.0, camera_processes: bool | None = None) -> dict[str, float]:
    """Time a closed loop on rendered images: the proportional 6D law (rig orientation guessed 20 deg
    wrong) on the resolved-rate arm, physics 1 kHz, control 4 ms, vision 30 ms (640x480 cameras,
    regions of interest), through :func:`stereo6d.runner.run` for ``duration_s`` simulated seconds.

    Parameters
    ----------
    duration_s : float, s
    camera_processes : bool, optional
        Render each camera in its own process; default ``VisionSettings().camera_processes``.

    Returns
    -------
    dict
        ``sim_s`` [s]; ``wall_s`` the loop's wall time [s]; ``realtime_factor`` ``sim_s / wall_s``;
        ``render_s`` the wall time during which a camera was rendering (:class:`PlantTiming`) and
        ``overhead`` ``(wall_s - render_s) / render_s``, what the loop adds on top of rendering,
        split into ``observe_other_s`` (in ``observe()``, not rendering: regions, detection,
        messages), ``physics_s``, ``apply_other_s`` (resolved rate, motor targets), ``controller_s``
        and ``runner_s`` (the rest: the runner, ``joint_state``, ``true_pose``, ``log``);
        ``render_calls_s`` and ``detect_s`` summed over both cameras; ``cpu_s`` this process's CPU
        time and ``camera_processes_cpu_s`` theirs (other jobs on the machine disturb CPU times
        less than wall times); ``frames`` and ``load_1min`` (the load average at the start).
    """
    from stereo6d.control.sixd import SixDController
    from stereo6d.runner import LoopSettings, run
    from stereo6d.visual_space import VisualSpace

    if camera_processes is None:
        camera_processes = VisionSettings().camera_processes
    with PyBulletPlant(CommandKind.EE_TWIST, vision=VisionSettings(camera_processes=camera_processes)) as plant:
        T0 = plant.true_pose()
        T_des = se3.make_T(se3.exp_so3([0.2, -0.15, 0.25]) @ T0[:3, :3], T0[:3, 3] + [-0.05, -0.08, 0.06])
        R_assumed = se3.exp_so3([0.0, 0.0, np.radians(20.0)]) @ plant.T_b_cl[:3, :3]
        desired = plant.features_at(T_des)
        controller = _TimedController(SixDController.teach_by_showing(VisualSpace(plant.rig), R_assumed, desired, gain=2.0))
        settings = LoopSettings(control_period=0.004, vision_period=0.030, max_steps=int(round(duration_s / 0.004)),
                                feature_tolerance_px=None)
        load = os.getloadavg()[0]
        plant.timing = PlantTiming()
        t0, c0 = _time.perf_counter(), _time.process_time()
        result = run(plant, controller, settings, desired=desired, T_desired=T_des)
        wall, cpu = _time.perf_counter() - t0, _time.process_time() - c0
        tm = plant.timing
    sim_s = result.steps * settings.control_period
    return {"sim_s": sim_s, "wall_s": wall, "realtime_factor": sim_s / wall, "render_s": tm.render_s,
            "overhead": (wall - tm.render_s) / tm.render_s,
            "observe_other_s": tm.observe_s - tm.render_s, "physics_s": tm.physics_s,
            "apply_other_s": tm.apply_s - tm.physics_s, "controller_s": controller.seconds,
            "runner_s": wall - tm.observe_s - tm.apply_s - controller.seconds,
            "render_calls_s": tm.render_calls_s, "detect_s": tm.detect_s, "cpu_s": cpu,
            "camera_processes_cpu_s": tm.camera_processes_cpu_s, "frames": tm.frames, "load_1min": load}


def bench_rendered_loop_realtime_factor() -> float:
    """Simulated seconds per wall second of :func:`rendered_loop_timing`. Key
    ``rendered_loop_realtime_factor`` (target >= 1)."""
    return rendered_loop_timing()["realtime_factor"]


def bench_rendered_loop_realtime_factor_camera_processes() -> float:
    """:func:`bench_rendered_loop_realtime_factor` with each camera in a process of its own.
    Key ``rendered_loop_realtime_factor_camera_processes``."""
    return rendered_loop_timing(camera_processes=True)["realtime_factor"]
