"""The plant protocol every controller runs against, its observation types, and the two ideal
kinematic plants (exact projection, exact integration) used for fast tests and Monte Carlo runs.

A plant is what the runner steps: it takes a command of one :class:`CommandKind`, advances by ``dt``,
and yields camera observations. The PyBullet plant in ``sim/`` implements the same protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import all_finite, as_array, as_transform
from stereo6d.errors import DegenerateGeometryError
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
        return bool(np.all(self.visible))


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
        self.T_b_ee = as_transform(T_b_ee, "T_b_ee")
        self.pixel_noise_px = float(pixel_noise_px)
        self.rng = rng
        self.rig_motion = rig_motion
        self.time = 0.0

    def features_at(self, T_b_ee: np.ndarray) -> Observation:
        P_cl = se3.inv_transform_points(self.T_b_cl, se3.transform_points(T_b_ee, self.P_ee))
        P_cr = se3.transform_points(self.rig.T_cr_cl, P_cl)
        return Observation(self.time, (_view(self.rig.left, P_cl), _view(self.rig.right, P_cr)))

    def observe(self) -> Observation:
        obs = self.features_at(self.T_b_ee)
        if self.pixel_noise_px <= 0:
            return obs
        return Observation(obs.t, tuple(_noisy(v, self.pixel_noise_px, self.rng) for v in obs.views))

    def joint_state(self) -> None:
        return None

    def apply(self, command: np.ndarray, dt: float) -> None:
        command = np.asarray(command, float)
        R = self.T_b_ee[:3, :3]
        R_new = se3.exp_so3(command[3:] * dt) @ R
        # the control point moves by v dt, the frame turns about it
        self.T_b_ee = se3.make_T(R_new, self.T_b_ee[:3, 3] + (R - R_new) @ self.p_ee_control + command[:3] * dt)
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
        return se3.inv_transform_points(self.T_b_cl, se3.transform_points(self.T_b_ee, self.P_ee))[:, 2]


def require_visible_pixels(view: View, name: str = "view") -> np.ndarray:
    """The view's pixels (N, 2), raising :class:`DegenerateGeometryError` when any is not measured
    (NaN): the controllers' policy for points behind a camera or lost."""
    if not all_finite(view.uv):
        raise DegenerateGeometryError(f"{name}: points {np.flatnonzero(~np.isfinite(view.uv[:, 0])).tolist()} are not measured")
    return view.uv
