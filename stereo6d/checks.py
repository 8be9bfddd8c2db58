"""Input validation at the public boundary: array shapes and finiteness, with messages that name the
argument, the expected shape and the one found."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from stereo6d.errors import ShapeError


def as_array(x, name: str, shape: Sequence[int | None]) -> np.ndarray:
    """Return ``x`` as a finite float array of the given shape.

    Parameters
    ----------
    x : array_like
    name : str
        Argument name, used in the error message.
    shape : sequence of int or None
        Expected shape; ``None`` matches any length along that axis.

    Raises
    ------
    ShapeError
        Wrong number of dimensions, wrong length along an axis, or a NaN/inf entry.
    """
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected a numeric array of shape {_fmt(shape)}, got {type(x).__name__}") from exc
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        raise ShapeError(f"{name}: expected shape {_fmt(shape)}, got {a.shape}")
    if not all_finite(a):
        raise ShapeError(f"{name}: expected finite values, got {int(np.sum(~np.isfinite(a)))} NaN/inf entries")
    return a


#: Up to this many entries :func:`all_finite` checks plain floats instead of calling numpy.
_SMALL_ARRAY = 64


def all_finite(a: np.ndarray) -> bool:
    """Whether every entry of the float array ``a`` (any shape) is finite (no NaN, no inf).

    For the few-point arrays of the control loop the check runs on plain floats: numpy's per-call
    overhead on such arrays (``np.isfinite(a).all()``) costs several times more than the check.
    """
    if a.size <= _SMALL_ARRAY:
        return all(map(math.isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())


def as_transform(T, name: str, atol: float = 1e-6) -> np.ndarray:
    """Return ``T`` as a (4, 4) float homogeneous transform, checking its rotation block.

    Raises
    ------
    ShapeError
        Wrong shape, non-finite entries, a last row other than ``[0, 0, 0, 1]``, or a rotation block
        that is not orthonormal with determinant +1 (within ``atol``).
    """
    a = as_array(T, name, (4, 4))
    R = a[:3, :3]
    if not _close(a[3], _LAST_ROW, atol):
        raise ShapeError(f"{name}: expected last row [0, 0, 0, 1], got {a[3].tolist()}")
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20)
    if not _close(R.T @ R, _EYE3, atol) or det < 0:
        raise ShapeError(f"{name}: expected a rotation block (orthonormal, det +1), got det {det:.6g}")
    return a


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def _close(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    # numpy.allclose's test (rtol 1e-5) for finite arrays, without its per-call overhead
    return bool((np.abs(a - b) <= atol + 1e-5 * np.abs(b)).all())


def _fmt(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
