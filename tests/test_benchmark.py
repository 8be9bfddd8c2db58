"""Tests of stereo6d.benchmark and ``stereo6d benchmark``: suites, failure classes, the comparison
table, and an external method (the example plugin, found through its entry point) benchmarked."""

from __future__ import annotations

import csv
import json
import math
import textwrap

import numpy as np
import pytest

from stereo6d import benchmark, se3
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
            "command": "tests/test_benchmark.py:small_suite", "cases": cases}


@pytest.fixture
def suite_file(tmp_path):
    path = tmp_path / "small_v1.json"
    benchmark.write_suite(path, small_suite())
    return path


def test_suite_file_round_trip_and_selection(suite_file):
    suite = benchmark.load_suite(suite_file)
    assert [c["group"] for c in suite["cases"]] == ["0-30", "0-30", "30-60", "30-60"]
    # the text is a function of the content: writing what was read gives the same bytes
    assert benchmark.suite_text(suite) == suite_file.read_text()
    assert [c["id"] for c in benchmark.selected_cases(suite, 1)] == [suite["cases"][0]["id"], suite["cases"][2]["id"]]
    assert len(benchmark.selected_cases(suite, 0)) == 4
    for case in suite["cases"]:
        parse_trial_set(case["trial_set"])  # each case replays alone


def test_malformed_suites_are_refused_by_key(tmp_path):
    good = small_suite()
    for mutate, match in (
        (lambda s: s.pop("group_key"), r"group_key: missing"),
        (lambda s: s["cases"][1].update(id=s["cases"][0]["id"]), "expected unique ids"),
        (lambda s: s["cases"][0]["trial_set"].pop("rig"), r"cases\[0\]\.trial_set\.rig"),
    ):
        s = json.loads(json.dumps(good))
        mutate(s)
        with pytest.raises(ConfigError, match=match):
            benchmark.check_suite(s, "bad.json")
    with pytest.raises(ConfigError, match="expected .* to exist"):
        benchmark.load_suite(tmp_path / "absent.json")


@pytest.fixture
def laws(monkeypatch, tmp_path):
    """Controllers of known failure: one that never moves, one that pushes the marker away, one that
    raises after a few steps."""
    (tmp_path / "bad_laws.py").write_text(textwrap.dedent("""
        import numpy as np
        from stereo6d.plants import CommandKind
        from stereo6d.runner import ControlOutput

        class Law:
            command_kind = CommandKind.EE_TWIST
            def __init__(self, command, fail_at=None):
                self.command, self.fail_at = np.asarray(command, float), fail_at
            def initial_state(self, obs, joints):
                return 0
            def step(self, k, obs, joints, t, dt):
                if self.fail_at is not None and k >= self.fail_at:
                    raise RuntimeError("numerical trouble")
                return ControlOutput(self.command, k + 1, {})

        def still(trial_set, trial, plant, options):
            return Law(np.zeros(6))

        def away(trial_set, trial, plant, options):
            return Law([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])

        def crash(trial_set, trial, plant, options):
            return Law(np.zeros(6), fail_at=3)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))


def test_failure_classes_and_error_rows(laws, suite_file, tmp_path):
    from stereo6d.experiment import parse_assignment, run_experiment

    rows = {}
    for method in ("bad_laws:still", "bad_laws:away", "bad_laws:crash"):
        config = benchmark.benchmark_config(method, baselines=["6d"], quick=True,
                                            overrides=[parse_assignment(f'suites.e2.file="{suite_file}"')])
        out = tmp_path / method.replace(":", "_")
        summary = run_experiment(config, out, progress=False)
        assert summary["status"] == "completed"
        rows[method] = summary["metrics"]["suites"]["e2"]["methods"][method]
        assert summary["metrics"]["suites"]["e2"]["methods"]["6d"]["success_rate"] == 1.0
    assert rows["bad_laws:still"]["failures"]["local_minimum"] == 2 and rows["bad_laws:still"]["success_rate"] == 0.0
    assert rows["bad_laws:away"]["failures"]["diverged"] + rows["bad_laws:away"]["failures"]["features_lost"] == 2
    assert rows["bad_laws:crash"]["failures"]["error"] == 2
    crash_rows = list(csv.DictReader((tmp_path / "bad_laws_crash" / "trials_e2_bad_laws_crash.csv").open()))
    assert crash_rows[0]["message"] == "RuntimeError: numerical trouble" and crash_rows[0]["status"] == "error"


def test_benchmark_command_with_the_example_plugin(monkeypatch, tmp_path, capsys, suite_file):
    from test_plugins import register_example

    register_example(monkeypatch, tmp_path)
    out = tmp_path / "bench"
    code = main(["benchmark", "--method", "points-dls", "--quick", "--out", str(out), "--baselines", "6d", "ibvs",
                 "--set", f'suites.e2.file="{suite_file}"', "--no-progress"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads((out / "summary.json").read_text())
    methods = summary["metrics"]["suites"]["e2"]["methods"]
    assert list(methods) == ["points-dls", "6d", "ibvs"]
    assert methods["points-dls"]["kind"] == "entry point" and methods["6d"]["kind"] == "built-in"
    assert methods["points-dls"]["success_rate_by_rotation_deg"] == {"0-30": 1.0, "30-60": 1.0}
    assert methods["points-dls"]["n"] == 2 and methods["points-dls"]["median_time_to_converge_s"] > 0
    table = (out / "benchmark.md").read_text()
    assert captured.out == table and "| **points-dls** | entry point | per trial | 100% | 100% | 100% |" in table
    rows = list(csv.DictReader((out / "benchmark.csv").open()))
    assert [r["method"] for r in rows] == ["points-dls", "6d", "ibvs"]
    assert rows[0]["factory"] == "points-dls" and rows[0]["success_0-30"] == "1.0" and rows[0]["failures_local_minimum"] == "0"
    for stem in ("e2_success_by_group", "e2_failures", "e2_time_to_converge"):
        assert (out / "figures" / f"{stem}.png").stat().st_size > 1000


def test_benchmark_command_refuses_bad_methods_cleanly(laws, tmp_path, capsys, suite_file):
    suite = ["--set", f'suites.e2.file="{suite_file}"']
    for argv, message in (
        (["--method", "nonexistent"], "method 'nonexistent' is unknown"),
        (["--method", "bad_laws:absent"], "has no attribute 'absent'"),
        (["--method", "6d", "--baselines", "7d"], "baselines: expected keys of the built-in table"),
        ([], "expected --method NAME"),
    ):
        out = tmp_path / "o"
        assert main(["benchmark", *argv, "--quick", "--out", str(out), *suite]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not out.exists()
