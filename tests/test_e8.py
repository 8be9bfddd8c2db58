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


@pytest.mark.parametrize("quick", [False, True])
def test_config_validates_and_its_trials_pair_the_variants(quick):
    config = load_config(CONFIG, quick=quick)
    validate(config)
    trials = e8.trials(config, np.random.default_rng(0))
    assert len({t["id"] for t in trials}) == len(trials)
    if not quick:
        assert len(trials) >= 200
        moves = [t for t in trials if t["motion"] == "move"]
        assert {t["rig_rotation_deg"] for t in moves} >= {0.0, 150.0} and {t["rig_translation_m"] for t in moves} >= {0.0, 0.5}
        assert {t["kind"] for t in trials} == set(e8.KINDS)
    for variant in e8.VARIANTS:
        rotations = {t["rig_rotation_deg"] for t in trials if t["variant"] == variant and t["kind"] == "move"}
        assert min(rotations) <= 40.0 and max(rotations) >= 100.0
    # both variants and both targets of a draw share its seed; the seeds of different draws differ
    by_group = {}
    for t in trials:
        by_group.setdefault(t["id"].rsplit("-", 2)[0], set()).add(t["draw_seed"])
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
    overrides = [{"scene": {"only": ["move"], "t_rig_s": 0.3, "supersampling": 1},
                  "motions": {"move": {"rig_rotation_deg": [20.0], "duration_s": [0.2], "settle_s": 0.2}},
                  "sweep": {"workers": 1}}]
    config = load_config(CONFIG, quick=True, overrides=overrides)
    summary = run_experiment(config, tmp_path / "e8", progress=False)
    assert summary["status"] == "completed"
    m = summary["metrics"]
    assert m["n_runs"] == 2 and len(m["cells"]) == 2
    for cell in m["cells"]:
        assert set(CELL_CONTRACT) <= set(cell)
        assert cell["n"] == 1 and 0.0 <= cell["success_rate"] <= 1.0 and cell["peak_error_mm"] > 0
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
    assert {"e8_success_maps.png", "e8_recovery_maps.png", "e8_worst_assumed_images.png", "e8_worst_estimated_images.png"} <= names
