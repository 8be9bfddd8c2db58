"""Position-based visual servoing (PBVS): estimate the target's pose from image points, then move a
fraction ``lambda`` of the remaining SE(3) error each step (Corke, *Robotics, Vision and Control*,
§15.1; the lecture's "PBVS" section).

Eye-in-hand (one camera, Corke §15.1)::

    T_c_t_hat  = PnP(P_t, s, K_nominal)                 pose of the target in the camera
    T_delta    = T_c_t_hat @ inv(T_c*_t)                camera motion to the goal (Corke's xi_Delta)
    T_step     = interp(T_delta, lambda)                translation lambda p, rotation exp(lambda log R)
    command    = log(T_step) / T_hold                   camera twist; the ideal plant moves exactly T_step

``T_hold`` is the time until the next frame (:func:`stereo6d.runner.frame_hold_s`): the runner holds
the command that long, so each image moves the camera ``lambda`` of the way whatever the interval
between frames (at 4 ms control and 30 ms vision, 32 and 28 ms in turn). The controller declares the
vision period it was built for (``vision_period``) and the runner refuses it in another loop.

The PnP solver is OpenCV's ``SOLVEPNP_SQPNP`` (globally optimal, no initial guess, valid for the
4 coplanar points of the baselines). ``SOLVEPNP_IPPE``, the planar method, was rejected: in OpenCV
5.1 it returned a wrong translation for Corke's square (a plane not through the model origin) and
NaN for a fronto-parallel view of a centred one; ``SOLVEPNP_ITERATIVE`` needs an initial guess.

Eye-to-hand (stereo rig)::

    P_cl_hat    = triangulate(s_l, s_r; nominal rig)
    T_cl_ee_hat = rigid alignment of the marker model P_ee to P_cl_hat (Kabsch through the SVD of
                  the cross-covariance; Umeyama without scale)
    T_step      = interp(inv(T_cl_ee_hat) @ T_cl_ee*_hat, lambda)   body-frame motion of the EE
    command     = (R_b_cl_nom dc_cl, R_b_cl_nom R_cl_ee_hat log(R_step)) / T_hold

with ``dc_cl = R_cl_ee_hat (R_step c_ee + p_step - c_ee)`` the centroid's displacement (the plant's
control point). The goal ``T_cl_ee*_hat`` is estimated from the desired features with the same
nominal rig (teach by showing): an eye-to-hand controller that does not know the rig's extrinsics
cannot use a goal given in the base frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import all_finite, as_array, as_transform
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.linalg import matvec
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput, frame_hold_s
from stereo6d.stereo import StereoRig

#: SQPnP stops at its own tolerance, so its pose is good to about 1e-4 (relative), and which
#: iteration it stops at depends on the last bits of its input; Levenberg-Marquardt on the
#: reprojection error from there converges to the digits of the data.
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)


def estimate_pose_pnp(P_t: np.ndarray, uv: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Pose ``T_c_t`` (4, 4) of a target in the camera frame from N >= 4 point correspondences, by
    OpenCV's ``SOLVEPNP_SQPNP`` (Terzakis & Lourakis, ECCV 2020: globally optimal, no initial guess,
    planar or not).

    Parameters
    ----------
    P_t : (N, 3) m
        Model points in the target frame.
    uv : (N, 2) px
        Their pixels.
    camera : PinholeCamera
        Nominal intrinsics (no distortion).

    Raises
    ------
    DegenerateGeometryError
        Fewer than 4 points, or OpenCV finds no finite solution.
    """
    P_t = as_array(P_t, "P_t", (None, 3))
    uv = as_array(uv, "uv", (P_t.shape[0], 2))
    if P_t.shape[0] < 4:
        raise DegenerateGeometryError(f"estimate_pose_pnp: expected >= 4 points, got {P_t.shape[0]}")
    ok, rvec, tvec = cv2.solvePnP(P_t, uv, camera.K, None, flags=cv2.SOLVEPNP_SQPNP)
    if not ok or not (all_finite(rvec) and all_finite(tvec)):
        raise DegenerateGeometryError("estimate_pose_pnp: cv2.solvePnP found no pose")
    rvec, tvec = cv2.solvePnPRefineLM(P_t, uv, camera.K, None, rvec, tvec, criteria=_REFINE_CRITERIA)
    if not (all_finite(rvec) and all_finite(tvec)):
        raise DegenerateGeometryError("estimate_pose_pnp: cv2.solvePnPRefineLM found no pose")
    return se3.make_T(se3.exp_so3(rvec.ravel()), tvec.ravel())


