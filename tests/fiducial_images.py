"""Synthetic camera images of a printed fiducial, the ArUco marker or the disc board (an exact
plane-to-image homography, supersampled and area-averaged like a sensor), for the fiducial and
``stereo6d measure`` tests."""

from __future__ import annotations

import cv2
import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.disc_marker import BOARD_HALF_EXTENT
from stereo6d.fiducial import FiducialSpec, disc_board_image, marker_image

MARKER_PX = 240  # resolution of the printed marker image (the black square; the disc board's side)


def printed_image(spec: FiducialSpec) -> tuple[np.ndarray, float]:
    """The printed image (n, n) uint8 of ``spec`` and the half side [m] it spans on the plane."""
    if spec.layout == "discs":
        return disc_board_image(spec.dictionary, spec.marker_id, MARKER_PX), BOARD_HALF_EXTENT * spec.side_m
    return marker_image(spec.dictionary, spec.marker_id, MARKER_PX), 0.5 * spec.side_m


def _plane_to_pixels(camera: PinholeCamera, T_c_m: np.ndarray, image: np.ndarray, h: float, s: int) -> np.ndarray:
    """Homography (3, 3) from the pixels of the printed ``image`` (centres at integers; it spans
    ``[-h, h]`` [m] of the marker plane) to the pixels of ``camera`` supersampled ``s`` times."""
    k = 2.0 * h / image.shape[0]
    A = np.array([[k, 0.0, -h + 0.5 * k], [0.0, -k, h - 0.5 * k], [0.0, 0.0, 1.0]])  # marker px -> (X, Y, 1) [m]
    K = np.array([[camera.fx * s, 0.0, (camera.cx + 0.5) * s - 0.5], [0.0, camera.fy * s, (camera.cy + 0.5) * s - 0.5],
                  [0.0, 0.0, 1.0]])
    return K @ np.column_stack([T_c_m[:3, 0], T_c_m[:3, 1], T_c_m[:3, 3]]) @ A


def render_marker(camera: PinholeCamera, T_c_m: np.ndarray, spec: FiducialSpec, *, supersampling: int = 4,
                  D: np.ndarray | None = None, background: int = 255) -> np.ndarray:
    """RGB image (H, W, 3) uint8 of the marker at ``T_c_m`` (4, 4) [m] on a plane of ``background``
    grey, through ``camera``, with lens distortion ``D`` (OpenCV's model) when given."""
    s = supersampling
    marker, h = printed_image(spec)
    H = _plane_to_pixels(camera, T_c_m, marker, h, s)
    size = (camera.width * s, camera.height * s)
    grey = cv2.warpPerspective(marker, H, size, flags=cv2.INTER_LINEAR, borderValue=background)
    grey = cv2.resize(grey, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if D is not None:
        # the distorted image at pixel u_d shows the ideal image at undistort(u_d)
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float32), np.arange(camera.height, dtype=np.float32))
        pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
        ideal = cv2.undistortPoints(pts, camera.K, np.asarray(D, float), P=camera.K).reshape(camera.height, camera.width, 2)
        grey = cv2.remap(grey, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR, borderValue=background)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)


def random_marker_pose(rng: np.random.Generator, distance_m: tuple[float, float] = (0.5, 1.0),
                       tilt_deg: float = 40.0, lateral: float = 0.15) -> np.ndarray:
    """A marker pose ``T_c_m`` (4, 4) facing the camera (its z towards it), tilted up to
    ``tilt_deg``, turned freely about its normal, off the axis by up to ``lateral`` times its
    distance in x and y."""
    facing = np.diag([1.0, -1.0, -1.0])  # marker z towards the camera, upright
    axis = rng.normal(size=2)
    tilt = np.radians(tilt_deg) * np.sqrt(rng.uniform())
    R = facing @ se3.exp_so3([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    R = se3.exp_so3(tilt * np.r_[axis / np.linalg.norm(axis), 0.0]) @ R
    z = rng.uniform(*distance_m)
    p = np.r_[rng.uniform(-lateral, lateral, 2) * z, z]
    return se3.make_T(R, p)
