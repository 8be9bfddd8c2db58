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
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    # per point in plain floats: for the few points of a marker this is ~4x faster than array
    # arithmetic on (N,) vectors, whose per-call overhead dominates at this size
    rows: list[float] = []
    for (u, v), z in zip(uv.tolist(), Z.tolist()):
        if z <= 0:
            raise DegenerateGeometryError(f"point_interaction_matrix: expected positive depths, got {Z[Z <= 0]} m")
        ub, vb = u - cx, v - cy
        rows += (-fx / z, 0.0, ub / z, ub * vb / fy, -(fx * fx + ub * ub) / fx, fx * vb / fy)
        rows += (0.0, -fy / z, vb / z, (fy * fy + vb * vb) / fy, -ub * vb / fx, -fy * ub / fx)
    L = np.array(rows).reshape(2 * n, 6)
    return -L if eye_to_hand else L
