"""Servoing a real arm (``stereo6d servo``): a stereo rig, a taught goal, a velocity-level method,
and a robot driver, in a real-time loop with its own clock, a watchdog and a stop on every way out.

Per tick of the loop (period ``1 / rate_hz`` on ``time.monotonic``, the next tick scheduled from the
loop's start, not from the previous tick's end, so delays do not accumulate; the loop starts with
the first frame, or after ``hold_timeout_s`` without one):

1. the newest measured frame pair (:class:`FrameFeed`: a thread reads the cameras and measures the
   marker, so a slow or stalled camera never blocks the loop) and the arm's joint state;
2. the method's command through the safety envelope: the method's controller (any registered
   method of :data:`stereo6d.trials.METHODS`, ``package.module:function`` or an entry point,
   :func:`build_controller`) at velocity level; an end-effector twist becomes joint velocities in
   :class:`ResolvedRate` (``q_dot = J_R(q)^+ u``, damped least squares, locked joints left out);
   :class:`stereo6d.safety.SafetyEnvelope` then holds on stale, lost or implausible frames, stops at
   joint-limit margins and near singularities and scales to the speed limits;
3. only the envelope's output goes to the driver, as a joint-velocity command with a deadline of
   ``deadline_periods`` ticks: if the loop stops commanding, the arm stops by itself.

Watchdog: the envelope holds (zero velocity) when the newest frame is older than
``vision_timeout_s``; a hold (of any cause) longer than ``hold_timeout_s`` ends the run,
``held-too-long``. Ends (:class:`ServoStatus`): ``converged`` (the visual error within tolerance for
``settle_s``), ``completed`` (``duration_s`` reached), ``stopped`` (SIGINT/SIGTERM), ``held-too-long``,
``robot-error`` (the driver raised), ``source-ended`` (a recorded source ran out). Every end stops
the arm: zero velocity, then the joint state polled until at rest (``driver.stop``).

Timing, measured against the loop's own schedule: ``period_jitter_ms`` (``|interval - period|`` between
tick starts, p50/p99/max), ``skipped_commands`` (scheduled ticks that never ran because the loop
overran), ``late_frames`` (frames older than half the vision timeout when the loop first used
them: half the watchdog's budget spent before the frame acts), frame age p50/p99 (at every tick)
and the camera's frame rate.

Per-step columns (:data:`STEP_COLUMNS`, then ``q_i``, ``dq_i``, ``cmd_i`` per joint): ``t`` [s on the
clock the frames are stamped with; the loop starts at summary.json's ``loop_start_s``],
``interval_s``, ``late_s`` (start after its schedule), ``frame_age_s``, ``fresh`` (a new frame this
tick), ``safety_status``, ``safety_flags``, ``safety_scale`` (:mod:`stereo6d.safety`), ``W_s`` and
``dW`` (6 each; NaN without a whole marker).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.fiducial import FiducialSpec
from stereo6d.linalg import dls_solve
from stereo6d.measure import FrameMeasurement, StereoMeasurer
from stereo6d.plants import CommandKind, JointState, Observation
from stereo6d.robots.driver import RobotDriver, RobotError
from stereo6d.runner import Controller, ControlOutput
from stereo6d.safety import SafetyEnvelope, SafetyLimits, SafetyStatus, safety_summary
from stereo6d.sources import StereoSource
from stereo6d.teach import Goal
from stereo6d.visual_space import VisualSpace, visual_error

#: The first per-step columns (a contract: extended, never renamed).
STEP_COLUMNS = ("t", "interval_s", "late_s", "frame_age_s", "fresh", "safety_status", "safety_flags", "safety_scale",
                "x_s", "y_s", "z_s", "alpha_s", "beta_s", "gamma_s",
                "dx_s", "dy_s", "dz_s", "dalpha_s", "dbeta_s", "dgamma_s")

#: Damping [m] of the resolved-rate inverse: negligible away from singularities (the simulated arm's).
RESOLVED_RATE_DAMPING = 1e-3

#: Envelope statuses that hold the arm (zero velocity).
HOLDS = frozenset(s for s in SafetyStatus if s.name.startswith("HOLD_")) | {SafetyStatus.STOP_SINGULARITY}


class ServoStatus(Enum):
    """How a servo run ended (module docstring)."""

    CONVERGED = "converged"
    COMPLETED = "completed"
    STOPPED = "stopped"
    HELD_TOO_LONG = "held-too-long"
    ROBOT_ERROR = "robot-error"
    SOURCE_ENDED = "source-ended"


@dataclass(frozen=True)
class ServoSettings:
    """The loop's rates, watchdog and stopping rules.

    Attributes
    ----------
    rate_hz : float, Hz
        Control rate.
    vision_timeout_s : float, s
        The envelope holds when the newest frame is older.
    hold_timeout_s : float, s
        A hold longer than this ends the run (``held-too-long``).
    duration_s : float or None, s
        End (``completed``) after this long; None: run until converged or stopped.
    tolerance_px : float, px
        Converged when ``|dx_s|, |dy_s|, |dz_s|`` are all below it ...
    tolerance_deg : float, deg
        ... and the three angle errors below this ...
    settle_s : float, s
        ... for this long without interruption.
    deadline_periods : float
        A command's deadline in control periods (the arm stops by itself after it).
    max_joint_speed : float, rad/s
        The envelope's bound on every joint's speed (and never above the driver's ``v_max``).
    joint_margin_rad : float, rad
        The envelope's joint-limit margin.
    stop_timeout_s : float, s
        How long the stop may take to bring the arm to rest.
    """

    rate_hz: float = 30.0
    vision_timeout_s: float = 0.25
    hold_timeout_s: float = 1.0
    duration_s: float | None = None
    tolerance_px: float = 3.0
    tolerance_deg: float = 0.5
    settle_s: float = 0.5
    deadline_periods: float = 3.0
    max_joint_speed: float = 0.5
    joint_margin_rad: float = 0.05
    stop_timeout_s: float = 3.0

    def __post_init__(self) -> None:
        for name in ("rate_hz", "vision_timeout_s", "hold_timeout_s", "tolerance_px", "tolerance_deg", "settle_s",
                     "deadline_periods", "max_joint_speed", "joint_margin_rad", "stop_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: expected a positive number, got {value!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"duration_s: expected a positive number of seconds or None, got {self.duration_s!r}")
        if self.deadline_periods < 1.0:
            raise ConfigError(f"deadline_periods: expected at least one control period, got {self.deadline_periods}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


# ------------------------------------------------------------------------------------ the controller
class _GoalPlant:
    """What a method's factory asks of a plant, on a real rig: the command kind and the goal's
    features (the taught corners, whatever pose is asked for: the goal pose itself is unknown)."""

    command_kind = CommandKind.EE_TWIST

    def __init__(self, goal: Goal):
        self._goal = goal

    def features_at(self, T_b_ee: np.ndarray) -> Observation:
        return self._goal.observation()


def build_controller(method: str, goal: Goal, space: VisualSpace, T_b_cl: np.ndarray, spec: FiducialSpec, *,
                     gain: float, period_s: float, options: Mapping[str, Any]) -> Controller:
    """The controller of ``method`` for a taught goal, through the method's factory
    (:mod:`stereo6d.plugins`), at velocity level (end-effector twist).

    The factory gets an eye-to-hand stereo trial set with the rig file's rig as both the rig and the
    nominal rig, ``T_b_cl`` [4, 4] as the (nominal) left-camera pose, the marker's corners
    ``spec.P_marker`` (4, 3) [m] in the marker frame, ``controller.gain = gain`` [1/s] and
    ``options``; one trial whose poses are unknown (identity): the goal's features come from the
    taught corners.

    Raises
    ------
    ConfigError
        An unknown method, a factory that raises, a controller that is not velocity-level.
    """
    from stereo6d import plugins
    from stereo6d.trials import METHODS, ControllerSettings, Setup, Trial, TrialSet

    rig = space.rig
    trial_set = TrialSet(setup=Setup.EYE_TO_HAND_STEREO,
                         controller=ControllerSettings(gain=gain, dt=period_s, max_steps=1, options=dict(options)),
                         trials=(Trial("servo", np.eye(4), np.eye(4)),), points=spec.P_marker, rig=rig, T_b_cl=T_b_cl,
                         nominal_rig=rig, T_b_cl_nominal=T_b_cl)
    factory = plugins.load_factory(method, METHODS)
    return plugins.call_factory(method, factory, (trial_set, trial_set.trials[0], _GoalPlant(goal), dict(options)),
                                CommandKind.EE_TWIST, external=method not in METHODS)


@dataclass(frozen=True)
class ResolvedRate:
    """A twist controller as a joint-velocity one: ``q_dot = J_R(q)^+ u`` by damped least squares
    (:func:`stereo6d.linalg.dls_solve`) on the columns of the joints that are not locked; locked
    joints get zero. Logs the controller's log plus ``twist`` (6,) [m/s, rad/s].

    Parameters
    ----------
    controller : Controller
        ``command_kind`` EE_TWIST: marker-centre velocity and angular velocity, base frame.
    jacobian : callable
        ``J_R(q)`` (6, n) of the marker frame (:meth:`stereo6d.dynamics.ArmDynamics.marker_jacobian`).
    n_joints : int
    locked : sequence of int
        0-based indices of joints to keep still.
    damping : float, m
    """

    controller: Controller
    jacobian: Callable[[np.ndarray], np.ndarray]
    n_joints: int
    locked: tuple[int, ...] = ()
    damping: float = RESOLVED_RATE_DAMPING
    free: np.ndarray = field(init=False)
    command_kind = CommandKind.JOINT_VELOCITY

    def __post_init__(self) -> None:
        bad = [j for j in self.locked if not (isinstance(j, int) and 0 <= j < self.n_joints)]
        if bad:
            raise ConfigError(f"--lock-joint: expected joint numbers 1..{self.n_joints}, got {[j + 1 for j in bad]}")
        free = np.setdiff1d(np.arange(self.n_joints), np.asarray(self.locked, int))
        if free.size < 6:
            raise ConfigError(f"--lock-joint: a 6D task needs 6 free joints, {free.size} of {self.n_joints} are left")
        object.__setattr__(self, "free", free)

    def initial_state(self, obs: Observation, joints: JointState | None) -> Any:
        return self.controller.initial_state(obs, joints)

    def step(self, state: Any, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        out = self.controller.step(state, obs, joints, t, dt)
        dq = np.zeros(self.n_joints)
        dq[self.free] = dls_solve(self.jacobian(joints.q)[:, self.free], out.command, self.damping)
        return ControlOutput(dq, out.state, {**out.log, "twist": np.asarray(out.command, float)})


def joint_velocity_controller(controller: Controller, driver: RobotDriver, locked: Sequence[int] = ()) -> Controller:
    """``controller`` at joint-velocity level for ``driver``'s arm: a twist controller through
    :class:`ResolvedRate`, a joint-velocity one as it is.

    Raises
    ------
    ConfigError
        A camera-twist or torque controller (a real arm here takes joint velocities).
    """
    kind = controller.command_kind
    if kind is CommandKind.EE_TWIST:
        return ResolvedRate(controller, driver.arm.marker_jacobian, driver.arm.n_joints, tuple(locked))
    if kind is CommandKind.JOINT_VELOCITY:
        if locked:
            raise ConfigError("--lock-joint: only for a twist controller (the joint-velocity one chooses every joint)")
        return controller
    raise ConfigError(f"servo: expected a velocity-level controller (ee_twist or joint_velocity), found {kind.value!r}")


def envelope_for(controller: Controller, driver: RobotDriver, settings: ServoSettings) -> SafetyEnvelope:
    """The safety envelope in front of ``driver``: the vision timeout, the joint-limit margin, each
    joint's speed bounded by ``min(max_joint_speed, v_max)``, the singularity slow-down on the marker
    Jacobian; the wrapped controller restarts from the first trusted frame after a hold."""
    limits = driver.limits
    speed = np.minimum(settings.max_joint_speed, limits.v_max)
    return SafetyEnvelope(controller, SafetyLimits(vision_timeout=settings.vision_timeout_s, joint_margin=settings.joint_margin_rad,
                                                   q_lower=limits.q_lower, q_upper=limits.q_upper, velocity_limit=speed),
                          jacobian=driver.arm.marker_jacobian)


# ------------------------------------------------------------------------------------ the cameras
class FrameFeed:
    """The newest measured frame pair of a stereo source, read and measured in a thread of its own
    (the loop never waits for a camera). ``t`` of each observation is the time [s, ``clock()``] just
    before its pair was read.

    Parameters
    ----------
    measurer : StereoMeasurer
    source : StereoSource
    clock : callable
        Seconds since the loop's start.
    on_frame : callable, optional
        Gets every :class:`~stereo6d.measure.FrameMeasurement` (a recording), in the feed's thread.
    """

    def __init__(self, measurer: StereoMeasurer, source: StereoSource, clock: Callable[[], float],
                 on_frame: Callable[[FrameMeasurement], None] | None = None):
        self.measurer, self.source, self.clock, self.on_frame = measurer, source, clock, on_frame
        self._lock = threading.Lock()
        self._latest: tuple[int, Observation] | None = None
        self._stop = threading.Event()
        self.ended = False
        self.error: BaseException | None = None
        self.frames = 0
        self._thread = threading.Thread(target=self._run, name="stereo6d-frames", daemon=True)

    def start(self) -> FrameFeed:
        self._thread.start()
        return self

    def _run(self) -> None:
        names = (self.source.left.name, self.source.right.name)
        try:
            while not self._stop.is_set():
                t = self.clock()
                pair = self.source.read()
                if pair is None:
                    self.ended = True
                    return
                m = self.measurer.measure_pair(self.frames, *pair, names)
                if self.on_frame is not None:
                    self.on_frame(m)
                obs = Observation(t, m.pinhole)
                with self._lock:
                    self.frames += 1
                    self._latest = (self.frames, obs)
        except BaseException as exc:  # reported by the loop, which stops the arm
            self.error = exc

    def latest(self) -> tuple[int, Observation] | None:
        """``(sequence number, observation)`` of the newest frame, or None before the first."""
        with self._lock:
            return self._latest

    def close(self, wait_s: float = 2.0) -> None:
        """Stop reading; wait up to ``wait_s`` for the thread (a stalled camera may hold it: it is a
        daemon thread), then close the source."""
        self._stop.set()
        self._thread.join(wait_s)
        self.source.close()


# ------------------------------------------------------------------------------------ the loop
@dataclass
class ServoResult:
    """A finished run: its status, the per-step rows, the summary (summary.json) and the error
    message of a ``robot-error`` end."""

    status: ServoStatus
    rows: list[dict]
    summary: dict
    error: str | None = None


def _percentiles(x: Sequence[float], scale: float = 1.0) -> dict:
    a = np.asarray(x, float) * scale
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def servo(driver: RobotDriver, feed: FrameFeed, envelope: SafetyEnvelope, goal: Goal, space: VisualSpace,
          settings: ServoSettings, stop: threading.Event, clock: Callable[[], float]) -> ServoResult:
    """Run the loop (module docstring) until it ends; the arm is stopped on every way out.

    Parameters
    ----------
    driver : RobotDriver
    feed : FrameFeed
        Started; its clock must be ``clock``.
    envelope : SafetyEnvelope
        Around the joint-velocity controller (:func:`envelope_for`).
    goal : Goal
        ``W_s`` [px, rad] to converge to.
    space : VisualSpace
        The nominal rig's, for the convergence check.
    settings : ServoSettings
    stop : threading.Event
        Set (by a signal handler) to end the run, ``stopped``.
    clock : callable
        Seconds since the start (``time.monotonic`` shifted).

    Returns
    -------
    ServoResult
    """
    period, n = settings.period_s, driver.arm.n_joints
    deadline = settings.deadline_periods * period
    tol_rad = math.radians(settings.tolerance_deg)
    rows: list[dict] = []
    intervals, ages, late_starts = [], [], []
    skipped = late_frames = 0
    status, error = None, None
    state, last_seq, last_start = None, 0, None
    W_s = dW = np.full(6, np.nan)
    k, t0 = 0, clock()
    try:
        # the schedule starts with the first frame (the cameras' start-up is no tick late), or after
        # the hold timeout without one (then held-too-long at once)
        t_begin = clock()
        while (feed.latest() is None and feed.error is None and not feed.ended and not stop.is_set()
               and clock() < t_begin + settings.hold_timeout_s):
            time.sleep(0.005)
        t0 = clock()
        hold_since, within_since = t_begin, None  # waiting for the first frame counts as holding
        while status is None:
            scheduled = t0 + k * period
            now = clock()
            if now < scheduled:
                time.sleep(scheduled - now)
                now = clock()
            behind = int((now - scheduled) // period)
            if behind > 0:  # the loop overran: those ticks' commands are never sent
                skipped += behind
                k += behind
                scheduled = t0 + k * period
            k += 1
            if stop.is_set():
                status = ServoStatus.STOPPED
                break
            if settings.duration_s is not None and now - t0 >= settings.duration_s:
                status = ServoStatus.COMPLETED
                break
            if feed.error is not None:
                raise feed.error
            latest = feed.latest()
            if latest is None and feed.ended:
                status = ServoStatus.SOURCE_ENDED
                break
            joints = driver.joint_state()
            command, safety, scale, age, fresh = np.zeros(n), SafetyStatus.HOLD_VISION_TIMEOUT, 0.0, math.nan, False
            flags = 1 << safety
            if latest is not None:
                seq, obs = latest
                fresh, age = seq != last_seq, now - obs.t
                if fresh:
                    last_seq = seq
                    try:
                        W_s = space.pose(obs.views[0].uv, obs.views[1].uv) if obs.all_visible else np.full(6, np.nan)
                    except DegenerateGeometryError:
                        W_s = np.full(6, np.nan)
                    dW = visual_error(W_s, goal.W_s) if np.all(np.isfinite(W_s)) else np.full(6, np.nan)
                if state is None:
                    state = envelope.initial_state(obs, joints)
                out = envelope.step(state, obs, joints, now, period)
                state, command = out.state, out.command
                safety, scale, flags = SafetyStatus(out.log["safety_status"]), out.log["safety_scale"], out.log["safety_flags"]
                if fresh and age > 0.5 * settings.vision_timeout_s:
                    late_frames += 1
                ages.append(age)
            driver.command_velocity(command, deadline)
            if last_start is not None:
                intervals.append(now - last_start)
            late_starts.append(now - scheduled)
            last_start = now
            rows.append({"t": now, "interval_s": intervals[-1] if intervals else math.nan, "late_s": now - scheduled,
                         "frame_age_s": age, "fresh": int(fresh), "safety_status": int(safety), "safety_flags": flags,
                         "safety_scale": scale,
                         **dict(zip(STEP_COLUMNS[8:14], W_s.tolist())), **dict(zip(STEP_COLUMNS[14:20], dW.tolist())),
                         **{f"q_{j + 1}": joints.q[j] for j in range(n)}, **{f"dq_{j + 1}": joints.dq[j] for j in range(n)},
                         **{f"cmd_{j + 1}": command[j] for j in range(n)}})
            if safety in HOLDS:
                if now - hold_since > settings.hold_timeout_s:
                    status = ServoStatus.HELD_TOO_LONG
            else:
                hold_since = now
            within = bool(np.all(np.isfinite(dW)) and np.all(np.abs(dW[:3]) < settings.tolerance_px)
                          and np.all(np.abs(dW[3:]) < tol_rad) and safety not in HOLDS)
            within_since = (within_since if within_since is not None else now) if within else None
            if within_since is not None and now - within_since >= settings.settle_s:
                status = ServoStatus.CONVERGED
    except RobotError as exc:
        status, error = ServoStatus.ROBOT_ERROR, str(exc)
    finally:
        try:
            rest = driver.stop(settings.stop_timeout_s)
            rest_speed = float(np.max(np.abs(rest.dq)))
        except RobotError as exc:
            rest_speed = math.nan
            status, error = ServoStatus.ROBOT_ERROR, error or str(exc)
        feed.close()
    trace = {key: np.array([r[key] for r in rows], float) for key in ("t", "safety_status", "safety_flags")}
    jitter = np.abs(np.asarray(intervals) - period)
    summary = {
        "status": status, "error": error, "steps": len(rows), "duration_s": rows[-1]["t"] - t0 if rows else 0.0,
        "loop_start_s": t0,
        "rate_hz": settings.rate_hz,
        "final_dW": dW, "final_W_s": W_s, "goal_W_s": goal.W_s,
        "rest_speed_rad_s": rest_speed,
        "timing": {
            "period_jitter_ms": _percentiles(jitter, 1e3),
            "late_start_ms": _percentiles(late_starts, 1e3),
            "skipped_commands": skipped,
            "late_frames": late_frames,
            "frame_age_ms": _percentiles(ages, 1e3),
            "frames": feed.frames,
            "frame_rate_hz": feed.frames / rows[-1]["t"] if rows and rows[-1]["t"] > 0 else None,
        },
        "safety": safety_summary(trace),
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
    }
    return ServoResult(status, rows, summary, error)


def step_columns(n_joints: int) -> list[str]:
    """Every per-step column for an arm of ``n_joints`` joints (:data:`STEP_COLUMNS`, then ``q_i``,
    ``dq_i``, ``cmd_i``)."""
    return [*STEP_COLUMNS, *(f"{p}_{j + 1}" for p in ("q", "dq", "cmd") for j in range(n_joints))]


__all__ = [
    "HOLDS",
    "STEP_COLUMNS",
    "FrameFeed",
    "ResolvedRate",
    "ServoResult",
    "ServoSettings",
    "ServoStatus",
    "build_controller",
    "envelope_for",
    "joint_velocity_controller",
    "servo",
    "step_columns",
]
