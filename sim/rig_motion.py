"""Moving the stereo rig during a run, as a hand would, by a schedule the controller is never told.

A schedule is a sequence of moves. Move ``k`` starts at ``t_k``, lasts ``D_k`` and carries the rig
rigidly by a rotation ``exp(s rotvec_b)`` about its pivot point (by default the midpoint of the
baseline, as it was when the move began) followed by a translation ``s translation_b``, both in base
axes, with the quintic profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``, ``tau = (t - t_k)/D_k``
(zero velocity and acceleration at both ends), or for a slow drift the constant rate
``s(tau) = tau``::

    T_b_cl(t) = Trans(p + s d) Rot(exp(s rotvec_b)) Trans(-p) T_b_cl(t_k)

with ``p`` the pivot in the base frame at ``t_k`` and ``d = translation_b``. A tremor
(:class:`RigTremor`) shakes the scheduled pose by a small translation on top.

The same schedule, with the left camera frame in place of the base frame, moves the right camera
alone (``T_cl_cr(t)``); :class:`PairSchedule` turns that and the cameras' zooms (:class:`Zoom`) into
the true pair over time, ``t -> StereoRig``. :func:`draw_rig_move` draws a move of a given size
whose random axis and direction keep the workspace in view, :func:`draw_right_camera_turn` a turn of
the right camera alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.trajectories import quintic_blend

#: Time profiles of a move: rest to rest, or at a constant rate (a drift).
PROFILES = ("quintic", "linear")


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
    profile : {"quintic", "linear"}
        ``s(tau)``: quintic (rest to rest) or ``tau`` (constant rate: a drift).
    """

    t_start: float
    duration: float
    rotvec_b: np.ndarray = (0.0, 0.0, 0.0)
    translation_b: np.ndarray = (0.0, 0.0, 0.0)
    profile: str = "quintic"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.t_start) and np.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"RigMove: expected finite t_start and duration > 0 [s], got {self.t_start}, {self.duration}")
        if self.profile not in PROFILES:
            raise ConfigError(f"RigMove.profile: expected one of {list(PROFILES)}, got {self.profile!r}")
        object.__setattr__(self, "rotvec_b", as_array(self.rotvec_b, "rotvec_b", (3,)))
        object.__setattr__(self, "translation_b", as_array(self.translation_b, "translation_b", (3,)))

    def progress(self, t: float) -> float:
        """``s`` in [0, 1], the fraction of the move done by time ``t`` [s]."""
        tau = (t - self.t_start) / self.duration
        return quintic_blend(tau)[0] if self.profile == "quintic" else min(max(tau, 0.0), 1.0)

    def increment(self, t: float, p_b_pivot: np.ndarray) -> np.ndarray:
        """The part ``(4, 4)`` of the move done by time ``t`` [s], a transform in the base frame."""
        s = self.progress(t)
        R = se3.exp_so3(s * self.rotvec_b)
        return se3.make_T(R, p_b_pivot + s * self.translation_b - R @ p_b_pivot)


@dataclass(frozen=True)
class RigTremor:
    """A hand's tremor: the rig translated by ``d(t) = e(t) sin(2 pi f (t - t_start)) amplitude_b``
    during ``[t_start, t_start + duration]``, with the envelope ``e`` rising and falling over
    ``ramp_s`` (quintic) so that the shaking starts and stops without a jump in velocity.

    Attributes
    ----------
    amplitude_b : (3,) m
        Peak displacement, base axes.
    frequency_hz : float, Hz (> 0)
    t_start, duration : float, s
    ramp_s : float, s (>= 0, at most half the duration)
    """

    amplitude_b: np.ndarray
    frequency_hz: float
    t_start: float
    duration: float
    ramp_s: float = 0.25

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude_b", as_array(self.amplitude_b, "amplitude_b", (3,)))
        if not (self.frequency_hz > 0 and self.duration > 0 and 0 <= self.ramp_s <= self.duration / 2):
            raise ConfigError(f"RigTremor: expected frequency_hz > 0, duration > 0 and 0 <= ramp_s <= duration/2, "
                              f"got {self.frequency_hz}, {self.duration}, {self.ramp_s}")

    def offset(self, t: float) -> np.ndarray:
        """``d(t)`` (3,) [m], base axes."""
        u = t - self.t_start
        if not 0.0 < u < self.duration:
            return np.zeros(3)
        envelope = 1.0
        if self.ramp_s > 0:
            envelope = quintic_blend(u / self.ramp_s)[0] * quintic_blend((self.duration - u) / self.ramp_s)[0]
        return envelope * np.sin(2.0 * np.pi * self.frequency_hz * u) * self.amplitude_b


