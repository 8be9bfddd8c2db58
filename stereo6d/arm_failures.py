"""Why an unsuccessful run on an arm failed: the failure classes of rendered runs on the simulated
(or a real) arm, where the ideal plant's classes (:mod:`stereo6d.diagnosis`) are too coarse.

The first class that applies, in this order (:func:`classify_arm_failure`):

* ``left_view``, ``turned_away``, ``occluded``: the marker was not measured whole in some frame;
  the cause is read from the ground truth at the first such frame: a point outside an image, the
  marker seen from behind (a facing angle above 90 deg), or otherwise hidden (by the arm);
* ``joint_limit``: a joint came within :attr:`ArmDiagnosisSettings.joint_margin_rad` of a limit;
* ``arm_singular``: the smallest singular value of the marker Jacobian ``J_R`` fell below
  :attr:`ArmDiagnosisSettings.min_singular_value`;
* ``torque_saturated``: the run was stopped with its torques saturated (``runaway``), or they
  were saturated for more than :attr:`ArmDiagnosisSettings.saturated_fraction` of its steps;
* ``diverged``: stopped as diverged, singular or growing (``runaway``), or a command that is no
  command (``invalid_command``);
* ``local_minimum``: converged in the image (final feature error below the image threshold) but not
  in the pose, or the feature error stalled over the last :attr:`ArmDiagnosisSettings.window_s`
  with a residual of at least :attr:`ArmDiagnosisSettings.min_residual_px`;
* ``not_finished``: the feature error still falling over that window (the run's time ran out);
* ``unexplained``: none of these.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from stereo6d.checks import as_array
from stereo6d.dynamics import ArmDynamics
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.visibility import facing_angles_deg, in_view


class ArmFailure(Enum):
    """Failure classes of a run on an arm (module docstring)."""

    LEFT_VIEW = "left_view"
    TURNED_AWAY = "turned_away"
    OCCLUDED = "occluded"
    JOINT_LIMIT = "joint_limit"
    ARM_SINGULAR = "arm_singular"
    TORQUE_SATURATED = "torque_saturated"
    DIVERGED = "diverged"
    LOCAL_MINIMUM = "local_minimum"
    NOT_FINISHED = "not_finished"
    UNEXPLAINED = "unexplained"


#: The class names: the keys of :func:`count_arm_failures` (a summary contract).
ARM_FAILURE_CLASSES = tuple(c.value for c in ArmFailure)

#: The causes of a lost marker, in the order they are checked at the first frame it was lost.
LOST_CAUSES = (ArmFailure.LEFT_VIEW, ArmFailure.TURNED_AWAY, ArmFailure.OCCLUDED)


@dataclass(frozen=True)
class ArmDiagnosisSettings:
    """Thresholds of :func:`classify_arm_failure`.

    Attributes
    ----------
    joint_margin_rad : float, rad
    min_singular_value : float
        Of ``J_R`` (m/rad and 1 mixed, as the sliding-mode law's damping threshold).
    saturated_fraction : float
    image_threshold_px : float, px
        Converged in the image: the final feature error (largest point distance) below this.
    window_s : float, s
        The final window whose error trend tells a stall from a run still on its way.
    stall_ratio : float
        Stalled: the error at the end above this fraction of the error a window earlier.
    min_residual_px : float, px
    """

    joint_margin_rad: float = 0.02
    min_singular_value: float = 0.02
    saturated_fraction: float = 0.2
    image_threshold_px: float = 2.0
    window_s: float = 0.5
    stall_ratio: float = 0.9
    min_residual_px: float = 1.0

    def __post_init__(self) -> None:
        for name in ("joint_margin_rad", "min_singular_value", "saturated_fraction", "image_threshold_px", "window_s",
                     "stall_ratio", "min_residual_px"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"ArmDiagnosisSettings.{name}: expected a finite value > 0, got {value!r}")


@dataclass(frozen=True)
class ArmRun:
    """What a finished run on an arm leaves for its diagnosis.

    Attributes
    ----------
    status, message : str
        The runner's :class:`~stereo6d.runner.Status` value and message.
    success : bool
    t : (T,) s
    feature_error_px : (T,) px
        The runner's trace (NaN where a point was not measured).
    all_visible : (T,) bool
    lost_cause : ArmFailure or None
        One of :data:`LOST_CAUSES` at the first frame the marker was not measured whole (None when
        it always was).
    q : (T, n) rad
    q_lower, q_upper : (n,) rad
    min_singular_J_R : (T,)
        Smallest singular value of the marker Jacobian at each step.
    saturated : (T,) bool
        Torques at a limit (all False for a velocity-level law).
    """

    status: str
    message: str
    success: bool
    t: np.ndarray
    feature_error_px: np.ndarray
    all_visible: np.ndarray
    lost_cause: ArmFailure | None
    q: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    min_singular_J_R: np.ndarray
    saturated: np.ndarray


def classify_arm_failure(run: ArmRun, settings: ArmDiagnosisSettings = ArmDiagnosisSettings()) -> ArmFailure | None:
    """The failure class of ``run`` (module docstring), None when it succeeded."""
    if run.success:
        return None
    t = as_array(run.t, "t", (None,))
    err = np.asarray(run.feature_error_px, float).reshape(t.shape)
    if not np.all(np.asarray(run.all_visible, bool)):
        if run.lost_cause not in LOST_CAUSES:
            raise ConfigError(f"classify_arm_failure: lost_cause: expected one of {[c.value for c in LOST_CAUSES]} "
                              f"for a run that lost its marker, got {run.lost_cause!r}")
        return run.lost_cause
    q = np.asarray(run.q, float)
    if q.size and np.any((q - run.q_lower < settings.joint_margin_rad) | (run.q_upper - q < settings.joint_margin_rad)):
        return ArmFailure.JOINT_LIMIT
    if np.size(run.min_singular_J_R) and np.nanmin(run.min_singular_J_R) < settings.min_singular_value:
        return ArmFailure.ARM_SINGULAR
    saturated = np.asarray(run.saturated, bool)
    if (run.status == "runaway" and "saturated" in run.message) or (
            saturated.size and saturated.mean() > settings.saturated_fraction):
        return ArmFailure.TORQUE_SATURATED
    if run.status in ("diverged", "singular", "runaway", "invalid_command"):
        return ArmFailure.DIVERGED
    final = err[-1] if err.size else math.nan
    if math.isfinite(final) and final < settings.image_threshold_px:
        return ArmFailure.LOCAL_MINIMUM
    earlier = err[t <= t[-1] - settings.window_s] if t.size else err
    if not (earlier.size and math.isfinite(final)):
        return ArmFailure.UNEXPLAINED
    if final > settings.stall_ratio * earlier[-1]:
        return ArmFailure.LOCAL_MINIMUM if final >= settings.min_residual_px else ArmFailure.UNEXPLAINED
    return ArmFailure.NOT_FINISHED


def lost_cause(rig: StereoRig, T_cl_ee: np.ndarray, P_ee: np.ndarray) -> ArmFailure:
    """Why the marker ``P_ee`` (N, 3) [m] at the true pose ``T_cl_ee`` (4, 4) in the left camera of
    the true ``rig`` is not measured whole: a point outside an image or behind a camera
    (``LEFT_VIEW``), the marker seen from behind by a camera (``TURNED_AWAY``), else ``OCCLUDED``."""
    if not in_view(rig, T_cl_ee, P_ee):
        return ArmFailure.LEFT_VIEW
    T_cr_ee = rig.T_cr_cl @ np.asarray(T_cl_ee, float)
    if np.max(facing_angles_deg(np.stack([T_cl_ee, T_cr_ee]), P_ee)) > 90.0:
        return ArmFailure.TURNED_AWAY
    return ArmFailure.OCCLUDED


def min_singular_values(dynamics: ArmDynamics, q: np.ndarray) -> np.ndarray:
    """Smallest singular value (T,) of the marker Jacobian ``J_R`` at each joint configuration of
    ``q`` (T, n) [rad]."""
    q = as_array(q, "q", (None, dynamics.n_joints))
    return np.array([np.linalg.svd(dynamics.marker_jacobian(qk), compute_uv=False)[-1] for qk in q])


def count_arm_failures(classes: Iterable[ArmFailure | str | None]) -> dict[str, int]:
    """Counts per class, every key of :data:`ARM_FAILURE_CLASSES` present (None, a success, is not
    counted)."""
    counts = dict.fromkeys(ARM_FAILURE_CLASSES, 0)
    for c in classes:
        if c is not None:
            counts[ArmFailure(c).value] += 1
    return counts


__all__ = ["ARM_FAILURE_CLASSES", "ArmDiagnosisSettings", "ArmFailure", "ArmRun", "LOST_CAUSES", "classify_arm_failure",
           "count_arm_failures", "lost_cause", "min_singular_values"]
