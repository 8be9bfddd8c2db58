"""Seeded random draws of eye-to-hand servoing trials: general initial rotations stratified by
angle, and the calibration errors of the nominal rig (the E2 Monte Carlo, and any benchmark built on
it).

The scene is given, not drawn: the true rectified rig, the left camera's pose ``T_b_cl``, the marker
points ``P_ee`` and the goal ``T_b_goal`` (the marker pose every trial must reach).

General-rotation draw (:func:`draw_trials`, settings :class:`RotationDraw`)
---------------------------------------------------------------------------
Trial ``k`` has a goal of its own: the reference goal ``T_b_goal`` turned about the marker centroid
by an angle uniform in ``[0, goal_rotation_deg]`` about a uniformly random axis and moved by an
offset uniform in a ball of ``goal_translation_m`` (left camera frame). It starts from that goal
turned about the marker centroid by an angle ``theta`` about a uniformly random axis (uniform on the
sphere, left camera frame), then moved by an offset uniform in a ball of ``max_translation_m``::

    T_b_ee_desired = T_goal_offset @ T_goal_turn @ T_b_goal
    T_b_ee_initial = T_offset @ T_turn @ T_b_ee_desired

The angle ``theta`` (the geodesic angle between the start and the goal orientations) is stratified:
the trials cycle through the bins of ``bin_width_deg`` over ``[0, max_rotation_deg]`` and draw the
angle uniformly inside their bin, so every bin holds the same number of general trials. Every
``half_turn_every``-th trial instead turns exactly 180 deg about the left camera's optical axis from
the reference goal itself (the classical IBVS failure, the marker squarely facing the camera on its
axis), still with a drawn start offset; it belongs to the top bin.

A draw is accepted only when, at the start and at the goal, the marker faces the left camera (its
normal within ``facing_max_deg`` of the line of sight: a printed marker is not seen from behind,
:func:`stereo6d.visibility.facing_angles_deg`) and every point is inside both images at least
``image_margin_px`` from the borders (:func:`stereo6d.visibility.in_view`), and when the optional
``accept(T_b_ee_initial, T_b_ee_desired)`` says yes (e.g. the arm can reach both poses); else the
goal, axis, angle and offset of that trial are drawn again (the bin is kept). Large angles about an
axis in the image plane turn the marker's back to the camera, so the accepted axes of the top bins
lie near the optical axis: the draw covers what a camera can see, not all of SO(3).

Calibration draw (:func:`draw_calibration`, settings :class:`CalibrationDraw`)
------------------------------------------------------------------------------
Nominal focal length ``f (1 + U(-e, e))`` (both cameras, ``fx = fy``), principal point
``c + U(-e, e)`` per axis, baseline ``B (1 + U(-e, e))``, and the assumed ``R_b_cl`` the true one
rotated by an angle ``U(0, e)`` about a uniform axis; redrawn until the convergence margin
``min eig (Q + Q^T)/2`` of the 6D law at the goal (``Q = J_img J_img_hat^-1``,
:func:`stereo6d.visual_space.convergence_margin`) exceeds ``min_margin``.

Every function takes an explicit ``numpy.random.Generator``; the same settings, scene and seed give
the same trials.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, fields
from functools import partial

import numpy as np

from stereo6d import schema, se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.visibility import facing_angles_deg, in_view
from stereo6d.visual_space import VisualSpace, convergence_margin, exact_image_jacobian, image_jacobian_inv

#: The rotation bins of the E2 summary [deg] (``success_rate_by_rotation_deg`` keys).
ROTATION_BINS = ("0-30", "30-60", "60-90", "90-120", "120-150", "150-180")


def rotation_bin(angle_deg: float, width_deg: float = 30.0, max_deg: float = 180.0) -> str:
    """The bin ``"lo-hi"`` [deg] holding a rotation angle; bins are ``[lo, hi)`` except the top one,
    which holds ``max_deg`` too (the exact half turns)."""
    n = max(1, math.ceil(max_deg / width_deg - 1e-9))
    k = min(math.floor(angle_deg / width_deg), n - 1)
    lo, hi = k * width_deg, min((k + 1) * width_deg, max_deg)
    return f"{lo:g}-{hi:g}"


def _from_section(cls, section: Mapping, spec: dict, name: str):
    """A settings dataclass from the keys of ``section`` that ``spec`` knows (a config table may hold
    more), validated under the table ``name``."""
    d = schema.validate({k: section[k] for k in section if k in spec["keys"]}, spec, name)
    return cls(**{f.name: d[f.name] for f in fields(cls)})


def _settings_schema(cls, specs: Mapping) -> dict:
    """The schema of a settings dataclass: each field's spec from ``specs`` (its type and bounds),
    with the field's default as the key's default (the defaults are written once, in the fields)."""
    if set(specs) != {f.name for f in fields(cls)}:
        raise ValueError(f"{cls.__name__}: the specs must name its fields")
    return schema.obj({f.name: specs[f.name]() if f.default is MISSING else specs[f.name](default=f.default) for f in fields(cls)})


@dataclass(frozen=True)
class RotationDraw:
    """Settings of the general-rotation draw (module docstring); the ``[trials]`` table of a config.

    Attributes
    ----------
    n_trials : int
    max_translation_m : float, m
    goal_rotation_deg : float, deg, in [0, 90)
    goal_translation_m : float, m
    max_rotation_deg : float, deg, in (0, 180]
    bin_width_deg : float, deg
    facing_max_deg : float, deg, in (0, 90)
    image_margin_px : float, px
    half_turn_every : int
        0: no exact half turns.
    max_attempts : int
        Draws per trial before :class:`~stereo6d.errors.ConfigError`.
    """

    n_trials: int
    max_translation_m: float = 0.25
    goal_rotation_deg: float = 60.0
    goal_translation_m: float = 0.15
    max_rotation_deg: float = 180.0
    bin_width_deg: float = 30.0
    facing_max_deg: float = 75.0
    image_margin_px: float = 10.0
    half_turn_every: int = 10
    max_attempts: int = 100000

    @classmethod
    def from_config(cls, section: Mapping) -> RotationDraw:
        """From a mapping with these keys (others ignored), validated (:data:`ROTATION_DRAW`)."""
        return _from_section(cls, section, ROTATION_DRAW, "trials")


#: Schema of :class:`RotationDraw` (a config's ``[trials]`` table may hold more keys).
ROTATION_DRAW = _settings_schema(RotationDraw, {
    "n_trials": partial(schema.integer, ge=0),
    "max_translation_m": partial(schema.number, ge=0),
    "goal_rotation_deg": partial(schema.number, ge=0, lt=90),
    "goal_translation_m": partial(schema.number, ge=0),
    "max_rotation_deg": partial(schema.number, gt=0, le=180),
    "bin_width_deg": partial(schema.number, gt=0, le=180),
    "facing_max_deg": partial(schema.number, gt=0, lt=90),
    "image_margin_px": partial(schema.number, ge=0),
    "half_turn_every": partial(schema.integer, ge=0),
    "max_attempts": partial(schema.integer, gt=0),
})


@dataclass(frozen=True)
class CalibrationDraw:
    """Settings of the calibration draw (module docstring); the ``[calibration]`` table.

    Attributes
    ----------
    focal_rel, baseline_rel : float, relative, in [0, 1)
    principal_point_px : float, px
    rig_rotation_deg : float, deg, in [0, 180]
    min_margin : float
    max_attempts : int
    """

    focal_rel: float = 0.2
    principal_point_px: float = 30.0
    baseline_rel: float = 0.2
    rig_rotation_deg: float = 60.0
    min_margin: float = 0.2
    max_attempts: int = 100000

    @classmethod
    def from_config(cls, section: Mapping) -> CalibrationDraw:
        """From a mapping with these keys (others ignored), validated (:data:`CALIBRATION_DRAW`)."""
        return _from_section(cls, section, CALIBRATION_DRAW, "calibration")


#: Schema of :class:`CalibrationDraw`.
CALIBRATION_DRAW = _settings_schema(CalibrationDraw, {
    "focal_rel": partial(schema.number, ge=0, lt=1),
    "principal_point_px": partial(schema.number, ge=0),
    "baseline_rel": partial(schema.number, ge=0, lt=1),
    "rig_rotation_deg": partial(schema.number, ge=0, le=180),
    "min_margin": partial(schema.number, ge=0),
    "max_attempts": partial(schema.integer, gt=0),
})


def unit_vector(rng: np.random.Generator) -> np.ndarray:
    """A direction (3,) uniform on the unit sphere."""
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def ball_offset(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point (3,) uniform in the ball of ``radius``."""
    return unit_vector(rng) * radius * rng.uniform() ** (1.0 / 3.0)


