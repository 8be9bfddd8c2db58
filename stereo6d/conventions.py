"""Frames, axes, units and orders used everywhere in the library, and the converters at its boundary.

* Units: SI (m, rad, s) everywhere; image quantities in pixels (px). Degrees appear only in
  configuration keys ending in ``_deg`` and in human-facing logs named ``*_deg``.
* Transforms: ``T_a_b`` is the pose of frame ``b`` in frame ``a`` (4x4 homogeneous), so
  ``T_a_c = T_a_b @ T_b_c`` and ``p_a = T_a_b @ p_b``. ``R_a_b`` is its rotation block.
* Camera frames follow OpenCV: x right, y down, z forward (along the optical axis). Pixel ``(u, v)``
  has its origin at the top-left pixel's *centre*; ``u`` grows to the right, ``v`` downwards.
* Twists are ``(v, omega)``: linear part first, angular part second, shape (6,).
* Quaternions are ``(x, y, z, w)`` (scalar last), the order of both PyBullet and
  ``scipy.spatial.transform.Rotation``.
* Frames: ``b`` robot base (= world in the simulator), ``cl``/``cr`` left/right camera, ``ee`` the
  end-effector marker frame (origin at the marker centre), ``V`` the virtual visual frame,
  ``target`` the target's marker frame.
* OpenGL (PyBullet's renderer) cameras look along -z with y up. The flip below turns an OpenGL
  camera frame into the OpenCV one; ``sim/`` converts on the way in, the library never sees OpenGL.
"""

from __future__ import annotations

import numpy as np

#: Rotation taking OpenCV camera axes to OpenGL camera axes (and back: it is its own inverse):
#: ``R_gl_cv = diag(1, -1, -1)``.
R_GL_CV = np.diag([1.0, -1.0, -1.0])

#: Homogeneous version of :data:`R_GL_CV`, ``T_gl_cv``.
T_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])

TWIST_ORDER = ("vx", "vy", "vz", "wx", "wy", "wz")
QUATERNION_ORDER = ("x", "y", "z", "w")


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to the half-open interval (-pi, pi].

    Parameters
    ----------
    angle : array_like, any shape, rad

    Returns
    -------
    numpy.ndarray, same shape, rad, in (-pi, pi].
    """
    a = np.asarray(angle, dtype=float)
    # pi - (pi - a mod 2 pi) lands in (-pi, pi] directly, closed at +pi
    return np.pi - np.remainder(np.pi - a, 2.0 * np.pi)


def deg(x: np.ndarray | float) -> np.ndarray:
    """Radians to degrees, for logs and configs only."""
    return np.degrees(np.asarray(x, dtype=float))


def rad(x: np.ndarray | float) -> np.ndarray:
    """Degrees to radians, for reading ``*_deg`` config keys."""
    return np.radians(np.asarray(x, dtype=float))
