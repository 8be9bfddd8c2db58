"""Fault injection as a plant wrapper: any plant, any controller, faults chosen in a config file.

:class:`FaultyPlant` implements the :class:`~stereo6d.plants.Plant` protocol around another plant.
Each fault is a frozen dataclass with a time window in simulated seconds (``t_start <= t < t_end``,
``t_end = None`` meaning "to the end"), applied at one of three places:

* **capture** (``observe``): the raw frame is corrupted — a point occluded, every point lost, pixel
  outliers, a noise burst, one NaN pixel;
* **delivery** (``observe``): the (corrupted) frame is dropped — the previous one is delivered
  again, with its old capture time — or delivered ``frames`` frames late;
* **plant** (``apply``): the camera rig is bumped or turned away from the target, or the command
  is saturated before it reaches the plant.

Rig motions need the wrapped plant to support :func:`bump_rig`. Every fault's start, end and
one-off application is appended to :attr:`FaultyPlant.events` (for summary.json); :meth:`FaultyPlant.log`
gives per-step flags the runner writes into the trace.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError
from stereo6d.plants import JointState, Observation, View
from stereo6d.schema import FAULTS, validate


@dataclass(frozen=True)
class Fault:
    """Base of every fault: a window ``[t_start, t_end)`` [s] of simulated time."""

    kind: ClassVar[str] = ""
    #: True for a fault that happens once, at ``t_start`` (its window is that instant).
    one_off: ClassVar[bool] = False
    t_start: float = 0.0
    t_end: float | None = None

    def active(self, t: float) -> bool:
        """True when ``t`` [s] lies in the window."""
        return self.t_start <= t and (self.t_end is None or t < self.t_end)

    def window(self, t_end_run: float) -> tuple[float, float]:
        """``(t_start, t_end)`` [s] of the fault in a run that ends at ``t_end_run`` [s]: ``(t, t)`` for
        a one-off fault (:attr:`one_off`), the run's end for an open window."""
        if self.one_off:
            return self.t_start, self.t_start
        return self.t_start, t_end_run if self.t_end is None else self.t_end


@dataclass(frozen=True)
class OccludePoint(Fault):
    """Marker point ``index`` is not measured (NaN pixels, not visible) in camera ``camera``
    (every camera when None) for frames captured in the window."""

    kind: ClassVar[str] = "occlude_point"
    index: int = 0
    camera: int | None = None


@dataclass(frozen=True)
class LoseAllPoints(Fault):
    """Every point of every view (the target's too) is lost for frames captured in the window."""

    kind: ClassVar[str] = "lose_all_points"

    @classmethod
    def starting(cls, t_start: float, duration: float = 0.5) -> LoseAllPoints:
        """All points lost from ``t_start`` for ``duration`` [s]."""
        return cls(t_start, t_start + duration)


@dataclass(frozen=True)
class PixelOutliers(Fault):
    """Each point of each view is, with ``probability``, displaced by ``magnitude_px`` [px] in a
    uniformly random direction (still flagged visible: a wrong detection)."""

    kind: ClassVar[str] = "pixel_outliers"
    probability: float = 0.05
    magnitude_px: float = 30.0


@dataclass(frozen=True)
class NoiseBurst(Fault):
    """Gaussian pixel noise of ``sigma_px`` [px] on every point during the window."""

    kind: ClassVar[str] = "noise_burst"
    sigma_px: float = 3.0


@dataclass(frozen=True)
class DropFrames(Fault):
    """Each frame captured in the window is lost with ``probability``: the previous delivered frame
    (with its old capture time) is delivered instead."""

    kind: ClassVar[str] = "drop_frames"
    probability: float = 0.3


@dataclass(frozen=True)
class DelayFrames(Fault):
    """Frames are delivered ``frames`` captures late during the window (capture times kept). The
    delivered stream never goes back in time: at the onset it repeats the last frame until the lag
    has built up; at ``t_end`` it jumps to the newest frame."""

    kind: ClassVar[str] = "delay_frames"
    frames: int = 3