def turned_pose(T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_goal: np.ndarray, axis_cl: np.ndarray, angle_rad: float,
                offset_cl: np.ndarray) -> np.ndarray:
    """``T_b_ee`` (4, 4): the goal turned by ``angle_rad`` about ``axis_cl`` (3,) (left camera frame)
    through the marker centroid, then moved by ``offset_cl`` (3,) m (left camera frame)."""
    R_b_cl = np.asarray(T_b_cl, float)[:3, :3]
    c_b = se3.transform_points(T_b_goal, np.asarray(P_ee, float).mean(axis=0)[None])[0]
    R_b = R_b_cl @ se3.exp_so3(angle_rad * np.asarray(axis_cl, float)) @ R_b_cl.T
    return se3.make_T(R_b, c_b - R_b @ c_b + R_b_cl @ np.asarray(offset_cl, float)) @ T_b_goal


def observable(rig: StereoRig, T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_ee: np.ndarray, facing_max_deg: float,
               margin_px: float) -> bool:
    """The acceptance rule of the draw at one pose: facing the left camera within ``facing_max_deg``
    and every point inside both images with ``margin_px``."""
    T_cl_ee = se3.inv(T_b_cl) @ T_b_ee
    return bool(facing_angles_deg(T_cl_ee, P_ee) <= facing_max_deg) and in_view(rig, T_cl_ee, P_ee, margin_px)