def rigid_align(P_b: np.ndarray, P_a: np.ndarray) -> np.ndarray:
    """Rigid transform ``T_a_b`` (4, 4) minimising ``sum |P_a - T_a_b P_b|^2`` (Kabsch 1976; Umeyama
    1991 without scale) through the SVD of the centred points' cross-covariance
    (:func:`rigid_align_batch`; tested against ``scipy.spatial.transform.Rotation.align_vectors``).

    Parameters
    ----------
    P_b : (N, 3) m
        Points in frame b (the model).
    P_a : (N, 3) m
        The same points measured in frame a.

    Raises
    ------
    DegenerateGeometryError
        Fewer than 3 points or collinear points (rotation not unique).
    """
    P_b = as_array(P_b, "P_b", (None, 3))
    P_a = as_array(P_a, "P_a", (P_b.shape[0], 3))
    if not non_collinear(P_b):
        raise DegenerateGeometryError("rigid_align: expected >= 3 non-collinear model points")
    return rigid_align_batch(P_b[None], P_a[None])[0]


def non_collinear(P: np.ndarray) -> np.ndarray:
    """Whether point sets (..., N, 3) [m] hold 3 or more non-collinear points (...,) bool, so that
    :func:`rigid_align_batch` has one rotation: the second singular value of the centred points
    above ``1e-9`` times the first."""
    P = np.asarray(P, float)
    if P.shape[-2] < 3:
        return np.zeros(P.shape[:-2], bool)
    S = np.linalg.svd(P - P.mean(axis=-2, keepdims=True), compute_uv=False)
    return S[..., 1] > 1e-9 * S[..., 0]


def rigid_align_batch(P_b: np.ndarray, P_a: np.ndarray) -> np.ndarray:
    """:func:`rigid_align` over a leading batch axis, without validation: ``T_a_b`` (n, 4, 4) of
    point sets ``P_b``, ``P_a`` (n, N, 3) [m], through one batched SVD of the cross-covariances
    ``H = sum (P_b - mu_b)(P_a - mu_a)^T``: ``R = V diag(1, 1, det(V U^T)) U^T`` (Kabsch)."""
    mu_b, mu_a = P_b.mean(axis=1), P_a.mean(axis=1)
    H = np.einsum("nki,nkj->nij", P_b - mu_b[:, None], P_a - mu_a[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.matmul(U, Vt)))
    d = np.where(d == 0, 1.0, d)
    D = np.ones((len(H), 3))
    D[:, 2] = d
    R_a_b = np.matmul(np.swapaxes(Vt, -1, -2) * D[:, None, :], np.swapaxes(U, -1, -2))
    T = np.zeros((len(H), 4, 4))
    T[:, :3, :3] = R_a_b
    T[:, :3, 3] = mu_a - np.einsum("nij,nj->ni", R_a_b, mu_b)
    T[:, 3, 3] = 1.0
    return T


@dataclass(frozen=True)
class _HeldStep:
    """The last vision frame a PBVS controller acted on, the command it gave and its log."""

    obs: Observation
    command: np.ndarray
    log: dict


def _held(state: _HeldStep | None, obs: Observation) -> ControlOutput | None:
    """The previous command while the runner holds the same frame (zero-order hold): the fraction
    ``lambda`` is taken once per image, as in Corke §15.1, not once per control step."""
    return ControlOutput(state.command, state, state.log) if state is not None and state.obs is obs else None


def _new_step(obs: Observation, command: np.ndarray, log: dict) -> ControlOutput:
    return ControlOutput(command, _HeldStep(obs, command, log), log)


