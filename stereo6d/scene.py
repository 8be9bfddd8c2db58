"""The ideal eye-to-hand scene of the studies on the kinematic plants (E2, E7): a rectified stereo
rig looking at a point, a square 4-point marker on the end-effector and a goal facing the left
camera, from a config section (``[scene]``, :data:`SCENE`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from stereo6d import schema, se3
from stereo6d.camera import PinholeCamera
from stereo6d.stereo import StereoRig

#: ``[scene]``: the true rig, its placement and the marker (:func:`eye_to_hand_scene`).
SCENE = schema.obj(
    {
        "camera": schema.CAMERA,
        "baseline_m": schema.number(gt=0),
        "eye_m": schema.array((3,)),
        "look_at_m": schema.array((3,)),
        "marker_half_size_m": schema.number(gt=0),
        "goal_depth_m": schema.number(gt=0),
    }
)


def square_marker(half_size_m: float) -> np.ndarray:
    """Corners (4, 3) [m] of a square marker of half side ``half_size_m`` in its own (end-effector)
    frame, in the plane z = 0, cyclic order starting at (+h, +h)."""
    return float(half_size_m) * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])


def eye_to_hand_scene(section: Mapping) -> dict:
    """The scene of a validated ``[scene]`` section (:data:`SCENE`).

    Returns
    -------
    dict
        ``rig``: the true :class:`~stereo6d.stereo.StereoRig` (rectified, ``baseline_m``);
        ``T_b_cl`` (4, 4): the left camera at ``eye_m`` looking at ``look_at_m`` (base frame, m);
        ``P_ee`` (4, 3) m: the marker (:func:`square_marker`); ``T_b_goal`` (4, 4): the marker
        facing the left camera on its optical axis at ``goal_depth_m``.
    """
    cam = PinholeCamera.from_dict(section["camera"])
    T_b_cl = se3.look_at(section["eye_m"], section["look_at_m"])
    return {
        "rig": StereoRig.rectified(cam, float(section["baseline_m"])),
        "T_b_cl": T_b_cl,
        "P_ee": square_marker(section["marker_half_size_m"]),
        "T_b_goal": T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, float(section["goal_depth_m"])]),
    }
