"""Smoke runs of the E3 and E6 studies' quick configs (exact projected features, a few simulated
seconds on the PyBullet arm) asserting their outcomes, plus their figures from the saved results."""

import json

import numpy as np
import pytest

from experiments import config_path
from stereo6d.experiment import load_config, load_trace, run_experiment
from study_reference import assert_matches_reference

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def e3(tmp_path_factory):
    out = tmp_path_factory.mktemp("e3")
    return out, run_experiment(load_config(config_path("e3_smc"), quick=True), out, progress=False)


@pytest.fixture(scope="module")
def e6(tmp_path_factory):
    out = tmp_path_factory.mktemp("e6")
    return out, run_experiment(load_config(config_path("e6_payload_chattering"), quick=True), out, progress=False)


def test_quick_metrics_stay_within_their_physical_bounds(e3, e6):
    assert_matches_reference(e3[0], "e3_smc")
    assert_matches_reference(e6[0], "e6_payload_chattering")


def test_e3_quick_regulation_converges_exponentially_and_tracks(e3):
    out, summary = e3
    assert summary["status"] == "completed"
    m = summary["metrics"]
    assert m["features"] == "exact"
    reg = m["regulation"]
    assert reg["initial_position_error_px"] > 400 and reg["initial_orientation_error_deg"] > 80
    assert reg["final_position_error_px"] < 1.0 and reg["final_orientation_error_deg"] < 0.2
    # exact features: steady state (mean over the last 0.5 s) below 1 px and 0.1 deg
    assert reg["steady_position_error_px"] < 1.0 and reg["steady_orientation_error_deg"] < 0.1
    assert reg["convergence_rate_per_s"] > 2.4  # measured 4.88 /s
    assert reg["saturated_fraction"] < 0.05
    assert m["tracking"]["rms_tracking_error_px"] < 45.0  # measured 21.8 px
    trace = load_trace(out / "traces" / "regulation.npz")
    assert trace["tau"].shape[1] == 6 and not trace["holding"].any()
    np.testing.assert_allclose(json.loads((out / "summary.json").read_text())["metrics"]["regulation"]["final_position_error_px"],
                               reg["final_position_error_px"])


def test_e6_quick_adaptation_and_chattering(e6):
    _, summary = e6
    assert summary["status"] == "completed"
    m = summary["metrics"]
    # measured: reduction 0.964 (3.6 % of the fixed-parameter error left), ratio 2.5e4
    assert m["payload"]["payload_rms_reduction"] >= 0.9
    assert m["chattering"]["torque_hf_energy_ratio"] >= 1e4
    assert m["chattering"]["adaptive"]["final_position_error_px"] < 2.0


def test_figures_from_saved_results(e3, e6, tmp_path):
    from paper_figures import e3 as fig3
    from paper_figures import e6 as fig6

    files = fig3.make_figures(e3[0], tmp_path) + fig6.make_figures(e6[0], tmp_path)
    names = {f.name for f in files}
    assert {"e3_regulation.png", "e3_tracking.png", "e6_payload.png", "e6_chattering.png"} <= names
    assert all(f.stat().st_size > 1000 for f in files)
