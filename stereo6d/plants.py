"""The plant protocol every controller runs against, its observation types, and the two ideal
kinematic plants (exact projection, exact integration) used for fast tests and Monte Carlo runs.

A plant is what the runner steps: it takes a command of one :class:`CommandKind`, advances by ``dt``,
and yields camera observations. The PyBullet plant in ``sim/`` implements the same protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera, project_points
from stereo6d.checks import all_finite, as_array, as_transform
from stereo6d.errors import DegenerateGeometryError
from stereo6d.linalg import transform
from stereo6d.stereo import StereoRig


class CommandKind(Enum):
    """What a controller commands and a plant accepts (all (6,))."""

    CAMERA_TWIST = "camera_twist"  # (v, w) of the camera in its own frame [m/s, rad/s]
    EE_TWIST = "ee_twist"  # velocity of the marker centre and angular velocity, base frame [m/s, rad/s]
    JOINT_VELOCITY = "joint_velocity"  # [rad/s]
    JOINT_TORQUE = "joint_torque"  # [N m]


@dataclass(frozen=True)
class View:
    """The marker points as one camera sees them.

    Attributes
    ----------
    uv : (N, 2) px
        Pixel coordinates; NaN rows where a point was not measured (behind the camera, occluded,
        not detected). A point outside the image may still carry its (extrapolated) pixels on the
        ideal plants, flagged not visible.
    visible : (N,) bool
        Measured and inside the image.
    """

    uv: np.ndarray
    visible: np.ndarray

    @property
    def all_visible(self) -> bool:
        return all(self.visible.tolist())  # plain bools: numpy's all() costs more on a few points


@dataclass(frozen=True)
class Observation:
    """One vision frame.

    Attributes
    ----------
    t : float, s
        Capture time.
    views : tuple of View
        One per camera: ``(left,)`` for a monocular plant, ``(left, right)`` for a stereo rig; the
        end-effector's marker (eye-to-hand) or the target's (eye-in-hand).
    target_views : tuple of View or None
        The target's own marker as the same cameras see it (eye-to-hand with a target), else None.
    """

    t: float
    views: tuple[View, ...]
    target_views: tuple[View, ...] | None = None

    @property
    def all_visible(self) -> bool:
        return all(v.all_visible for v in self.views)


@dataclass(frozen=True)
class JointState:
    """Joint positions ``q`` (n,) [rad] and velocities ``dq`` (n,) [rad/s]."""

    q: np.ndarray
    dq: np.ndarray


class Plant(Protocol):
    """What the runner needs from a plant."""

    command_kind: CommandKind
    time: float  # simulated time [s]

    def observe(self) -> Observation:
        """Take a vision frame now."""

    def joint_state(self) -> JointState | None:
        """Proprioception at the control rate; None for free-flying plants."""

    def apply(self, command: np.ndarray, dt: float) -> None:
        """Hold ``command`` (6,) for ``dt`` [s] and advance the plant."""

    def true_pose(self) -> np.ndarray:
        """Ground-truth pose (4, 4) the task is judged on (never shown to a controller)."""

    def features_at(self, T: np.ndarray) -> Observation:
        """The exact (noise-free) observation the plant would give at pose ``T`` (4, 4): the desired
        features of a teach-by-showing task."""


def _view(camera: PinholeCamera, P_c: np.ndarray) -> View:
    uv, visible = camera.project_visible(P_c)
    return View(uv, visible)


def _noisy(view: View, sigma_px: float, rng: np.random.Generator | None) -> View:
    if sigma_px <= 0 or rng is None:
        return view
    return View(view.uv + rng.normal(0.0, sigma_px, view.uv.shape), view.visible)


class FreeFlyingCamera:
    """Eye-in-hand ideal plant: a free-flying camera over a static target.

    State: ``T_target_camera`` (4, 4), the camera's pose in the target frame. Command: the camera's
    twist ``(v, w)`` in its own frame, integrated exactly, ``T <- T exp(xi dt)``.

    Parameters
    ----------
    camera : PinholeCamera
        The true camera.
    P_target : (N, 3) m
        Target points in the target frame.
    T_target_camera : (4, 4)
        Initial pose.
    pixel_noise_px : float
        Standard deviation of Gaussian pixel noise [px]; 0 for exact features.
    rng : numpy.random.Generator, optional
        Needed when ``pixel_noise_px > 0``.
    """

    command_kind = CommandKind.CAMERA_TWIST

    def __init__(self, camera: PinholeCamera, P_target, T_target_camera, *, pixel_noise_px: float = 0.0, rng=None):
        self.camera = camera
        self.P_target = as_array(P_target, "P_target", (None, 3))
        self.T_target_camera = as_transform(T_target_camera, "T_target_camera")
        self.pixel_noise_px = float(pixel_noise_px)
        self.rng = rng
        self.time = 0.0
        self._P_c_cache: tuple[bytes, np.ndarray] | None = None

    def _points_in_camera(self, T_target_camera: np.ndarray) -> np.ndarray:
        """The target points in the camera frame (N, 3) [m] at a pose, computed once per pose: a
        control step's ``observe()`` and ``depths()`` share them (keyed on the pose's bytes, so an
        in-place change of the pose is seen too)."""
        key = T_target_camera.tobytes()
        if self._P_c_cache is None or self._P_c_cache[0] != key:
            self._P_c_cache = (key, se3.inv_transform_points(T_target_camera, self.P_target))
        return self._P_c_cache[1]

    def features_at(self, T_target_camera: np.ndarray) -> Observation:
        return Observation(self.time, (_view(self.camera, self._points_in_camera(T_target_camera)),))

    def observe(self) -> Observation:
        obs = self.features_at(self.T_target_camera)
        if self.pixel_noise_px <= 0:
            return obs
        return Observation(obs.t, (_noisy(obs.views[0], self.pixel_noise_px, self.rng),))

    def joint_state(self) -> None:
        return None

    def apply(self, command: np.ndarray, dt: float) -> None:
        self.T_target_camera = self.T_target_camera @ se3.exp_twist(np.asarray(command, float) * dt)
        self.time += dt

    def true_pose(self) -> np.ndarray:
        return self.T_target_camera

    def bump_rig(self, T_c_cnew: np.ndarray) -> None:
        """Move the camera by ``T_c_cnew`` (4, 4), its new pose in the old camera frame (a bump)."""
        self.T_target_camera = self.T_target_camera @ as_transform(T_c_cnew, "T_c_cnew")

    def depths(self) -> np.ndarray:
        """True depths (N,) [m] of the target points in the camera frame."""
        return self._points_in_camera(self.T_target_camera)[:, 2].copy()


class FreeFlyingEndEffector:
    """Eye-to-hand ideal plant: a free-flying end-effector marker watched by a stereo rig.

    State: ``T_b_ee`` (4, 4), the end-effector frame in the robot base frame. The marker points
    ``P_ee`` are fixed in the end-effector frame; the *control point* is their centroid. Command: the
    control point's velocity and the angular velocity, both in the base frame (6,), integrated exactly
    (``p_c <- p_c + v dt``, ``R <- exp(w dt) R``).

    Parameters
    ----------
    rig : StereoRig
        The true stereo rig.
    T_b_cl : (4, 4)
        True pose of the left camera in the base frame (unknown to the controller).
    P_ee : (N, 3) m
        Marker points in the end-effector frame.
    T_b_ee : (4, 4)
        Initial pose.
    pixel_noise_px : float
        Standard deviation of Gaussian pixel noise [px].
    rng : numpy.random.Generator, optional
    rig_motion : callable, optional
        ``t -> T_b_cl(t)`` (4, 4): the rig moved during the run, never shown to the controller.
    """

    command_kind = CommandKind.EE_TWIST

    def __init__(self, rig: StereoRig, T_b_cl, P_ee, T_b_ee, *, pixel_noise_px: float = 0.0, rng=None, rig_motion=None):
        self.rig = rig
        self.T_b_cl = as_transform(T_b_cl, "T_b_cl")
        self.P_ee = as_array(P_ee, "P_ee", (None, 3))
        self.p_ee_control = self.P_ee.mean(axis=0)
        self._control_point = tuple(self.p_ee_control.tolist())  # the floats apply() works with
        self.T_b_ee = as_transform(T_b_ee, "T_b_ee")
        self.pixel_noise_px = float(pixel_noise_px)
        self.rng = rng
        self.rig_motion = rig_motion
        self.time = 0.0
        self._increment: tuple = (None, None, None)  # (command, dt), exp(w dt) row-major, v dt
        self._cameras_cache: tuple | None = None
        self._points_cache: tuple[bytes, np.ndarray, np.ndarray, np.ndarray] | None = None

    def _cameras(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``T_c_b`` (2, 4, 4), the base frame in the left and the right camera frames, and the cameras'
        intrinsics (2, 4) and sizes (2, 2) (:func:`stereo6d.camera.project_points`), rebuilt when the
        rig or its pose changes (keyed on the pose's bytes: an in-place change is seen too)."""
        key = self.T_b_cl.tobytes()
        cameras = self._cameras_cache
        if cameras is None or cameras[0] != key or cameras[1] is not self.rig:
            rig = self.rig
            T_cl_b = se3.inv(self.T_b_cl)
            self._cameras_cache = cameras = (key, rig, np.stack([T_cl_b, rig.T_cr_cl @ T_cl_b]),
                                             np.stack([rig.left.intrinsics, rig.right.intrinsics]),
                                             np.array([[rig.left.width, rig.left.height], [rig.right.width, rig.right.height]], float))
        return cameras[2], cameras[3], cameras[4]

    def _points_in_cameras(self, T_b_ee: np.ndarray) -> np.ndarray:
        """The marker points (2, N, 3) [m] in the left and the right camera frames with the end-effector
        at a pose, computed once per pose and rig pose: a vision frame's ``observe()`` and
        ``depths()`` share them (keyed on the pose's bytes, so an in-place change is seen too)."""
        T_c_b = self._cameras()[0]
        key = T_b_ee.tobytes()
        cache = self._points_cache
        if cache is None or cache[0] != key or cache[1] is not T_c_b or cache[2] is not self.P_ee:
            self._points_cache = cache = (key, T_c_b, self.P_ee, marker_points_in_cameras(T_c_b, T_b_ee, self.P_ee))
        return cache[3]

    def features_at(self, T_b_ee: np.ndarray) -> Observation:
        _, intrinsics, size = self._cameras()
        uv, visible = project_points(self._points_in_cameras(T_b_ee), intrinsics, size)
        return Observation(self.time, (View(uv[0], visible[0]), View(uv[1], visible[1])))

    def observe(self) -> Observation:
        obs = self.features_at(self.T_b_ee)
        if self.pixel_noise_px <= 0:
            return obs
        return Observation(obs.t, tuple(_noisy(v, self.pixel_noise_px, self.rng) for v in obs.views))

    def joint_state(self) -> None:
        return None

    @property
    def T_b_ee(self) -> np.ndarray:
        """The end-effector pose (4, 4) in the base frame; the array is built on first access after a
        step (a held step integrates on floats), and in-place changes of it are seen by the plant."""
        if self._T_b_ee is None:
            T_b_ee = np.array(self._pose_row)
            T_b_ee.shape = (4, 4)  # a flat list converts faster than a nested one, and this beats reshape()
            self._T_b_ee = T_b_ee
        return self._T_b_ee

    @T_b_ee.setter
    def T_b_ee(self, T_b_ee: np.ndarray) -> None:
        self._T_b_ee, self._pose_row = T_b_ee, None

    def _true_pose_row(self) -> list | tuple:
        """:meth:`true_pose` as 16 floats, row-major, without building the array (the runner's trace
        of a held step)."""
        return self._pose_row if self._T_b_ee is None else self._T_b_ee.ravel().tolist()

    def apply(self, command: np.ndarray, dt: float) -> None:
        # plain floats: this runs every control step, and a dozen numpy calls on 3x3 blocks cost
        # several times the arithmetic
        command = np.asarray(command, float)
        key = (command.tobytes(), dt)
        if key != self._increment[0]:  # a held command repeats its increment: exp(w dt), v dt
            vx, vy, vz, wx, wy, wz = command.tolist()
            self._increment = (key, se3.exp_so3_floats(wx * dt, wy * dt, wz * dt), (vx * dt, vy * dt, vz * dt))
        _, (e00, e01, e02, e10, e11, e12, e20, e21, e22), (dx, dy, dz) = self._increment
        r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz, _, _, _, _ = (
            self._pose_row if self._T_b_ee is None else self._T_b_ee.ravel().tolist())
        # R_new = exp(w dt) R
        n00, n01, n02 = e00 * r00 + e01 * r10 + e02 * r20, e00 * r01 + e01 * r11 + e02 * r21, e00 * r02 + e01 * r12 + e02 * r22
        n10, n11, n12 = e10 * r00 + e11 * r10 + e12 * r20, e10 * r01 + e11 * r11 + e12 * r21, e10 * r02 + e11 * r12 + e12 * r22
        n20, n21, n22 = e20 * r00 + e21 * r10 + e22 * r20, e20 * r01 + e21 * r11 + e22 * r21, e20 * r02 + e21 * r12 + e22 * r22
        # the control point c moves by v dt, the frame turns about it: p_new = p + (R - R_new) c + v dt
        cx, cy, cz = self._control_point
        self._T_b_ee, self._pose_row = None, (
            n00, n01, n02, px + (r00 - n00) * cx + (r01 - n01) * cy + (r02 - n02) * cz + dx,
            n10, n11, n12, py + (r10 - n10) * cx + (r11 - n11) * cy + (r12 - n12) * cz + dy,
            n20, n21, n22, pz + (r20 - n20) * cx + (r21 - n21) * cy + (r22 - n22) * cz + dz,
            0.0, 0.0, 0.0, 1.0,
        )
        self.time += dt
        if self.rig_motion is not None:
            self.T_b_cl = as_transform(self.rig_motion(self.time), "rig_motion(t)")

    def true_pose(self) -> np.ndarray:
        return self.T_b_ee

    def bump_rig(self, T_cl_clnew: np.ndarray) -> None:
        """Move the rig by ``T_cl_clnew`` (4, 4), the new left-camera pose in the old one, unknown to
        the controller; a ``rig_motion`` schedule keeps the bump from then on."""
        T_delta = as_transform(T_cl_clnew, "T_cl_clnew")
        self.T_b_cl = self.T_b_cl @ T_delta
        if self.rig_motion is not None:
            schedule = self.rig_motion
            self.rig_motion = lambda t: schedule(t) @ T_delta

    def depths(self) -> np.ndarray:
        """True depths (N,) [m] of the marker points in the left camera frame."""
        return self._points_in_cameras(self.T_b_ee)[0, :, 2].copy()

    def depths_in_cameras(self) -> np.ndarray:
        """True depths (2, N) [m] of the marker points in the left and the right camera frames."""
        return self._points_in_cameras(self.T_b_ee)[:, :, 2].copy()


