"""The closed loop: a controller and a plant stepped at fixed rates, ending with a status.

One runner serves the ideal plants (vision at every control step) and the simulator (physics inside
``plant.apply``, control every ``control_period``, vision every ``vision_period`` with zero-order
hold and optional latency in frames).
"""

from __future__ import annotations

import contextvars
import inspect
import math
import struct
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np

from stereo6d import se3
from stereo6d.errors import ConfigError, ContractError, DegenerateGeometryError, ShapeError
from stereo6d.plants import CommandKind, JointState, Observation, Plant, _pose_row_source


class Status(Enum):
    """How a run ended."""

    CONVERGED = "converged"  # feature error below tolerance
    MAX_STEPS = "max_steps"  # ran out of steps without converging
    DIVERGED = "diverged"  # the error or the depth grew past the divergence bound
    FEATURES_LOST = "features_lost"  # a feature left an image / went behind a camera (on_features_lost="stop")
    SINGULAR = "singular"  # the controller's matrix lost rank (cond above cond_limit)
    INTERRUPTED = "interrupted"  # stopped by the user (SIGINT/SIGTERM); the partial trace is kept
    COMPLETED = "completed"  # a tracking run reached its duration (no convergence criterion)
    INVALID_COMMAND = "invalid_command"  # a non-finite command, or one beyond MAX_COMMAND (not applied)
    RUNAWAY = "runaway"  # stopped: torques saturated, or the feature error growing, for runaway_s


#: The largest absolute value of a command's entry a controller may give, in the units of its
#: :class:`~stereo6d.plants.CommandKind`: m/s and rad/s for the twists (``CAMERA_TWIST``,
#: ``EE_TWIST``), rad/s for ``JOINT_VELOCITY``, N m for ``JOINT_TORQUE``. Beyond it the command is a
#: bug, not a control law: the run stops as :attr:`Status.INVALID_COMMAND` without applying it. Ten
#: times the largest any built-in law gives on the shipped suites (9.2e3 m/s, ``2.5d`` on a
#: diverging ``rig_error_v1`` case, which its divergence bound stops a step later).
MAX_COMMAND = 1e5

#: The step contract, as the contract errors quote it.
STEP_CONTRACT = ("step(state, obs, joints, t, dt) -> ControlOutput(command, state, log) with command 6 finite numbers "
                 "and log a mapping of numbers or arrays of them (stereo6d.runner.Controller)")


@dataclass(frozen=True)
class ControlOutput:
    """One controller step: the command (6,), the controller's new state, and a per-step log record.

    The log maps names to numbers, booleans or small arrays of them, each key of one shape at every
    step; the trace writes NaN (False) where a step lacks a key, and a NaN in a log value means the
    same: no value at this step. Two keys are read by the runner, and a value of theirs that says
    nothing is a bug (:class:`~stereo6d.errors.ContractError` naming the key):

    - ``cond``: the condition number of the matrix the step inverted (SINGULAR above
      :attr:`LoopSettings.cond_limit`; ``inf``, a singular matrix, stops the run so). NaN or a
      negative value is refused: it would pass the singularity check unjudged. A step that inverts
      no matrix leaves ``cond`` out.
    - ``saturated``: whether the torques are at their limits (:attr:`LoopSettings.runaway_s`), a
      boolean.
    """

    command: np.ndarray
    state: Any
    log: Mapping[str, Any]