class RigSchedule:
    """Pose of a camera over time, ``t -> T_b_cl(t)`` (4, 4): the rig's left camera in the base
    frame, or (with the left camera frame as ``b``) the right camera alone in the left camera frame.

    Parameters
    ----------
    T_b_cl : (4, 4)
        Initial pose of the camera in the reference frame.
    moves : sequence of RigMove
        Non-overlapping in time (sorted here); axes of the reference frame.
    p_cl_pivot : (3,) m
        Pivot of the rotations in the camera frame: the baseline midpoint ``(B/2, 0, 0)`` turns
        the rig on the spot (the scene soon leaves the images); a point on the optical axis at the
        working distance, ``(B/2, 0, d)``, swings the rig around the workspace, which stays in view.
    tremor : RigTremor, optional
        Added to the scheduled position.
    """

    def __init__(self, T_b_cl, moves=(), p_cl_pivot=(0.0, 0.0, 0.0), tremor: RigTremor | None = None):
        # read-only, and returned as such while the rig is at rest there: what depends on the rig pose
        # only can be cached (sim.plant.PyBulletPlant does)
        self.T_b_cl0 = np.array(as_transform(T_b_cl, "T_b_cl"))
        self.T_b_cl0.flags.writeable = False
        self.moves = sorted(moves, key=lambda m: m.t_start)
        self.p_cl_pivot = as_array(p_cl_pivot, "p_cl_pivot", (3,))
        self.tremor = tremor
        for a, b in zip(self.moves, self.moves[1:]):
            if b.t_start < a.t_start + a.duration:
                raise ConfigError(f"RigSchedule: moves overlap: one starts at {b.t_start} s before the previous ends "
                                  f"at {a.t_start + a.duration} s")
        self._starts, self._ends = [], []  # rig pose at the start and at the end of each move
        T = self.T_b_cl0
        for m in self.moves:
            self._starts.append(T)
            T = m.increment(m.t_start + m.duration, self._pivot(T)) @ T
            T.flags.writeable = False  # at rest again: cacheable like the start pose
            self._ends.append(T)

    def _pivot(self, T_b_cl: np.ndarray) -> np.ndarray:
        return T_b_cl[:3, :3] @ self.p_cl_pivot + T_b_cl[:3, 3]

    def __call__(self, t: float) -> np.ndarray:
        """``T_b_cl(t)`` (4, 4) at time ``t`` [s]."""
        T = self.T_b_cl0
        for m, T_start, T_end in zip(self.moves, self._starts, self._ends):
            if t < m.t_start:
                break
            T = T_end if t >= m.t_start + m.duration else m.increment(t, self._pivot(T_start)) @ T_start
        if self.tremor is not None and self.tremor.t_start < t < self.tremor.t_start + self.tremor.duration:
            T = T.copy()
            T[:3, 3] += self.tremor.offset(t)
        return T


@dataclass(frozen=True)
class Zoom:
    """One camera's focal lengths scaled from 1 to ``factor`` over ``[t_start, t_start + duration]``
    (quintic), principal point kept: ``f(t) = f0 (1 + s(tau) (factor - 1))``.

    Attributes
    ----------
    camera : {"left", "right"}
    t_start, duration : float, s
    factor : float (> 0)
    """

    camera: str
    t_start: float
    duration: float
    factor: float

    def __post_init__(self) -> None:
        if self.camera not in ("left", "right"):
            raise ConfigError(f"Zoom.camera: expected 'left' or 'right', got {self.camera!r}")
        if not (self.duration > 0 and self.factor > 0 and np.isfinite(self.factor)):
            raise ConfigError(f"Zoom: expected duration > 0 and factor > 0, got {self.duration}, {self.factor}")

    def scale(self, t: float) -> float:
        """Focal-length scale at time ``t`` [s]."""
        return 1.0 + quintic_blend((t - self.t_start) / self.duration)[0] * (self.factor - 1.0)


