"""What a stereo rig can resolve of a marker's pose: the spread of the pose that pixel noise leaves,
and the success thresholds that follow from it.

A run cannot be judged more finely than its marker is measured. With the stacked stereo point
Jacobian ``J_x`` (16, 6) at a pose (:func:`stereo6d.visual_space.stereo_point_jacobian`: pixels per
unit twist, true rig) and independent pixel noise of ``sigma`` px per coordinate, the
least-squares pose from those pixels has the covariance ``Sigma = sigma^2 (J_x^T J_x)^-1``
(Gauss-Markov; linearised at the pose). :func:`pose_resolution` gives its standard deviation along
the worst direction of position and of rotation; :func:`resolution_thresholds` turns them into
thresholds: ``k`` standard deviations, never below a floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.visual_space import stereo_point_jacobian


@dataclass(frozen=True)
class PoseResolution:
    """Worst-direction standard deviations of a marker pose measured from noisy pixels.

    Attributes
    ----------
    position_m : float, m
        Of the marker centroid (largest eigenvalue of the position block of ``Sigma``, square-rooted).
    rotation_rad : float, rad
        Of the marker's orientation (same, rotation block).
    sigma_px : float, px
        The pixel noise it was computed for.
    """

    position_m: float
    rotation_rad: float
    sigma_px: float


def pose_resolution(rig: StereoRig, T_b_cl: np.ndarray, P_ee: np.ndarray, T_b_ee: np.ndarray, sigma_px: float) -> PoseResolution:
    """The resolution of the pose ``T_b_ee`` (4, 4) of a 4-point marker ``P_ee`` (4, 3) [m, marker
    frame] seen by ``rig`` (left camera at ``T_b_cl``, (4, 4)) with pixel noise ``sigma_px`` [px, per
    coordinate] (module docstring)."""
    if not (math.isfinite(sigma_px) and sigma_px > 0):
        raise ConfigError(f"pose_resolution: sigma_px: expected a finite value > 0, got {sigma_px!r}")
    P_ee = as_array(P_ee, "P_ee", (4, 3))
    P_b = se3.transform_points(as_transform(T_b_ee, "T_b_ee"), P_ee)
    J = stereo_point_jacobian(rig, se3.inv(as_transform(T_b_cl, "T_b_cl")), P_b)
    cov = sigma_px**2 * np.linalg.inv(J.T @ J)
    return PoseResolution(float(math.sqrt(np.linalg.eigvalsh(cov[:3, :3])[-1])),
                          float(math.sqrt(np.linalg.eigvalsh(cov[3:, 3:])[-1])), float(sigma_px))


def resolution_thresholds(resolution: PoseResolution, k: float = 3.0, floor_m: float = 1e-3,
                          floor_rad: float = math.radians(0.5)) -> tuple[float, float]:
    """Success thresholds ``(position [m], rotation [rad])``: ``k`` standard deviations of
    ``resolution``, at least ``floor_m`` and ``floor_rad`` (what a static pose's jitter aside, the
    rendering and the arm's settling leave)."""
    if not (math.isfinite(k) and k > 0):
        raise ConfigError(f"resolution_thresholds: k: expected a finite value > 0, got {k!r}")
    return max(k * resolution.position_m, floor_m), max(k * resolution.rotation_rad, floor_rad)


__all__ = ["PoseResolution", "pose_resolution", "resolution_thresholds"]
