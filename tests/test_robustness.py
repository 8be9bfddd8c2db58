"""Tests of stereo6d.robustness: one run's outcome (success, recovery, peaks, marker loss) and cells."""

import math

import numpy as np
import pytest

from stereo6d.errors import ConfigError, ShapeError
from stereo6d.robustness import ERROR, LOST, STOPPED, SuccessCriteria, cells, longest_span, run_outcome
from stereo6d.statistics import wilson_interval

T = np.arange(0.0, 5.0, 0.01)


def test_longest_span_times_runs_of_true_samples():
    mask = np.zeros(T.size, bool)
    assert longest_span(T, mask) == 0.0
    mask[100:130] = True  # 1.00 .. 1.29, recovered at 1.30
    mask[200:260] = True  # 2.00 .. 2.59
    assert longest_span(T, mask) == pytest.approx(0.6)
    mask[450:] = True  # to the end: 4.50 .. 4.99
    mask[200:260] = False
    assert longest_span(T, mask) == pytest.approx(0.49)
    assert longest_span(T, np.ones(T.size, bool)) == pytest.approx(4.99)
    with pytest.raises(ShapeError):
        longest_span(T, mask[:-1])


def errors(t_recover=2.0, final_mm=0.5, final_deg=0.2):
    """A transient from 1 s decaying linearly to its final value at t_recover (later: constant)."""
    dp = np.where(T < 1.0, 1e-4, np.interp(T, [1.0, t_recover], [0.05, 1e-3 * final_mm]))
    dr = np.where(T < 1.0, 1e-4, np.interp(T, [1.0, t_recover], [0.2, np.radians(final_deg)]))
    return dp, dr


def test_a_recovered_run_succeeds_and_its_recovery_is_when_both_errors_stay_below():
    dp, dr = errors()
    out = run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, t_recovered_from=1.5)
    assert out["success"] and out["failure"] is None
    assert out["peak_error_mm"] == pytest.approx(50.0) and out["peak_error_deg"] == pytest.approx(math.degrees(0.2))
    assert out["final_error_mm"] == pytest.approx(0.5)
    # the rotation line crosses 1 deg at 1.93 s, the position line 2 mm at 1.97 s: both are below
    # from the later one on
    t_rot = 1.0 + (0.2 - np.radians(1.0)) / (0.2 - np.radians(0.2))
    t_pos = 1.0 + (0.05 - 0.002) / (0.05 - 0.0005)
    assert t_pos - t_rot > 0.03
    assert out["recovery_s"] == pytest.approx(t_pos - 1.5, abs=0.011)


@pytest.mark.parametrize("final_mm, final_deg", [(2.5, 0.2), (0.5, 1.5)])
def test_an_error_above_either_threshold_at_the_end_fails(final_mm, final_deg):
    dp, dr = errors(final_mm=final_mm, final_deg=final_deg)
    out = run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0)
    assert not out["success"] and out["failure"] == ERROR and out["recovery_s"] == math.inf


def test_markers_lost_longer_than_allowed_fail_even_if_the_errors_recover():
    dp, dr = errors()
    measured = np.ones(T.size, bool)
    measured[150:200] = False  # 0.5 s: allowed
    assert run_outcome(T, dp, dr, measured, 1.0)["success"]
    measured[150:201] = False  # 0.51 s
    out = run_outcome(T, dp, dr, measured, 1.0)
    assert not out["success"] and out["failure"] == LOST and out["longest_lost_s"] == pytest.approx(0.51)
    strict = run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, SuccessCriteria(position_m=1e-4))
    assert strict["failure"] == ERROR
    stopped = run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, completed=False)
    assert stopped["failure"] == STOPPED and stopped["recovery_s"] == math.inf
    with pytest.raises(ConfigError):
        SuccessCriteria(rotation_rad=0.0)
    with pytest.raises(ConfigError):
        run_outcome(T, dp, dr, measured, 6.0)


def test_cells_group_runs_and_take_medians_with_unrecovered_runs_as_infinite():
    runs = [{"variant": "a", "rot": 30, "success": True, "recovery_s": 1.0, "peak_error_mm": 10.0, "failure": None},
            {"variant": "a", "rot": 30, "success": False, "recovery_s": math.inf, "peak_error_mm": 40.0, "failure": LOST},
            {"variant": "a", "rot": 30, "success": True, "recovery_s": 2.0, "peak_error_mm": 20.0, "failure": None},
            {"variant": "b", "rot": 30, "success": False, "recovery_s": None, "peak_error_mm": 5.0, "failure": ERROR},
            {"variant": "b", "rot": 30, "success": True, "recovery_s": 0.5, "peak_error_mm": 7.0, "failure": None}]
    a, b = cells(runs, ("variant", "rot"))
    assert a == {"variant": "a", "rot": 30, "n": 3, "success_rate": pytest.approx(2 / 3),
                 "success_ci95": pytest.approx(list(wilson_interval(2, 3))), "median_recovery_s": 2.0,
                 "peak_error_mm": 40.0, "median_peak_error_mm": 20.0, "n_lost": 1}
    assert b["n"] == 2 and b["median_recovery_s"] == math.inf and b["n_lost"] == 0  # half never recovered
    with pytest.raises(ConfigError, match="lacks"):
        cells(runs, ("variant", "target"))


def ringing(t_inside_from):
    """A decaying 2.5 Hz oscillation about zero, with the position error inside 2 mm only from
    ``t_inside_from`` on, and (by the phase) at the last sample."""
    envelope = np.where(T < t_inside_from, 0.004, 0.001)
    dp = np.abs(envelope * np.cos(2.0 * np.pi * 2.5 * (T - T[-1])))  # at its crest at the last sample ...
    dp[-1] = 1e-4  # ... but the one sample a last-sample rule looks at is inside
    return dp, np.full(T.size, 1e-4)


def test_a_ringing_run_whose_last_sample_is_inside_fails_unless_its_whole_final_window_is():
    # inside from 4.7 s: the final 0.5 s window (from 4.49 s) still holds crests of 4 mm
    dp, dr = ringing(4.7)
    assert dp[-1] < 0.002 and dp[T >= T[-1] - 0.5].max() > 0.002
    out = run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, t_recovered_from=1.5)
    assert not out["success"] and out["failure"] == ERROR and out["recovery_s"] == math.inf
    # inside from 4.3 s, i.e. over the whole final window: succeeds; recovered since the last 4 mm
    # crest (4.19 s) fell below 2 mm, |cos| = 1/2 at 4.19 + 1/15 s
    dp, dr = ringing(4.3)
    out = run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, t_recovered_from=1.5)
    assert out["success"] and out["recovery_s"] == pytest.approx(4.19 + 1.0 / 15.0 - 1.5, abs=0.011)
    # a shorter window takes the first ringing run in; a window longer than the record is refused
    dp, dr = ringing(4.7)
    assert run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, SuccessCriteria(window_s=0.2))["success"]
    with pytest.raises(ConfigError, match="window_s"):
        run_outcome(T, dp, dr, np.ones(T.size, bool), 1.0, SuccessCriteria(window_s=6.0))
    with pytest.raises(ConfigError, match="window_s"):
        SuccessCriteria(window_s=-0.5)
