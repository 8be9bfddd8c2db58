"""A safety envelope around any controller, in the manner of servo executors such as MoveIt Servo.

:class:`SafetyEnvelope` implements the :class:`~stereo6d.runner.Controller` protocol around another
controller. Each step it first checks the measurement and holds when it cannot be trusted, then lets
the wrapped controller compute a command and shapes it:

====================  ==========================================================================
hold (no command)     the vision frame is older than ``vision_timeout``; a point is lost or not
                      visible; a pixel is NaN; a point triangulates (with the rig the controller
                      believes) outside ``[min_depth_m, max_depth_m]``; a point jumped more than
                      ``max_feature_jump_px`` since the previous frame; the controller raised
                      DegenerateGeometryError; its command is non-finite
singularity           on ``c = cond(J_R(q))``, when the command moves towards a singularity (the
                      condition number grows along it): scale by ``(c_high - c)/(c_high - c_low)``
                      for ``c_low < c < c_high``; stop (hold) for ``c >= c_high``
joint limits          a joint inside ``joint_margin`` of a limit may not be driven towards it
                      (velocity: its command is zeroed; torque: the damped hold on every joint,
                      since the inertia coupling lets any joint's torque drive the blocked one)
velocity / torque     the command is scaled (direction kept) so that no component exceeds the limit
====================  ==========================================================================

The hold command is zero for velocity-level controllers and ``tau = g(q) - D q_dot`` (gravity
compensation plus damping ``D = hold_damping``) for torque-level ones, through the torque limit like
any torque command (``TORQUE_LIMITED`` is then flagged with the hold).

The depth gate stands in front of the law because nothing behind it bounds a stereo measurement:
the triangulation accepts any positive disparity, so a wrong correspondence 0.1 px apart puts the
point at a thousand times its depth and the law turns that into a huge error and command.
:func:`workspace_depth_range` gives the range from the rig and a workspace ball.

Every step logs ``safety_status`` (the most severe :class:`SafetyStatus` of the step, an int code),
``safety_flags`` (bit ``1 << status`` set for every intervention of the step), ``safety_scale`` (the
factor the command was scaled by) and ``cond_J_R``; the runner writes them into the trace.
:func:`safety_events` turns the status column into an event list for summary.json.

The wrapped controller's state across a hold: it is not stepped while holding; with
``resume="reinitialise"`` (default) it is re-initialised from the first trusted frame after the
hold (integrators, sliding surfaces and filters restart from the current error, so no wind-up or
stale reference survives the hold); ``resume="continue"`` keeps the state from before the hold
(for controllers whose state is learned, e.g. adaptive parameter estimates).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.plants import CommandKind, JointState, Observation
from stereo6d.runner import ControlOutput, Controller
from stereo6d.schema import SAFETY, validate
from stereo6d.stereo import StereoRig


class SafetyStatus(IntEnum):
    """What the envelope did in a step; a larger value is more severe (holds are the largest). The
    codes are logged in traces: a new status is appended, never renumbered."""

    OK = 0
    VELOCITY_LIMITED = 1
    TORQUE_LIMITED = 2
    JOINT_LIMIT = 3
    SLOWDOWN_SINGULARITY = 4
    STOP_SINGULARITY = 5
    HOLD_OUTLIER = 6
    HOLD_VISION_TIMEOUT = 7
    HOLD_FEATURES_LOST = 8
    HOLD_NONFINITE_MEASUREMENT = 9
    HOLD_DEGENERATE = 10
    HOLD_NONFINITE_COMMAND = 11
    HOLD_IMPLAUSIBLE_DEPTH = 12


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds of the envelope (the ``safety`` config section, :data:`stereo6d.schema.SAFETY`).

    Attributes
    ----------
    vision_timeout : float or None, s
        Hold when ``t - obs.t`` exceeds it; None disables.
    cond_low, cond_high : float
        Singularity slow-down starts at ``cond(J_R) = cond_low`` and stops the motion at ``cond_high``.
    joint_margin : float, rad
        Distance to a joint limit inside which motion towards the limit is stopped.
    q_lower, q_upper : (n,) rad or None
        Joint limits (from the arm model, e.g. :class:`stereo6d.dynamics.ArmDynamics`).
    velocity_limit : float or (k,) or None
        Per-component bound on velocity-level commands (m/s, rad/s; twists: apply to all 6).
    torque_limit : float or (n,) or None, N m
        Per-joint bound on torque commands.
    hold_damping : float or (n,), N m s/rad
        ``D`` of the torque hold ``g(q) - D q_dot`` (per joint: light wrist links need a smaller
        ``D`` than the shoulder for the hold to be stable at the physics step).
    max_feature_jump_px : float or None, px
        Hold for one frame when a point moves more than this between consecutive frames.
    min_depth_m, max_depth_m : float or None, m
        Plausible depths of the measured points in the left camera of the envelope's ``rig``: a
        frame with a point triangulated outside them (or not at all: a zero or negative disparity)
        is held (``HOLD_IMPLAUSIBLE_DEPTH``); None: no bound on that side.
    resume : {"reinitialise", "continue"}
        What happens to the wrapped controller's state after a hold (module docstring).
    probe_dt : float, s
        Look-ahead ``q + q_dot probe_dt`` used to tell whether a command approaches a singularity.
    """

    vision_timeout: float | None = 0.2
    cond_low: float = 50.0
    cond_high: float = 200.0
    joint_margin: float = 0.05
    q_lower: np.ndarray | None = None
    q_upper: np.ndarray | None = None
    velocity_limit: float | np.ndarray | None = None
    torque_limit: float | np.ndarray | None = None
    hold_damping: float | np.ndarray = 5.0
    max_feature_jump_px: float | None = None
    min_depth_m: float | None = None
    max_depth_m: float | None = None
    resume: str = "reinitialise"
    probe_dt: float = 0.05

    def __post_init__(self) -> None:
        if not (1.0 <= self.cond_low < self.cond_high):
            raise ConfigError(f"SafetyLimits: expected 1 <= cond_low < cond_high, got {self.cond_low}, {self.cond_high}")
        if self.resume not in ("reinitialise", "continue"):
            raise ConfigError(f"SafetyLimits.resume: expected 'reinitialise' or 'continue', got {self.resume!r}")
        lo, hi = self.min_depth_m, self.max_depth_m
        if (lo is not None and not lo > 0) or (hi is not None and not hi > 0) or (lo is not None and hi is not None and not lo < hi):
            raise ConfigError(f"SafetyLimits: expected 0 < min_depth_m < max_depth_m, got {lo}, {hi}")
        if (self.q_lower is None) != (self.q_upper is None):
            raise ConfigError("SafetyLimits: expected both q_lower and q_upper or neither")
        if self.q_lower is not None:
            lo, hi = np.asarray(self.q_lower, float), np.asarray(self.q_upper, float)
            if lo.shape != hi.shape or lo.ndim != 1 or not np.all(lo < hi):
                raise ConfigError(f"SafetyLimits: expected q_lower < q_upper of equal shape (n,), got {lo}, {hi}")
            object.__setattr__(self, "q_lower", lo)
            object.__setattr__(self, "q_upper", hi)

    @classmethod
    def from_config(cls, section: Mapping[str, Any], *, q_lower=None, q_upper=None) -> SafetyLimits:
        """Limits from a config's ``safety`` table (validated; defaults filled in) and the arm's
        joint limits (n,) [rad] when there is an arm."""
        return cls(**validate(dict(section), SAFETY, "safety"), q_lower=q_lower, q_upper=q_upper)


