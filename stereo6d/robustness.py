"""Robustness maps: the outcome of one closed-loop run under a disturbance (success, recovery time,
peak error, longest loss of the markers) and the cells that gather many such runs.

A run succeeds when it lasted to its planned end, the ground-truth task errors stayed below the
criteria's position and rotation thresholds at every sample of its final ``window_s`` (a ringing
run is not judged by the phase of its last sample), and the markers were never unmeasured for
longer than ``max_lost_s``. Its recovery time is the time after the disturbance from which both
errors stay below their thresholds to the end (:func:`stereo6d.target_tracking.recovery_time` of
the larger of the two normalised errors), infinite unless they stay below over the whole final
window. Cells give each success rate with its Wilson score interval (:func:`stereo6d.statistics.wilson_interval`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from stereo6d.checks import as_array
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.statistics import wilson_interval
from stereo6d.target_tracking import recovery_time

#: Why a run failed: stopped before its end (the loop's verdict), the markers unmeasured too long, or
#: the task error above a threshold in the final window.
STOPPED, LOST, ERROR = "stopped", "lost", "error"


@dataclass(frozen=True)
class SuccessCriteria:
    """Thresholds of a successful run.

    Attributes
    ----------
    position_m : float, m
    rotation_rad : float, rad
    max_lost_s : float, s
        Longest time the markers may go unmeasured.
    window_s : float, s
        The final window over which both errors must stay below their thresholds.
    """

    position_m: float = 0.002
    rotation_rad: float = math.radians(1.0)
    max_lost_s: float = 0.5
    window_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("position_m", "rotation_rad", "max_lost_s", "window_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"SuccessCriteria.{name}: expected a finite value > 0, got {value}")


def longest_span(t: np.ndarray, mask: np.ndarray) -> float:
    """Longest time [s] over which ``mask`` holds: from the first sample of a run of True samples to
    the first sample after it (to the last sample for a run lasting to the end).

    Parameters
    ----------
    t : (T,) s, increasing
    mask : (T,) bool
    """
    t = as_array(t, "t", (None,))
    mask = np.asarray(mask, bool)
    if mask.shape != t.shape:
        raise ShapeError(f"mask: expected shape {t.shape} like t, got {mask.shape}")
    edges = np.diff(np.concatenate([[False], mask, [False]]).astype(np.int8))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if starts.size == 0:
        return 0.0
    ends = np.minimum(ends, t.size - 1)  # a run to the end stops at the last sample
    return float(np.max(t[ends] - t[starts]))


def run_outcome(t: np.ndarray, position_error_m: np.ndarray, rotation_error_rad: np.ndarray, measured: np.ndarray,
                t_from: float, criteria: SuccessCriteria = SuccessCriteria(), *, t_recovered_from: float | None = None,
                completed: bool = True) -> dict:
    """Outcome of one run from its ground-truth task errors.

    Parameters
    ----------
    t : (T,) s
    position_error_m : (T,) m
    rotation_error_rad : (T,) rad
    measured : (T,) bool
        Whether the markers were measured at each sample (all points in both views).
    t_from : float, s
        Start of the disturbance: peaks are counted from here.
    criteria : SuccessCriteria
    t_recovered_from : float, s, optional
        Recovery is timed from here (default ``t_from``; e.g. the end of a move).
    completed : bool
        Whether the run lasted to its planned end (a run the loop stopped early fails).

    Returns
    -------
    dict
        ``success`` (bool), ``failure`` (None, :data:`STOPPED`, :data:`LOST` or :data:`ERROR`), ``recovery_s`` [s] (inf
        when the errors do not stay below the thresholds over the whole final window, or the run
        stopped), ``peak_error_mm``, ``peak_error_deg`` (from ``t_from`` on), ``final_error_mm``,
        ``final_error_deg``, ``longest_lost_s`` [s].

    Raises
    ------
    ConfigError
        ``t_from`` after the last sample, or the record shorter than the final window.
    """
    t = as_array(t, "t", (None,))
    dp = as_array(position_error_m, "position_error_m", t.shape)
    dr = as_array(rotation_error_rad, "rotation_error_rad", t.shape)
    after = t >= t_from
    if not np.any(after):
        raise ConfigError(f"run_outcome: t_from = {t_from} s is after the last sample ({t[-1]} s)")
    t_window = t[-1] - criteria.window_s
    if t_window < t[0]:
        raise ConfigError(f"run_outcome: the record ({t[-1] - t[0]} s) is shorter than the final window "
                          f"window_s = {criteria.window_s} s")
    lost = longest_span(t, ~np.asarray(measured, bool))
    normalised = np.maximum(dp / criteria.position_m, dr / criteria.rotation_rad)
    inside = bool(np.all(normalised[t >= t_window] < 1.0))  # NaN counts as outside
    failure = None
    if not completed:
        failure = STOPPED
    elif lost > criteria.max_lost_s:
        failure = LOST
    elif not inside:
        failure = ERROR
    recovery = math.inf
    if completed and inside:
        recovery = recovery_time(t, normalised, t_from if t_recovered_from is None else t_recovered_from, 1.0)
    return {
        "success": failure is None,
        "failure": failure,
        "recovery_s": recovery,
        "peak_error_mm": float(1e3 * np.max(dp[after])),
        "peak_error_deg": float(np.degrees(np.max(dr[after]))),
        "final_error_mm": float(1e3 * dp[-1]),
        "final_error_deg": float(np.degrees(dr[-1])),
        "longest_lost_s": lost,
    }


def cells(runs: Sequence[Mapping], keys: Sequence[str]) -> list[dict]:
    """Runs grouped into cells by the values of ``keys``, in the order each cell first appears.

    Parameters
    ----------
    runs : sequence of mapping
        Each with the ``keys`` and the :func:`run_outcome` fields ``success``, ``recovery_s``,
        ``peak_error_mm``.
    keys : sequence of str

    Returns
    -------
    list of dict
        Per cell: the ``keys``, ``n``, ``success_rate``, ``success_ci95`` ([low, high], the
        Wilson 95 % interval of the success rate, :func:`stereo6d.statistics.wilson_interval`), ``median_recovery_s`` (the median over the
        cell's runs, a run that never recovered counting as infinite: inf when half of them or more
        never did), ``peak_error_mm`` (the largest over the runs), ``median_peak_error_mm``,
        ``n_lost`` (runs failed by a loss of the markers).
    """
    groups: dict[tuple, list[Mapping]] = {}
    for r in runs:
        missing = [k for k in keys if k not in r]
        if missing:
            raise ConfigError(f"cells: a run lacks the keys {missing}")
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    out = []
    for values, members in groups.items():
        recovery = np.array([np.inf if r["recovery_s"] is None else float(r["recovery_s"]) for r in members])
        peaks = np.array([float(r["peak_error_mm"]) for r in members])
        successes = sum(bool(r["success"]) for r in members)
        out.append({
            **dict(zip(keys, values)),
            "n": len(members),
            "success_rate": successes / len(members),
            "success_ci95": list(wilson_interval(successes, len(members))),
            "median_recovery_s": float(np.median(recovery)),  # inf when a middle value is
            "peak_error_mm": float(np.max(peaks)),
            "median_peak_error_mm": float(np.median(peaks)),
            "n_lost": int(sum(r.get("failure") == LOST for r in members)),
        })
    return out
