"""E2 (experiments/monte_carlo.py): the summary contract of a quick run (general-rotation draw, eight
methods, failure classes, canonical tasks), the 6D-vs-PBVS path comparison, the rendered subset on
the arm, and the figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from experiments.monte_carlo import geodesic_deviation_deg
from stereo6d.diagnosis import FAILURE_CLASSES
from stereo6d.draws import ROTATION_BINS
from stereo6d.experiment import load_config, parse_assignment, run_experiment

CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "e2_monte_carlo.toml"
METHODS = ("6d", "6d-smc", "ibvs", "ibvs-est", "ibvs-mean", "ibvs-partitioned", "2.5d", "pbvs")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2") / "results"
    config = load_config(CONFIG, quick=True, overrides=[parse_assignment("trials.n_trials=5"), parse_assignment("rendered.n_trials=0")])
    run_experiment(config, out, progress=False)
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


def test_quick_summary_contract(quick_run):
    out, summary = quick_run
    m = summary["metrics"]
    assert m["n_trials"] == 5  # --set trials.n_trials=5 took
    assert m["note"].startswith("Smoke run")
    assert set(m["methods"]) == set(METHODS)
    for name, v in m["methods"].items():
        assert 0.0 <= v["success_rate"] <= 1.0
        assert list(v["success_rate_by_rotation_deg"])[:6] == list(ROTATION_BINS)
        assert tuple(v["failures"]) == FAILURE_CLASSES
        # every unsuccessful trial has exactly one class
        assert sum(v["failures"].values()) == round((1.0 - v["success_rate"]) * m["n_trials"]), name
    # the 6D laws and PBVS reach every goal of the smoke run
    for name in ("6d", "6d-smc", "pbvs"):
        assert m["methods"][name]["success_rate"] == 1.0
    assert m["rendered"] == {"n_trials": 0, "methods": {}}  # --set rendered.n_trials=0 took
    half = m["canonical"]["optical_axis_rotation_180"]
    assert set(half) == set(METHODS)
    # the canonical half turn: 6D and the partitioned scheme turn in place, IBVS retreats
    assert half["6d"]["success"] and half["6d"]["depth_excursion_m"] < 1e-3
    assert half["ibvs-partitioned"]["success"] and half["ibvs-partitioned"]["depth_excursion_m"] < 1e-2
    assert half["ibvs"]["depth_excursion_m"] > 0.1
    rows = (out / "trials_ibvs.csv").read_text().splitlines()
    assert rows[0].split(",")[:7] == ["id", "status", "steps", "final_feature_error_px", "final_position_error_m",
                                     "final_rotation_error_deg", "features_left_image"]
    assert "failure" in rows[0] and "rotation_bin" in rows[0] and len(rows) == 6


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
    # (b) with the exact rig PBVS stays on the geodesic; 6D leaves it on a general rotation
    assert s["calibrated"]["geodesic_deviation_max_deg"]["pbvs"] < 1e-3
    general = [r for r in paths["trials"].values() if r["angle_deg"] < 180.0]
    assert general and max(r["calibrated"]["geodesic_deviation_max_deg"]["6d"] for r in general) > 1.0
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
        # measured: equal to 2.1e-7 m at most (1e-5 m excursions), not bit for bit
        assert excursion == pytest.approx(excursions["pbvs"][tid], abs=5e-7), tid
    with np.load(out / "paths.npz") as z:
        tid = next(iter(paths["trials"]))
        assert z[f"{tid}.calibrated.6d.T_b_ee"].shape[1:] == (4, 4)
        assert int(z[f"{tid}.calibrated.n_common"]) <= len(z[f"{tid}.calibrated.t"])


def test_figures_build_from_the_quick_run(quick_run, tmp_path):
    from paper_figures import make_figures
    from paper_figures.e2 import readme_tables

    out, summary = quick_run
    files = make_figures(out, tmp_path)
    stems = {p.stem for p in files}
    assert {"success_rates", "success_by_rotation", "canonical_tasks", "condition_numbers", "outcomes_vs_6d",
            "depth_excursion_vs_rotation", "sixd_vs_pbvs"} <= stems
    if summary["metrics"]["local_minimum_example"] is not None:
        assert "local_minimum" in stems
    assert all(p.stat().st_size > 0 for p in files)
    tables = readme_tables(summary)
    assert "| `ibvs-partitioned` |" in tables and "optical_axis_rotation_180" in tables


#: Short rendered runs: small turns (a plan of about its 0.5 s minimum, :func:`_short_rendered`), no settling time.
SHORT_RENDERED = ["rendered.duration_s=0.3", "rendered.settle_s=0"]


def _short_rendered(config: dict, methods: tuple[str, ...]) -> dict:
    config["rendered"]["trials"] = {**config["rendered"]["trials"], "max_rotation_deg": 20.0, "half_turn_every": 0}
    config["rendered"]["methods"] = {k: config["rendered"]["methods"][k] for k in methods}
    return config


@pytest.mark.sim
def test_rendered_subset_runs_on_the_arm():
    """One rendered trial, the torque-level sliding-mode law and PBVS, 0.5 s: the trial is reachable
    (its start is the inverse kinematics' solution) and the runs end with finite ground-truth errors."""
    from experiments.monte_carlo import rendered_scene, rendered_trial, rendered_trials

    from stereo6d.arm_failures import ARM_FAILURE_CLASSES

    config = load_config(CONFIG, quick=True, overrides=[parse_assignment(a) for a in SHORT_RENDERED + ["rendered.n_trials=1"]])
    _short_rendered(config, ("6d-smc", "pbvs"))
    trials = rendered_trials(config, np.random.default_rng(0))
    assert len(trials) == 1
    sc = rendered_scene()
    np.testing.assert_allclose(sc["arm"].marker_pose(np.array(trials[0]["q_initial"])), trials[0]["T_b_ee_initial"], atol=1e-5)
    out = rendered_trial(config, trials[0], np.random.default_rng(0))
    rows = out["methods"]
    assert set(rows) == {"6d-smc", "pbvs"}
    # the run lasts the sliding-mode law's plan (at least 0.5 s) plus the settling time, at least duration_s
    assert out["duration_s"] == pytest.approx(max(0.3, out["plan_s"])) and out["plan_s"] >= 0.5
    for row in rows.values():
        assert row["status"] == "completed" and np.isfinite(row["final_position_error_m"])
        assert row["failure"] is None if row["success"] else row["failure"] in ARM_FAILURE_CLASSES
        assert row["error_growth_m"] == pytest.approx(row["final_position_error_m"] - row["initial_position_error_m"])
        # a small turn: every joint well inside its speed limit, the 6D law far from beta_s = 90 deg
        assert 0.0 < row["max_joint_speed_ratio"] < 1.0
    assert 0.5 < rows["6d-smc"]["min_abs_cos_beta_s"] <= 1.0 and rows["pbvs"]["min_abs_cos_beta_s"] is None


@pytest.mark.sim
def test_rendered_trials_on_the_processs_reset_plant_equal_runs_on_fresh_plants():
    """Three methods of two rendered trials, short ones, one after the other on the process's plant
    (reset between runs, torque and velocity mixed): each row equals, bit for bit, the run of that
    method alone on a fresh plant."""
    from experiments.monte_carlo import rendered_trial, rendered_trials
    from sim.plant import release_plants

    config = load_config(CONFIG, quick=True, overrides=[parse_assignment(a) for a in SHORT_RENDERED + ["rendered.n_trials=2"]])
    _short_rendered(config, ("6d-smc", "pbvs", "2.5d"))
    trials = rendered_trials(config, np.random.default_rng(0))
    methods = config["rendered"]["methods"]
    try:
        fresh = {}
        for t in trials:
            for name in methods:
                release_plants()
                alone = {**config, "rendered": {**config["rendered"], "methods": {name: methods[name]}}}
                fresh[t["id"], name] = rendered_trial(alone, t, np.random.default_rng(0))["methods"][name]
        release_plants()
        for t in trials:
            rows = rendered_trial(config, t, np.random.default_rng(0))["methods"]
            for name in methods:
                assert rows[name] == fresh[t["id"], name], (t["id"], name)
    finally:
        release_plants()



def test_the_batch_task_gives_the_rows_of_the_trial_task():
    """mc_batch (batched laws stepping the chunk together) equals mc_trial trial by trial."""
    import experiments.monte_carlo as mc
    from experiments import config_path
    from experiments.monte_carlo import mc_batch, mc_trials

    config = load_config(config_path("e2_monte_carlo"), quick=True,
                         overrides=[parse_assignment("controller.max_steps=60"), parse_assignment("trials.n_trials=3")])
    trials = mc_trials(config, np.random.default_rng(0))
    rngs = [np.random.default_rng(i) for i in range(len(trials))]
    batched = mc_batch(config, trials, rngs)
    sc = mc.scene(config)
    diagnosis = mc.DiagnosisSettings(**config["diagnosis"])
    for trial, result in zip(trials, batched):
        for name, m in config["methods"].items():
            ts = mc.parse_trial_set(mc.trial_set_dict(config, trial, name))
            single = mc._run_row(config, sc, ts, mc.run_trial(ts, 0, m["method"]), diagnosis)
            row = result["methods"][name]
            assert (row["status"], row["steps"], row["failure"]) == (single["status"], single["steps"], single["failure"]), name
            for key in ("final_position_error_m", "final_rotation_error_deg", "max_distance_m", "path_length_m"):
                assert row[key] == pytest.approx(single[key], abs=1e-9, nan_ok=True), (name, key)


def test_rendered_metrics_count_the_runs_over_a_speed_limit_and_the_closest_approach_to_the_euler_singularity():
    from experiments.monte_carlo import _rendered_metrics

    config = load_config(CONFIG)

    def row(success, speed, cos_beta):
        return {"status": "completed", "success": success, "success_fixed_thresholds": success, "failure": None if success else "diverged",
                "final_position_error_m": 0.001, "final_rotation_error_deg": 0.5, "error_growth_m": -0.05, "error_growth_deg": -30.0,
                "max_joint_speed_ratio": speed, "min_abs_cos_beta_s": cos_beta}

    records = [{"trial": {"rotation_bin": "0-30"}, "result": {"duration_s": 3.0, "methods": {"6d": row(True, s, c), "pbvs": row(ok, s, None)}}}
               for s, c, ok in ((0.4, 0.9, True), (1.3, 0.2, False), (1.0006, 0.6, True))]
    m = _rendered_metrics(records, config)["methods"]
    assert m["6d"]["n_over_speed_limit"] == 1 and m["6d"]["max_joint_speed_ratio"] == 1.3
    assert m["6d"]["min_abs_cos_beta_s"] == 0.2 and "min_abs_cos_beta_s" not in m["pbvs"]
    assert m["pbvs"]["success_rate"] == pytest.approx(2 / 3) and m["6d"]["failures"]["diverged"] == 0
