"""The closed-loop sliding-mode controller (:class:`SlidingModeController`, runner protocol): per
vision frame ``W_s`` and ``J_img_hat``, per control step the torque law
(:func:`stereo6d.control.sliding_mode.torque.smc_torque_step`) or the velocity-level law, the hold
while the features are lost, and the measured visual rate
(:class:`stereo6d.estimation.VisualRateObserver`).

Decisions [D] (method.md leaves them open):

* ``W_s_dot`` in ``S`` (:attr:`SlidingModeGains.rate_source`). ``MODEL`` (default, method.md §3):
  ``W_s_dot = J_img_hat J_R q_dot``. With the inner loop at ``S_q = 0`` this equals ``Wr_dot``, so
  ``S_s = -gamma sigma`` whatever the visual error is: the surface runs through the same wrong
  ``J_img_hat`` as the command, ``sigma`` rejects only joint-loop errors, and a task moving at
  ``W_task_dot`` under ``Q = J_img J_img_hat^-1 != I`` leaves ``dW ~ (I - Q^-1) W_task_dot / alpha``
  (:func:`stereo6d.target_tracking.miscalibration_residual`). ``MEASURED``:
  ``W_s_dot = J_img_hat J_R q_dot + b_hat`` with ``b_hat`` the low-frequency discrepancy between
  the measured visual rate and the model rate (:class:`stereo6d.estimation.VisualRateObserver`: a
  Kalman filter on the end-effector's own ``W_s`` with the model rate as known input, vision rate,
  then a low-pass of time constant ``rate_tau_s``), and the joint reference asks the model for ``Wr_dot - b_hat``
  (``q_dot_r = J_R^# J_img_hat^-1 (Wr_dot - b_hat)``; ``b_hat``'s rate is left out of
  ``q_ddot_r``). Then on the manifold the true ``dW_dot = -alpha dW`` (up to the error of
  ``b_hat``) and ``dW -> 0`` for any ``Q`` with a stable fixed point of
  ``b = (Q - I)(Wr_dot - b)``, i.e. ``Q + Q^T > 0`` (method.md §2). Without the ``- b_hat`` in the
  reference ``sigma`` has to grow to ``b_hat / gamma`` at a slew rate of at most ``gamma``
  (200 px/s^2), which on E5 took ~2 s for the ~200 px/s of the 35 deg rig error. Measured:
  pinocchio arm with exact features, 30 ms vision, rig rotation 35 deg wrong, task at
  (120, -80, 60) px/s (tests/test_sliding_mode.py): steady error 8.15 px (MODEL) vs 0.01 px
  (MEASURED). E5 (PyBullet, 35 deg rig move, target feedforward, images with 2 x 2 samples per
  pixel and coverage centroids): late RMS error 19.4 -> 2.9 px on the line, 19.7 (predicted) ->
  4.7 px on the circle, with ``filtered_pose`` and ``rate_tau_s = 0.03`` (4.2 px on the line with
  the raw pose and 0.1 s); what is left is a 1-3 Hz motion of the arm of a few px that is there
  without any rig move too (line 2.0 px, circle 3.2 px late RMS). MODEL stays the default because MEASURED is not better
  everywhere: without feedforward the measured rate also sees the rig moved by hand (which the
  model rate ignores) while ``W_sd_dot = 0`` says the task is still, so the law drags the arm
  along with the rig (E5 static target without feedforward: RMS 6.3 -> 22.9 px, peak 32 -> 57 px);
  and ``b_hat`` lags a fast regulation transient (``b = (Q - I) u`` follows ``u``), so the arm
  overshoots and settles slower (E3 quick, exact features, 30 deg rig error: regulation final error
  0.06 -> 2.4 px after 3 s, convergence rate 4.9 -> 1.5 1/s; its circle tracking 21.8 -> 5.6 px).
  :attr:`SlidingModeGains.filtered_pose` (``dW`` from the observer's ``W_s``) stays off by
  default: on images with one sample per pixel it did not cut the E5 error (line 9.8 -> 13.3 px
  late RMS with MEASURED); on supersampled images it helps a little (line 4.2 -> 3.4 px).
* ``J_img_hat``'s rig orientation (:attr:`SlidingModeGains.rig_rotation`). ``ASSUMED`` (default,
  method.md §2-3): the ``R_b_cl`` given to the controller, fixed; the law then relies on
  ``Q + Q^T > 0`` alone. ``ESTIMATED``: each measured frame gives
  ``R_V_b = R_V_s R_b_m(q)^T`` from the end-effector marker's visual orientation and the arm's
  forward kinematics at the joint positions of the step the frame arrives at (its capture, unless
  the loop adds frame latency; :func:`stereo6d.visual_space.rig_orientation_from_marker`), low-passed on SO(3) with time
  constant ``rig_tau_s``; the first measured frame starts it. Nothing is told to the controller:
  the estimate uses only its images and its own kinematic model. It makes ``Q -> I`` once the rig
  stops, which the measured rate alone does not: with ``Q != I`` the observer's loop
  ``b_hat = H (Q - I)(Wr_dot - b_hat)`` has a gain of ``2 sin(phi / 2)`` (0.6 at 35 deg) at a
  phase of ``90 + phi / 2`` deg, which with the observer's lag rings at 1-3 Hz (its analysis and
  the residual form scaled by the marker's rig estimate, :attr:`SlidingModeGains.rate_rig_scaled`,
  in :class:`stereo6d.estimation.VisualRateObserver`). It does not see the
  rig's *motion* (a moving rig shifts ``W_s`` with the arm still), so during a hand move the
  measured rate is still needed. Measured (tests/test_sliding_mode.py, pinocchio arm, exact
  features, 35 deg wrong, task at (120, -80, 60) px/s): steady error 8.15 px (ASSUMED) vs 0.03 px
  (ESTIMATED, model rate); E5 numbers in the study's notes.

Validation happens once, at the public boundaries (:class:`SlidingModeController`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.control.sliding_mode.gains import RateSource, RigRotation, SlidingModeGains
from stereo6d.control.sliding_mode.surface import _ZERO6, SurfaceState
from stereo6d.control.sliding_mode.torque import SmcParams, SmcState, SmcInputs, _norm, hold_torque, init_smc_state, make_smc_params, smc_torque_step
from stereo6d.control.sliding_mode.velocity import _velocity_law
from stereo6d.dynamics import ArmDynamics
from stereo6d.errors import ConfigError, DegenerateGeometryError, ShapeError
from stereo6d.estimation import TargetFilterConfig, VisualRateObserver
from stereo6d.plants import CommandKind, JointState, Observation
from stereo6d.runner import ControlOutput
from stereo6d.visual_space import (
    VisualMeasurement,
    VisualSpace,
    image_jacobian,
    image_jacobian_cond,
    image_jacobian_inv,
    marker_points_frame,
    rig_orientation_from_marker,
)


#: ``(t, obs) -> (W_sd, W_sd_dot, W_sd_ddot)``, each (6,) [px, rad; px/s, rad/s; px/s^2, rad/s^2]:
#: the desired visual pose at control time ``t`` [s] given the latest vision frame ``obs`` (a
#: target-relative provider reads ``obs.target_views``; a plain trajectory ignores it).
DesiredProvider = Callable[[float, Observation], tuple[np.ndarray, np.ndarray, np.ndarray]]


def from_trajectory(trajectory: Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]) -> DesiredProvider:
    """A :data:`DesiredProvider` from a trajectory ``t -> (W, W_dot, W_ddot)`` (e.g.
    :class:`stereo6d.trajectories.CircleTrajectory`) that ignores the observation."""
    if not callable(trajectory):
        raise ConfigError(
            f"from_trajectory: expected a callable t -> (W, W_dot, W_ddot), got {type(trajectory).__name__}"
        )
    return lambda t, obs: trajectory(t)


class VisionFrame(NamedTuple):
    """What one vision frame gives the controller.

    Attributes
    ----------
    obs : Observation
    measurement : VisualMeasurement or None
        None when a marker point is not measured (features lost).
    J_img_hat, J_img_hat_inv : (6, 6) or None
        Estimated image Jacobian at the measured ``theta_s`` and its closed-form inverse.
    cond : float
        Unit-free condition number of ``J_img_hat`` (:func:`stereo6d.visual_space.image_jacobian_cond`).
    R_V_b : (3, 3) or None
        The rig orientation ``J_img_hat`` uses (:attr:`SlidingModeGains.rig_rotation`); None before
        the first measured frame.
    rate_loop_gain : (6, 6) or None
        With :attr:`SlidingModeGains.rate_rig_scaled`, ``Q_hat^-1 = J_img_hat J_img(R_est)^-1``
        for the rig orientation ``R_est`` this frame's marker implies (the observer's loop gain);
        None otherwise.
    """

    obs: Observation
    measurement: VisualMeasurement | None
    J_img_hat: np.ndarray | None
    J_img_hat_inv: np.ndarray | None
    cond: float
    R_V_b: np.ndarray | None = None
    rate_loop_gain: np.ndarray | None = None


class SmcControllerState(NamedTuple):
    """State of :class:`SlidingModeController`: the last frame, the law's state, its resolved
    parameters (torque level; None at velocity level), while the features are lost the joint
    positions ``q_hold`` (n,) [rad] it holds (None otherwise), and the :class:`VisualRateObserver`
    (None with :attr:`RateSource.MODEL` and the raw pose, or before the first measured frame)."""

    frame: VisionFrame
    law: SmcState
    params: SmcParams | None
    q_hold: np.ndarray | None = None
    observer: VisualRateObserver | None = None


_NAN6 = np.full(6, np.nan)
_NAN6.flags.writeable = False
_NAN33 = np.full((3, 3), np.nan)
_NAN33.flags.writeable = False


class SlidingModeController:
    """The 6D visual sliding-mode law on a plant with joints (runner protocol, state in, state out).

    Per step: the 6D visual pose ``W_s`` measured from the latest frame's two views with the
    **nominal** rig (``space``, once per frame), ``J_img_hat`` from the **assumed** rig orientation
    or, with :attr:`RigRotation.ESTIMATED`, the one the frame's marker implies (once per frame),
    ``J_R`` from the controller's arm model, the desired pose from ``desired``, then
    :func:`smc_torque_step` (``command_kind`` JOINT_TORQUE) or the velocity-level law
    (JOINT_VELOCITY, ``q_dot_cmd = q_dot_r`` with the measured ``q_dot``).

    Lost features (a point not measured or not visible, with the runner's
    ``on_features_lost="continue"``): the command holds the arm at the joint positions of the first
    lost step (:func:`hold_torque`, or ``q_dot_cmd = alpha (q_hold - q)``) and neither ``sigma`` nor
    ``Theta_hat`` is integrated; when the features come back
    the surface restarts at the current ``S`` (``S_d`` re-anchored, no reaching phase, ``sigma``
    kept).

    Parameters
    ----------
    dynamics : ArmDynamics
        The controller's model of the arm: kinematics (marker frame) and regressor.
    space : VisualSpace
        The controller's visual space: nominal rig, virtual frame, ``rho``.
    R_b_cl_assumed : (3, 3)
        Assumed orientation of the left camera in the base frame; ``J_img_hat`` uses
        ``R_hat_V_b = R_V_cl R_b_cl_assumed^T``.
    desired : DesiredProvider or (6,)
        ``(t, obs) -> (W_sd, W_sd_dot, W_sd_ddot)`` (see :func:`from_trajectory`), or a fixed
        ``W_sd`` [px, rad] for regulation.
    gains : SlidingModeGains
        Variant and gains.
    theta_hat0 : (10 n,), optional
        Initial parameter estimate (default: ``dynamics.theta``, the nominal model).
    command_kind : CommandKind
        ``JOINT_TORQUE`` [N m] or ``JOINT_VELOCITY`` [rad/s].
    marker_points : (4, 3) m, optional
        The marker's points in the ``dynamics``' marker frame, in the order the images give them.
        ``W_s`` measures the frame they define (centroid, a/b axes;
        :func:`stereo6d.visual_space.marker_points_frame`), so ``J_R`` and the estimated rig
        orientation are taken at that frame (:attr:`dynamics` is then the arm re-anchored there).
        None: the marker frame is assumed to be that frame (a centred square listed from its
        (+x, +y) corner); listing the same square from another corner is then a 90 deg rig error,
        an off-centre marker a wrong ``J_R``.

    Notes
    -----
    Log keys per step: ``W_s``, ``W_sd``, ``dW`` (6,) [px, rad], ``S_s``, ``sigma`` (6,), ``S_q``
    (n,) [rad/s] (NaN at velocity level), ``tau`` (n,) [N m] (NaN at velocity level),
    ``saturated`` (bool, any joint at its torque limit), ``theta_hat_norm``, ``cos_beta_s``,
    ``cond_J_R`` (Frobenius condition number of ``J_R``), ``mu_J_R`` (its damping), ``cond``
    (unit-free condition number of ``J_img_hat``, the runner's SINGULAR test; left out while
    holding, when no ``J_img_hat`` is inverted), ``holding`` (features lost: the measured values NaN,
    the joints held), and
    the :class:`VisualRateObserver`'s ``W_s_dot_bias`` (``b_hat``, (6,) px/s, rad/s) and
    ``W_s_filtered`` ((6,) px, rad, at the frame's capture time), NaN without an observer; with
    :attr:`RigRotation.ESTIMATED` also ``R_V_b_hat`` (3, 3), the rig orientation ``J_img_hat`` used.
    ``W_s`` is always the raw frame's pose; ``dW`` uses ``W_s_filtered`` with
    :attr:`SlidingModeGains.filtered_pose`.
    """

    def __init__(self, dynamics: ArmDynamics, space: VisualSpace, R_b_cl_assumed: np.ndarray,
                 desired: DesiredProvider | np.ndarray, *, gains: SlidingModeGains = SlidingModeGains(),
                 theta_hat0: np.ndarray | None = None, command_kind: CommandKind = CommandKind.JOINT_TORQUE,
                 marker_points: np.ndarray | None = None):
        if not isinstance(dynamics, ArmDynamics):
            raise ConfigError(f"dynamics: expected an ArmDynamics, got {type(dynamics).__name__}")
        if not isinstance(space, VisualSpace):
            raise ConfigError(f"space: expected a VisualSpace, got {type(space).__name__}")
        if not isinstance(gains, SlidingModeGains):
            raise ConfigError(f"gains: expected SlidingModeGains, got {type(gains).__name__}")
        if command_kind not in (CommandKind.JOINT_TORQUE, CommandKind.JOINT_VELOCITY):
            raise ConfigError(f"command_kind: expected joint_torque or joint_velocity, got {command_kind!r}")
        if dynamics.n_joints != 6:
            raise ConfigError(f"dynamics: expected a 6-joint arm (square J_R), got {dynamics.n_joints} joints")
        R = as_array(R_b_cl_assumed, "R_b_cl_assumed", (3, 3))
        as_transform(se3.make_T(R, np.zeros(3)), "R_b_cl_assumed")
        if marker_points is not None:
            T_m_s = marker_points_frame(marker_points)
            if not np.allclose(T_m_s, np.eye(4), rtol=0.0, atol=1e-12):
                dynamics = dynamics.with_marker_frame(dynamics.T_flange_marker @ T_m_s)
        self.dynamics = dynamics
        self.space = space
        self.R_hat_V_b = space.frame.R_V_cl @ R.T
        self.gains = gains
        self.command_kind = command_kind
        if theta_hat0 is None:
            self.theta_hat0 = dynamics.theta
        else:
            self.theta_hat0 = as_array(theta_hat0, "theta_hat0", (dynamics.n_params,)).copy()
        if callable(desired):
            self.desired = desired
        else:
            W = as_array(desired, "desired", (6,)).copy()
            self.desired = lambda t, obs: (W, _ZERO6, _ZERO6)
        n = dynamics.n_joints
        self._nan_n = np.full(n, np.nan)
        self._observe = gains.rate_source is RateSource.MEASURED or gains.filtered_pose
        # the estimated rig needs no scaling: its J_img_hat already makes Q_hat = I
        self._rig_scaled = (gains.rate_rig_scaled and gains.rate_source is RateSource.MEASURED
                            and gains.rig_rotation is RigRotation.ASSUMED)
        self._rate_filter = TargetFilterConfig(q_px=gains.rate_q_px, q_rad=gains.rate_q_rad)

    # -- per frame
    def frame(self, obs: Observation, q: np.ndarray | None = None, previous: VisionFrame | None = None) -> VisionFrame:
        """Measure ``W_s`` and build ``J_img_hat`` and its inverse for a vision frame (method.md §2);
        a frame whose marker is not measured whole gives ``measurement = None``.

        Parameters
        ----------
        obs : Observation
        q : (n,) rad, optional
            Joint positions at the frame's capture; needed with ``RigRotation.ESTIMATED``.
        previous : VisionFrame, optional
            The frame before, whose ``R_V_b`` the estimate low-passes from (none: start at this
            frame's estimate).

        Raises
        ------
        DegenerateGeometryError
            ``J_img_hat`` at the Euler singularity (``cos beta_s = 0``).
        ConfigError
            ``RigRotation.ESTIMATED`` without ``q``.
        """
        if len(obs.views) != 2:
            raise ShapeError(f"obs.views: expected (left, right), got {len(obs.views)} views")
        R_before = None if previous is None else previous.R_V_b
        if not obs.all_visible:
            return VisionFrame(obs, None, None, None, math.nan, R_before)
        try:
            m = self.space.measure(obs.views[0].uv, obs.views[1].uv)
        except DegenerateGeometryError:
            return VisionFrame(obs, None, None, None, math.nan, R_before)
        theta = m.W_s[3:]
        rho = self.space.rho
        R_V_b = self.R_hat_V_b
        if self.gains.rig_rotation is RigRotation.ESTIMATED or self._rig_scaled:
            if q is None:
                raise ConfigError("SlidingModeController.frame: the marker's rig orientation needs the joint positions q")
            R_est = rig_orientation_from_marker(theta, self.dynamics.marker_pose(q)[:3, :3])
        if self.gains.rig_rotation is RigRotation.ESTIMATED:
            R_V_b = R_est
            if R_before is not None:
                # first-order low-pass on SO(3): a fraction 1 - exp(-dt / tau) of the way to the new estimate
                tau = self.gains.rig_tau_s
                k = 1.0 - math.exp(-(obs.t - previous.obs.t) / tau) if tau > 0.0 else 1.0
                R_V_b = R_before @ se3.exp_so3(k * se3.log_so3(R_before.T @ R_V_b))
        J_hat = image_jacobian(theta, R_V_b, rho)
        # the observer's loop gain Q_hat^-1 = J_img_hat J_img(R_est)^-1 (rho cancels)
        loop_gain = J_hat @ image_jacobian_inv(theta, R_est, rho) if self._rig_scaled else None
        return VisionFrame(obs, m, J_hat, image_jacobian_inv(theta, R_V_b, rho), image_jacobian_cond(m.W_s[4]), R_V_b,
                           loop_gain)

    # -- protocol
    def initial_state(self, obs: Observation, joints: JointState | None) -> SmcControllerState:
        """Gains resolved at the initial joint positions (``K_d = kd_scale H(q0)``), the surface at
        ``t0`` (first step), ``Theta_hat = theta_hat0``.

        Raises
        ------
        ConfigError
            No joint state (a free-flying plant).
        """
        q0 = self._joints(joints)[0]
        params = None
        if self.command_kind is CommandKind.JOINT_TORQUE:
            params = make_smc_params(self.dynamics, q0, self.theta_hat0, self.gains)
        return SmcControllerState(self.frame(obs, q0), init_smc_state(self.theta_hat0), params)

    def _joints(self, joints: JointState | None) -> tuple[np.ndarray, np.ndarray]:
        if joints is None:
            raise ConfigError("SlidingModeController: expected a plant with joints (joint_state() is None)")
        q, dq = joints.q, joints.dq
        n = self.dynamics.n_joints
        if getattr(q, "shape", None) != (n,) or getattr(dq, "shape", None) != (n,):
            raise ShapeError(f"joints: expected q and dq of shape ({n},), got {np.shape(q)} and {np.shape(dq)}")
        if not math.isfinite(q.sum() + dq.sum()):
            raise ShapeError("joints: expected finite q and dq, got non-finite values")
        return q, dq

    def step(
        self, state: SmcControllerState, obs: Observation, joints: JointState | None, t: float, dt: float
    ) -> ControlOutput:
        """One control step.

        Parameters
        ----------
        state : SmcControllerState
        obs : Observation
            Latest frame (zero-order hold): ``views = (left, right)`` of the end-effector marker.
        joints : JointState
            ``q`` (n,) [rad], ``dq`` (n,) [rad/s].
        t, dt : float, s
            Control time and period.

        Returns
        -------
        ControlOutput
            ``command`` (n,) [N m] or [rad/s]; ``state``; ``log`` (keys in the class notes).

        Raises
        ------
        ShapeError
            Joint state or desired pose of the wrong shape or non-finite, ``dt <= 0``.
        """
        q, dq = self._joints(joints)
        if not dt > 0.0:
            raise ShapeError(f"dt: expected a control period > 0 s, got {dt}")
        new_frame = state.frame.obs is not obs
        frame = self.frame(obs, q, state.frame) if new_frame else state.frame
        m = frame.measurement
        law = state.law
        observer = state.observer
        if m is None:
            if observer is not None and new_frame:
                observer.update(obs.t, None)
            q_hold = q.copy() if state.q_hold is None else state.q_hold
            if self.command_kind is CommandKind.JOINT_TORQUE:
                command = hold_torque(self.dynamics, state.params, law.theta_hat, q, dq, q_hold)
            else:
                command = self.gains.alpha * (q_hold - q)
            log = self._log(_NAN6, _NAN6, _NAN6, _NAN6, law.surface.sigma, self._nan_n, command, _norm(law.theta_hat),
                            math.nan, math.nan, math.nan, math.nan, True, state.params, observer, frame)
            return ControlOutput(command, SmcControllerState(frame, law, state.params, q_hold, observer), log)
        W_sd, Wd_dot, Wd_ddot = self.desired(t, obs)
        _check_desired(W_sd, Wd_dot, Wd_ddot)
        if state.q_hold is not None:
            law = SmcState(SurfaceState(None, 0.0, law.surface.sigma), law.theta_hat)
        if self._observe:
            if observer is None or state.q_hold is not None:
                # first frame, or back from lost features (the arm moved unobserved): restart at this
                # frame, keeping the bias (the rig error did not change)
                observer = VisualRateObserver(m.W_s, obs.t, self._rate_filter, self.gains.rate_tau_s,
                                              None if observer is None else observer.bias, self._rig_scaled,
                                              frame.rate_loop_gain)
            elif new_frame:
                observer.update(obs.t, m.W_s, self._covariance(obs), frame.rate_loop_gain)
        W_s = observer.W_s if self.gains.filtered_pose else m.W_s
        bias = observer.bias if self.gains.rate_source is RateSource.MEASURED else _ZERO6
        if self.command_kind is CommandKind.JOINT_TORQUE:
            inputs = SmcInputs(q, dq, W_s, frame.J_img_hat, frame.J_img_hat_inv, W_sd, Wd_dot, Wd_ddot, bias)
            command, law, slog = smc_torque_step(law, inputs, self.dynamics, state.params, dt)
            log = self._log(m.W_s, W_sd, slog.dW, slog.S_s, slog.sigma, slog.S_q, command, slog.theta_hat_norm, m.cos_beta,
                            slog.cond_J_R, slog.mu, frame.cond, False, state.params, observer, frame)
        else:
            J_R = self.dynamics.marker_jacobian(q)
            command, surface, slog = _velocity_law(law.surface, W_s, frame.J_img_hat, frame.J_img_hat_inv, J_R, dq,
                                                   W_sd, Wd_dot, dt, self.gains, bias)
            law = SmcState(surface, law.theta_hat)
            log = self._log(m.W_s, W_sd, slog.dW, slog.S_s, slog.sigma, self._nan_n, None, _norm(law.theta_hat), m.cos_beta,
                            slog.cond_J_R, slog.mu, frame.cond, False, None, observer, frame)
        if observer is not None:
            observer.advance(slog.W_s_dot_model, dt)
        return ControlOutput(command, SmcControllerState(frame, law, state.params, None, observer), log)

    def _covariance(self, obs: Observation) -> np.ndarray:
        # R = sigma_uv^2 J J^T of the frame's W_s (once per frame)
        J = self.space.measurement_jacobian(obs.views[0].uv, obs.views[1].uv)
        return self.gains.rate_pixel_sigma_px**2 * (J @ J.T)

    def _log(self, W_s, W_sd, dW, S_s, sigma, S_q, tau, theta_hat_norm, cos_beta, cond_J_R, mu, cond, holding,
             params, observer, frame) -> dict[str, Any]:
        torque = tau is not None and params is not None
        log = {
            "W_s": W_s, "W_sd": W_sd, "dW": dW, "S_s": S_s, "sigma": sigma, "S_q": S_q,
            "tau": tau if torque else self._nan_n,
            "saturated": bool(torque and (np.abs(tau) >= params.tau_max).any()),
            "theta_hat_norm": theta_hat_norm, "cos_beta_s": cos_beta,
            "cond_J_R": cond_J_R, "mu_J_R": mu, "holding": holding,
            "W_s_dot_bias": _NAN6 if observer is None else observer.bias,
            "W_s_filtered": _NAN6 if observer is None else observer.W_s,
        }
        if not holding:  # the runner's SINGULAR test; a hold inverts no J_img_hat (stereo6d.runner.ControlOutput)
            log["cond"] = cond
        if self.gains.rig_rotation is RigRotation.ESTIMATED:
            log["R_V_b_hat"] = _NAN33 if frame.R_V_b is None else frame.R_V_b
        return log


def _check_desired(W_sd, Wd_dot, Wd_ddot) -> None:
    # the provider is user code: shapes and finiteness checked each step, cheaply
    for name, x in (("W_sd", W_sd), ("W_sd_dot", Wd_dot), ("W_sd_ddot", Wd_ddot)):
        if getattr(x, "shape", None) != (6,):
            raise ShapeError(f"desired: expected {name} of shape (6,), got {np.shape(x)}")
    if not math.isfinite(W_sd.sum() + Wd_dot.sum() + Wd_ddot.sum()):
        raise ShapeError("desired: expected finite W_sd and rates, got non-finite values")
