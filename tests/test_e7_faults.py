"""E7 (experiments.e7_faults), quick config: every fault case holds as the README fault table
defines, recovers to convergence, never sends a NaN command, and logs its events in the trace and
in summary.json; the figure is built from the saved results."""

from __future__ import annotations

import json

import numpy as np
import pytest

import paper_figures
from experiments import STUDIES, config_path
from experiments.e7_faults import case_names
from stereo6d.experiment import load_config, load_trace, run_experiment
from stereo6d.faults import faults_from_config
from stereo6d.safety import SafetyStatus
from study_reference import assert_matches_reference

#: The interventions each case must show (README fault table), in summary.json's step counts.
EXPECTED_HOLDS = {
    "occlude_point": "HOLD_FEATURES_LOST",
    "lose_all_points": "HOLD_FEATURES_LOST",
    "target_leaves_view": "HOLD_FEATURES_LOST",
    "pixel_outliers": "HOLD_OUTLIER",
    "drop_frames": "HOLD_VISION_TIMEOUT",
    "delay_frames": "HOLD_VISION_TIMEOUT",
    "nan_measurement": "HOLD_NONFINITE_MEASUREMENT",
}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("e7") / "results"
    config = load_config(config_path("e7_faults"), quick=True)
    summary = run_experiment(config, out, progress=False)
    return out, config, summary


def test_quick_metrics_stay_within_their_physical_bounds(results):
    assert_matches_reference(results[0], "e7_faults")


def test_registered():
    assert STUDIES[-1] == "e7_faults"
    assert paper_figures.FIGURES["e7_faults"] == "paper_figures.e7:make_figures"


def test_one_case_per_fault_of_the_readme_table(results):
    _, config, summary = results
    cases = summary["metrics"]["cases"]
    assert list(cases) == case_names(faults_from_config(config["faults"]))
    assert set(cases) == set(EXPECTED_HOLDS) | {"rig_bump", "noise_burst", "saturate_command"}
    assert summary["metrics"]["n_cases"] == 10


def test_every_case_recovers_without_a_nan_command(results):
    out, _, summary = results
    m = summary["metrics"]
    assert summary["status"] == "completed"
    assert m["all_recovered"] is True
    for name, case in m["cases"].items():
        assert case["status"] == "completed" and case["converged"], name
        assert case["final_feature_error_px"] < 0.5, name
        assert case["time_to_converge_after_fault_s"] is not None, name
        trace = load_trace(out / "traces" / f"{name}.npz")
        assert np.all(np.isfinite(trace["command"])), name


def test_each_case_shows_its_defined_intervention(results):
    out, _, summary = results
    cases = summary["metrics"]["cases"]
    for name, status in EXPECTED_HOLDS.items():
        assert cases[name]["interventions"].get(status, 0) > 0, (name, cases[name]["interventions"])
        assert cases[name]["time_held_s"] > 0.0, name
        assert status in {e["safety_status"] for e in cases[name]["safety_events"]}, name
    # a noise burst below the jump gate keeps servoing: no hold
    assert not any(k.startswith("HOLD") for k in cases["noise_burst"]["interventions"])
    assert cases["noise_burst"]["faults"]["counts"]["corrupted_frames"] > 0
    # actuator clipping reaches the plant; the loop never holds for it
    assert cases["saturate_command"]["faults"]["counts"]["saturated_steps"] > 0
    assert cases["saturate_command"]["time_held_s"] == 0.0
    # the bump leaves the pose offset by the knock (the goal is an image), the image re-converges
    assert cases["rig_bump"]["final_position_error_mm"] > 50.0
    assert cases["rig_bump"]["faults"]["events"][0]["event"] == "applied"
    # held steps command exactly zero (velocity-level hold)
    for name in EXPECTED_HOLDS:
        trace = load_trace(out / "traces" / f"{name}.npz")
        held = trace["safety_scale"] == 0.0
        assert np.all(trace["command"][held] == 0.0), name
        assert np.all(trace["safety_status"][held] >= SafetyStatus.HOLD_OUTLIER), name


def test_events_are_in_the_trace_and_in_summary_json(results):
    out, _, summary = results
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["metrics"]["all_recovered"] is True
    for name, case in on_disk["metrics"]["cases"].items():
        events = case["faults"]["events"]
        assert events and events[0]["fault"] == case["faults"]["faults"][0]["kind"], name
        trace = load_trace(out / "traces" / f"{name}.npz")
        assert "safety_status" in trace and f"fault_0_{case['faults']['faults'][0]['kind']}" in trace, name
    # window faults log their start and end
    occl = on_disk["metrics"]["cases"]["occlude_point"]["faults"]["events"]
    assert [(e["event"], round(e["t"], 3)) for e in occl] == [("start", 1.0), ("end", 1.5)]
    assert on_disk["metrics"]["reference"]["interventions"].keys() <= {"VELOCITY_LIMITED"}


def test_figure_from_saved_results(results, tmp_path):
    out, _, _ = results
    files = paper_figures.make_figures(out, tmp_path)
    assert sorted(p.name for p in files) == ["fault_cases.pdf", "fault_cases.png"]
    assert all(p.stat().st_size > 0 for p in files)
