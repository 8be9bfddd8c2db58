"""E2 (experiments/monte_carlo.py): the 6D-vs-PBVS path comparison of a quick run and its figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from experiments.monte_carlo import geodesic_deviation_deg
from stereo6d.experiment import load_config, run_experiment

CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "e2_monte_carlo.toml"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2") / "results"
    run_experiment(load_config(CONFIG, quick=True), out, progress=False)
    return out, json.loads((out / "summary.json").read_text())


def test_geodesic_deviation_matches_a_dense_search_with_scipy():
    rng = np.random.default_rng(7)
    R0, Rd = Rotation.random(2, random_state=rng).as_matrix()
    path = Rotation.random(50, random_state=rng).as_matrix()
    # oracle: the nearest of 20001 geodesic samples, angles by scipy
    rv = Rotation.from_matrix(R0.T @ Rd).as_rotvec()
    geo = Rotation.from_matrix(R0) * Rotation.from_rotvec(np.linspace(0, 1, 20001)[:, None] * rv)
    oracle = [np.degrees(np.min((geo.inv() * Rotation.from_matrix(R)).magnitude())) for R in path]
    np.testing.assert_allclose(geodesic_deviation_deg(path, R0, Rd), oracle, atol=0.02)
    # on the geodesic: zero; a half turn has two geodesics, the nearer counts
    on = (Rotation.from_matrix(R0) * Rotation.from_rotvec(0.3 * rv)).as_matrix()[None]
    assert geodesic_deviation_deg(on, R0, Rd)[0] < 1e-5
    half = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    back = Rotation.from_rotvec([0, 0, -1.0]).as_matrix()[None]
    assert geodesic_deviation_deg(back, np.eye(3), half)[0] < 1e-5


def test_quick_paths_coincide_in_translation_and_differ_in_rotation(quick_run):
    out, summary = quick_run
    paths = summary["metrics"]["paths"]
    s = paths["summary"]
    assert s["n_trials"] == 2
    # (a) the same centroid step of the same triangulated centroid: equal paths up to rounding
    for cal in ("calibrated", "miscalibrated"):
        assert s[cal]["centroid_max_distance_m"] < 1e-12
        for m in ("6d", "pbvs"):
            assert s[cal]["max_final_position_error_m"][m] < 1e-3
            assert s[cal]["max_final_rotation_error_deg"][m] < 0.1
    # (b) with the exact rig PBVS stays on the geodesic; 6D leaves it on the y tilt past 90 deg
    assert s["calibrated"]["geodesic_deviation_max_deg"]["pbvs"] < 1e-3
    tilts = [r for r in paths["trials"].values() if r["axis"] == "y" and r["angle_deg"] > 90.0]
    assert tilts, "the quick trials should hold a tilt about y past 90 deg"
    assert all(r["calibrated"]["geodesic_deviation_max_deg"]["6d"] > 10.0 for r in tilts)
    # (c) taught goal: no model error matters; metric goal: the moved point biases PBVS by ~1 mm
    model = s["model"]
    for name, goals in model.items():
        assert goals["taught_miscalibrated"]["max_final_position_error_m"] < 1e-4, name
    moved = [n for n in model if n.startswith("point")]
    assert len(moved) == 1
    assert 0.5e-3 < model[moved[0]]["metric_calibrated"]["max_final_position_error_m"] < 2e-3
    for n in model:
        if n.startswith(("scale", "x spacing")):
            assert model[n]["metric_calibrated"]["max_final_position_error_m"] < 1e-4, n
    assert model["true"]["metric_miscalibrated"]["max_final_position_error_m"] > 1e-2
    # hence the sweep's depth excursions of 6D and PBVS agree trial by trial (what the finding states)
    excursions = {m: {r["id"]: float(r["depth_excursion_m"]) for r in csv.DictReader((out / f"trials_{m}.csv").open())}
                  for m in ("6d", "pbvs")}
    assert excursions["6d"].keys() == excursions["pbvs"].keys() and len(excursions["6d"]) == summary["metrics"]["n_trials"]
    for tid, excursion in excursions["6d"].items():
        assert excursion == pytest.approx(excursions["pbvs"][tid], abs=5e-7), tid  # measured: 2.4e-7 m apart at most
    with np.load(out / "paths.npz") as z:
        tid = next(iter(paths["trials"]))
        assert z[f"{tid}.calibrated.6d.T_b_ee"].shape[1:] == (4, 4)
        assert int(z[f"{tid}.calibrated.n_common"]) <= len(z[f"{tid}.calibrated.t"])


def test_figures_build_from_the_quick_run(quick_run, tmp_path):
    from paper_figures import make_figures

    out, _ = quick_run
    files = make_figures(out, tmp_path)
    stems = {p.stem for p in files}
    assert {"success_rates", "condition_numbers", "outcomes_vs_6d", "depth_excursion_vs_rotation", "sixd_vs_pbvs"} <= stems
    assert all(p.stat().st_size > 0 for p in files)