def _check_settings(gain: float, vision_period: float | None) -> None:
    if not (np.isfinite(gain) and 0 < gain <= 1):
        raise ConfigError(f"gain: expected the PBVS fraction lambda in (0, 1], got {gain}")
    if vision_period is not None and not (np.isfinite(vision_period) and vision_period > 0):
        raise ConfigError(f"vision_period: expected a positive number of seconds or None, got {vision_period}")


@dataclass(frozen=True)
class PBVSEyeInHand:
    """Monocular eye-in-hand PBVS (Corke §15.1); command ``CommandKind.CAMERA_TWIST``.

    Attributes
    ----------
    camera : PinholeCamera
        Nominal intrinsics for PnP.
    P_target : (N, 3) m
        Target model points in the target frame (N >= 4).
    T_camera_target_desired : (4, 4)
        Desired pose of the target in the camera frame (Corke's ``pose_d``).
    gain : float
        Fraction ``lambda`` in (0, 1] of the remaining motion per vision frame.
    vision_period : float or None, s
        The loop's :attr:`~stereo6d.runner.LoopSettings.vision_period` (None: a frame every control
        step); each command is held until the next frame of that schedule.
    """

    camera: PinholeCamera
    P_target: np.ndarray
    T_camera_target_desired: np.ndarray
    gain: float = 0.1
    vision_period: float | None = None
    command_kind: CommandKind = field(default=CommandKind.CAMERA_TWIST, init=False)
    _T_target_cdesired: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        P = as_array(self.P_target, "P_target", (None, 3))
        if P.shape[0] < 4:
            raise ConfigError(f"P_target: expected >= 4 points for PnP, got {P.shape[0]}")
        _check_settings(self.gain, self.vision_period)
        object.__setattr__(self, "P_target", P)
        object.__setattr__(self, "_T_target_cdesired", se3.inv(as_transform(self.T_camera_target_desired, "T_camera_target_desired")))

    def initial_state(self, obs: Observation, joints: JointState | None) -> _HeldStep | None:
        """No frame seen yet."""
        return None

    def step(self, state: _HeldStep | None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One step per vision frame: estimate ``T_c_t``, move ``lambda`` of the way to ``T_c*_t``
        over the frame period (the command is held while the frame is).

        Returns
        -------
        ControlOutput
            ``command`` (6,) camera twist [m/s, rad/s] (``log(T_step)/T_hold``); log
            ``est_position_error_m`` and ``est_rotation_error_deg`` (the estimated remaining motion;
            no ``cond``: no interaction matrix is inverted).
        """
        held = _held(state, obs)
        if held is not None:
            return held
        uv = require_visible_pixels(obs.views[0], "views[0]")
        T_c_t = estimate_pose_pnp(self.P_target, uv, self.camera)
        T_delta = T_c_t @ self._T_target_cdesired
        command = se3.log_twist(se3.interpolate(T_delta, self.gain)) / frame_hold_s(t, dt, self.vision_period)
        return _new_step(obs, command, _log(T_delta))


@dataclass(frozen=True)
class PBVSStereo:
    """Stereo eye-to-hand PBVS: triangulation with the nominal rig, rigid alignment to the marker
    model, a ``lambda`` fraction of the remaining motion as an EE twist (``CommandKind.EE_TWIST``).

    Attributes
    ----------
    nominal_rig : StereoRig
        The rig the controller believes.
    T_b_cl_nominal : (4, 4)
        Assumed left-camera pose in the base frame (only its rotation is used).
    P_ee : (N, 3) m
        Marker model in the end-effector frame (N >= 3, not collinear).
    uv_desired_l, uv_desired_r : (N, 2) px
        Desired features; the goal pose ``T_cl_ee*`` is estimated from them with the nominal rig.
    gain : float
        Fraction ``lambda`` in (0, 1] of the remaining motion per vision frame.
    vision_period : float or None, s
        The loop's :attr:`~stereo6d.runner.LoopSettings.vision_period` (None: a frame every control
        step); each command is held until the next frame of that schedule.
    """

    nominal_rig: StereoRig
    T_b_cl_nominal: np.ndarray
    P_ee: np.ndarray
    uv_desired_l: np.ndarray
    uv_desired_r: np.ndarray
    gain: float = 0.1
    vision_period: float | None = None
    command_kind: CommandKind = field(default=CommandKind.EE_TWIST, init=False)
    _T_cl_ee_desired: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        _check_settings(self.gain, self.vision_period)
        object.__setattr__(self, "T_b_cl_nominal", as_transform(self.T_b_cl_nominal, "T_b_cl_nominal"))
        object.__setattr__(self, "P_ee", as_array(self.P_ee, "P_ee", (None, 3)))
        object.__setattr__(self, "_T_cl_ee_desired", self.estimate_T_cl_ee(self.uv_desired_l, self.uv_desired_r))

    def estimate_T_cl_ee(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Marker pose ``T_cl_ee`` (4, 4) in the (nominal) left camera from stereo pixels (N, 2) each."""
        return rigid_align(self.P_ee, self.nominal_rig.triangulate(uv_l, uv_r))

    def initial_state(self, obs: Observation, joints: JointState | None) -> _HeldStep | None:
        """No frame seen yet."""
        return None

    def step(self, state: _HeldStep | None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One step per vision frame (held while the frame is); see the module docstring.

        Returns
        -------
        ControlOutput
            ``command`` (6,): centroid velocity and angular velocity in the base frame [m/s, rad/s];
            log as :meth:`PBVSEyeInHand.step`.
        """
        held = _held(state, obs)
        if held is not None:
            return held
        uv_l = require_visible_pixels(obs.views[0], "views[0]")
        uv_r = require_visible_pixels(obs.views[1], "views[1]")
        T_cl_ee = self.estimate_T_cl_ee(uv_l, uv_r)
        command, T_delta = stereo_pbvs_commands(T_cl_ee[None], self._T_cl_ee_desired[None], np.array([self.gain]),
                                                self.P_ee.mean(axis=0)[None], self.T_b_cl_nominal[None, :3, :3])
        return _new_step(obs, command[0] / frame_hold_s(t, dt, self.vision_period), _log(T_delta[0]))


def stereo_pbvs_commands(T_cl_ee: np.ndarray, T_cl_ee_desired: np.ndarray, gain: np.ndarray, c_ee: np.ndarray,
                         R_b_cl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stereo PBVS step of a batch (module docstring): the motion ``T_delta = inv(T_cl_ee)
    T_cl_ee*`` (n, 4, 4), its fraction ``gain`` (n,), and the end-effector displacement it asks for
    over one period, ``(R_b_cl dc_cl, R_b_cl R_cl_ee log(R_step))`` (n, 6) [m, rad] (divide by the
    period for the command).

    Parameters
    ----------
    T_cl_ee, T_cl_ee_desired : (n, 4, 4)
        Estimated current and goal marker poses in the (nominal) left camera.
    gain : (n,)
    c_ee : (n, 3) m
        The control point (marker centroid) in the end-effector frame.
    R_b_cl : (n, 3, 3)
        Assumed left-camera orientation in the base frame.
    """
    T_delta = np.matmul(se3.inv(T_cl_ee), T_cl_ee_desired)
    R_step = se3.exp_so3(gain[:, None] * se3.log_so3(T_delta[:, :3, :3]))
    p_step = gain[:, None] * T_delta[:, :3, 3]
    R_cl_ee = T_cl_ee[:, :3, :3]
    dc_cl = matvec(R_cl_ee, (matvec(R_step, c_ee) + p_step) - c_ee)
    w_cl = matvec(R_cl_ee, se3.log_so3(R_step))
    return np.concatenate([matvec(R_b_cl, dc_cl), matvec(R_b_cl, w_cl)], axis=1), T_delta


def _log(T_delta: np.ndarray) -> dict:
    dp, dr = se3.pose_error(np.eye(4), T_delta)
    return {"est_position_error_m": dp, "est_rotation_error_deg": float(np.degrees(dr))}