class PairSchedule:
    """The true stereo pair over time, ``t -> StereoRig``: the right camera moved alone
    (``T_cl_cr(t)``, a :class:`RigSchedule` in the left camera frame) and zooms.

    Parameters
    ----------
    rig : StereoRig
        The pair at ``t = 0``.
    right_moves : sequence of RigMove
        Moves of the right camera, left-camera axes.
    p_cr_pivot : (3,) m
        Pivot of their rotations in the right camera frame (a point at the working distance on its
        optical axis keeps the workspace in its view).
    zooms : sequence of Zoom
        Scales of the same camera multiply.

    Notes
    -----
    While neither camera changes, the same :class:`StereoRig` object is returned, so what depends on
    the pair only can be cached (:class:`sim.plant.PyBulletPlant` does).
    """

    def __init__(self, rig: StereoRig, right_moves: Sequence[RigMove] = (), p_cr_pivot=(0.0, 0.0, 0.0),
                 zooms: Sequence[Zoom] = ()):
        if not isinstance(rig, StereoRig):
            raise ConfigError(f"PairSchedule.rig: expected a StereoRig, got {type(rig).__name__}")
        self.rig0 = rig
        self.T_cl_cr = RigSchedule(rig.T_cl_cr, right_moves, p_cl_pivot=p_cr_pivot)
        self.zooms = tuple(zooms)
        self._last = (self.T_cl_cr.T_b_cl0, (1.0, 1.0), rig)

    def scales(self, t: float) -> tuple[float, float]:
        """Focal-length scales of the left and right cameras at time ``t`` [s]."""
        left = right = 1.0
        for z in self.zooms:
            if z.camera == "left":
                left *= z.scale(t)
            else:
                right *= z.scale(t)
        return left, right

    def __call__(self, t: float) -> StereoRig:
        """The pair at time ``t`` [s]."""
        T_cl_cr, scales = self.T_cl_cr(t), self.scales(t)
        last_T, last_scales, last_rig = self._last
        if T_cl_cr is last_T and scales == last_scales:
            return last_rig
        cams = [replace(c, fx=c.fx * k, fy=c.fy * k) for c, k in zip((self.rig0.left, self.rig0.right), scales)]
        rig = StereoRig(cams[0], cams[1], T_cl_cr)
        if not T_cl_cr.flags.writeable:
            self._last = (T_cl_cr, scales, rig)
        return rig


def workspace_in_view(rig: StereoRig, T_b_cl: np.ndarray, points_b: np.ndarray, normals_b: np.ndarray | None = None, *,
                      margin_px: float = 20.0, depth_range_m: tuple[float, float] = (0.4, 2.0),
                      max_facing_rad: float = np.radians(70.0), min_height_m: float = 0.05) -> bool:
    """Whether both cameras of a rig at ``T_b_cl`` see the workspace.

    Parameters
    ----------
    rig : StereoRig
    T_b_cl : (4, 4)
        Left camera pose, base frame.
    points_b : (N, 3) m
        Points that must be in both images, at least ``margin_px`` [px] inside the borders, at depths
        within ``depth_range_m`` [m].
    normals_b : (N, 3), optional
        Unit normal of the board each point sits on (base axes): each camera must see the board's
        front within ``max_facing_rad`` [rad] of its normal (a marker seen edge-on or from behind
        cannot be measured).
    min_height_m : float, m
        Both optical centres stay above this height (the floor is ``z = 0``).
    """
    points_b = as_array(points_b, "points_b", (None, 3))
    T_b_cl = as_transform(T_b_cl, "T_b_cl")
    for cam, T_b_c in ((rig.left, T_b_cl), (rig.right, T_b_cl @ rig.T_cl_cr)):
        if T_b_c[2, 3] < min_height_m:
            return False
        P_c = se3.transform_points(se3.inv(T_b_c), points_b)
        if not np.all((P_c[:, 2] >= depth_range_m[0]) & (P_c[:, 2] <= depth_range_m[1])):
            return False
        uv = cam.project(P_c)
        inside = ((uv[:, 0] >= margin_px) & (uv[:, 0] <= cam.width - 1 - margin_px)
                  & (uv[:, 1] >= margin_px) & (uv[:, 1] <= cam.height - 1 - margin_px))
        if not np.all(inside):
            return False
        if normals_b is not None:
            to_camera = T_b_c[:3, 3] - points_b
            cos = np.einsum("ij,ij->i", to_camera, as_array(normals_b, "normals_b", points_b.shape)) / np.linalg.norm(to_camera, axis=1)
            if not np.all(cos >= np.cos(max_facing_rad)):
                return False
    return True


