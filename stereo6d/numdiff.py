"""Central finite differences, the one shared helper every analytic Jacobian is checked against.

For functions of a pose, perturb along twists (``T <- exp(delta) T`` or ``T <- T exp(delta)``), never
along matrix entries.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from stereo6d import se3


def numjac(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Jacobian (M, N) of ``f: R^N -> R^M`` at ``x`` (N,) by central differences of step ``eps``."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = eps
        cols.append((np.asarray(f(x + dx), float).ravel() - np.asarray(f(x - dx), float).ravel()) / (2 * eps))
    return np.column_stack(cols)


def numjac_pose(
    f: Callable[[np.ndarray], np.ndarray], T_a_b: np.ndarray, eps: float = 1e-6, *, side: str = "world"
) -> np.ndarray:
    """Jacobian (M, 6) of a function of a pose ``T_a_b`` (4, 4) with respect to a twist ``(v, w)``.

    Parameters
    ----------
    side : {"world", "body", "mixed"}
        ``"world"``: ``T <- exp(delta) T``, a twist expressed in frame a (spatial).
        ``"body"``: ``T <- T exp(delta)``, a twist expressed in frame b.
        ``"mixed"``: ``p <- p + dv``, ``R <- exp(dw) R``: the velocity of b's origin and the angular
        velocity, both expressed in frame a (the convention of the end-effector twist commands).
    """
    def perturbed(delta: np.ndarray) -> np.ndarray:
        if side == "world":
            return se3.exp_twist(delta) @ T_a_b
        if side == "body":
            return T_a_b @ se3.exp_twist(delta)
        if side == "mixed":
            return se3.make_T(se3.exp_so3(delta[3:]) @ T_a_b[:3, :3], T_a_b[:3, 3] + delta[:3])
        raise ValueError(f"numjac_pose: side must be 'world', 'body' or 'mixed', got {side!r}")

    return numjac(lambda d: f(perturbed(d)), np.zeros(6), eps)
