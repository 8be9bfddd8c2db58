"""Tests of stereo6d.trial_suites: the suite file format, the recipes and the shipped suites."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stereo6d import benchmark, se3, trial_suites
from stereo6d.cli import main
from stereo6d.errors import ConfigError
from stereo6d.trials import generate_trials, parse_trial_set, trial_set_to_dict

GROUPS = ("0-30", "30-60")


def small_suite() -> dict:
    """Four eye-to-hand cases, two per 30 deg bin of the rotation to the goal, at the suites' loop
    settings."""
    from test_ibvs import stereo_set

    d = stereo_set()
    d["controller"].update(gain=3.0, dt=0.01, max_steps=1500, feature_tolerance_px=0.005, on_features_lost="continue")
    template = parse_trial_set(d)
    cases = []
    for g, (lo, hi) in zip(GROUPS, ((5.0, 25.0), (35.0, 55.0))):
        ts = generate_trials(template, 2, np.random.default_rng(int(lo)), max_translation_m=0.03, max_rotation_deg=hi, id_prefix=f"g{int(lo)}_")
        for trial in ts.trials:
            angle = math.degrees(float(np.linalg.norm(se3.log_so3(trial.T_initial[:3, :3].T @ trial.T_desired[:3, :3]))))
            one = {**trial_set_to_dict(ts), "trials": [
                {"id": trial.id, "T_b_ee_initial": trial.T_initial.tolist(), "T_b_ee_desired": trial.T_desired.tolist()}]}
            cases.append({"id": trial.id, "group": g, "tags": {"rotation_deg": angle}, "trial_set": one})
    return {"suite": "small", "version": 1, "description": "four test cases", "group_key": "rotation_deg",
            "groups": list(GROUPS), "command": "tests/test_benchmark.py:small_suite", "cases": cases}


@pytest.fixture
def suite_file(tmp_path):
    path = tmp_path / "small_v1.json"
    trial_suites.write_suite(path, small_suite())
    return path


def test_suite_file_round_trip_and_selection(suite_file):
    suite = trial_suites.load_suite(suite_file)
    assert [c["group"] for c in suite["cases"]] == ["0-30", "0-30", "30-60", "30-60"]
    # the text is a function of the content: writing what was read gives the same bytes
    assert trial_suites.suite_text(suite) == suite_file.read_text()
    assert [c["id"] for c in trial_suites.selected_cases(suite, 1)] == [suite["cases"][0]["id"], suite["cases"][2]["id"]]
    assert len(trial_suites.selected_cases(suite, 0)) == 4
    for case in suite["cases"]:
        parse_trial_set(case["trial_set"])  # each case replays alone


def test_malformed_suites_are_refused_by_key(tmp_path):
    good = small_suite()
    for mutate, match in (
        (lambda s: s.pop("group_key"), r"group_key: missing"),
        (lambda s: s["cases"][1].update(id=s["cases"][0]["id"]), "expected unique ids"),
        (lambda s: s["cases"][1].update(group="90-120"), r"expected groups of \['0-30', '30-60'\], found \['90-120'\]"),
        (lambda s: s["cases"][0]["trial_set"].pop("rig"), r"cases\[0\]\.trial_set\.rig"),
    ):
        s = json.loads(json.dumps(good))
        mutate(s)
        with pytest.raises(ConfigError, match=match):
            trial_suites.check_suite(s, "bad.json")
    with pytest.raises(ConfigError, match="expected .* to exist"):
        trial_suites.load_suite(tmp_path / "absent.json")


def test_shipped_suites_are_what_their_recipes_write(tmp_path, capsys):
    assert main(["benchmark", "--write-suites", str(tmp_path)]) == 0
    written = sorted(p.name for p in tmp_path.glob("*.json"))
    recipes = sorted(p.stem + ".json" for p in trial_suites.SUITES_DIR.glob("*_v*.toml"))
    assert written == recipes and written
    for name in written:
        assert (tmp_path / name).read_bytes() == (trial_suites.SUITES_DIR / name).read_bytes(), name
    # every shipped suite is one the benchmark runs
    config = benchmark.benchmark_config("6d")
    assert sorted(s["file"] for s in config["suites"].values()) == written


def test_rig_error_suite_draws_what_it_says():
    suite = trial_suites.load_suite("rig_error_v1.json")
    assert [c["group"] for c in suite["cases"][::5]] == trial_suites.bins([0, 30, 60, 90, 120, 150, 180])
    for case in suite["cases"]:
        ts = parse_trial_set(case["trial_set"])
        lo, hi = map(float, case["group"].split("-"))
        error = math.degrees(se3.rotation_angles(ts.T_b_cl[:3, :3], ts.T_b_cl_nominal[:3, :3]))
        assert lo <= error < hi and error == pytest.approx(case["tags"]["rig_rotation_error_deg"], abs=1e-6)
        start = math.degrees(se3.rotation_angles(ts.trials[0].T_initial[:3, :3], ts.trials[0].T_desired[:3, :3]))
        assert start == pytest.approx(30.0, abs=1e-6)
        assert ts.rig.left == ts.nominal_rig.left and ts.rig.baseline == ts.nominal_rig.baseline
