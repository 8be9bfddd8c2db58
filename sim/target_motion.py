"""Scripted target trajectories ``t -> T_b_target(t)`` (4, 4): the pose of the target's marker frame
in the base frame at time ``t`` [s]. The target is moved kinematically (teleported each frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError
from stereo6d.trajectories import quintic_blend


@dataclass(frozen=True)
class StaticTarget:
    """The target stays at ``T_b_target`` (4, 4), returned as one read-only array (so that what
    depends on it only can be cached: :class:`sim.plant.PyBulletPlant` does)."""

    T_b_target: np.ndarray

    def __post_init__(self) -> None:
        T = np.array(as_transform(self.T_b_target, "T_b_target"))
        T.flags.writeable = False
        object.__setattr__(self, "T_b_target", T)

    def __call__(self, t: float) -> np.ndarray:
        return self.T_b_target


@dataclass(frozen=True)
class LineTarget:
    """Straight line from ``T_b_target``'s position to ``p_b_end`` (3,) [m], orientation kept,
    between ``t_start`` and ``t_start + duration`` [s] with a quintic profile (rest to rest)."""

    T_b_target: np.ndarray
    p_b_end: np.ndarray
    t_start: float = 0.0
    duration: float = 2.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_b_target", as_transform(self.T_b_target, "T_b_target"))
        object.__setattr__(self, "p_b_end", as_array(self.p_b_end, "p_b_end", (3,)))
        if not self.duration > 0:
            raise ConfigError(f"LineTarget.duration: expected > 0 s, got {self.duration}")

    def __call__(self, t: float) -> np.ndarray:
        s = quintic_blend((t - self.t_start) / self.duration)[0]
        p0 = self.T_b_target[:3, 3]
        return se3.make_T(self.T_b_target[:3, :3], p0 + s * (self.p_b_end - p0))


@dataclass(frozen=True)
class ConstantVelocityLine:
    """Target translated at constant velocity ``v_b`` (3,) [m/s] during ``[t_start, t_start + duration]``
    (``duration`` [s]), orientation kept: a ramp in position, so the target starts and stops abruptly."""

    T_b_target: np.ndarray
    v_b: np.ndarray
    t_start: float
    duration: float

    def __call__(self, t: float) -> np.ndarray:
        s = min(max(t - self.t_start, 0.0), self.duration)
        return se3.make_T(self.T_b_target[:3, :3], self.T_b_target[:3, 3] + s * np.asarray(self.v_b, float))


@dataclass(frozen=True)
class CircleTarget:
    """Circle of radius ``radius_m`` [m] through ``T_b_target``'s position in the plane normal to
    ``normal_b`` (3,), period ``period_s`` [s], orientation kept, starting at ``t_start`` [s]:
    ``p(t) = c + r (cos(w t') e1 + sin(w t') e2)``, ``c = p0 - r e1``, ``t' = max(t - t_start, 0)``."""

    T_b_target: np.ndarray
    radius_m: float = 0.05
    period_s: float = 4.0
    normal_b: np.ndarray = (1.0, 0.0, 0.0)
    t_start: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_b_target", as_transform(self.T_b_target, "T_b_target"))
        n = as_array(self.normal_b, "normal_b", (3,))
        if np.linalg.norm(n) < 1e-9 or not self.period_s > 0:
            raise ConfigError(f"CircleTarget: expected a non-zero normal and period > 0, got {n}, {self.period_s}")
        object.__setattr__(self, "normal_b", n / np.linalg.norm(n))

    def __call__(self, t: float) -> np.ndarray:
        n = self.normal_b
        e1 = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        phase = 2.0 * np.pi * max(t - self.t_start, 0.0) / self.period_s
        p0 = self.T_b_target[:3, 3]
        p = p0 + self.radius_m * ((np.cos(phase) - 1.0) * e1 + np.sin(phase) * e2)
        return se3.make_T(self.T_b_target[:3, :3], p)


@dataclass(frozen=True)
class SmoothRandomTarget:
    """Smooth random motion about ``T_b_target``: per axis a sum of ``n_components`` sinusoids of
    random frequency in ``[0.2, 1] max_frequency_hz`` and random phase, shifted so the displacement is
    zero at ``t = 0``; translation amplitude ``amplitude_m`` [m] and rotation-vector amplitude
    ``amplitude_rad`` [rad] per axis (base axes, rotation applied on the left).

    Parameters
    ----------
    T_b_target : (4, 4)
    rng : numpy.random.Generator
        Draws the frequencies and phases (once, at construction).
    """

    T_b_target: np.ndarray
    rng: np.random.Generator
    amplitude_m: float = 0.05
    amplitude_rad: float = 0.15
    max_frequency_hz: float = 0.3
    n_components: int = 3
    _omega: np.ndarray = field(init=False, repr=False)
    _phase: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_b_target", as_transform(self.T_b_target, "T_b_target"))
        shape = (6, self.n_components)
        f = self.rng.uniform(0.2, 1.0, shape) * self.max_frequency_hz
        object.__setattr__(self, "_omega", 2.0 * np.pi * f)
        object.__setattr__(self, "_phase", self.rng.uniform(0.0, 2.0 * np.pi, shape))

    def __call__(self, t: float) -> np.ndarray:
        d = (np.sin(self._omega * t + self._phase) - np.sin(self._phase)).sum(axis=1) / self.n_components
        R = se3.exp_so3(self.amplitude_rad * d[3:]) @ self.T_b_target[:3, :3]
        return se3.make_T(R, self.T_b_target[:3, 3] + self.amplitude_m * d[:3])