def draw_trials(
    draw: RotationDraw,
    rig: StereoRig,
    T_b_cl: np.ndarray,
    P_ee: np.ndarray,
    T_b_goal: np.ndarray,
    rng: np.random.Generator,
    *,
    accept: Callable[[np.ndarray, np.ndarray], bool] | None = None,
    id_prefix: str = "mc",
) -> list[dict]:
    """The general-rotation trials (module docstring), JSON-able.

    Returns
    -------
    list of dict
        Per trial: ``id`` (``<id_prefix><k:04d>``), ``kind`` (``"general"`` or ``"half_turn"``),
        ``axis_cl`` (3,) unit, ``angle_deg``, ``rotation_bin`` (:func:`rotation_bin`),
        ``offset_cl_m`` (3,), ``translation_m`` (its norm), ``facing_initial_deg``,
        ``facing_desired_deg``, ``T_b_ee_initial`` and ``T_b_ee_desired`` (4x4 row lists).

    Raises
    ------
    ConfigError
        The goal itself is not observable, or a trial found no accepted draw in ``max_attempts``.
    """
    if not observable(rig, T_b_cl, P_ee, T_b_goal, draw.facing_max_deg, draw.image_margin_px):
        raise ConfigError("trials: the reference goal does not face the left camera within facing_max_deg or is not in both images")
    n_bins = max(1, math.ceil(draw.max_rotation_deg / draw.bin_width_deg - 1e-9))
    trials, n_general = [], 0
    for k in range(draw.n_trials):
        half_turn = draw.half_turn_every > 0 and k % draw.half_turn_every == 0
        if not half_turn:
            lo = (n_general % n_bins) * draw.bin_width_deg
            hi = min(lo + draw.bin_width_deg, draw.max_rotation_deg)
            n_general += 1
        for _ in range(draw.max_attempts):
            if half_turn:
                T_desired = np.asarray(T_b_goal, float)
                axis, angle = np.array([0.0, 0.0, 1.0]), 180.0
            else:
                T_desired = turned_pose(T_b_cl, P_ee, T_b_goal, unit_vector(rng), math.radians(rng.uniform(0.0, draw.goal_rotation_deg)),
                                        ball_offset(rng, draw.goal_translation_m))
                axis, angle = unit_vector(rng), float(rng.uniform(lo, hi))
            offset = ball_offset(rng, draw.max_translation_m)
            T_initial = turned_pose(T_b_cl, P_ee, T_desired, axis, math.radians(angle), offset)
            if all(observable(rig, T_b_cl, P_ee, T, draw.facing_max_deg, draw.image_margin_px) for T in (T_desired, T_initial)) and (
                    accept is None or accept(T_initial, T_desired)):
                break
        else:
            raise ConfigError(f"trials: no accepted initial pose for trial {k} in max_attempts draws")
        T_cl_b = se3.inv(T_b_cl)
        trials.append({
            "id": f"{id_prefix}{k:04d}", "kind": "half_turn" if half_turn else "general", "axis_cl": axis.tolist(),
            "angle_deg": angle, "rotation_bin": rotation_bin(angle, draw.bin_width_deg, draw.max_rotation_deg),
            "offset_cl_m": offset.tolist(), "translation_m": float(np.linalg.norm(offset)),
            "facing_initial_deg": float(facing_angles_deg(T_cl_b @ T_initial, P_ee)),
            "facing_desired_deg": float(facing_angles_deg(T_cl_b @ T_desired, P_ee)),
            "T_b_ee_initial": T_initial.tolist(), "T_b_ee_desired": T_desired.tolist(),
        })
    return trials


