"""The closed loop: a controller and a plant stepped at fixed rates, ending with a status.

One runner serves the ideal plants (vision at every control step) and the simulator (physics inside
``plant.apply``, control every ``control_period``, vision every ``vision_period`` with zero-order
hold and optional latency in frames).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np

from stereo6d import se3
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.plants import CommandKind, JointState, Observation, Plant


class Status(Enum):
    """How a run ended."""

    CONVERGED = "converged"  # feature error below tolerance
    MAX_STEPS = "max_steps"  # ran out of steps without converging
    DIVERGED = "diverged"  # non-finite command, or the error grew past the divergence bound
    FEATURES_LOST = "features_lost"  # a feature left an image / went behind a camera (on_features_lost="stop")
    SINGULAR = "singular"  # the controller's matrix lost rank (cond above cond_limit)
    INTERRUPTED = "interrupted"  # stopped by the user (SIGINT/SIGTERM); the partial trace is kept
    COMPLETED = "completed"  # a tracking run reached its duration (no convergence criterion)


@dataclass(frozen=True)
class ControlOutput:
    """One controller step: the command (6,), the controller's new state, and a per-step log record
    (floats or small arrays; ``cond`` is the condition number of the matrix it inverted)."""

    command: np.ndarray
    state: Any
    log: Mapping[str, Any]


class Controller(Protocol):
    """A control law as explicit state in, state out."""

    command_kind: CommandKind

    def initial_state(self, obs: Observation, joints: JointState | None) -> Any: ...

    def step(self, state: Any, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput: ...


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
    """

    control_period: float
    max_steps: int
    vision_period: float | None = None
    latency_frames: int = 0
    feature_tolerance_px: float | None = 0.5
    on_features_lost: str = "stop"
    divergence_factor: float = 20.0
    cond_limit: float = 1e8

    def __post_init__(self) -> None:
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
    """Per-step records (mappings of floats, bools or small arrays), turned into columns at the end:
    one array per key, with a row per step (NaN, or False for boolean columns, where a step lacks
    the key). Appending a row costs far less per step than writing every column in place."""

    def __init__(self, n_max: int):
        self.n_max = n_max
        self.rows: list[Mapping[str, Any]] = []

    @property
    def n(self) -> int:
        return len(self.rows)

    def record(self, values: Mapping[str, Any]) -> None:
        self.rows.append(values)

    def arrays(self) -> dict[str, np.ndarray]:
        keys: dict[str, np.ndarray] = {}
        for row in self.rows:
            for key, value in row.items():
                if key not in keys:
                    keys[key] = np.asarray(value)
        columns = {}
        for key, example in keys.items():
            boolean = example.dtype == bool
            fill = False if boolean else np.full(example.shape, np.nan)
            columns[key] = np.array([row.get(key, fill) for row in self.rows], dtype=bool if boolean else float)
        return columns


def feature_error_px(obs: Observation, desired: Observation) -> float:
    """Largest pixel distance between a point and its desired position, over every point of every
    view [px] (NaN when a point is not measured)."""
    return max(float(np.sqrt(((v.uv - d.uv) ** 2).sum(axis=1).max())) for v, d in zip(obs.views, desired.views))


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
        Called with ``(step, record)`` after every step (progress bars, live plots).

    Returns
    -------
    RunResult
        Trace columns: ``t`` [s], ``feature_error_px``, ``position_error_m``, ``rotation_error_deg``,
        ``command`` (6,), ``all_visible``, ``fresh_frame``, the controller's log keys, and the
        plant's ``log()`` keys when it has that method.
    """
    if controller.command_kind is not plant.command_kind:
        raise ConfigError(f"controller commands {controller.command_kind.value}, plant takes {plant.command_kind.value}")
    dt = settings.control_period
    vision_period = dt if settings.vision_period is None else settings.vision_period
    trace = TraceRecorder(settings.max_steps)
    events: list[dict] = []
    frames = [plant.observe()]
    obs = frames[0]
    joints = plant.joint_state()
    state = controller.initial_state(obs, joints)
    initial_error = feature_error_px(obs, desired) if desired is not None else float("nan")
    plant_log = getattr(plant, "log", None)
    depths_of = getattr(plant, "depths", None)
    initial_depth = float(np.mean(depths_of())) if depths_of is not None else float("nan")
    depth_ratio = 1.0
    status, message, was_visible = Status.MAX_STEPS, "", True
    k = 0
    try:
        for k in range(settings.max_steps):
            t = k * dt
            # a frame whenever a vision period boundary passed since the last control step: frames keep
            # their mean period even when it is not a multiple of the control period (30 ms vs 4 ms)
            fresh = k > 0 and math.floor(k * dt / vision_period + 1e-9) > math.floor((k - 1) * dt / vision_period + 1e-9)
            if fresh:
                frames.append(plant.observe())
                del frames[: -(settings.latency_frames + 1)]
                obs = frames[0]
            joints = plant.joint_state()
            if fresh or k == 0:  # a held frame keeps its visibility and feature error
                visible = obs.all_visible
                err = feature_error_px(obs, desired) if desired is not None else float("nan")
                if depths_of is not None:
                    depth_ratio = float(np.mean(depths_of())) / initial_depth
            if visible != was_visible:
                events.append({"t": t, "event": "features_recovered" if visible else "features_lost"})
                was_visible = visible
            record: dict[str, Any] = {"t": t, "feature_error_px": err, "all_visible": visible, "fresh_frame": fresh}
            if T_desired is not None:
                dp, dr = se3.pose_error(plant.true_pose(), T_desired)
                record["position_error_m"], record["rotation_error_deg"] = dp, math.degrees(dr)
            if plant_log is not None:
                record.update(plant_log())
            if not visible and settings.on_features_lost == "stop":
                status, message = Status.FEATURES_LOST, "a feature left an image"
                trace.record(record)
                break
            if settings.feature_tolerance_px is not None and err < settings.feature_tolerance_px:
                status = Status.CONVERGED
                trace.record(record)
                break
            # only measured features count: extrapolated pixels of points out of view are not an error
            if visible and math.isfinite(initial_error) and err > settings.divergence_factor * max(initial_error, 1.0):
                status, message = Status.DIVERGED, f"feature error {err:.3g} px > {settings.divergence_factor} x initial"
                trace.record(record)
                break
            if depth_ratio > settings.divergence_factor:
                status, message = Status.DIVERGED, f"mean depth {depth_ratio:.3g} x initial > {settings.divergence_factor}"
                trace.record(record)
                break
            try:
                out = controller.step(state, obs, joints, t, dt)
            except DegenerateGeometryError as exc:
                status = Status.FEATURES_LOST if not visible else Status.SINGULAR
                message = str(exc)
                trace.record(record)
                break
            record.update(out.log)
            record["command"] = out.command
            trace.record(record)
            if not np.all(np.isfinite(out.command)):
                status, message = Status.DIVERGED, "non-finite command (not applied)"
                break
            if out.log.get("cond", 0.0) > settings.cond_limit:
                status, message = Status.SINGULAR, f"cond {out.log['cond']:.3g} > {settings.cond_limit:.3g}"
                break
            state = out.state
            plant.apply(out.command, dt)
            if on_step is not None:
                on_step(k, record)
        else:
            status = Status.MAX_STEPS if settings.feature_tolerance_px is not None else Status.COMPLETED
    except KeyboardInterrupt:
        status, message = Status.INTERRUPTED, "interrupted"
    return RunResult(status, trace.n, trace.arrays(), events, message)
