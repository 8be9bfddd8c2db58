"""E8 (robustness map): the config and its trials, the drawn motions at the grid's extremes, and a
shortened run through the sweep engine whose summary follows the ``metrics.cells`` contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import e8_robustness as e8
from paper_figures import make_figures
from stereo6d.experiment import load_config, run_experiment, validate

CONFIG = "experiments/configs/e8_robustness.toml"

#: The summary contract of issue 17 (extended, never renamed).
CELL_CONTRACT = ("variant", "rig_rotation_deg", "rig_translation_m", "duration_s", "target", "n", "success_rate",
                 "median_recovery_s", "peak_error_mm")
#: ... and of issue 26.
CELL_STATISTICS = ("success_ci95", "median_peak_error_mm", "n_lost")


@pytest.mark.parametrize("quick", [False, True])
def test_config_validates_and_its_trials_pair_the_variants(quick):
    config = load_config(CONFIG, quick=quick)
    validate(config)
    trials = e8.trials(config, np.random.default_rng(0))
    assert len({t["id"] for t in trials}) == len(trials)
    assert {t["variant"] for t in trials} == set(e8.VARIANTS) == {"assumed", "assumed-measured", "estimated"}
    if not quick:
        assert len(trials) >= 400
        moves = [t for t in trials if t["motion"] == "move"]
        assert {t["rig_rotation_deg"] for t in moves} >= {0.0, 150.0} and {t["rig_translation_m"] for t in moves} >= {0.0, 0.5}
        assert {t["kind"] for t in trials} == set(e8.KINDS)
        # at least 3 seeds per cell wherever a seed draws something (a zoom, or no rotation and no
        # translation, draws nothing: one run)
        per_cell = {}
        for t in trials:
            per_cell.setdefault(tuple(t[k] for k in e8.CELL_KEYS), set()).add(t["seed"])
        for cell, seeds in per_cell.items():
            draws_nothing = cell[2] == "zoom" or (cell[3] == 0.0 and cell[4] == 0.0)
            assert len(seeds) == (1 if draws_nothing else 3), cell
    for variant in e8.VARIANTS:
        # plain moves on both sides of the bound, in the quick study too
        rotations = {t["rig_rotation_deg"] for t in trials if t["variant"] == variant and t["motion"] == "move"}
        assert min(rotations) <= 40.0 and max(rotations) >= 100.0
    # all variants and both targets of a draw share its seed; the seeds of different draws differ
    by_group = {}
    for t in trials:
        by_group.setdefault(t["id"].removesuffix(f"-{t['target']}-{t['variant']}"), set()).add(t["draw_seed"])
    assert all(len(s) == 1 for s in by_group.values())
    assert len({next(iter(s)) for s in by_group.values()}) == len(by_group)


@pytest.mark.parametrize("motion, rotation, translation, target", [
    ("move", 150.0, 0.5, "line"), ("move", 0.0, 0.5, "static"), ("right_camera", 15.0, 0.0, "static")])
def test_the_largest_motions_are_drawn_with_the_workspace_in_view(motion, rotation, translation, target):
    from sim.rig_motion import RigSchedule

    config = load_config(CONFIG)
    trial = next(t for t in e8.trials(config, np.random.default_rng(0)) if t["motion"] == motion and t["target"] == target
                 and t["rig_rotation_deg"] == rotation and t["rig_translation_m"] == translation)
    scene = e8._scene(config, trial)
    assert scene["t_end"] == pytest.approx(config["scene"]["t_rig_s"] + trial["duration_s"] + 1.5)
    if motion == "move":
        schedule = scene["rig_motion"]
        assert isinstance(schedule, RigSchedule)
        move = schedule.moves[0]
        assert np.degrees(np.linalg.norm(move.rotvec_b)) == pytest.approx(rotation)
        assert np.linalg.norm(move.translation_b) == pytest.approx(translation)
    else:
        assert np.degrees(np.linalg.norm(scene["drawn"]["rotvec_cl"])) == pytest.approx(rotation)
    # same study seed, same draw
    np.testing.assert_array_equal(json.dumps(e8._scene(config, trial)["drawn"]), json.dumps(scene["drawn"]))


@pytest.mark.sim
def test_a_shortened_study_through_the_sweep_follows_the_cells_contract(tmp_path):
    # one sample per pixel: the contract, not the accuracy, is under test here
    overrides = [{"scene": {"only": ["move"], "t_rig_s": 0.3, "supersampling": 1}, "success": {"window_s": 0.2},
                  "motions": {"move": {"rig_rotation_deg": [20.0], "duration_s": [0.2], "settle_s": 0.2}},
                  "sweep": {"workers": 1}}]
    config = load_config(CONFIG, quick=True, overrides=overrides)
    summary = run_experiment(config, tmp_path / "e8", progress=False)
    assert summary["status"] == "completed"
    m = summary["metrics"]
    assert m["n_runs"] == 3 and len(m["cells"]) == 3
    for cell in m["cells"]:
        assert set(CELL_CONTRACT) <= set(cell) and set(CELL_STATISTICS) <= set(cell)
        assert cell["n"] == 1 and 0.0 <= cell["success_rate"] <= 1.0 and cell["peak_error_mm"] > 0
        low, high = cell["success_ci95"]
        assert 0.0 <= low <= cell["success_rate"] <= high <= 1.0
    assert {c["variant"] for c in m["cells"]} == set(e8.VARIANTS)
    records = json.loads((tmp_path / "e8" / "results.json").read_text())
    for r in records:
        assert r["result"]["status"] == "completed" and r["result"]["t_end_s"] == pytest.approx(0.7, abs=0.005)
        assert r["result"]["rig_rotation_done_deg"] == pytest.approx(20.0, abs=1e-6)
    # the worst run of each variant, re-run for its trace, is the same run (same config, same seed)
    for variant, worst in m["worst"].items():
        assert worst["rerun_peak_error_mm"] == worst["peak_error_mm"]
        assert (tmp_path / "e8" / "traces" / f"worst_{variant}.npz").exists()
    names = {p.name for p in make_figures(tmp_path / "e8")}
    assert {"e8_success_maps.png", "e8_recovery_maps.png"} | {f"e8_worst_{v}_images.png" for v in e8.VARIANTS} <= names


def test_the_variants_run_the_paper_law_and_the_measured_rate_on_the_nominal_rig():
    from stereo6d.control.sliding_mode import RateSource, RigRotation

    config = load_config(CONFIG)
    gains = {v: e8.controller_gains(config, v) for v in e8.VARIANTS}
    assert (gains["assumed"].rate_source, gains["assumed"].rig_rotation) == (RateSource.MODEL, RigRotation.ASSUMED)
    assert (gains["assumed-measured"].rate_source, gains["assumed-measured"].rig_rotation) == (RateSource.MEASURED,
                                                                                             RigRotation.ASSUMED)
    assert gains["estimated"].rig_rotation is RigRotation.ESTIMATED


def test_the_final_window_must_lie_after_the_motion():
    from stereo6d.errors import ConfigError

    config = load_config(CONFIG, overrides=[{"success": {"window_s": 2.0}}])
    with pytest.raises(ConfigError, match="success.window_s"):
        validate(config)


def test_the_bound_counts_plain_moves_only():
    def run(motion, rotation, success, variant="assumed"):
        return {"variant": variant, "motion": motion, "kind": "move", "rig_rotation_deg": rotation, "success": success}

    runs = [run("move", 0.0, True), run("move", 40.0, False), run("move", 120.0, False),
            run("durations", 40.0, True), run("durations", 120.0, True), run("move", 40.0, True, "estimated")]
    bound = e8.bound_rates(runs)
    assert bound["assumed"]["n_below"] == 2 and bound["assumed"]["success_rate_below_90_deg"] == 0.5
    assert bound["assumed"]["n_above"] == 1 and bound["assumed"]["success_rate_above_90_deg"] == 0.0
    low, high = bound["assumed"]["success_ci95_below_90_deg"]
    assert 0.0 < low < 0.5 < high < 1.0
    assert bound["estimated"]["n_below"] == 1 and bound["estimated"]["n_above"] == 0
    assert bound["estimated"]["success_rate_above_90_deg"] is None and bound["assumed-measured"]["n_below"] == 0


def test_map_cells_are_labelled_with_their_interval_and_number_of_runs():
    from paper_figures.e8 import cell_text

    cell = {"success_rate": 1.0, "success_ci95": [0.4385, 1.0], "n": 3, "median_recovery_s": None}
    assert cell_text(cell, "success_rate", "{:.2f}") == "1.00\n[0.44, 1.00]\nn=3"
    assert cell_text(cell, "median_recovery_s", "{:.1f}") == "-\nn=3"
    assert cell_text(None, "success_rate", "{:.2f}") == ""