def draw_calibration(cal: CalibrationDraw, rig: StereoRig, T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_goal: np.ndarray,
                     rng: np.random.Generator) -> dict:
    """One nominal rig (module docstring) for a rectified true ``rig``, JSON-able.

    Returns
    -------
    dict
        ``fx, fy, cx, cy`` [px], ``baseline_m``, ``T_b_cl`` (the assumed pose: the true position,
        the rotation wrong; 4x4 row lists), ``rig_rotation_error_deg``, ``margin``.

    Raises
    ------
    ConfigError
        No draw above ``min_margin`` in ``max_attempts``.
    """
    cam = rig.left
    T_b_cl = np.asarray(T_b_cl, float)
    P_b = se3.transform_points(T_b_goal, P_ee)
    P_cl = se3.inv_transform_points(T_b_cl, P_b)
    uv_l, uv_r = rig.project(P_cl)
    for _ in range(cal.max_attempts):
        f = cam.fx * (1.0 + rng.uniform(-1.0, 1.0) * cal.focal_rel)
        cx, cy = cam.cx + rng.uniform(-1.0, 1.0, 2) * cal.principal_point_px
        B = rig.baseline * (1.0 + rng.uniform(-1.0, 1.0) * cal.baseline_rel)
        R_err = se3.random_rotation(rng, math.radians(cal.rig_rotation_deg))
        T_b_cl_nominal = se3.make_T(T_b_cl[:3, :3] @ R_err, T_b_cl[:3, 3])
        space = VisualSpace(StereoRig.rectified(PinholeCamera(f, f, cx, cy, cam.width, cam.height), B))
        W = space.pose(uv_l, uv_r)
        J = exact_image_jacobian(space, rig, se3.inv(T_b_cl), P_b)
        margin = convergence_margin(J, image_jacobian_inv(W[3:], T_b_cl_nominal[:3, :3].T, space.rho))
        if margin > cal.min_margin:
            return {"fx": f, "fy": f, "cx": float(cx), "cy": float(cy), "baseline_m": B, "T_b_cl": T_b_cl_nominal.tolist(),
                    "rig_rotation_error_deg": math.degrees(float(np.linalg.norm(se3.log_so3(R_err)))), "margin": margin}
    raise ConfigError("calibration: no draw inside min_margin in max_attempts draws")


def nominal_rig_dict(rig: StereoRig, nominal: Mapping) -> dict:
    """The trial-set ``nominal_rig`` mapping of a :func:`draw_calibration` draw (rectified pair)."""
    cam = {**rig.left.to_dict(), "fx": nominal["fx"], "fy": nominal["fy"], "cx": nominal["cx"], "cy": nominal["cy"]}
    return {"left": cam, "right": cam, "T_b_cl": [list(r) for r in nominal["T_b_cl"]],
            "T_cl_cr": se3.make_T(np.eye(3), [nominal["baseline_m"], 0.0, 0.0]).tolist()}


def stereo_trial_set(rig: StereoRig, T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_goal: np.ndarray, trial: Mapping,
                     controller: Mapping, nominal: Mapping | None = None) -> dict:
    """The eye-to-hand trial-set mapping (:mod:`stereo6d.trials` format) of one drawn trial.

    Parameters
    ----------
    rig, T_b_cl, P_ee, T_b_goal
        The scene (true rectified rig).
    trial : mapping
        With ``id``, ``T_b_ee_initial`` and optionally ``T_b_ee_desired`` (:func:`draw_trials`;
        default ``T_b_goal``).
    controller : mapping
        The trial set's ``controller`` section (gain, dt, max_steps, ... and method options).
    nominal : mapping, optional
        A :func:`draw_calibration` draw; default the true rig.
    """
    true_rig = {"left": rig.left.to_dict(), "right": rig.right.to_dict(), "T_b_cl": np.asarray(T_b_cl, float).tolist(),
                "T_cl_cr": rig.T_cl_cr.tolist()}
    return {
        "setup": "eye_to_hand_stereo", "rig": true_rig,
        "nominal_rig": true_rig if nominal is None else nominal_rig_dict(rig, nominal),
        "marker_points": np.asarray(P_ee, float).tolist(), "controller": dict(controller),
        "trials": [{"id": trial["id"], "T_b_ee_initial": [list(r) for r in trial["T_b_ee_initial"]],
                    "T_b_ee_desired": np.asarray(trial.get("T_b_ee_desired", T_b_goal), float).tolist()}],
    }


__all__ = [
    "CALIBRATION_DRAW",
    "ROTATION_BINS",
    "ROTATION_DRAW",
    "CalibrationDraw",
    "RotationDraw",
    "ball_offset",
    "draw_calibration",
    "draw_trials",
    "nominal_rig_dict",
    "observable",
    "rotation_bin",
    "stereo_trial_set",
    "turned_pose",
    "unit_vector",
]
