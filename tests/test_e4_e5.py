"""Smoke runs of the E4 (moving target) and E5 (rig moved by hand) studies on the rendered PyBullet
scene, shortened further than their [quick] configs, asserting the tracking outcomes."""

from __future__ import annotations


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
    # measured 2.00 px against 72.0 px (0.028x)
    assert m["line_ff"]["rms_tracking_error_px"] < 0.07 * m["line_no_ff"]["rms_tracking_error_px"]
    assert m["line_ff"]["lag_s"] < m["line_no_ff"]["lag_s"]
    assert (tmp_path / "e4" / "traces" / "line_ff.npz").exists()


def test_e5_static_target_recovers_and_a_moving_one_keeps_the_predicted_residual_unless_the_rig_is_estimated(tmp_path):
    config = _shortened("e5_rig_moved", only=["static_no_ff", "line_ff", "line_ff_estimated_rig"])
    summary = run_experiment(config, tmp_path / "e5", progress=False)
    m = summary["metrics"]["static_no_ff"]
    assert summary["status"] == "completed"
    assert m["rig_rotation_deg"] == pytest.approx(35.0, abs=0.5)
    assert m["rig_displacement_m"] == pytest.approx(0.3, abs=0.01)
    # back to the measurement-noise level once the rig stops; measured: 0.09 px RMS, 0.08 mm final
    # ground-truth error
    assert m["rms_late_tracking_error_px"] < 2.0
    assert m["final_gt_position_error_mm"] < 2.0
    assert m["rms_predicted_residual_px"] == pytest.approx(0.0, abs=0.1)
    assert (tmp_path / "e5" / "frames_static_no_ff.npz").exists()
    # a moving target keeps the residual the 35 deg rig error leaves through J_img_hat (full E5:
    # 15.7 px against 15.7 px predicted): the 2 px target is not met with target motion
    line = summary["metrics"]["line_ff"]
    assert line["target_missed"] == 0
    assert 0.7 * line["rms_predicted_residual_px"] < line["rms_late_tracking_error_px"] < 1.5 * line["rms_predicted_residual_px"]
    assert line["recovery_time_s"] is None or line["recovery_time_s"] > 2.0
    assert "peak_rig_estimate_error_deg" not in line
    # with the rig orientation estimated from the end-effector marker and the measured rate carrying
    # the rig's own motion, the residual goes (quick E5: 0.47 px late RMS; the estimate 3.7 deg behind
    # the moving rig at most, 0.04 deg at the end)
    estimated = summary["metrics"]["line_ff_estimated_rig"]
    assert estimated["rms_late_tracking_error_px"] < 0.2 * line["rms_late_tracking_error_px"]
    assert estimated["peak_rig_estimate_error_deg"] < 10.0
    assert estimated["final_rig_estimate_error_deg"] < 0.5
