"""Point features and their interaction matrices (image Jacobians) in pixel coordinates.

References: Chaumette & Hutchinson, "Visual servo control, Part I", IEEE RAM 2006; Corke, *Robotics,
Vision and Control*, §15.2.1 (Eq. 15.6, pixel form); method.md §0 for the eye-to-hand sign.
"""

from __future__ import annotations

import numpy as np

from stereo6d.camera import PinholeCamera
from stereo6d.checks import as_array
from stereo6d.errors import DegenerateGeometryError


def point_interaction_matrix(uv: np.ndarray, Z: np.ndarray, camera: PinholeCamera, *, eye_to_hand: bool = False) -> np.ndarray:
    """Stacked interaction matrix ``L`` (2N, 6) of N point features in pixels.

    With ``ub = u - cx``, ``vb = v - cy`` (pixels relative to the principal point), for each point::

        eye-in-hand (camera twist (v_c, w_c) in the camera frame; Corke Eq. 15.6 for fx = fy = f):
          [ -fx/Z,  0,     ub/Z,  ub vb/fy,        -(fx^2 + ub^2)/fx,  fx vb/fy ]
          [  0,    -fy/Z,  vb/Z,  (fy^2 + vb^2)/fy, -ub vb/fx,         -fy ub/fx ]

    so that ``d(u, v)/dt = L @ (v_c, w_c)``. With ``eye_to_hand=True`` the twist is that of the
    observed body, ``(v, w)`` expressed in the camera frame with ``dP_c/dt = w x P_c + v``
    (method.md §0), and ``L`` changes sign.

    Parameters
    ----------
    uv : (N, 2) px
        Current (or desired, or mean) pixel coordinates.
    Z : (N,) or scalar, m
        Depths of the points in the camera frame (positive).
    camera : PinholeCamera
        The camera whose intrinsics are assumed (nominal intrinsics for uncalibrated use).
    eye_to_hand : bool

    Returns
    -------
    L : (2N, 6) [px/m for the linear columns, px/rad for the angular ones], rows ordered
        ``u1, v1, u2, v2, ...``, twist columns ``(vx, vy, vz, wx, wy, wz)``.

    Raises
    ------
    DegenerateGeometryError
        A depth is zero or negative.
    """
    uv = as_array(uv, "uv", (None, 2))
    n = uv.shape[0]
    Z = np.asarray(Z, dtype=float)
    Z = as_array(Z if Z.shape == (n,) else np.broadcast_to(Z, (n,)), "Z", (n,))
    if np.any(Z <= 0):
        raise DegenerateGeometryError(f"point_interaction_matrix: expected positive depths, got {Z[Z <= 0]} m")
    return interaction_matrices(uv, Z, camera.intrinsics, eye_to_hand=eye_to_hand)


def interaction_matrices(uv: np.ndarray, Z: np.ndarray, intrinsics: np.ndarray, *, eye_to_hand: bool = False) -> np.ndarray:
    """:func:`point_interaction_matrix` over leading batch axes, without validation: ``L`` (..., 2N, 6)
    of pixels ``uv`` (..., N, 2), depths ``Z`` (..., N) [m] and camera intrinsics ``(fx, fy, cx, cy)``
    (..., 4) [px] (a non-positive depth gives non-finite or meaningless rows: the caller checks)."""
    uv = np.asarray(uv, float)
    f = np.asarray(intrinsics, float)[..., None, :]
    fx, fy, cx, cy = f[..., 0], f[..., 1], f[..., 2], f[..., 3]
    ub, vb = uv[..., 0] - cx, uv[..., 1] - cy
    zero = np.zeros_like(ub)
    row_u = (-fx / Z + zero, zero, ub / Z, ub * vb / fy, -(fx * fx + ub * ub) / fx, fx * vb / fy)
    row_v = (zero, -fy / Z + zero, vb / Z, (fy * fy + vb * vb) / fy, -ub * vb / fx, -fy * ub / fx)
    L = np.stack([np.stack(row_u, axis=-1), np.stack(row_v, axis=-1)], axis=-2)  # (..., N, 2, 6)
    L = L.reshape(*L.shape[:-3], 2 * L.shape[-3], 6)
    return -L if eye_to_hand else L
