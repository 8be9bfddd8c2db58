"""Smoke runs of the E4 (moving target) and E5 (rig moved by hand) studies on the rendered PyBullet
scene, shortened further than their [quick] configs, asserting the tracking outcomes."""

from __future__ import annotations

import math

import pytest

from stereo6d.experiment import load_config, run_experiment

pytestmark = pytest.mark.sim


def _shortened(name, **scene):
    overrides = [{"scene": scene}]
    return load_config(f"experiments/configs/{name}.toml", quick=True, overrides=overrides)


def test_e4_feedforward_cuts_the_line_tracking_error(tmp_path):
    config = _shortened("e4_moving_target", only=["line_ff", "line_no_ff"])
    summary = run_experiment(config, tmp_path / "e4", progress=False)
    m = summary["metrics"]
    assert summary["status"] == "completed"
    assert m["line_ff"]["rms_tracking_error_px"] < 0.5 * m["line_no_ff"]["rms_tracking_error_px"]
    assert m["line_ff"]["lag_s"] < m["line_no_ff"]["lag_s"]
    assert (tmp_path / "e4" / "traces" / "line_ff.npz").exists()


def test_e5_recovers_after_the_rig_move_and_saves_frames(tmp_path):
    config = _shortened("e5_rig_moved", only=["static_no_ff"])
    summary = run_experiment(config, tmp_path / "e5", progress=False)
    m = summary["metrics"]["static_no_ff"]
    assert summary["status"] == "completed"
    assert m["rig_rotation_deg"] == pytest.approx(35.0, abs=0.5)
    assert math.isfinite(m["recovery_time_s"]) and m["recovery_time_s"] < 2.0
    assert (tmp_path / "e5" / "frames_static_no_ff.npz").exists()