def marker_points_in_cameras(T_c_b: np.ndarray, T_b_ee: np.ndarray, P_ee: np.ndarray) -> np.ndarray:
    """Marker points (..., V, N, 3) [m] in V camera frames: ``T_c_b`` (..., V, 4, 4) the base frame in
    each camera, ``T_b_ee`` (..., 4, 4) the end-effector pose, ``P_ee`` (N, 3) the marker points
    (:func:`stereo6d.linalg.transform`, so one trial and a batch round alike)."""
    P_b = transform(T_b_ee[..., :3, :3], T_b_ee[..., :3, 3], P_ee)
    return transform(T_c_b[..., :3, :3], T_c_b[..., :3, 3], P_b[..., None, :, :])


def _pose_row_source(plant) -> Callable[[], list | tuple] | None:
    """The plant's ``true_pose()`` as a callable returning its 16 floats row-major, when the plant
    (or the plant a wrapper delegates ``true_pose`` to) is a :class:`FreeFlyingEndEffector` that
    integrates on floats; else None (use ``true_pose()``)."""
    true_pose = getattr(plant, "true_pose", None)
    if getattr(true_pose, "__func__", None) is FreeFlyingEndEffector.true_pose:
        return true_pose.__self__._true_pose_row
    return None


def require_visible_pixels(view: View, name: str = "view") -> np.ndarray:
    """The view's pixels (N, 2), raising :class:`DegenerateGeometryError` when any is not measured
    (NaN): the controllers' policy for points behind a camera or lost."""
    if not all_finite(view.uv):
        raise DegenerateGeometryError(f"{name}: points {np.flatnonzero(~np.isfinite(view.uv[:, 0])).tolist()} are not measured")
    return view.uv