@dataclass(frozen=True)
class SafetyState:
    """The envelope's state: the wrapped controller's (``None`` until initialised from a trusted
    frame), the pixels of the last frame seen and its capture time, and the capture time of the
    frame the outlier gate rejected (held for as long as the runner holds that frame)."""

    inner: Any
    ready: bool
    last_uv: tuple[np.ndarray, ...] | None
    last_t: float | None
    outlier_t: float | None = None


def cond_number(J: np.ndarray) -> float:
    """Condition number ``sigma_max / sigma_min`` of ``J`` (6, n); ``inf`` at rank loss."""
    s = np.linalg.svd(J, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def singularity_scale(cond: float, cond_low: float, cond_high: float) -> float:
    """Command scale on the approach to a singularity (MoveIt Servo's linear deceleration):
    ``1`` for ``cond <= cond_low``, ``(cond_high - cond)/(cond_high - cond_low)`` in between, ``0``
    at and past ``cond_high``."""
    return float(np.clip((cond_high - cond) / (cond_high - cond_low), 0.0, 1.0))


def scale_to_limit(command: np.ndarray, limit, offset: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Scale ``command - offset`` by the largest ``s`` in [0, 1] that keeps every component of
    ``offset + s (command - offset)`` within ``[-limit, limit]``, so the direction of the deviation is
    kept. ``offset`` is the gravity torque for torque commands (gravity compensation is never
    scaled away), zero otherwise; components where ``offset`` alone exceeds the limit are clipped.

    Returns the limited command (k,) and ``s`` (1 when nothing was limited).
    """
    offset = np.zeros_like(command) if offset is None else offset
    lim = np.broadcast_to(np.asarray(limit, float), command.shape)
    d = command - offset
    over = np.abs(command) > lim
    if not np.any(over):
        return command, 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        s_i = (np.sign(d) * lim - offset) / d
    s = float(np.clip(np.min(np.where(over & (d != 0), s_i, 1.0)), 0.0, 1.0))
    return np.clip(offset + s * d, -lim, lim), s


class SafetyEnvelope:
    """A controller wrapped in a safety envelope (implements the Controller protocol).

    Parameters
    ----------
    controller : Controller
    limits : SafetyLimits
    jacobian : callable, optional
        ``J_R(q)`` (6, n), the robot Jacobian the singularity check uses; None for free-flying plants
        (``J_R = I``: no check).
    gravity : callable, optional
        ``g(q)`` (n,) [N m], e.g. ``ArmDynamics.gravity``; required for torque-level controllers.
    rig : StereoRig, optional
        The rig the controller believes (nominal), for the depth gate; required with
        ``limits.min_depth_m`` or ``max_depth_m``.

    Raises
    ------
    ConfigError
        A torque-level controller without ``gravity``; a depth bound without ``rig``.
    """

    def __init__(
        self,
        controller: Controller,
        limits: SafetyLimits,
        *,
        jacobian: Callable[[np.ndarray], np.ndarray] | None = None,
        gravity: Callable[[np.ndarray], np.ndarray] | None = None,
        rig: StereoRig | None = None,
    ):
        self.controller = controller
        self.limits = limits
        self.jacobian = jacobian
        self.gravity = gravity
        self.rig = rig
        self.depth_gate = limits.min_depth_m is not None or limits.max_depth_m is not None
        if self.depth_gate and rig is None:
            raise ConfigError("SafetyEnvelope: min_depth_m / max_depth_m need the rig the controller believes (rig=)")
        self.command_kind = controller.command_kind
        if hasattr(controller, "vision_period"):  # the frame schedule it was built for, for the runner's check
            self.vision_period = controller.vision_period
        self.torque = self.command_kind is CommandKind.JOINT_TORQUE
        if self.torque and gravity is None:
            raise ConfigError("SafetyEnvelope: a torque-level controller needs gravity(q) for its hold command")

    # ---------------------------------------------------------------- protocol
    def initial_state(self, obs: Observation, joints: JointState | None) -> SafetyState:
        """Initialise the wrapped controller when the first frame is trusted (else at the first
        trusted frame)."""
        inner, ok = None, self._measurement_verdict(obs) is SafetyStatus.OK
        if ok:
            try:
                inner = self.controller.initial_state(obs, joints)
            except DegenerateGeometryError:
                ok = False
        return SafetyState(inner, ok, _pixels(obs), obs.t)

    def step(self, state: SafetyState, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One step: hold, or the wrapped controller's command shaped by the envelope.

        Returns
        -------
        ControlOutput
            ``log`` = the wrapped controller's log (when it was stepped) plus ``safety_status``,
            ``safety_flags``, ``safety_scale``, ``cond_J_R``.
        """
        lim = self.limits
        status = self._measurement_verdict(obs)
        fresh = state.last_t is None or obs.t != state.last_t
        if status is SafetyStatus.OK and lim.vision_timeout is not None and t - obs.t > lim.vision_timeout:
            status = SafetyStatus.HOLD_VISION_TIMEOUT
        if status is SafetyStatus.OK and lim.max_feature_jump_px is not None and fresh and state.last_uv is not None:
            jump = max(float(np.nanmax(np.linalg.norm(a - b, axis=1), initial=0.0)) for a, b in zip(_pixels(obs), state.last_uv))
            if jump > lim.max_feature_jump_px:
                status = SafetyStatus.HOLD_OUTLIER
        elif status is SafetyStatus.OK and not fresh and obs.t == state.outlier_t:
            status = SafetyStatus.HOLD_OUTLIER  # the rejected frame is still the one held
        outlier_t = obs.t if status is SafetyStatus.HOLD_OUTLIER else state.outlier_t
        last_uv, last_t = (_pixels(obs), obs.t) if fresh else (state.last_uv, state.last_t)

        inner_log: Mapping[str, Any] = {}
        inner, ready = state.inner, state.ready
        command = None
        if status is SafetyStatus.OK:
            try:
                if not ready:
                    inner = self.controller.initial_state(obs, joints)
                out = self.controller.step(inner, obs, joints, t, dt)
            except DegenerateGeometryError:
                status = SafetyStatus.HOLD_DEGENERATE
            else:
                inner_log = out.log
                if np.all(np.isfinite(out.command)):
                    command, inner, ready = np.asarray(out.command, float), out.state, True
                else:
                    status = SafetyStatus.HOLD_NONFINITE_COMMAND
        if status is not SafetyStatus.OK and lim.resume == "reinitialise":
            ready = False

        flags = 0 if status is SafetyStatus.OK else 1 << status
        scale, cond = 1.0, float("nan")
        if command is not None:
            command, flags, scale, cond = self._shape(command, joints, flags)
            if flags & (1 << SafetyStatus.STOP_SINGULARITY):
                command = None
        if command is None:
            command, flags = self._hold(joints, flags)
            scale = 0.0
        worst = SafetyStatus(max((s for s in SafetyStatus if flags & (1 << s)), default=SafetyStatus.OK))
        log = {**inner_log, "safety_status": int(worst), "safety_flags": flags, "safety_scale": scale, "cond_J_R": cond}
        return ControlOutput(command, SafetyState(inner, ready, last_uv, last_t, outlier_t), log)

    # ---------------------------------------------------------------- internals
    def _measurement_verdict(self, obs: Observation) -> SafetyStatus:
        """The measurement checks of the module (:func:`_measurement_status`), then the depth gate."""
        status = _measurement_status(obs)
        if status is SafetyStatus.OK and self.depth_gate:
            lo, hi = self.limits.min_depth_m, self.limits.max_depth_m
            for views in (obs.views, obs.target_views or ()):
                if len(views) != 2:
                    continue
                try:
                    z = self.rig.triangulate(views[0].uv, views[1].uv)[:, 2]
                except DegenerateGeometryError:  # zero or negative disparity, a point at infinity or behind
                    return SafetyStatus.HOLD_IMPLAUSIBLE_DEPTH
                if (lo is not None and z.min() < lo) or (hi is not None and z.max() > hi):
                    return SafetyStatus.HOLD_IMPLAUSIBLE_DEPTH
        return status

    def _hold(self, joints: JointState | None, flags: int) -> tuple[np.ndarray, int]:
        """The hold command and the flags with ``TORQUE_LIMITED`` added when the torque limit cut the
        damping part of a torque hold (gravity compensation is kept, as for any torque command)."""
        if not self.torque:
            n = 6 if joints is None or self.command_kind is not CommandKind.JOINT_VELOCITY else len(joints.q)
            return np.zeros(n), flags
        if joints is None:
            raise ConfigError("SafetyEnvelope: a torque-level hold needs the plant's joint state")
        g = np.asarray(self.gravity(joints.q), float)
        tau = g - self.limits.hold_damping * joints.dq
        if self.limits.torque_limit is not None:
            limited, _ = scale_to_limit(tau, self.limits.torque_limit, g)
            if not np.array_equal(limited, tau):
                flags |= 1 << SafetyStatus.TORQUE_LIMITED
            tau = limited
        return tau, flags

    def _joint_velocity(self, command: np.ndarray, joints: JointState, J: np.ndarray) -> np.ndarray:
        """The joint motion the command produces (for the look-ahead), rad/s."""
        if self.command_kind is CommandKind.JOINT_VELOCITY:
            return command
        if self.torque:
            return joints.dq
        return np.linalg.lstsq(J, command, rcond=None)[0]  # a twist command resolved by the plant

    def _shape(self, command: np.ndarray, joints: JointState | None, flags: int):
        lim = self.limits
        g = np.asarray(self.gravity(joints.q), float) if self.torque else np.zeros_like(command)
        scale, cond = 1.0, float("nan")
        joint_space = self.command_kind in (CommandKind.JOINT_VELOCITY, CommandKind.JOINT_TORQUE)
        if joints is not None and joint_space and lim.q_lower is not None:
            # a torque pushes towards a limit when its part beyond gravity compensation does; a joint
            # already moving towards it is driven there too (the torque law may be only slowing it)
            push = command - g
            up, down = push > 0, push < 0
            if self.torque:
                up, down = up | (joints.dq > 0), down | (joints.dq < 0)
            near_hi = joints.q >= lim.q_upper - lim.joint_margin
            near_lo = joints.q <= lim.q_lower + lim.joint_margin
            blocked = (near_hi & up) | (near_lo & down)
            if np.any(blocked):
                flags |= 1 << SafetyStatus.JOINT_LIMIT
                if self.torque:
                    # the damped hold on every joint: through the inertia coupling, the other joints'
                    # torques would drive the blocked one on past its limit
                    command = g - lim.hold_damping * joints.dq
                else:
                    command = command.copy()
                    command[blocked] = 0.0
        if joints is not None and self.jacobian is not None:
            J = self.jacobian(joints.q)
            cond = cond_number(J)
            dq = self._joint_velocity(command, joints, J)
            ahead = cond_number(self.jacobian(joints.q + dq * lim.probe_dt))
            if cond > lim.cond_low and ahead > cond:
                s = singularity_scale(cond, lim.cond_low, lim.cond_high)
                if s <= 0.0:
                    return command, flags | 1 << SafetyStatus.STOP_SINGULARITY, 0.0, cond
                flags |= 1 << SafetyStatus.SLOWDOWN_SINGULARITY
                command, scale = g + s * (command - g), scale * s
        if self.torque and lim.torque_limit is not None:
            limited, s = scale_to_limit(command, lim.torque_limit, g)
            if not np.array_equal(limited, command):
                flags |= 1 << SafetyStatus.TORQUE_LIMITED
            command, scale = limited, scale * s
        elif not self.torque and lim.velocity_limit is not None:
            limited, s = scale_to_limit(command, lim.velocity_limit)
            if not np.array_equal(limited, command):
                flags |= 1 << SafetyStatus.VELOCITY_LIMITED
            command, scale = limited, scale * s
        return command, flags, scale, cond


def workspace_depth_range(rig: StereoRig, T_b_cl: np.ndarray, centre_b, radius_m: float, margin_m: float = 0.0) -> tuple[float, float]:
    """Plausible depths ``(min_depth_m, max_depth_m)`` [m] of points inside a workspace ball seen by a
    stereo rig: the ball's nearest and farthest extent from the left camera centre (``d -/+ r``, ``d``
    the distance to its centre, widened by ``margin_m``: the believed rig pose is not the true one),
    no nearer than the depth at which the disparity of a rectified pair fills the image width
    (``fx B / width``: nearer points cannot be in both images).

    Parameters
    ----------
    rig : StereoRig
        The rig the controller believes.
    T_b_cl : (4, 4)
        Its left camera's pose in the base frame (assumed).
    centre_b : (3,) m
        Workspace centre in the base frame (e.g. the arm's shoulder).
    radius_m : float, m
        Workspace radius (e.g. the arm's reach).
    margin_m : float, m

    Raises
    ------
    ConfigError
        A non-positive radius, a negative margin, or a workspace wholly behind the near bound.
    """
    if not (np.isfinite(radius_m) and radius_m > 0) or not (np.isfinite(margin_m) and margin_m >= 0):
        raise ConfigError(f"workspace_depth_range: expected radius_m > 0 and margin_m >= 0, got {radius_m}, {margin_m}")
    d = float(np.linalg.norm(np.asarray(centre_b, float) - np.asarray(T_b_cl, float)[:3, 3]))
    near = rig.left.fx * rig.baseline / rig.left.width
    lo, hi = max(d - radius_m - margin_m, near), d + radius_m + margin_m
    if not lo < hi:
        raise ConfigError(f"workspace_depth_range: the workspace lies nearer than {near:.3g} m to the rig")
    return lo, hi


def _pixels(obs: Observation) -> tuple[np.ndarray, ...]:
    return tuple(v.uv for v in obs.views) + tuple(v.uv for v in (obs.target_views or ()))


def _measurement_status(obs: Observation) -> SafetyStatus:
    views = obs.views + tuple(obs.target_views or ())
    if any(np.any(~np.isfinite(v.uv[v.visible])) for v in views):
        return SafetyStatus.HOLD_NONFINITE_MEASUREMENT
    if not all(v.all_visible for v in views):
        return SafetyStatus.HOLD_FEATURES_LOST
    return SafetyStatus.OK


def safety_events(trace: Mapping[str, np.ndarray]) -> list[dict]:
    """Status changes of a run's ``safety_status`` column, for summary.json.

    Returns
    -------
    list of dict
        ``{"t": t [s], "safety_status": name}`` at the first step and at every change.
    """
    status = trace.get("safety_status")
    if status is None or len(status) == 0:
        return []
    t = trace["t"]
    valid = np.isfinite(status)
    out, prev = [], None
    for k in np.flatnonzero(valid):
        s = int(status[k])
        if s != prev:
            out.append({"t": float(t[k]), "safety_status": SafetyStatus(s).name})
            prev = s
    return out


def safety_summary(trace: Mapping[str, np.ndarray]) -> dict:
    """Steps spent with each intervention (from ``safety_flags``) and the status events.

    Returns
    -------
    dict
        ``{"steps": {status name: count}, "events": safety_events(trace)}``.
    """
    flags = trace.get("safety_flags")
    steps: dict[str, int] = {}
    if flags is not None:
        f = np.nan_to_num(flags, nan=0.0).astype(np.int64)
        for s in SafetyStatus:
            if s is not SafetyStatus.OK and np.any(f & (1 << s)):
                steps[s.name] = int(np.count_nonzero(f & (1 << s)))
    return {"steps": steps, "events": safety_events(trace)}
