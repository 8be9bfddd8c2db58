"""Moving the stereo rig during a run, as a hand would, by a schedule the controller is never told.

A schedule is a sequence of moves. Move ``k`` starts at ``t_k``, lasts ``D_k`` and carries the rig
rigidly by a rotation ``exp(s rotvec_b)`` about its pivot point (by default the midpoint of the
baseline, as it was when the move began) followed by a translation ``s translation_b``, both in base
axes, with the quintic profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``, ``tau = (t - t_k)/D_k``
(zero velocity and acceleration at both ends)::

    T_b_cl(t) = Trans(p + s d) Rot(exp(s rotvec_b)) Trans(-p) T_b_cl(t_k)

with ``p`` the pivot in the base frame at ``t_k`` and ``d = translation_b``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError
from stereo6d.trajectories import quintic_blend


@dataclass(frozen=True)
class RigMove:
    """One smooth rig move.

    Attributes
    ----------
    t_start : float, s
    duration : float, s (> 0)
    rotvec_b : (3,) rad
        Rotation (axis times angle) about the pivot, base axes.
    translation_b : (3,) m
        Translation of the pivot, base axes.
    """

    t_start: float
    duration: float
    rotvec_b: np.ndarray = (0.0, 0.0, 0.0)
    translation_b: np.ndarray = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.t_start) and np.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"RigMove: expected finite t_start and duration > 0 [s], got {self.t_start}, {self.duration}")
        object.__setattr__(self, "rotvec_b", as_array(self.rotvec_b, "rotvec_b", (3,)))
        object.__setattr__(self, "translation_b", as_array(self.translation_b, "translation_b", (3,)))

    def increment(self, t: float, p_b_pivot: np.ndarray) -> np.ndarray:
        """The part ``(4, 4)`` of the move done by time ``t`` [s], a transform in the base frame."""
        s = quintic_blend((t - self.t_start) / self.duration)[0]
        R = se3.exp_so3(s * self.rotvec_b)
        return se3.make_T(R, p_b_pivot + s * self.translation_b - R @ p_b_pivot)


class RigSchedule:
    """Pose of the left camera over time, ``t -> T_b_cl(t)`` (4, 4).

    Parameters
    ----------
    T_b_cl : (4, 4)
        Initial pose of the left camera in the base frame.
    moves : sequence of RigMove
        Non-overlapping in time (sorted here).
    p_cl_pivot : (3,) m
        Pivot of the rotations in the left camera frame: the baseline midpoint ``(B/2, 0, 0)`` turns
        the rig on the spot (the scene soon leaves the images); a point on the optical axis at the
        working distance, ``(B/2, 0, d)``, swings the rig around the workspace, which stays in view.
    """

    def __init__(self, T_b_cl, moves=(), p_cl_pivot=(0.0, 0.0, 0.0)):
        # read-only, and returned as such while the rig is at rest there: what depends on the rig pose
        # only can be cached (sim.plant.PyBulletPlant does)
        self.T_b_cl0 = np.array(as_transform(T_b_cl, "T_b_cl"))
        self.T_b_cl0.flags.writeable = False
        self.moves = sorted(moves, key=lambda m: m.t_start)
        self.p_cl_pivot = as_array(p_cl_pivot, "p_cl_pivot", (3,))
        for a, b in zip(self.moves, self.moves[1:]):
            if b.t_start < a.t_start + a.duration:
                raise ConfigError(f"RigSchedule: moves overlap: one starts at {b.t_start} s before the previous ends "
                                  f"at {a.t_start + a.duration} s")
        self._starts = []  # rig pose at the start of each move
        T = self.T_b_cl0
        for m in self.moves:
            self._starts.append(T)
            T = m.increment(m.t_start + m.duration, self._pivot(T)) @ T

    def _pivot(self, T_b_cl: np.ndarray) -> np.ndarray:
        return T_b_cl[:3, :3] @ self.p_cl_pivot + T_b_cl[:3, 3]

    def __call__(self, t: float) -> np.ndarray:
        """``T_b_cl(t)`` (4, 4) at time ``t`` [s]."""
        T = self.T_b_cl0
        for m, T_start in zip(self.moves, self._starts):
            if t < m.t_start:
                break
            T = m.increment(t, self._pivot(T_start)) @ T_start
        return T
