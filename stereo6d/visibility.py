"""What a camera can see of a planar marker: its normal, the angle at which it faces a camera, and
whether all its points are inside both images with a margin.

A printed marker is seen only from its front: the angle between its normal and the line of sight to
the camera must stay below 90 deg (and far below it for a reliable detection).
"""

from __future__ import annotations

import numpy as np

from stereo6d import se3
from stereo6d.checks import as_array
from stereo6d.linalg import cross3
from stereo6d.stereo import StereoRig


def marker_normal(P_ee: np.ndarray) -> np.ndarray:
    """Unit normal (3,) of a planar marker in its own frame (Newell's method), pointing to the side
    from which its points run counter-clockwise (right-hand rule about the normal): the side it is
    printed on when the points are listed counter-clockwise as seen by a camera facing it.

    Parameters
    ----------
    P_ee : (N, 3) m, N >= 3, in cyclic order.
    """
    P = as_array(P_ee, "P_ee", (None, 3))
    n = np.sum(np.cross(P, np.roll(P, -1, axis=0)), axis=0)
    norm = float(np.linalg.norm(n))
    if norm <= 1e-12:
        raise ValueError("marker_normal: the points span no area")
    return n / norm


def facing_angles_deg(T_c_ee: np.ndarray, P_ee: np.ndarray) -> np.ndarray:
    """Angles (...) [deg] between the marker's normal and the line of sight from its centroid to the
    camera origin: 0 facing the camera squarely, above 90 seen from behind.

    Parameters
    ----------
    T_c_ee : (..., 4, 4)
        Marker poses in the camera frame.
    P_ee : (N, 3) m
        Marker points, end-effector frame (cyclic order, :func:`marker_normal`).
    """
    T = np.asarray(T_c_ee, float)
    P = as_array(P_ee, "P_ee", (None, 3))
    n_c = T[..., :3, :3] @ marker_normal(P)
    c_c = T[..., :3, :3] @ P.mean(axis=0) + T[..., :3, 3]
    # atan2 of |n x l| and n . l with l = -c the line of sight: accurate near 0 and 180 deg too
    return np.degrees(np.arctan2(np.linalg.norm(cross3(n_c, c_c), axis=-1), -np.sum(n_c * c_c, axis=-1)))


def in_view(rig: StereoRig, T_cl_ee: np.ndarray, P_ee: np.ndarray, margin_px: float = 0.0) -> bool:
    """True when every marker point is in front of both cameras and inside both images at least
    ``margin_px`` [px] from every border (pixel centres span ``[0, width - 1] x [0, height - 1]``).

    Parameters
    ----------
    rig : StereoRig
        The true rig.
    T_cl_ee : (4, 4)
        Marker pose in the left camera frame.
    P_ee : (N, 3) m
    margin_px : float, px
    """
    P_cl = se3.transform_points(np.asarray(T_cl_ee, float), as_array(P_ee, "P_ee", (None, 3)))
    P_cr = se3.transform_points(rig.T_cr_cl, P_cl)
    for cam, P in ((rig.left, P_cl), (rig.right, P_cr)):
        if not np.all(P[:, 2] > 0):
            return False
        uv = cam.project(P)
        if not (np.all(uv >= margin_px) and np.all(uv[:, 0] <= cam.width - 1 - margin_px)
                and np.all(uv[:, 1] <= cam.height - 1 - margin_px)):
            return False
    return True


__all__ = ["facing_angles_deg", "in_view", "marker_normal"]