@dataclass(frozen=True)
class NaNMeasurement(Fault):
    """One frame — the first captured at or after ``t_start`` — carries NaN pixels for point
    ``index`` of camera ``camera`` while still flagging it visible (a corrupt detection)."""

    kind: ClassVar[str] = "nan_measurement"
    one_off: ClassVar[bool] = True
    camera: int = 0
    index: int = 0


@dataclass(frozen=True)
class RigBump(Fault):
    """At ``t_start`` the camera rig turns by ``angle_deg`` [deg] about ``axis`` (left camera
    frame, through its optical centre) and stays there: a knock the controller is not told of."""

    kind: ClassVar[str] = "rig_bump"
    one_off: ClassVar[bool] = True
    angle_deg: float = 5.0
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def T_cl_clnew(self) -> np.ndarray:
        """The bump as the new left-camera pose in the old one (4, 4)."""
        return rig_rotation(self.angle_deg, self.axis)


@dataclass(frozen=True)
class TargetLeavesView(Fault):
    """During the window the rig is turned by ``angle_deg`` about ``axis`` (left camera frame), far
    enough that the target leaves the field of view, and turned back at ``t_end``."""

    kind: ClassVar[str] = "target_leaves_view"
    angle_deg: float = 40.0
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)


@dataclass(frozen=True)
class SaturateCommand(Fault):
    """The actuators saturate: each command component is clipped to ``[-limit, limit]`` (command
    units: m/s, rad/s or N m) before it reaches the plant."""

    kind: ClassVar[str] = "saturate_command"
    limit: float = 1.0


FAULT_TYPES: dict[str, type[Fault]] = {
    c.kind: c
    for c in (
        OccludePoint,
        LoseAllPoints,
        PixelOutliers,
        NoiseBurst,
        DropFrames,
        DelayFrames,
        NaNMeasurement,
        RigBump,
        TargetLeavesView,
        SaturateCommand,
    )
}

_ONE_OFF = (NaNMeasurement, RigBump)


def rig_rotation(angle_deg: float, axis: Sequence[float]) -> np.ndarray:
    """Rotation by ``angle_deg`` [deg] about the unit vector of ``axis`` (3,), as a (4, 4) transform
    with zero translation: ``T = [exp([a theta]_x), 0; 0, 1]``."""
    a = as_array(axis, "axis", (3,))
    return se3.make_T(se3.exp_so3(a / np.linalg.norm(a) * math.radians(angle_deg)), np.zeros(3))


def faults_from_config(section: Sequence[Mapping[str, Any]]) -> list[Fault]:
    """Build the faults of a config's ``faults`` list (validated with :data:`stereo6d.schema.FAULTS`).

    Each entry is a table with ``kind`` (one of :data:`FAULT_TYPES`) and that fault's keys; the
    windows are ``t_start``/``t_end``, except ``lose_all_points`` (``t_start``, ``duration``
    [s], default 0.5) and the one-off ``rig_bump``/``nan_measurement`` (``t``).

    Raises
    ------
    ConfigError
        A malformed entry (the message names ``faults[i].key``).
    """
    faults: list[Fault] = []
    for entry in validate(list(section), FAULTS, "faults"):
        params = {k: v for k, v in entry.items() if k != "kind"}
        cls = FAULT_TYPES[entry["kind"]]
        if cls is LoseAllPoints:
            faults.append(LoseAllPoints.starting(params["t_start"], params["duration"]))
            continue
        if "t" in params:
            params["t_start"] = params.pop("t")
        if "axis" in params:
            params["axis"] = tuple(float(x) for x in params["axis"])
        faults.append(cls(**params))
    return faults


def bump_rig(plant: Any, T_cl_clnew: np.ndarray) -> None:
    """Turn the plant's camera rig by ``T_cl_clnew`` (4, 4), the new left-camera pose in the old one.

    A plant supports this by defining ``bump_rig(T_cl_clnew)`` (both ideal plants and the PyBullet
    plant do).

    Raises
    ------
    ConfigError
        The plant has no camera rig that can be moved.
    """
    T_delta = as_transform(T_cl_clnew, "T_cl_clnew")
    own = getattr(plant, "bump_rig", None)
    if own is not None:
        own(T_delta)
    else:
        raise ConfigError(f"rig faults: expected a plant with a bump_rig(T_cl_clnew) method, got {type(plant).__name__}")


