"""Planned point-to-point visual trajectories: from the first measured 6D visual pose to a taught goal,
timed within an arm's limits.

The sliding-mode law tracks a desired trajectory ``W_sd(t)`` (method.md §3); asked to regulate onto
a goal half a turn away in one step, its surface demands accelerations no arm has, the torques
saturate and the adaptation winds up. A plan gives it the motion it is built for:
:func:`plan_to_goal` is the quintic blend (:class:`stereo6d.trajectories.SmoothStart`) from the
first measured ``W_s`` onto the goal, at rest at both ends, over the duration of
:func:`point_to_point_duration`.

The duration rule (the same for every trial): the quintic ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``
peaks at ``15/8`` of the mean rate and at ``10/sqrt(3)`` of ``distance / T^2`` in acceleration, so
for a marker that turns by ``theta`` and moves by ``d``::

    T = max(T_min, 15/8 theta / omega_max, 15/8 d / v_max,
            sqrt(10/sqrt(3) theta / alpha_max), sqrt(10/sqrt(3) d / a_max))

with the marker's limits taken from the arm's (:meth:`MotionLimits.of_arm`): the marker turns no
faster than a fraction of the slowest joint's velocity limit (``omega_max``) and accelerates no
faster than a fraction of the smallest ``tau_max,i / H_ii(q)`` (the acceleration a joint's torque
limit gives against its own inertia, ``alpha_max``); the linear limits are those times the marker's
distance from the shoulder (the second joint's axis origin), the farthest a joint's motion moves
it per radian. ``theta`` and ``d`` are measured in the controller's own (nominal) metric space
(:func:`stereo6d.visual_space.pose_of_visual_pose`), so the plan needs nothing the controller
does not believe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array
from stereo6d.dynamics import ArmDynamics
from stereo6d.errors import ConfigError
from stereo6d.trajectories import ConstantTrajectory, SmoothStart
from stereo6d.visual_space import VisualSpace, pose_of_visual_pose

#: The quintic's peak rate over its mean rate, and its peak acceleration over ``distance / T^2``.
QUINTIC_PEAK_RATE = 15.0 / 8.0
QUINTIC_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class MotionLimits:
    """Limits of the marker's motion along a plan.

    Attributes
    ----------
    angular_speed : float, rad/s
    angular_acceleration : float, rad/s^2
    linear_speed : float, m/s
    linear_acceleration : float, m/s^2
    min_duration : float, s
        Shortest plan (a motion of almost nothing still takes this long).
    """

    angular_speed: float
    angular_acceleration: float
    linear_speed: float
    linear_acceleration: float
    min_duration: float = 0.5

    def __post_init__(self) -> None:
        for name in ("angular_speed", "angular_acceleration", "linear_speed", "linear_acceleration", "min_duration"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"MotionLimits.{name}: expected a finite value > 0, got {value!r}")

    @classmethod
    def of_arm(cls, dynamics: ArmDynamics, q: np.ndarray, *, speed_fraction: float = 0.5,
               torque_fraction: float = 0.25, min_duration: float = 0.5) -> MotionLimits:
        """The marker's limits from the arm's (module docstring) at joint positions ``q`` (n,) [rad].

        ``speed_fraction`` of the slowest joint's velocity limit, ``torque_fraction`` of the
        smallest ``tau_max,i / H_ii(q)``; the margin left is for gravity, the Coriolis terms and
        the feedback that corrects the errors along the way.
        """
        for name, value in (("speed_fraction", speed_fraction), ("torque_fraction", torque_fraction)):
            if not (math.isfinite(value) and 0.0 < value <= 1.0):
                raise ConfigError(f"MotionLimits.of_arm: {name}: expected a fraction in (0, 1], got {value!r}")
        q = as_array(q, "q", (dynamics.n_joints,))
        omega = speed_fraction * float(np.min(dynamics.v_max))
        alpha = torque_fraction * float(np.min(dynamics.tau_max / np.diag(dynamics.mass_matrix(q))))
        reach = float(np.linalg.norm(dynamics.marker_pose(q)[:3, 3] - dynamics.joint_origin(q, 1)))
        return cls(omega, alpha, omega * reach, alpha * reach, min_duration)


def point_to_point_duration(rotation_rad: float, distance_m: float, limits: MotionLimits) -> float:
    """Duration [s] of a quintic point-to-point motion that turns the marker by ``rotation_rad``
    [rad] and moves it by ``distance_m`` [m] within ``limits`` (module docstring)."""
    if not (math.isfinite(rotation_rad) and rotation_rad >= 0 and math.isfinite(distance_m) and distance_m >= 0):
        raise ConfigError(f"point_to_point_duration: expected finite sizes >= 0, got {rotation_rad!r} rad, {distance_m!r} m")
    return max(limits.min_duration,
               QUINTIC_PEAK_RATE * rotation_rad / limits.angular_speed,
               QUINTIC_PEAK_RATE * distance_m / limits.linear_speed,
               math.sqrt(QUINTIC_PEAK_ACCELERATION * rotation_rad / limits.angular_acceleration),
               math.sqrt(QUINTIC_PEAK_ACCELERATION * distance_m / limits.linear_acceleration))


def motion_size(space: VisualSpace, W_start: np.ndarray, W_goal: np.ndarray) -> tuple[float, float]:
    """``(rotation [rad], distance [m])`` between two 6D visual poses (6,) [px, rad], in the metric
    space the controller believes in (:func:`stereo6d.visual_space.pose_of_visual_pose`)."""
    T_start, T_goal = pose_of_visual_pose(space, W_start), pose_of_visual_pose(space, W_goal)
    distance, rotation = se3.pose_error(T_start, T_goal)
    return float(rotation), float(distance)


def plan_to_goal(space: VisualSpace, W_start: np.ndarray, W_goal: np.ndarray, limits: MotionLimits,
                 t0: float = 0.0) -> SmoothStart:
    """The planned trajectory ``t -> (W_sd, W_sd_dot, W_sd_ddot)`` from ``W_start`` (the first
    measured ``W_s``, (6,) [px, rad]) at ``t0`` [s] onto the fixed goal ``W_goal`` (6,), over
    :func:`point_to_point_duration` of their :func:`motion_size`; it holds the goal afterwards."""
    W_start, W_goal = as_array(W_start, "W_start", (6,)), as_array(W_goal, "W_goal", (6,))
    duration = point_to_point_duration(*motion_size(space, W_start, W_goal), limits)
    return SmoothStart(W_start, ConstantTrajectory(W_goal), t0=t0, duration=duration)


__all__ = ["MotionLimits", "QUINTIC_PEAK_ACCELERATION", "QUINTIC_PEAK_RATE", "motion_size", "plan_to_goal",
           "point_to_point_duration"]
