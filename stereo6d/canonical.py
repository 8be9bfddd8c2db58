"""The field's canonical performance tasks for visual servoing (Gans, Hutchinson & Corke,
"Performance tests for visual servo control systems, with application to partitioned approaches to
visual servo control", IJRR 22(10-11), 2003), for the eye-to-hand stereo scene, and their metrics.

Tasks (:func:`canonical_trials`, settings :class:`CanonicalTasks`), each a start pose from which the
marker must return to the goal ``T_b_goal`` (its motions in the left camera frame, about the marker
centroid, :func:`stereo6d.draws.turned_pose`):

* ``optical_axis_rotation``: a pure rotation about the left optical axis, swept over
  ``optical_axis_rotation_deg`` (0 to 180 deg);
* ``optical_axis_translation``: a pure translation along the optical axis by each of
  ``optical_axis_translation_m`` (positive: away from the camera);
* ``image_plane_rotation``: a rotation about the left camera's x axis (parallel to the image plane)
  by each of ``image_plane_rotation_deg``;
* ``general_motion``: a rotation of ``general_rotation_deg`` about ``general_axis_cl`` together with
  the offset ``general_offset_m``.

Trial ids are ``<task>_<value>`` (e.g. ``optical_axis_rotation_180``, ``optical_axis_translation_+0.3``).

Metrics of a run (:func:`path_metrics`) from the true poses it went through: the largest feature
excursion from the image centre (any point, either camera), the largest distance of the marker
centroid from the straight segment start-goal, the centroid's path length and its ratio to the
straight-line length (None when that is below 1 mm: pure rotations).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from stereo6d import schema, se3
from stereo6d.draws import observable, turned_pose
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig

#: The task names (``canonical.<task>_<value>`` keys of a summary start with these).
TASKS = ("optical_axis_rotation", "optical_axis_translation", "image_plane_rotation", "general_motion")

#: Straight-line lengths below this [m] give no path-length ratio.
MIN_STRAIGHT_LINE_M = 1e-3


@dataclass(frozen=True)
class CanonicalTasks:
    """Settings of the canonical tasks (module docstring); the ``[canonical]`` table.

    Attributes
    ----------
    optical_axis_rotation_deg : tuple of float, deg
    optical_axis_translation_m : tuple of float, m
    image_plane_rotation_deg : tuple of float, deg
    general_rotation_deg : float, deg
    general_axis_cl : (3,)
    general_offset_m : (3,) m, left camera frame
    enabled : bool
        False: no canonical trials.
    """

    optical_axis_rotation_deg: tuple = (30.0, 60.0, 90.0, 120.0, 150.0, 180.0)
    optical_axis_translation_m: tuple = (-0.3, 0.3)
    image_plane_rotation_deg: tuple = (30.0, 60.0)
    general_rotation_deg: float = 90.0
    general_axis_cl: tuple = (0.3, 0.4, 1.0)
    general_offset_m: tuple = (0.08, -0.05, 0.15)
    enabled: bool = True

    @classmethod
    def from_config(cls, section: Mapping) -> CanonicalTasks:
        d = schema.validate(dict(section), CANONICAL_TASKS, "canonical")
        return cls(**{f.name: tuple(np.asarray(d[f.name], float).tolist()) if isinstance(d[f.name], (list, np.ndarray))
                      else d[f.name] for f in fields(cls)})


CANONICAL_TASKS = schema.obj(
    {
        "enabled": schema.boolean(default=True),
        "optical_axis_rotation_deg": schema.list_of(schema.number(ge=0, le=180), default=[30.0, 60.0, 90.0, 120.0, 150.0, 180.0]),
        "optical_axis_translation_m": schema.list_of(schema.number(), default=[-0.3, 0.3]),
        "image_plane_rotation_deg": schema.list_of(schema.number(ge=0, lt=90), default=[30.0, 60.0]),
        "general_rotation_deg": schema.number(ge=0, le=180, default=90.0),
        "general_axis_cl": schema.array((3,), default=[0.3, 0.4, 1.0]),
        "general_offset_m": schema.array((3,), default=[0.08, -0.05, 0.15]),
    }
)


def canonical_trials(tasks: CanonicalTasks, rig: StereoRig, T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_goal: np.ndarray,
                     *, facing_max_deg: float = 89.0, margin_px: float = 0.0) -> list[dict]:
    """The canonical tasks as trials (JSON-able): ``id``, ``kind`` (``"canonical"``), ``task``,
    ``value`` (deg or m), ``T_b_ee_initial`` (4x4 row lists); empty when ``tasks.enabled`` is False.

    Raises
    ------
    ConfigError
        A task's start pose is not observable (facing the left camera within ``facing_max_deg`` and
        inside both images with ``margin_px``), naming the task.
    """
    if not tasks.enabled:
        return []
    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    specs = [("optical_axis_rotation", float(a), z, math.radians(a), np.zeros(3)) for a in tasks.optical_axis_rotation_deg]
    specs += [("optical_axis_translation", float(d), z, 0.0, d * z) for d in tasks.optical_axis_translation_m]
    specs += [("image_plane_rotation", float(a), x, math.radians(a), np.zeros(3)) for a in tasks.image_plane_rotation_deg]
    axis = np.asarray(tasks.general_axis_cl, float)
    specs.append(("general_motion", float(tasks.general_rotation_deg), axis / np.linalg.norm(axis),
                  math.radians(tasks.general_rotation_deg), np.asarray(tasks.general_offset_m, float)))
    trials = []
    for task, value, ax, angle, offset in specs:
        T_initial = turned_pose(T_b_cl, P_ee, T_b_goal, ax, angle, offset)
        tid = f"{task}_{value:+g}" if task == "optical_axis_translation" else f"{task}_{value:g}"
        if not observable(rig, T_b_cl, P_ee, T_initial, facing_max_deg, margin_px):
            raise ConfigError(f"canonical.{task}: the start pose of {tid} is not observable (marker facing away or out of an image)")
        trials.append({"id": tid, "kind": "canonical", "task": task, "value": value, "T_b_ee_initial": T_initial.tolist()})
    return trials


def path_metrics(T_b_ee: np.ndarray, rig: StereoRig, T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_goal: np.ndarray) -> dict:
    """Path metrics of a run (module docstring).

    Parameters
    ----------
    T_b_ee : (T, 4, 4)
        The true poses of the run, the initial one first.
    rig, T_b_cl
        The true rig and left-camera pose.
    P_ee : (N, 3) m
    T_b_goal : (4, 4)

    Returns
    -------
    dict
        ``feature_excursion_px`` (largest distance of a point's pixels from the principal point,
        both cameras, points behind a camera skipped), ``path_deviation_m``, ``path_length_m``,
        ``path_length_ratio`` (None below :data:`MIN_STRAIGHT_LINE_M`), ``straight_line_m``.
    """
    T = np.asarray(T_b_ee, float)
    P = np.asarray(P_ee, float)
    P_b = np.einsum("tij,nj->tni", T[:, :3, :3], P) + T[:, None, :3, 3]
    T_cl_b = se3.inv(T_b_cl)
    P_cl = np.einsum("ij,tnj->tni", T_cl_b[:3, :3], P_b) + T_cl_b[:3, 3]
    P_cr = np.einsum("ij,tnj->tni", rig.T_cr_cl[:3, :3], P_cl) + rig.T_cr_cl[:3, 3]
    excursion = 0.0
    for cam, Pc in ((rig.left, P_cl), (rig.right, P_cr)):
        front = Pc[..., 2] > 1e-9
        uv = Pc[..., :2] / np.where(front, Pc[..., 2], 1.0)[..., None] * (cam.fx, cam.fy)
        r = np.linalg.norm(uv, axis=-1)  # from the principal point
        if np.any(front):
            excursion = max(excursion, float(r[front].max()))
    c = T[:, :3, :3] @ P.mean(axis=0) + T[:, :3, 3]
    c_goal = se3.transform_points(T_b_goal, P.mean(axis=0)[None])[0]
    line = c_goal - c[0]
    length = float(np.linalg.norm(line))
    if length > 0:
        s = np.clip((c - c[0]) @ line / length**2, 0.0, 1.0)
        deviation = float(np.max(np.linalg.norm(c - (c[0] + s[:, None] * line), axis=1)))
    else:
        deviation = float(np.max(np.linalg.norm(c - c[0], axis=1)))
    path = float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))
    return {"feature_excursion_px": excursion, "path_deviation_m": deviation, "path_length_m": path,
            "straight_line_m": length, "path_length_ratio": path / length if length >= MIN_STRAIGHT_LINE_M else None}


__all__ = ["CANONICAL_TASKS", "MIN_STRAIGHT_LINE_M", "TASKS", "CanonicalTasks", "canonical_trials", "path_metrics"]
