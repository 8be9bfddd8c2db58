"""Damped least-squares servoing of triangulated marker points, eye-to-hand stereo: an example of a
stereo6d method that lives outside the package.

The features are the marker points triangulated with the *nominal* rig, rotated into the base frame
with the *assumed* camera orientation: ``p_i = R_b_cl_hat P_cl_i`` (N, 3) [m], and their goal the
same of the desired images, ``p_i*``. The end-effector command ``u = (v, w)`` (the velocity of the
marker centroid and the angular velocity, both in the base frame: ``CommandKind.EE_TWIST``) moves
each point as ``dp_i/dt = v + w x (p_i - c)``, ``c`` the centroid, so the stacked Jacobian is::

    J = [[I, -[r_1]x], ..., [I, -[r_N]x]]   (3N, 6),   r_i = p_i - c

and the law is the damped least-squares step (Nakamura & Hanafusa 1986; Wampler 1986)::

    u = -lambda (J^T J + mu^2 I)^-1 J^T (p - p*)

with ``lambda = controller.gain`` [1/s] and the option ``damping`` ``mu`` [m] (default 0.01; it
weighs against the angular columns, whose scale is the marker's radius). No ground truth is read:
the controller sees the nominal rig, the assumed ``T_b_cl`` and the two images.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from stereo6d.errors import ConfigError
from stereo6d.plants import CommandKind, JointState, Observation, require_visible_pixels
from stereo6d.runner import ControlOutput
from stereo6d.stereo import StereoRig


def _skew(r: np.ndarray) -> np.ndarray:
    """``[r]x`` (N, 3, 3) of vectors ``r`` (N, 3): ``[r]x a = r x a``."""
    S = np.zeros((len(r), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    return S - S.transpose(0, 2, 1)


class PointsDLS:
    """The law of the module docstring for one stereo rig and one goal.

    Parameters
    ----------
    nominal_rig : StereoRig
        The rig the controller believes (intrinsics, ``T_cl_cr``).
    R_b_cl : (3, 3)
        Assumed orientation of the left camera in the base frame.
    uv_l_desired, uv_r_desired : (N, 2) px
        Desired features.
    gain : float, 1/s
    damping : float, m
    """

    command_kind = CommandKind.EE_TWIST

    def __init__(self, nominal_rig: StereoRig, R_b_cl: np.ndarray, uv_l_desired: np.ndarray, uv_r_desired: np.ndarray,
                 gain: float, damping: float):
        self.rig, self.R_b_cl, self.gain, self.damping = nominal_rig, np.asarray(R_b_cl, float), float(gain), float(damping)
        self.p_desired = self._points(uv_l_desired, uv_r_desired)

    def _points(self, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
        """Triangulated points (N, 3) [m] in the base frame's orientation (left-camera origin)."""
        return self.rig.triangulate(uv_l, uv_r) @ self.R_b_cl.T

    def initial_state(self, obs: Observation, joints: JointState | None) -> None:
        return None

    def step(self, state: None, obs: Observation, joints: JointState | None, t: float, dt: float) -> ControlOutput:
        """One step of the law; a point not measured in either image raises
        :class:`~stereo6d.errors.DegenerateGeometryError` (the runner reports FEATURES_LOST)."""
        uv_l, uv_r = (require_visible_pixels(v, f"views[{k}]") for k, v in enumerate(obs.views[:2]))
        p = self._points(uv_l, uv_r)
        n = len(p)
        J = np.zeros((n, 3, 6))
        J[:, :, :3] = np.eye(3)
        J[:, :, 3:] = -_skew(p - p.mean(axis=0))
        J = J.reshape(3 * n, 6)
        e = (p - self.p_desired).ravel()
        u = -self.gain * np.linalg.solve(J.T @ J + self.damping**2 * np.eye(6), J.T @ e)
        return ControlOutput(u, None, {"cond": float(np.linalg.cond(J)), "point_error_m": float(np.linalg.norm(e) / np.sqrt(n))})


def make_controller(trial_set: Any, trial: Any, plant: Any, options: Mapping[str, Any]) -> PointsDLS:
    """The stereo6d factory: ``make_controller(trial_set, trial, plant, options) -> Controller``.

    Reads the nominal rig and the assumed ``T_b_cl`` of the trial set, the desired features from
    ``plant.features_at(trial.T_desired)`` (teach by showing), the gain from the trial set's
    controller section and the option ``damping`` [m]."""
    if trial_set.setup.value != "eye_to_hand_stereo":
        raise ConfigError(f"setup: expected 'eye_to_hand_stereo' (a stereo rig watching the marker), found {trial_set.setup.value!r}")
    try:
        damping = float(options.get("damping", 0.01))
    except (TypeError, ValueError):
        raise ConfigError(f"damping: expected a number of metres, found {options['damping']!r}") from None
    if not damping >= 0:
        raise ConfigError(f"damping: expected >= 0, found {damping}")
    desired = plant.features_at(trial.T_desired)
    return PointsDLS(trial_set.nominal_rig, trial_set.T_b_cl_nominal[:3, :3], desired.views[0].uv, desired.views[1].uv,
                     trial_set.controller.gain, damping)
