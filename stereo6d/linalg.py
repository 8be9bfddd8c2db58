"""Small products over leading batch axes, written so that one trial and a batch of trials round alike.

A BLAS call may sum a product in a different order for a (6, 6) matrix than for a stack of them; the
batched Monte Carlo (:mod:`stereo6d.batch`) must give the single-trial runner's results to rounding,
and on the trials that sit on a knife edge (a half turn about the optical axis) rounding decides the
path. These sum column by column, in index order, for any batch shape.

:func:`dls_solve` is the damped least-squares inverse of the resolved rate (a twist to joint velocities
through the arm's Jacobian), shared by the simulated arm and the real-arm servo loop.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from stereo6d.errors import ConfigError


def matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A x`` (..., r) for ``A`` (..., r, c) and ``x`` (..., c), summed over the columns in order."""
    out = A[..., 0] * x[..., 0, None]
    for j in range(1, A.shape[-1]):
        out = out + A[..., j] * x[..., j, None]
    return out


def transform(R: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``R P + t`` (..., N, 3) of points ``P`` (..., N, 3) for rotations ``R`` (..., 3, 3) and
    translations ``t`` (..., 3), summed in order (``(R0 x + R1 y) + R2 z``, then ``+ t``)."""
    R = R[..., None, :, :]
    return ((R[..., 0] * P[..., 0, None] + R[..., 1] * P[..., 1, None]) + R[..., 2] * P[..., 2, None]) + t[..., None, :]


def norm3(v: np.ndarray) -> np.ndarray:
    """Euclidean norms (...,) of 3-vectors (..., 3), ``sqrt((x^2 + y^2) + z^2)`` in that order."""
    return np.sqrt((v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]) + v[..., 2] * v[..., 2])


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` (..., 3) of 3-vectors (..., 3) broadcast against each other: numpy.cross's
    arithmetic (``a1 b2 - a2 b1``, ...) without its per-call overhead (~50 us)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def dls_solve(J: np.ndarray, u: np.ndarray, damping: float) -> np.ndarray:
    """Damped least squares ``x = J^T (J J^T + damping^2 I)^-1 u`` for ``J`` (m, n), ``u`` (m,): the
    minimiser of ``|J x - u|^2 + damping^2 |x|^2``, i.e. the least-squares solution of the stacked
    system ``[J; damping I] x = [u; 0]``, which is solved here (QR; full column rank for
    ``damping > 0``)."""
    if not damping > 0:
        raise ConfigError(f"dls_solve: expected damping > 0, got {damping}")
    # one QR solve through OpenCV: in the control loop a sixth cheaper than forming J J^T + damping^2 I
    # and its Cholesky solve, and half the cost of numpy's; no squared condition number either
    J = np.asarray(J, dtype=float)
    D, zeros = _dls_padding(J.shape[1], damping)
    _, x = cv2.solve(np.concatenate([J, D]), np.concatenate([np.asarray(u, dtype=float), zeros])[:, None], flags=cv2.DECOMP_QR)
    return x[:, 0]


@functools.lru_cache(maxsize=8)
def _dls_padding(n: int, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """``damping I`` (n, n) and zeros (n,), the rows :func:`dls_solve` stacks under ``J`` and ``u``."""
    D, zeros = damping * np.eye(n), np.zeros(n)
    D.flags.writeable = zeros.flags.writeable = False
    return D, zeros
