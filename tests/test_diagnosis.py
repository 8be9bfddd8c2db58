"""Tests of stereo6d.diagnosis: each failure class on synthetic traces and on a real run."""

from __future__ import annotations

import numpy as np
import pytest

from stereo6d.diagnosis import (
    FAILURE_CLASSES,
    DiagnosisSettings,
    FailureClass,
    classify_failure,
    count_failures,
)
from stereo6d.errors import ConfigError
from stereo6d.trials import parse_trial_set, run_trial


def _trace(T=100, final_command=1e-6, final_error=5.0, visible=True):
    command = np.outer(np.geomspace(1.0, final_command, T), np.ones(6))
    return {"feature_error_px": np.linspace(50.0, final_error, T), "command": command, "all_visible": np.full(T, visible)}


def test_classes_in_order():
    assert classify_failure("converged", True, **_trace()) is None
    assert classify_failure("max_steps", False, **_trace()) is FailureClass.LOCAL_MINIMUM
    assert classify_failure("max_steps", False, **_trace(final_command=0.5)) is FailureClass.MAX_STEPS
    # at rest but within a pixel: still converging slowly, not a minimum
    assert classify_failure("max_steps", False, **_trace(final_error=0.5)) is FailureClass.MAX_STEPS
    assert classify_failure("diverged", False, **_trace()) is FailureClass.DIVERGED
    assert classify_failure("singular", False, **_trace()) is FailureClass.DIVERGED
    assert classify_failure("features_lost", False, **_trace()) is FailureClass.FEATURES_LOST
    # a point out of an image, or the marker seen from behind, outranks everything else
    t = _trace()
    t["all_visible"][40] = False
    assert classify_failure("max_steps", False, **t) is FailureClass.FEATURES_LOST
    t["feature_error_px"][40] = np.nan  # a point behind a camera
    assert classify_failure("max_steps", False, **t) is FailureClass.FEATURES_LOST
    assert classify_failure("max_steps", False, **_trace(), facing_deg=np.array([10.0, 95.0])) is FailureClass.FEATURES_LOST
    assert classify_failure("max_steps", False, **_trace(), facing_deg=np.array([10.0, 85.0])) is FailureClass.LOCAL_MINIMUM
    # the stop step has no command (NaN row): the last command given counts
    t = _trace()
    t["command"][-1] = np.nan
    assert classify_failure("max_steps", False, **t) is FailureClass.LOCAL_MINIMUM
    # the image error met, the pose not: a minimum away from the goal
    assert classify_failure("converged", False, **_trace()) is FailureClass.LOCAL_MINIMUM
    # the points went behind a camera: the error is NaN from then on, the run lost its features
    t = _trace(visible=False)
    t["feature_error_px"][60:] = np.nan
    assert classify_failure("max_steps", False, **t) is FailureClass.FEATURES_LOST


def test_an_invalid_command_is_a_bug_not_a_control_failure():
    # even with the features lost on the way: the run stopped on a command no law gives
    assert classify_failure("invalid_command", False, **_trace(visible=False)) is FailureClass.INVALID_COMMAND
    assert classify_failure("diverged", False, **_trace()) is FailureClass.DIVERGED


def test_a_run_with_a_nan_command_is_invalid_command():
    from test_ibvs import stereo_set

    from stereo6d.plants import CommandKind
    from stereo6d.runner import ControlOutput

    class NaNLaw:
        command_kind = CommandKind.EE_TWIST

        def initial_state(self, obs, joints):
            return None

        def step(self, state, obs, joints, t, dt):
            return ControlOutput(np.full(6, np.nan), None, {})

    import sys
    import types

    module = types.ModuleType("nan_law_for_diagnosis")
    module.make = lambda ts, trial, plant, options: NaNLaw()
    sys.modules[module.__name__] = module
    try:
        outcome = run_trial(parse_trial_set(stereo_set()), 0, "nan_law_for_diagnosis:make")
    finally:
        del sys.modules[module.__name__]
    assert outcome.row["status"] == "invalid_command" and outcome.row["message"] == "non-finite command (not applied)"


def test_counts_and_settings():
    assert count_failures([None, "local_minimum", FailureClass.DIVERGED, "local_minimum"]) == {
        "local_minimum": 2, "features_lost": 0, "diverged": 1, "max_steps": 0, "invalid_command": 0}
    assert tuple(count_failures([])) == FAILURE_CLASSES
    with pytest.raises(ConfigError, match="command_ratio"):
        DiagnosisSettings(command_ratio=2.0)


def test_the_monocular_half_turn_retreat_is_diverged():
    from test_ibvs import rotation_set

    out = run_trial(parse_trial_set(rotation_set(np.pi)), 0, "ibvs")
    tr = out.result.trace
    c = classify_failure(out.row["status"], out.row["success"], feature_error_px=tr["feature_error_px"], command=tr["command"],
                         all_visible=tr["all_visible"])
    assert c is FailureClass.DIVERGED