def _map_views(obs: Observation, fn, *, target: bool = True) -> Observation:
    views = tuple(fn(i, v) for i, v in enumerate(obs.views))
    targets = obs.target_views
    if target and targets is not None:
        targets = tuple(fn(i, v) for i, v in enumerate(targets))
    return Observation(obs.t, views, targets)


def _lose(view: View, mask: np.ndarray) -> View:
    uv = view.uv.copy()
    uv[mask] = np.nan
    return View(uv, view.visible & ~mask)


@dataclass
class _Counters:
    frames: int = 0
    dropped: int = 0
    delayed: int = 0
    outlier_points: int = 0
    corrupted_frames: int = 0
    saturated_steps: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class FaultyPlant:
    """A plant with faults injected (implements :class:`~stereo6d.plants.Plant`).

    Parameters
    ----------
    plant : Plant
        The wrapped plant; its ``features_at`` (the desired features) is never corrupted.
    faults : sequence of Fault
    rng : numpy.random.Generator
        Draws the probabilistic faults (drops, outliers, noise).

    Attributes
    ----------
    events : list of dict
        ``{"t", "fault", "index", "event"}`` with event ``"start"``, ``"end"`` or ``"applied"``
        (one-off faults), in time order; ``index`` is the fault's position in ``faults``.
    """

    def __init__(self, plant: Any, faults: Sequence[Fault], rng: np.random.Generator):
        self.plant = plant
        self.faults = tuple(faults)
        for i, f in enumerate(self.faults):
            if not isinstance(f, Fault):
                raise ConfigError(f"faults[{i}]: expected a Fault, got {type(f).__name__}")
        self.rng = rng
        self.command_kind = plant.command_kind
        self.events: list[dict] = []
        self.counters = _Counters()
        self._was_active = [False] * len(self.faults)
        self._fired: set[int] = set()
        self._history: list[Observation] = []
        self._delivered: Observation | None = None
        self._last = {"frame_dropped": False, "frame_delay": 0, "outlier_points": 0}
        self._track(self.time)

    # ---------------------------------------------------------------- protocol
    @property
    def time(self) -> float:
        return self.plant.time

    def joint_state(self) -> JointState | None:
        return self.plant.joint_state()

    def true_pose(self) -> np.ndarray:
        return self.plant.true_pose()

    def features_at(self, T: np.ndarray) -> Observation:
        return self.plant.features_at(T)

    def observe(self) -> Observation:
        """The wrapped plant's frame after the capture and delivery faults active now."""
        t = self.time
        self._track(t)
        raw = self.plant.observe()
        frame, n_outliers = self._corrupt(raw, t)
        self._history.append(frame)
        delay = max((f.frames for f in self.faults if isinstance(f, DelayFrames) and f.active(t)), default=0)
        del self._history[: max(0, len(self._history) - delay - 1)]
        delivered = self._history[0] if delay else frame
        dropped = self._delivered is not None and any(
            isinstance(f, DropFrames) and f.active(t) and self.rng.random() < f.probability for f in self.faults
        )
        if dropped:
            delivered = self._delivered
        self.counters.frames += 1
        self.counters.dropped += int(dropped)
        self.counters.delayed += int(delay > 0 and not dropped)
        self.counters.outlier_points += n_outliers
        self._last = {"frame_dropped": dropped, "frame_delay": delay, "outlier_points": n_outliers}
        self._delivered = delivered
        return delivered

    def apply(self, command: np.ndarray, dt: float) -> None:
        """Saturate the command if a saturation fault is active, advance the wrapped plant, then
        apply the rig motions that became due."""
        command = np.asarray(command, float)
        limits = [f.limit for f in self.faults if isinstance(f, SaturateCommand) and f.active(self.time)]
        if limits:
            clipped = np.clip(command, -min(limits), min(limits))
            self.counters.saturated_steps += int(np.any(clipped != command))
            command = clipped
        self.plant.apply(command, dt)
        self._track(self.time)

    def log(self) -> dict[str, Any]:
        """Per-step trace fields: ``fault_<i>_<kind>`` (bool, window active), ``faults_active``
        (count), and for the latest ``observe()``: ``frame_dropped`` (bool), ``frame_delay``
        (frames), ``outlier_points`` (count); plus the wrapped plant's own ``log()`` when it has one."""
        t = self.time
        flags = {f"fault_{i}_{f.kind}": f.active(t) for i, f in enumerate(self.faults)}
        inner = getattr(self.plant, "log", None)
        return {**(inner() if inner is not None else {}), **flags, "faults_active": sum(flags.values()), **self._last}

    def summary(self) -> dict[str, Any]:
        """For summary.json: the configured faults, the event list and the counters."""
        return {
            "faults": [{"kind": f.kind, **{k: v for k, v in f.__dict__.items()}} for f in self.faults],
            "events": list(self.events),
            "counts": self.counters.as_dict(),
        }

    # ---------------------------------------------------------------- internals
    def _track(self, t: float) -> None:
        """Record window starts/ends and fire due rig motions (one-off faults once)."""
        for i, f in enumerate(self.faults):
            if isinstance(f, _ONE_OFF):
                if isinstance(f, RigBump) and i not in self._fired and t >= f.t_start:
                    bump_rig(self.plant, f.T_cl_clnew())
                    self._fired.add(i)
                    self.events.append({"t": t, "fault": f.kind, "index": i, "event": "applied"})
                continue
            now = f.active(t)
            if now != self._was_active[i]:
                self._was_active[i] = now
                self.events.append({"t": t, "fault": f.kind, "index": i, "event": "start" if now else "end"})
                if isinstance(f, TargetLeavesView):
                    T = rig_rotation(f.angle_deg, f.axis)
                    bump_rig(self.plant, T if now else se3.inv(T))

    def _corrupt(self, obs: Observation, t: float) -> tuple[Observation, int]:
        n_outliers = 0
        corrupted = False
        for i, f in enumerate(self.faults):
            if isinstance(f, NaNMeasurement):
                if i in self._fired or t < f.t_start:
                    continue
                self._fired.add(i)
                self.events.append({"t": t, "fault": f.kind, "index": i, "event": "applied"})
                obs = _map_views(obs, lambda c, v, f=f: _nan_point(v, f.index) if c == f.camera else v, target=False)
                corrupted = True
            elif not f.active(t):
                continue
            elif isinstance(f, OccludePoint):
                obs = _map_views(
                    obs, lambda c, v, f=f: _lose(v, np.arange(len(v.uv)) == f.index) if f.camera in (None, c) else v, target=False
                )
                corrupted = True
            elif isinstance(f, LoseAllPoints):
                obs = _map_views(obs, lambda c, v: _lose(v, np.ones(len(v.uv), bool)))
                corrupted = True
            elif isinstance(f, NoiseBurst):
                obs = _map_views(obs, lambda c, v, f=f: replace(v, uv=v.uv + self.rng.normal(0.0, f.sigma_px, v.uv.shape)))
                corrupted = True
            elif isinstance(f, PixelOutliers):
                counted: list[int] = []

                def outliers(c, v, f=f, counted=counted):
                    hit = self.rng.random(len(v.uv)) < f.probability
                    phi = self.rng.uniform(0.0, 2.0 * np.pi, len(v.uv))
                    counted.append(int(hit.sum()))
                    shift = f.magnitude_px * np.stack([np.cos(phi), np.sin(phi)], axis=1) * hit[:, None]
                    return replace(v, uv=v.uv + shift)

                obs = _map_views(obs, outliers)
                n_outliers += sum(counted)
                corrupted = corrupted or sum(counted) > 0
        self.counters.corrupted_frames += int(corrupted)
        return obs, n_outliers


def _nan_point(view: View, index: int) -> View:
    uv = view.uv.copy()
    uv[index] = np.nan
    return View(uv, view.visible.copy())
