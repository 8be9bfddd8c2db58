"""Metrics of closed-loop traces that several studies use: error norms, convergence rates, RMS
errors, recovery and convergence times, torque chattering. Pure functions of arrays (and of the
runner's traces, :class:`stereo6d.runner.RunResult`); a study's summary is built from them.
"""

from __future__ import annotations

import numpy as np


def time_to_converge(t: np.ndarray, err: np.ndarray, t_from: float, tol: float) -> float | None:
    """Time [s] after ``t_from`` from which ``err`` (T,) [px] stays below ``tol`` to the end (0 when it
    already does at ``t_from``); None when it is not below at the end. NaN (unmeasured) counts as
    above. It differs from :func:`stereo6d.target_tracking.recovery_time` in two ways: None (not
    inf) when the last sample is above, and samples before ``t_from`` count too (the first sample
    after the last excursion may lie after ``t_from``).

    Parameters
    ----------
    t : (T,) s
    err : (T,) px
    t_from : float, s
    tol : float, px
    """
    above = ~(err < tol)
    if above[-1]:
        return None
    last = np.flatnonzero(above)
    t_ok = t[last[-1] + 1] if len(last) else t[0]
    return max(0.0, float(t_ok) - t_from)