def draw_rig_move(rng: np.random.Generator, rig: StereoRig, T_b_cl: np.ndarray, p_cl_pivot, points_b: np.ndarray,
                  rotation_rad: float, translation_m: float, t_start: float, duration: float, *,
                  normals_b: np.ndarray | None = None, profile: str = "quintic", n_checks: int = 11,
                  max_attempts: int = 5000, **view) -> RigMove:
    """A move of the rig by ``rotation_rad`` [rad] about a random axis through the pivot and
    ``translation_m`` [m] in a random direction, drawn (axes and directions uniform on the sphere,
    rejected until accepted) so that the workspace stays in view all along:
    :func:`workspace_in_view` at ``n_checks`` evenly spaced fractions of the move.

    Parameters
    ----------
    rng : numpy.random.Generator
    rig : StereoRig
    T_b_cl : (4, 4)
        Left camera pose at the start of the move, base frame.
    p_cl_pivot : (3,) m
        Pivot of the rotation, left camera frame (:class:`RigSchedule`).
    points_b, normals_b, **view
        The workspace and the view conditions of :func:`workspace_in_view`.
    rotation_rad, translation_m : float (>= 0)
    t_start, duration : float, s
    profile : {"quintic", "linear"}

    Returns
    -------
    RigMove
        Rotation and translation in base axes.

    Raises
    ------
    ConfigError
        No accepted draw in ``max_attempts``: the move is too large for the workspace to stay in view.
    """
    if not (rotation_rad >= 0 and translation_m >= 0):
        raise ConfigError(f"draw_rig_move: expected rotation_rad >= 0 and translation_m >= 0, got {rotation_rad}, {translation_m}")
    T_b_cl = np.array(as_transform(T_b_cl, "T_b_cl"))

    def propose():
        axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        return RigMove(t_start, duration, rotvec_b=rotation_rad * axis, translation_b=translation_m * direction, profile=profile)

    def accept(move):
        schedule = RigSchedule(T_b_cl, [move], p_cl_pivot=p_cl_pivot)
        return all(workspace_in_view(rig, schedule(t_start + s * duration), points_b, normals_b, **view)
                   for s in np.linspace(0.0, 1.0, n_checks))

    return _first_accepted(propose, accept, max_attempts,
                           f"draw_rig_move: no rotation of {np.degrees(rotation_rad):.1f} deg with a translation of "
                           f"{translation_m} m kept the workspace in view in {max_attempts} draws")


def draw_right_camera_turn(rng: np.random.Generator, rig: StereoRig, T_b_cl: np.ndarray, p_cr_pivot, points_b: np.ndarray,
                           rotation_rad: float, t_start: float, duration: float, *, normals_b: np.ndarray | None = None,
                           n_checks: int = 11, max_attempts: int = 5000, **view) -> RigMove:
    """A turn of the right camera alone by ``rotation_rad`` [rad] about a random axis (uniform on the
    sphere, left-camera axes) through ``p_cr_pivot`` (3,) [m] of its frame, for
    :class:`PairSchedule`, drawn until the workspace stays in view of both cameras all along
    (:func:`workspace_in_view`, the left camera at ``T_b_cl``). Arguments as :func:`draw_rig_move`.

    Raises
    ------
    ConfigError
        No accepted draw in ``max_attempts``.
    """
    if not rotation_rad >= 0:
        raise ConfigError(f"draw_right_camera_turn: expected rotation_rad >= 0, got {rotation_rad}")

    def propose():
        axis = rng.normal(size=3)
        return RigMove(t_start, duration, rotvec_b=rotation_rad * axis / np.linalg.norm(axis))

    def accept(move):
        pair = PairSchedule(rig, [move], p_cr_pivot=p_cr_pivot)
        return all(workspace_in_view(pair(t_start + s * duration), T_b_cl, points_b, normals_b, **view)
                   for s in np.linspace(0.0, 1.0, n_checks))

    return _first_accepted(propose, accept, max_attempts,
                           f"draw_right_camera_turn: no turn of {np.degrees(rotation_rad):.1f} deg kept the workspace "
                           f"in view in {max_attempts} draws")


def _first_accepted(propose, accept, max_attempts: int, failure: str):
    for _ in range(max_attempts):
        candidate = propose()
        if accept(candidate):
            return candidate
    raise ConfigError(failure)