class Controller(Protocol):
    """A control law as explicit state in, state out.

    A controller may also set ``constant_between_frames = True`` when its output depends on nothing
    but the frame it is given (a velocity-level law with a fixed goal, under zero-order hold): a step
    on the frame of the previous step would return the previous output. The runner then reuses that
    output instead of calling :meth:`step` again.

    A controller whose command depends on how long it is held (a step per image, such as PBVS's
    fraction ``lambda``) declares the ``vision_period`` it was built for (s; None: a frame every
    control step) and takes the hold from :func:`frame_hold_s`; the runner refuses it in a loop with
    another vision period.

    The step contract (:data:`STEP_CONTRACT`), checked at every step before anything is applied:
    ``step`` takes ``(state, obs, joints, t, dt)`` and returns a :class:`ControlOutput` whose
    ``command`` is 6 numbers and whose ``log`` is a mapping of numbers, booleans or arrays of them,
    its ``cond`` a condition number (neither NaN nor negative; ``inf`` for a singular matrix) and
    its ``saturated`` a boolean where given (the log rules of :class:`ControlOutput`); else
    :class:`~stereo6d.errors.ContractError` (checked at the end of the run for the values that are
    not numbers). A command with a non-finite entry or one beyond :data:`MAX_COMMAND` ends the run
    as :attr:`Status.INVALID_COMMAND`, unapplied.
    """

    command_kind: CommandKind

    def initial_state(self, obs: Observation, joints: JointState | None) -> Any: ...

    def step(self, state: Any, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput: ...


#: The runaway rule's growth (:attr:`LoopSettings.runaway_s`): the feature error above this many
#: times its lowest value so far plus :data:`RUNAWAY_MARGIN_PX` is growing; a loop on its way (a
#: PBVS path through the image, a turn) stays well inside it.
RUNAWAY_GROWTH = 2.0
RUNAWAY_MARGIN_PX = 5.0


@dataclass(frozen=True)
class LoopSettings:
    """Rates and stopping rules.

    Attributes
    ----------
    control_period : float, s
    max_steps : int
        Control steps at most.
    vision_period : float or None, s
        A new frame every ``vision_period`` (zero-order hold in between); None: every control step.
    latency_frames : int
        The controller sees the frame taken this many vision periods ago.
    feature_tolerance_px : float or None
        CONVERGED when the feature error drops below it; None: run to ``max_steps`` (COMPLETED).
    on_features_lost : {"stop", "continue"}
    divergence_factor : float
        DIVERGED when the feature error exceeds this many times its initial value (and 1 px), or
        when the mean depth of the observed points (plants with ``depths()``) exceeds this many
        times its initial value: a retreat shrinks the image, so the feature error alone stays
        bounded while the camera escapes.
    cond_limit : float
        SINGULAR when the controller logs ``cond`` above it.
    runaway_s : float or None, s
        RUNAWAY (the run is stopped, the command of that step not applied) when, for this long
        without a break, the controller's log says its torques are ``saturated``, or the measured
        feature error stays above :data:`RUNAWAY_GROWTH` times its lowest value so far plus
        :data:`RUNAWAY_MARGIN_PX`: a loop that has lost its way is stopped before it wanders off
        (what a real arm's driver does on a stop). None: no such rule.
    max_error_growth_m, max_error_growth_deg : float or None, m and deg
        RUNAWAY as soon as the marker's position error against ``T_desired`` (the arm's kinematics,
        or the simulator's pose) exceeds its initial value by ``max_error_growth_m``, or its
        rotation error by ``max_error_growth_deg``: a run never ends much further from its goal
        than it started. None: no such bound.
    max_joint_speed : float or (n,) or None, rad/s
        RUNAWAY as soon as a joint of the plant (one with joints) moves faster than this, as an
        arm's own overspeed stop does; checked every step, so that a light wrist that a saturated
        torque spins up is caught within a step. None: no such bound.
    """

    control_period: float
    max_steps: int
    vision_period: float | None = None
    latency_frames: int = 0
    feature_tolerance_px: float | None = 0.5
    on_features_lost: str = "stop"
    divergence_factor: float = 20.0
    cond_limit: float = 1e8
    runaway_s: float | None = None
    max_error_growth_m: float | None = None
    max_error_growth_deg: float | None = None
    max_joint_speed: float | np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("max_error_growth_m", "max_error_growth_deg"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: expected a positive number or None, got {value}")
        if self.runaway_s is not None and not (math.isfinite(self.runaway_s) and self.runaway_s > 0):
            raise ConfigError(f"runaway_s: expected a positive number of seconds or None, got {self.runaway_s}")
        if not (math.isfinite(self.control_period) and self.control_period > 0):
            raise ConfigError(f"control_period: expected a positive number of seconds, got {self.control_period}")
        if self.vision_period is not None and not (math.isfinite(self.vision_period) and self.vision_period >= self.control_period):
            raise ConfigError(
                f"vision_period: expected >= control_period ({self.control_period} s), got {self.vision_period}"
            )
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ConfigError(f"max_steps: expected a positive integer, got {self.max_steps}")
        if self.on_features_lost not in ("stop", "continue"):
            raise ConfigError(f"on_features_lost: expected 'stop' or 'continue', got {self.on_features_lost!r}")
        if self.latency_frames < 0:
            raise ConfigError(f"latency_frames: expected >= 0, got {self.latency_frames}")


@dataclass
class RunResult:
    """A finished run: its status, the number of control steps, the per-step trace (column name ->
    array with one row per step) and the logged events."""

    status: Status
    steps: int
    trace: dict[str, np.ndarray]
    events: list[dict] = field(default_factory=list)
    message: str = ""

    def final(self, key: str) -> float:
        """Last value of a scalar trace column (NaN for an empty trace)."""
        col = self.trace.get(key)
        return float(col[-1]) if col is not None and len(col) else float("nan")


class TraceRecorder:
    """The per-step trace, kept as references during the run and turned into columns at the end.

    A step records its time, feature error, visibility and frame freshness, the plant's true pose
    (when the run has a desired pose: the ground-truth pose errors are computed from the stored poses
    in one batch), the plant's log and the controller's output (mappings of floats, bools or small
    arrays). Consecutive steps that share the plant log and the output (a held frame) share one
    conversion; a column has NaN (False for boolean columns) where a step lacks its key."""

    def __init__(self, T_desired: np.ndarray | None = None):
        self.T_desired = T_desired
        # the steps' poses as 16 floats each, row-major, in one flat list: an extend per step (no
        # container per step for the garbage collector to track), one conversion at the end
        self.poses: list[float] | None = [] if T_desired is not None else None
        # t, feature error, all visible, fresh, plant log, controller output
        self.steps: list[tuple[float, float, bool, bool, Mapping[str, Any] | None, ControlOutput | None]] = []

    @property
    def n(self) -> int:
        return len(self.steps)

    def record(self, t: float, feature_error: float, visible: bool, fresh: bool, pose: list | tuple | None,
               plant_log: Mapping[str, Any] | None, output: ControlOutput | None) -> None:
        """Append a step; ``pose`` is the true pose as 16 floats, row-major (a snapshot: it is kept)."""
        if self.poses is not None:
            self.poses.extend(pose)
        self.steps.append((t, feature_error, visible, fresh, plant_log, output))

    def row(self, k: int) -> dict[str, Any]:
        """Step ``k``'s values as one mapping (the ground-truth pose errors excepted)."""
        t, err, visible, fresh, plant_log, output = self.steps[k]
        return {"t": t, "feature_error_px": err, "all_visible": visible, "fresh_frame": fresh, **_extras(plant_log, output)}

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.steps:
            return {}
        t, err, visible, fresh, plant_logs, outputs = zip(*self.steps)
        columns = {"t": np.array(t, float), "feature_error_px": np.array(err, float),
                   "all_visible": np.array(visible, bool), "fresh_frame": np.array(fresh, bool)}
        if self.poses is not None:
            dp, dr = se3.pose_errors(_pose_array(self.poses), self.T_desired)
            columns["position_error_m"], columns["rotation_error_deg"] = dp, np.degrees(dr)
        # the extra values of each run of steps with the same plant log and output, and each step's run
        # (the objects are all alive, so equal ids are the same object)
        n = len(outputs)
        output_ids, log_ids = (np.fromiter(map(id, objects), np.uintp, n) for objects in (outputs, plant_logs))
        new_run = np.zeros(n, int)
        new_run[1:] = (output_ids[1:] != output_ids[:-1]) | (log_ids[1:] != log_ids[:-1])
        run_of_step = np.cumsum(new_run)
        extras = [_extras(plant_logs[k], outputs[k]) for k in [0, *(np.flatnonzero(new_run)).tolist()]]
        examples: dict[str, np.ndarray] = {}
        for mapping in extras:
            for key, value in mapping.items():
                if key not in examples:
                    examples[key] = np.asarray(value)
        for key, example in examples.items():
            boolean = example.dtype == bool
            fill = False if boolean else np.full(example.shape, np.nan)
            try:
                values = np.array([mapping.get(key, fill) for mapping in extras], dtype=bool if boolean else float)
            except (TypeError, ValueError) as exc:  # the plant's keys are the package's: a controller's log
                raise ContractError(f"{STEP_CONTRACT}: log[{key!r}] is not numbers of one shape at every step "
                                    f"(first {example.dtype} of shape {example.shape}; {exc})") from None
            columns[key] = values[run_of_step]
        return columns


def _pose_row(T: np.ndarray) -> list:
    """A true pose (4, 4) as the 16 floats, row-major, the trace keeps."""
    T = np.asarray(T, float)
    if T.shape != (4, 4):
        raise ShapeError(f"true_pose: expected a (4, 4) pose, got shape {T.shape}")
    return T.ravel().tolist()


def _pose_array(values: list[float]) -> np.ndarray:
    """Poses (n, 4, 4) of their 16 n floats: packed as doubles, several times cheaper than numpy's
    conversion of a list."""
    return np.frombuffer(struct.pack(f"{len(values)}d", *values)).reshape(-1, 4, 4)


def _extras(plant_log: Mapping[str, Any] | None, output: ControlOutput | None) -> dict[str, Any]:
    """A step's trace values beyond the runner's own: the plant's log, the controller's log, the command."""
    extras = dict(plant_log or {})
    if output is not None:
        extras.update(output.log)
        extras["command"] = output.command
    return extras


def feature_error_px(obs: Observation, desired: Observation) -> float:
    """Largest pixel distance between a point and its desired position, over every point of every
    view [px] (NaN when a point is not measured)."""
    return _feature_error_px(obs, [view.uv.tolist() for view in desired.views])


def _feature_error_px(obs: Observation, goal: list[list]) -> float:
    # feature_error_px against the desired pixels as float rows per view, which a run converts once;
    # plain floats: a few points per view, where numpy's per-call cost dominates
    distances = [d for view, goal_uv in zip(obs.views, goal) for d in map(math.dist, view.uv.tolist(), goal_uv)]
    return math.nan if math.isnan(sum(distances)) else max(distances)


def _mean(values: np.ndarray) -> float:
    # plain floats: numpy's mean of a few values costs several microseconds
    values = np.asarray(values, float).tolist()
    return sum(values) / len(values)


def run(
    plant: Plant,
    controller: Controller,
    settings: LoopSettings,
    *,
    desired: Observation | None = None,
    T_desired: np.ndarray | None = None,
    on_step: Callable[[int, Mapping[str, Any]], None] | None = None,
) -> RunResult:
    """Run ``controller`` on ``plant`` until a stopping rule fires.

    Parameters
    ----------
    plant : Plant
    controller : Controller
        Its ``command_kind`` must match the plant's.
    settings : LoopSettings
    desired : Observation, optional
        Desired features, for the feature error and the convergence test.
    T_desired : (4, 4), optional
        Desired pose, for the logged ground-truth pose errors (``position_error_m``,
        ``rotation_error_deg``) of ``plant.true_pose()``.
    on_step : callable, optional
        Called with ``(step, record)`` after every step (progress bars, live plots); ``record`` holds
        the step's trace values except the ground-truth pose errors, which are computed at the end
        of the run.

    Returns
    -------
    RunResult
        Trace columns: ``t`` [s], ``feature_error_px``, ``all_visible``, ``fresh_frame``,
        ``position_error_m``, ``rotation_error_deg``, the plant's ``log()`` keys when it has that
        method, the controller's log keys and ``command`` (6,).
    """
    if controller.command_kind is not plant.command_kind:
        raise ConfigError(f"controller commands {controller.command_kind.value}, plant takes {plant.command_kind.value}")
    dt = settings.control_period
    vision_period = dt if settings.vision_period is None else settings.vision_period
    declared = getattr(controller, "vision_period", vision_period)
    if (dt if declared is None else declared) != vision_period:
        raise ConfigError(f"vision_period: the controller was built for a frame every {declared or dt} s, "
                          f"the loop delivers one every {vision_period} s")
    _check_step_signature(controller)
    reuse_on_held_frames = getattr(controller, "constant_between_frames", False)
    observer = _OBSERVER.get()
    trace = TraceRecorder(T_desired)
    events: list[dict] = []
    frames = [plant.observe()]
    obs = frames[0]
    joints = plant.joint_state()
    state = controller.initial_state(obs, joints)
    goal = [view.uv.tolist() for view in desired.views] if desired is not None else None
    initial_error = _feature_error_px(obs, goal) if goal is not None else float("nan")
    plant_log = getattr(plant, "log", None)
    depths_of = getattr(plant, "depths", None)
    initial_depth = _mean(depths_of()) if depths_of is not None else float("nan")
    status, message, was_visible = Status.MAX_STEPS, "", True
    runaway = _Runaway(settings.runaway_s) if settings.runaway_s is not None else None
    speed_limit = None if settings.max_joint_speed is None else np.asarray(settings.max_joint_speed, float)
    if speed_limit is not None and joints is None:
        raise ConfigError("max_joint_speed: expected a plant with joints")
    growth = None
    if settings.max_error_growth_m is not None or settings.max_error_growth_deg is not None:
        if T_desired is None:
            raise ConfigError("max_error_growth_m/_deg: expected a run with T_desired (the goal the errors are measured to)")
        growth = _ErrorGrowth(T_desired, settings.max_error_growth_m, settings.max_error_growth_deg)
    frame_index, next_frame, out, out_obs = 0, _next_frame_step(0, 0, dt, vision_period), None, None
    if observer is not None:
        observer.begin(plant, controller, desired, T_desired)
    # bound once: a held step on an ideal plant takes a few microseconds, the lookups a measurable part
    joint_state, record, apply = plant.joint_state, trace.record, plant.apply
    # the true pose as 16 floats per step, straight from an ideal plant that integrates on floats:
    # building its array every step costs more than integrating it
    pose_now = None
    if T_desired is not None:
        pose_now = _pose_row_source(plant) or (lambda: _pose_row(plant.true_pose()))
    try:
        for k in range(settings.max_steps):
            t = k * dt
            fresh = k == next_frame
            if fresh:
                frame_index = _frame_index(k, dt, vision_period)
                next_frame = _next_frame_step(k, frame_index, dt, vision_period)
                frames.append(plant.observe())
                del frames[: -(settings.latency_frames + 1)]
                obs = frames[0]
            if fresh or k == 0:  # a held frame keeps its visibility, feature error and stopping verdict
                visible = obs.all_visible
                err = _feature_error_px(obs, goal) if goal is not None else float("nan")
                # a start with the points at the camera's centre (mean depth 0) has no depth scale to diverge from
                depth_ratio = _mean(depths_of()) / initial_depth if depths_of is not None and initial_depth > 0 else 1.0
                if visible != was_visible:
                    events.append({"t": t, "event": "features_recovered" if visible else "features_lost"})
                    was_visible = visible
                stop = _frame_stop(settings, visible, err, initial_error, depth_ratio)
                if stop is None and runaway is not None:
                    stop = runaway.frame(t, visible, err)
            pose = pose_now() if pose_now is not None else None
            logged = plant_log() if plant_log is not None else None
            if stop is None and growth is not None:
                stop = growth.check(pose)
            if stop is None and speed_limit is not None:
                stop = _overspeed(joint_state(), speed_limit)
            if stop is not None:
                status, message = stop
                record(t, err, visible, fresh, pose, logged, None)
                break
            new_output = not (reuse_on_held_frames and obs is out_obs)  # else: same frame, same output
            if new_output:  # proprioception is read when the controller steps (a reused output needs none)
                try:
                    out, out_obs = controller.step(state, obs, joint_state(), t, dt), obs
                except DegenerateGeometryError as exc:
                    status = Status.FEATURES_LOST if not visible else Status.SINGULAR
                    message = str(exc)
                    record(t, err, visible, fresh, pose, logged, None)
                    break
            # checked before anything sees it: an output that breaks the contract raises here
            output_stop = _output_stop(settings, out) if new_output else None  # a reused output passed already
            record(t, err, visible, fresh, pose, logged, out)
            if observer is not None:
                observer.step(t, fresh or k == 0, obs, out, logged)
            if output_stop is None and new_output and runaway is not None:
                output_stop = runaway.output(t, out)
            if output_stop is not None:
                status, message = output_stop
                break
            if new_output:
                state = out.state
            apply(out.command, dt)
            if on_step is not None:
                on_step(k, trace.row(k))
        else:
            status = Status.MAX_STEPS if settings.feature_tolerance_px is not None else Status.COMPLETED
    except KeyboardInterrupt:
        status, message = Status.INTERRUPTED, "interrupted"
    if observer is not None:
        observer.end(status)
    return RunResult(status, trace.n, trace.arrays(), events, message)


class RunObserver(Protocol):
    """Something that watches every run made while it is active (:func:`observed`), e.g. a recording
    (:class:`stereo6d.recording.Recording`). Called by :func:`run` before the first step, after each
    step's trace row (before the command is applied, so the plant is still in that step's state) and
    at the end."""

    def begin(self, plant: Plant, controller: Controller, desired: Observation | None, T_desired: np.ndarray | None) -> None: ...

    def step(self, t: float, fresh: bool, obs: Observation, out: ControlOutput, logged: Mapping[str, Any] | None) -> None: ...

    def end(self, status: Status) -> None: ...


_OBSERVER: contextvars.ContextVar[RunObserver | None] = contextvars.ContextVar("stereo6d_run_observer", default=None)


@contextmanager
def observed(observer: RunObserver) -> Iterator[RunObserver]:
    """Let ``observer`` watch every :func:`run` made in this context (this thread or task)."""
    token = _OBSERVER.set(observer)
    try:
        yield observer
    finally:
        _OBSERVER.reset(token)


def frame_hold_s(t: float, dt: float, vision_period: float | None) -> float:
    """How long [s] a command given at control time ``t`` is held before the runner delivers the next
    vision frame, by the runner's own frame schedule: at 4 ms control and 30 ms vision, 32 ms and
    28 ms in turn from the frames, less from a step between frames.

    Parameters
    ----------
    t : float, s
        Control time (a multiple of ``dt``).
    dt : float, s
        Control period.
    vision_period : float or None, s
        :attr:`LoopSettings.vision_period` (None: a frame every control step, the hold is ``dt``).
    """
    if vision_period is None:
        return dt
    k = round(t / dt)
    return (_next_frame_step(k, _frame_index(k, dt, vision_period), dt, vision_period) - k) * dt


def _frame_index(k: int, dt: float, vision_period: float) -> int:
    # the latest vision frame at control step k: a frame whenever a vision period boundary passed since
    # the last control step, so frames keep their mean period even when it is not a multiple of the
    # control period (30 ms vs 4 ms)
    return math.floor(k * dt / vision_period + 1e-9)


def _next_frame_step(k: int, frame_index: int, dt: float, vision_period: float) -> int:
    """The first control step after ``k`` with a frame index above ``frame_index``."""
    # one step before the estimate of the boundary (rounding), then forward to it
    k_next = max(k + 1, math.ceil((frame_index + 1) * vision_period / dt) - 1)
    while _frame_index(k_next, dt, vision_period) <= frame_index:
        k_next += 1
    return k_next


def _frame_stop(settings: LoopSettings, visible: bool, err: float, initial_error: float, depth_ratio: float) -> tuple[Status, str] | None:
    """The stopping rule a frame triggers (status, message), or None."""
    if not visible and settings.on_features_lost == "stop":
        return Status.FEATURES_LOST, "a feature left an image"
    if settings.feature_tolerance_px is not None and err < settings.feature_tolerance_px:
        return Status.CONVERGED, ""
    # only measured features count: extrapolated pixels of points out of view are not an error
    if visible and math.isfinite(initial_error) and err > settings.divergence_factor * max(initial_error, 1.0):
        return Status.DIVERGED, f"feature error {err:.3g} px > {settings.divergence_factor} x initial"
    if depth_ratio > settings.divergence_factor:
        return Status.DIVERGED, f"mean depth {depth_ratio:.3g} x initial > {settings.divergence_factor}"
    return None


def _check_step_signature(controller: Controller) -> None:
    """Raise :class:`ContractError` when ``controller.step`` cannot take ``(state, obs, joints, t, dt)``."""
    try:
        inspect.signature(controller.step).bind(None, None, None, 0.0, 0.0)
    except TypeError as exc:
        raise ContractError(f"{STEP_CONTRACT}: step{_signature(controller.step)} cannot take them ({exc})") from None
    except ValueError:  # no signature to read (a builtin): the call itself will tell
        pass


def _signature(f: Callable) -> str:
    try:
        return str(inspect.signature(f))
    except (TypeError, ValueError):
        return "(...)"


def _command_values(out: Any) -> list[float]:
    """The command of a step's output as 6 floats; :class:`ContractError` when the output breaks the
    step contract (not a :class:`ControlOutput`, a command that is not 6 numbers, a log that is not a
    mapping)."""
    if not isinstance(out, ControlOutput):
        raise ContractError(f"{STEP_CONTRACT}: step returned a {type(out).__name__}")
    if not isinstance(out.log, Mapping):
        raise ContractError(f"{STEP_CONTRACT}: step returned a log of type {type(out.log).__name__}")
    try:
        command = np.asarray(out.command, float)
    except (TypeError, ValueError) as exc:
        raise ContractError(f"{STEP_CONTRACT}: step returned a command that is not numbers ({exc})") from None
    if command.shape != (6,):
        raise ContractError(f"{STEP_CONTRACT}: step returned a command of shape {command.shape}")
    return command.tolist()


def command_fault(values: Sequence[float]) -> str | None:
    """Why a command (6 floats) is invalid (:attr:`Status.INVALID_COMMAND`): a non-finite entry, or
    one beyond :data:`MAX_COMMAND`; None for a valid command."""
    if not all(map(math.isfinite, values)):
        return "non-finite command (not applied)"
    largest = max(map(abs, values))
    if largest > MAX_COMMAND:
        return f"command entry {largest:.3g} beyond stereo6d.runner.MAX_COMMAND = {MAX_COMMAND:.3g} (not applied)"
    return None


class _Runaway:
    """The runaway rule of :attr:`LoopSettings.runaway_s`: since when the torques have been saturated
    and the measured feature error growing, without a break."""

    def __init__(self, runaway_s: float):
        self.runaway_s, self.best, self.growing_since, self.saturated_since = runaway_s, math.inf, None, None

    def frame(self, t: float, visible: bool, err: float) -> tuple[Status, str] | None:
        if not (visible and math.isfinite(err)):  # unmeasured: neither growing nor settled
            return None
        self.best = min(self.best, err)
        if err <= RUNAWAY_GROWTH * self.best + RUNAWAY_MARGIN_PX:
            self.growing_since = None
            return None
        self.growing_since = t if self.growing_since is None else self.growing_since
        if t - self.growing_since >= self.runaway_s - 1e-9:
            return Status.RUNAWAY, (f"feature error growing for {t - self.growing_since:.3g} s "
                                    f"({err:.3g} px against a best of {self.best:.3g} px)")
        return None

    def output(self, t: float, out: ControlOutput) -> tuple[Status, str] | None:
        if not out.log.get("saturated", False):
            self.saturated_since = None
            return None
        self.saturated_since = t if self.saturated_since is None else self.saturated_since
        if t - self.saturated_since >= self.runaway_s - 1e-9:
            return Status.RUNAWAY, f"torques saturated for {t - self.saturated_since:.3g} s"
        return None


def _overspeed(joints: JointState, limit: np.ndarray) -> tuple[Status, str] | None:
    """RUNAWAY when a joint moves faster than its limit (:attr:`LoopSettings.max_joint_speed`)."""
    over = np.abs(joints.dq) > limit
    if not np.any(over):
        return None
    i = int(np.argmax(np.abs(joints.dq) - limit))
    return Status.RUNAWAY, f"joint {i} at {abs(joints.dq[i]):.3g} rad/s beyond its speed limit {np.broadcast_to(limit, over.shape)[i]:.3g} rad/s"


class _ErrorGrowth:
    """The bound of :attr:`LoopSettings.max_error_growth_m` and ``_deg`` on the growth of the pose
    errors against the goal since the first step."""

    def __init__(self, T_desired: np.ndarray, max_m: float | None, max_deg: float | None):
        self.T_desired, self.max_m, self.max_deg, self.initial = np.asarray(T_desired, float), max_m, max_deg, None

    def check(self, pose_row: list) -> tuple[Status, str] | None:
        dp, dr = se3.pose_error(np.reshape(pose_row, (4, 4)), self.T_desired)
        dr = math.degrees(dr)
        if self.initial is None:
            self.initial = (dp, dr)
        if self.max_m is not None and dp > self.initial[0] + self.max_m:
            return Status.RUNAWAY, f"position error {dp:.3g} m grew by more than {self.max_m:g} m"
        if self.max_deg is not None and dr > self.initial[1] + self.max_deg:
            return Status.RUNAWAY, f"rotation error {dr:.3g} deg grew by more than {self.max_deg:g} deg"
        return None


def logged_cond(log: Mapping[str, Any]) -> float | None:
    """The ``cond`` of a step's log as a float, None when the step logs none; :class:`ContractError`
    naming the key for a value that is not a number, NaN or negative (:class:`ControlOutput`)."""
    if "cond" not in log:
        return None
    value = log["cond"]
    try:
        cond = float(value)
    except (TypeError, ValueError):
        raise ContractError(f"{STEP_CONTRACT}: log['cond'] is a {type(value).__name__}, expected the condition number "
                            "of the matrix the step inverted") from None
    if not cond >= 0.0:  # NaN, -inf or negative: the singularity check would pass it unjudged
        raise ContractError(f"{STEP_CONTRACT}: log['cond'] = {cond}, expected the condition number of the matrix the "
                            "step inverted (inf when singular; leave cond out of a step that inverts none)")
    return cond


def _output_stop(settings: LoopSettings, out: ControlOutput) -> tuple[Status, str] | None:
    """The stopping rule a controller output triggers (status, message), or None; the command of a
    stopping output is not applied. Raises :class:`ContractError` for an output that breaks the
    step contract (:class:`ControlOutput`)."""
    fault = command_fault(_command_values(out))
    if fault is not None:
        return Status.INVALID_COMMAND, fault
    saturated = out.log.get("saturated", False)
    if not isinstance(saturated, (bool, np.bool_)):
        raise ContractError(f"{STEP_CONTRACT}: log['saturated'] is a {type(saturated).__name__} ({saturated!r}), "
                            "expected a boolean")
    cond = logged_cond(out.log)
    if cond is not None and cond > settings.cond_limit:
        return Status.SINGULAR, f"cond {cond:.3g} > {settings.cond_limit:.3g}"
    return None
