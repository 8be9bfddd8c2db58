"""6D image-based visual servoing at velocity level: the proportional law and the kinematic form of
the sliding-mode law, both in the 6D visual space (method.md §2–§3).

Command (``CommandKind.EE_TWIST``): the velocity of the marker centroid and the angular velocity,
both in the robot base frame; for a free-flying end-effector ``J_R = I``.

* :attr:`SixDLaw.PROPORTIONAL`::

      u = J_img_hat^-1 (W_sd_dot - lambda dW),   dW = W_s - W_sd (angles wrapped)

  with ``J_img_hat^-1 = blockdiag(R_hat^T / rho_hat, R_hat^T T(theta_s))`` in closed form
  (:func:`stereo6d.visual_space.image_jacobian_inv`), ``R_hat = R_V_cl R_hat_cl_b`` from the
  **assumed** rig orientation, fixed at start. Under a rig rotation error the closed loop is
  ``dW_dot = -lambda Q dW`` with ``Q = J_img J_img_hat^-1``; it converges when ``Q + Q^T > 0``, for
  scaled rotations when the assumed rig orientation is within 90 deg of the true one.
* :attr:`SixDLaw.SLIDING_MODE`: ``u = q_dot_r`` (``S_q = 0``) of method.md §3 through
  :func:`stereo6d.control.sliding_mode.velocity_step` (the shared sliding surface ``S, S_d, sigma,
  Wr_dot``), with ``J_R = I`` and the executed velocity taken to be the previous command, so
  ``dW_dot = J_img_hat u_prev - W_sd_dot``. ``controller.gain`` is the surface's ``alpha``.

The visual pose ``W_s`` and ``J_img_hat`` are recomputed only when a new vision frame arrives (the
runner holds the last frame between them); the desired pose is re-evaluated every control step. The
proportional law on a fixed goal declares ``constant_between_frames``: its output depends on the
frame alone, and the runner reuses it on held frames instead of stepping the controller.

Every step logs ``W_s`` (6,), ``dW`` (6,), ``cos_beta_s`` (the ZYX singularity is at 0) and ``cond``
(the unit-free condition number of ``J_img_hat``, :func:`stereo6d.visual_space.image_jacobian_cond`,
which the runner compares with its ``cond_limit``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.control.sliding_mode import SlidingModeGains, SurfaceState, velocity_step
from stereo6d.errors import ConfigError
from stereo6d.linalg import matvec
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput
from stereo6d.visual_space import (
    VisualMeasurement,
    VisualSpace,
    image_jacobian,
    image_jacobian_cond,
    image_jacobian_inv,
    visual_error,
)

#: ``t -> (W_sd, W_sd_dot, W_sd_ddot)``, each (6,) [px, rad and rates] (see stereo6d.trajectories).
Trajectory = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]

#: Sliding-mode gains of the kinematic form: method.md §3's kappa = 10 1/s, gamma = 2, lambda = 20
#: on every row (``alpha`` is the controller's gain). The torque law's retuned defaults
#: (``gamma = 200`` px/s^2 against gravity errors) make ``sigma`` chatter at 4 ms in the kinematic
#: loop, where no disturbance needs integral action. ``S_s`` is not identically zero there: ``dW``
#: jumps at each new frame while ``dW_dot`` comes from the previous command (measured |S_s| up to
#: ~50 px/s), so this form has small reaching phases at the frame rate.
KINEMATIC_SMC_GAINS = SlidingModeGains(kappa=10.0, gamma=2.0, gamma_rot=2.0, lam=20.0)

_ZERO6 = np.zeros(6)
_EYE6 = np.eye(6)


class SixDLaw(Enum):
    """Which 6D law a :class:`SixDController` runs."""

    PROPORTIONAL = "proportional"  # u = J_hat^-1 (W_sd_dot - lambda dW)
    SLIDING_MODE = "sliding_mode"  # kinematic form of method.md §3 (q_dot_cmd = q_dot_r)


@dataclass(frozen=True)
class FrameCache:
    """What a vision frame gives: the measurement, ``J_img_hat`` (6, 6), its inverse and its
    unit-free condition number."""

    obs: Observation
    measurement: VisualMeasurement
    J_hat: np.ndarray
    J_hat_inv: np.ndarray
    cond: float


@dataclass(frozen=True)
class SixDState:
    """Controller state: the last frame's cache, the previous command (6,) (the executed twist on a
    kinematic plant) and the sliding surface (sliding-mode law only)."""

    frame: FrameCache | None
    command: np.ndarray
    surface: SurfaceState | None


class SixDController:
    """6D visual servoing controller (state in, state out).

    Parameters
    ----------
    space : VisualSpace
        The controller's visual space: **nominal** rig, virtual frame, ``rho_hat``.
    R_b_cl_assumed : (3, 3)
        Assumed orientation of the left camera in the base frame (e.g. the rotation of the nominal
        ``T_b_cl``); ``J_img_hat`` uses ``R_hat_V_b = R_V_cl R_b_cl_assumed^T``.
    desired : (6,) or Trajectory
        A fixed desired visual pose ``W_sd`` [px, rad] (regulation; use :meth:`teach_by_showing` to
        measure it from the desired image pair) or ``t -> (W_sd, W_sd_dot, W_sd_ddot)`` (tracking,
        with feed-forward of ``W_sd_dot``).
    gain : float, 1/s
        ``lambda`` of the proportional law, ``alpha`` of the sliding-mode law.
    law : SixDLaw
    smc_gains : SlidingModeGains, optional
        Sliding-mode gains other than ``alpha`` (default :data:`KINEMATIC_SMC_GAINS`); ``alpha`` is
        set to ``gain``.
    max_linear_speed : float, optional, m/s
    max_angular_speed : float, optional, rad/s
        When given, the command is scaled down uniformly (direction kept) so that neither is exceeded.

    Attributes
    ----------
    constant_between_frames : bool
        True for the proportional law on a fixed goal (see :class:`stereo6d.runner.Controller`).

    Raises
    ------
    ConfigError
        Non-positive gain or speed limits, wrong law type.
    ShapeError
        ``R_b_cl_assumed`` not a rotation, ``desired`` not (6,) or callable.
    """

    command_kind = CommandKind.EE_TWIST

    def __init__(
        self,
        space: VisualSpace,
        R_b_cl_assumed: np.ndarray,
        desired: np.ndarray | Trajectory,
        *,
        gain: float = 1.0,
        law: SixDLaw = SixDLaw.PROPORTIONAL,
        smc_gains: SlidingModeGains | None = None,
        max_linear_speed: float | None = None,
        max_angular_speed: float | None = None,
    ):
        if not isinstance(law, SixDLaw):
            raise ConfigError(f"law: expected a SixDLaw, got {law!r}")
        if not (math.isfinite(gain) and gain > 0):
            raise ConfigError(f"gain: expected a positive number [1/s], got {gain}")
        for name, value in (("max_linear_speed", max_linear_speed), ("max_angular_speed", max_angular_speed)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: expected a positive number or None, got {value}")
        R = as_transform(se3.make_T(as_array(R_b_cl_assumed, "R_b_cl_assumed", (3, 3)), np.zeros(3)), "R_b_cl_assumed")[:3, :3]
        self.space = space
        self.R_hat_V_b = space.frame.R_V_cl @ R.T
        self.gain = float(gain)
        self.law = law
        base = KINEMATIC_SMC_GAINS if smc_gains is None else smc_gains
        self.smc_gains = replace(base, alpha=self.gain) if law is SixDLaw.SLIDING_MODE else None
        self.max_linear_speed = max_linear_speed
        self.max_angular_speed = max_angular_speed
        if callable(desired):
            self.trajectory: Trajectory | None = desired
            self.W_sd = None
        else:
            self.trajectory = None
            self.W_sd = as_array(desired, "desired", (6,)).copy()
        # the proportional law on a fixed goal depends on the frame alone: the runner reuses its output
        # on held frames (the sliding-mode law integrates, a trajectory moves the goal)
        self.constant_between_frames = law is SixDLaw.PROPORTIONAL and self.trajectory is None

    @classmethod
    def teach_by_showing(cls, space: VisualSpace, R_b_cl_assumed: np.ndarray, desired_obs: Observation, **kwargs) -> "SixDController":
        """Controller whose goal ``W_sd`` is measured from the desired image pair (the images taken at
        the desired pose), with the same visual space: the goal carries the same calibration errors as
        the feedback, so they cancel at convergence."""
        uv_l = require_visible_pixels(desired_obs.views[0], "desired views[0]")
        uv_r = require_visible_pixels(desired_obs.views[1], "desired views[1]")
        return cls(space, R_b_cl_assumed, space.pose(uv_l, uv_r), **kwargs)

    # -- protocol
    def initial_state(self, obs: Observation, joints: JointState | None) -> SixDState:
        """No frame cached, zero previous command, the sliding surface at ``t0`` (first step)."""
        surface = SurfaceState() if self.law is SixDLaw.SLIDING_MODE else None
        return SixDState(None, _ZERO6, surface)

    def frame(self, obs: Observation) -> FrameCache:
        """Measure ``W_s`` and build ``J_img_hat`` and its inverse for a vision frame (method.md §2).

        Raises
        ------
        DegenerateGeometryError
            A point is not measured, a disparity is not positive, the marker points are degenerate
            (the runner reports FEATURES_LOST or SINGULAR).
        """
        # measure() raises DegenerateGeometryError on unmeasured (NaN) pixels
        m = self.space.measure(obs.views[0].uv, obs.views[1].uv)
        beta = float(m.W_s[4])
        J_hat_inv = image_jacobian_inv(m.W_s[3:], self.R_hat_V_b, self.space.rho)
        J_hat = image_jacobian(m.W_s[3:], self.R_hat_V_b, self.space.rho) if self.law is SixDLaw.SLIDING_MODE else None
        return FrameCache(obs, m, J_hat, J_hat_inv, image_jacobian_cond(beta))

    def desired(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(W_sd, W_sd_dot, W_sd_ddot)`` at time ``t`` [s]."""
        if self.trajectory is None:
            return self.W_sd, _ZERO6, _ZERO6
        return self.trajectory(t)

    def step(self, state: SixDState, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One control step.

        Parameters
        ----------
        state : SixDState
        obs : Observation
            ``views = (left, right)`` of the end-effector marker (4 points, cyclic order).
        joints : ignored (free-flying plant).
        t, dt : float, s

        Returns
        -------
        ControlOutput
            ``command`` (6,) [m/s, rad/s], base frame; log ``W_s``, ``dW``, ``cos_beta_s``, ``cond``
            (and ``S``, ``S_d``, ``sigma`` for the sliding-mode law).
        """
        cache = state.frame if state.frame is not None and state.frame.obs is obs else self.frame(obs)
        W_s = cache.measurement.W_s
        W_sd, Wd_dot, _ = self.desired(t)
        log: dict[str, Any] = {"W_s": W_s, "cos_beta_s": cache.measurement.cos_beta, "cond": cache.cond}
        surface = None
        if self.law is SixDLaw.PROPORTIONAL:
            dW = visual_error(W_s, W_sd)
            if self.trajectory is None:  # W_sd_dot = 0: u = -lambda J_hat^-1 dW
                u = matvec(cache.J_hat_inv, dW) * -self.gain
            else:
                u = matvec(cache.J_hat_inv, Wd_dot - self.gain * dW)
        else:
            u, surface, slog = velocity_step(state.surface, W_s, cache.J_hat, _EYE6, state.command, W_sd, Wd_dot, dt, self.smc_gains,
                                             J_img_hat_inv=cache.J_hat_inv)
            dW = slog.dW
            log.update(S=slog.S, S_d=slog.S_d, sigma=slog.sigma)
        log["dW"] = dW
        u = self._saturate(u)
        return ControlOutput(u, SixDState(cache, u, surface), log)

    def _saturate(self, u: np.ndarray) -> np.ndarray:
        scale = 1.0
        if self.max_linear_speed is not None:
            scale = min(scale, self.max_linear_speed / max(float(np.linalg.norm(u[:3])), 1e-300))
        if self.max_angular_speed is not None:
            scale = min(scale, self.max_angular_speed / max(float(np.linalg.norm(u[3:])), 1e-300))
        return u * scale if scale < 1.0 else u


# -------------------------------------------------------------------------------- factories
def _float_option(options: Mapping[str, Any], key: str) -> float | None:
    if key not in options or options[key] is None:
        return None
    try:
        value = float(options[key])
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a positive number, found {options[key]!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{key}: expected a positive number, found {options[key]!r}")
    return value


def _build(trial_set, trial, plant, options: Mapping[str, Any], law: SixDLaw) -> SixDController:
    # an eye-in-hand set has no rig (stereo6d.trials.TrialSet); not importing trials keeps the laws below it
    if trial_set.nominal_rig is None:
        raise ConfigError(f"setup: expected 'eye_to_hand_stereo' for the 6D methods, found {trial_set.setup.value!r}")
    space = VisualSpace(trial_set.nominal_rig, rho=_float_option(options, "rho"))
    smc = None
    if law is SixDLaw.SLIDING_MODE:
        keys = (("kappa", "kappa"), ("gamma", "gamma"), ("gamma_rot", "gamma_rot"), ("lam", "lambda"))
        overrides = {name: _float_option(options, f"smc_{key}") for name, key in keys}
        smc = replace(KINEMATIC_SMC_GAINS, **{k: v for k, v in overrides.items() if v is not None})
    return SixDController.teach_by_showing(
        space,
        trial_set.T_b_cl_nominal[:3, :3],
        plant.features_at(trial.T_desired),
        gain=trial_set.controller.gain,
        law=law,
        smc_gains=smc,
        max_linear_speed=_float_option(options, "max_linear_speed"),
        max_angular_speed=_float_option(options, "max_angular_speed"),
    )


def make_controller(trial_set, trial, plant, options: Mapping[str, Any]) -> SixDController:
    """Factory of the ``"6d"`` method (:data:`stereo6d.trials.METHODS`): the proportional 6D law with
    the trial set's nominal rig and the rotation of its nominal ``T_b_cl``, goal measured from the
    desired features (teach by showing), ``lambda = controller.gain``.

    Options (others are ignored: they belong to other methods): ``rho`` [px/m] (default
    ``f / B`` of the nominal rig), ``max_linear_speed`` [m/s], ``max_angular_speed`` [rad/s].

    Raises
    ------
    ConfigError
        Not an eye-to-hand stereo set, or an option value that is not a positive number.
    """
    return _build(trial_set, trial, plant, options, SixDLaw.PROPORTIONAL)


def make_smc_controller(trial_set, trial, plant, options: Mapping[str, Any]) -> SixDController:
    """Factory of the ``"6d-smc"`` method: the kinematic sliding-mode law, ``alpha = controller.gain``;
    options as :func:`make_controller` plus ``smc_kappa`` [1/s], ``smc_gamma`` [px/s^2, position
    rows], ``smc_gamma_rot`` [rad/s^2], ``smc_lambda`` (defaults :data:`KINEMATIC_SMC_GAINS`)."""
    return _build(trial_set, trial, plant, options, SixDLaw.SLIDING_MODE)


__all__ = [
    "KINEMATIC_SMC_GAINS",
    "FrameCache",
    "SixDController",
    "SixDLaw",
    "SixDState",
    "make_controller",
    "make_smc_controller",
]
