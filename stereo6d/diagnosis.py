"""Why a trial failed: one failure class per unsuccessful run, from its status and its trace.

Classes (:class:`FailureClass`), tested in this order (the first that applies):

0. ``invalid_command``: the runner stopped on a command no control law gives (non-finite, or an
   entry beyond :data:`stereo6d.runner.MAX_COMMAND`; not applied): a bug in the controller, not a
   control failure.
1. ``features_lost``: the runner stopped on lost features, or at some step a point was outside an
   image or behind a camera (``all_visible`` False), or the marker turned its back to a camera (its
   facing angle above ``facing_lost_deg``, :func:`stereo6d.visibility.facing_angles_deg`). The ideal
   plants keep projecting such points, so the run may go on; a real camera would have lost them.
2. ``diverged``: the runner stopped on divergence (error or depth growing past its bound) or on
   a singular matrix (``cond`` above the runner's limit).
3. ``local_minimum``: the run came to rest away from the goal: at its last step the command norm is
   below ``command_ratio`` times the largest command norm of the run (norms of the 6-vector in
   m/s and rad/s: the ratio compares the run with itself) while the feature error is at least
   ``min_residual_px``; or the image error met the tolerance away from the goal pose (a minimum of
   the image error that is not the goal).
4. ``max_steps``: anything else (still moving when the steps ran out).

A successful trial (final pose within the success tolerance) has no class.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from stereo6d.errors import ConfigError


class FailureClass(Enum):
    """Why an unsuccessful trial failed (module docstring)."""

    LOCAL_MINIMUM = "local_minimum"
    FEATURES_LOST = "features_lost"
    DIVERGED = "diverged"
    MAX_STEPS = "max_steps"
    INVALID_COMMAND = "invalid_command"


#: The failure class names, the keys of :func:`count_failures` (a summary contract).
FAILURE_CLASSES = tuple(c.value for c in FailureClass)


@dataclass(frozen=True)
class DiagnosisSettings:
    """Thresholds of the classification (module docstring).

    Attributes
    ----------
    command_ratio : float
        At rest: final command norm below this fraction of the run's largest.
    min_residual_px : float, px
        A local minimum keeps at least this feature error (pixels of residual).
    facing_lost_deg : float, deg
        Facing angles above this count as seen from behind (lost).
    """

    command_ratio: float = 1e-3
    min_residual_px: float = 1.0
    facing_lost_deg: float = 90.0

    def __post_init__(self) -> None:
        if not 0 < self.command_ratio < 1:
            raise ConfigError(f"command_ratio: expected a number in (0, 1), got {self.command_ratio}")
        if not self.min_residual_px >= 0:
            raise ConfigError(f"min_residual_px: expected >= 0, got {self.min_residual_px}")
        if not 0 < self.facing_lost_deg <= 180:
            raise ConfigError(f"facing_lost_deg: expected a number in (0, 180], got {self.facing_lost_deg}")


def classify_failure(
    status: str,
    success: bool,
    *,
    feature_error_px: np.ndarray,
    command: np.ndarray,
    all_visible: np.ndarray,
    facing_deg: np.ndarray | None = None,
    settings: DiagnosisSettings = DiagnosisSettings(),
) -> FailureClass | None:
    """The failure class of one run, None when it succeeded.

    Parameters
    ----------
    status : str
        :class:`stereo6d.runner.Status` value of the run.
    success : bool
        Final pose within the success tolerance.
    feature_error_px : (T,) px
        Per-step feature error (the runner's trace; NaN where a point was not measured).
    command : (T, 6)
        Per-step command (NaN rows where none was given).
    all_visible : (T,) bool
    facing_deg : (T',) deg, optional
        Facing angles of the marker to each camera over the run (any length; NaN ignored).
    settings : DiagnosisSettings
    """
    if success:
        return None
    if status == "invalid_command":
        return FailureClass.INVALID_COMMAND
    # NaN where no point was measured (behind a camera): a lost run, not bad input
    err = np.asarray(feature_error_px, float).reshape(-1)
    visible = np.asarray(all_visible, bool)
    lost = status == "features_lost" or not bool(np.all(visible))
    if facing_deg is not None and len(facing_deg):
        lost = lost or bool(np.nanmax(np.asarray(facing_deg, float)) > settings.facing_lost_deg)
    if lost:
        return FailureClass.FEATURES_LOST
    if status in ("diverged", "singular"):
        return FailureClass.DIVERGED
    if status == "converged":  # the image error met the tolerance, the pose did not
        return FailureClass.LOCAL_MINIMUM
    u = np.asarray(command, float).reshape(-1, 6)
    norms = np.linalg.norm(u, axis=1)
    norms = norms[np.isfinite(norms)]
    final_err = err[-1] if err.size else np.nan
    if norms.size and np.isfinite(final_err) and final_err >= settings.min_residual_px and (
            norms[-1] <= settings.command_ratio * norms.max()):
        return FailureClass.LOCAL_MINIMUM
    return FailureClass.MAX_STEPS


def count_failures(classes: Iterable[FailureClass | str | None]) -> dict[str, int]:
    """Counts per failure class, every key of :data:`FAILURE_CLASSES` present (successes, None,
    are not counted)."""
    counts = dict.fromkeys(FAILURE_CLASSES, 0)
    for c in classes:
        if c is not None:
            counts[FailureClass(c).value] += 1
    return counts


__all__ = ["FAILURE_CLASSES", "DiagnosisSettings", "FailureClass", "classify_failure", "count_failures"]
