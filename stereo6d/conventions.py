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


#: Half turns [rad]: an angle error within this of +-pi, or a rotation within it of pi, is a half
#: turn, whose two equal ways round are told apart by :func:`angle_error` and
#: :func:`stereo6d.se3.log_so3` by a fixed rule, so that every machine takes the same one. Rounding
#: (1e-16 rad; a few 1e-15 through triangulation and SVD) lies far inside it; a rotation as close to
#: a half turn as this is already equivalent to one within any measurement's resolution.
HALF_TURN_TIE_RAD = 1e-6

#: The rotation axis of a tied half turn points into this direction's half-space (any fixed
#: direction would do; a generic one leaves no common axis on the boundary).
HALF_TURN_AXIS_SIDE = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)


def angle_error(difference: np.ndarray | float) -> np.ndarray:
    """Angle errors wrapped to [-pi, pi), the half turn decided alike on every machine.

    A difference within :data:`HALF_TURN_TIE_RAD` of +-pi is taken as negative (``-|wrapped|``),
    the end that the [-pi, pi) wrap of Corke & Hutchinson's partitioned scheme gives an exact half
    turn: whether rounding leaves it at ``pi - 1e-16`` or ``-pi + 1e-16``, a law driving the error
    to zero turns the same way. Elsewhere it equals :func:`wrap_angle`.

    Parameters
    ----------
    difference : array_like, any shape, rad
        Current minus desired angle.

    Returns
    -------
    numpy.ndarray, same shape, rad, in [-pi, pi) and outside [pi - HALF_TURN_TIE_RAD, pi).
    """
    e = wrap_angle(difference)
    return np.where(np.abs(e) > np.pi - HALF_TURN_TIE_RAD, -np.abs(e), e)


def deg(x: np.ndarray | float) -> np.ndarray:
    """Radians to degrees, for logs and configs only."""
    return np.degrees(np.asarray(x, dtype=float))


def rad(x: np.ndarray | float) -> np.ndarray:
    """Degrees to radians, for reading ``*_deg`` config keys."""
    return np.radians(np.asarray(x, dtype=float))
