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
            "groups": list(GROUPS), "command": "tests/test_benchmark.py:small_suite", "cases": cases}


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
        (lambda s: s["cases"][1].update(group="90-120"), r"expected groups of \['0-30', '30-60'\], found \['90-120'\]"),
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
    from stereo6d.experiment import run_experiment

    rows = {}
    for method in ("bad_laws:still", "bad_laws:away", "bad_laws:crash"):
        config = benchmark.benchmark_config(method, baselines=[], suites=[str(suite_file)])
        out = tmp_path / method.replace(":", "_")
        summary = run_experiment(config, out, progress=False)
        assert summary["status"] == "completed"
        assert list(summary["metrics"]["suites"]["small_v1"]["methods"]) == [method]
        rows[method] = summary["metrics"]["suites"]["small_v1"]["methods"][method]
    assert rows["bad_laws:still"]["failures"]["local_minimum"] == 4 and rows["bad_laws:still"]["success_rate"] == 0.0
    assert rows["bad_laws:away"]["failures"]["diverged"] + rows["bad_laws:away"]["failures"]["features_lost"] == 4
    assert rows["bad_laws:crash"]["failures"]["error"] == 4
    crash_rows = list(csv.DictReader((tmp_path / "bad_laws_crash" / "trials_small_v1_bad_laws_crash.csv").open()))
    assert crash_rows[0]["message"] == "RuntimeError: numerical trouble" and crash_rows[0]["status"] == "error"


def test_benchmark_quick_on_the_example_plugin(monkeypatch, tmp_path):
    """``stereo6d benchmark --quick`` in its own process on the example plugin, found as an installed
    distribution's ``stereo6d.methods`` entry point, beside a built-in method, on the shipped suites."""
    import os
    import subprocess
    import sys

    from test_plugins import EXAMPLE, register_example

    register_example(monkeypatch, tmp_path)  # writes the .dist-info; the child gets the path
    out = tmp_path / "bench"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), str(EXAMPLE)]), "MPLBACKEND": "Agg"}
    # two of the suites (the third, rig_error, runs the same code on other trial sets)
    proc = subprocess.run([sys.executable, "-m", "stereo6d.cli", "benchmark", "--method", "points-dls", "--quick",
                           "--baselines", "6d", "--suites", "e2", "canonical", "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["quick"] and list(summary["metrics"]["suites"]) == ["e2", "canonical"]
    for name, s in summary["metrics"]["suites"].items():
        suite = benchmark.load_suite(s["file"])
        groups = suite["groups"]
        assert list(s["methods"]) == ["points-dls", "6d"]
        mine = s["methods"]["points-dls"]
        assert mine["kind"] == "entry point" and mine["factory"] == "points-dls" and mine["runs"] == "per trial"
        assert mine["n"] == s["n_cases"] == len(groups)  # one case per group
        assert list(mine[f"success_rate_by_{s['group_key']}"]) == groups
        assert sum(mine["failures"].values()) == round(mine["n"] * (1 - mine["success_rate"]))
        assert (out / benchmark.trials_csv_name(name, "points-dls")).exists()
    table = (out / "benchmark.md").read_text()
    assert proc.stdout == table and "| **points-dls** | entry point | per trial |" in table
    rows = list(csv.DictReader((out / "benchmark.csv").open()))
    assert [r["method"] for r in rows][:2] == ["points-dls", "6d"]
    for stem in ("success_by_group", "failures", "time_to_converge"):
        assert all((out / "figures" / f"{suite}_{stem}.png").stat().st_size > 1000 for suite in summary["metrics"]["suites"])


def test_benchmark_command_refuses_bad_methods_cleanly(laws, tmp_path, capsys, suite_file):
    suite = ["--suites", str(suite_file)]
    for argv, message in (
        (["--method", "nonexistent"], "method 'nonexistent' is unknown"),
        (["--method", "bad_laws:absent"], "has no attribute 'absent'"),
        (["--method", "6d", "--baselines", "7d"], "baselines: expected keys of the built-in table"),
        (["--method", "6d", "--suites", "e3"], "or .json suite files, found 'e3'"),
        (["--method", "6d", "--suites", "absent.json"], "absent.json to exist"),
        (["--method", "bad_laws:still", "--option", "x"], "--set 'x': expected KEY=VALUE"),
        ([], "expected --method NAME"),
    ):
        out = tmp_path / "o"
        assert main(["benchmark", *argv, "--quick", "--out", str(out), *([] if "--suites" in argv else suite)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not out.exists()


def test_shipped_suites_are_what_their_recipes_write(tmp_path, capsys):
    assert main(["benchmark", "--write-suites", str(tmp_path)]) == 0
    written = sorted(p.name for p in tmp_path.glob("*.json"))
    recipes = sorted(p.stem + ".json" for p in benchmark.SUITES_DIR.glob("*_v*.toml"))
    assert written == recipes and written
    for name in written:
        assert (tmp_path / name).read_bytes() == (benchmark.SUITES_DIR / name).read_bytes(), name
    # every shipped suite is one the benchmark runs
    config = benchmark.benchmark_config("6d")
    assert sorted(s["file"] for s in config["suites"].values()) == written


def test_list_shows_builtin_and_installed_methods_and_the_suites(monkeypatch, tmp_path, capsys):
    from test_plugins import register_example

    register_example(monkeypatch, tmp_path)
    assert main(["benchmark", "--list"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed["methods"]["points-dls"] == {"kind": "entry point", "factory": "stereo6d_points_dls:make_controller"}
    assert listed["methods"]["6d"]["kind"] == "built-in"
    assert listed["suites"]["e2"]["n_cases"] == 120 and listed["suites"]["e2"]["groups"][0] == "0-30"


def test_rig_error_suite_draws_what_it_says():
    suite = benchmark.load_suite("rig_error_v1.json")
    assert [c["group"] for c in suite["cases"][::5]] == benchmark.bins([0, 30, 60, 90, 120, 150, 180])
    for case in suite["cases"]:
        ts = parse_trial_set(case["trial_set"])
        lo, hi = map(float, case["group"].split("-"))
        error = math.degrees(se3.rotation_angles(ts.T_b_cl[:3, :3], ts.T_b_cl_nominal[:3, :3]))
        assert lo <= error < hi and error == pytest.approx(case["tags"]["rig_rotation_error_deg"], abs=1e-6)
        start = math.degrees(se3.rotation_angles(ts.trials[0].T_initial[:3, :3], ts.trials[0].T_desired[:3, :3]))
        assert start == pytest.approx(30.0, abs=1e-6)
        assert ts.rig.left == ts.nominal_rig.left and ts.rig.baseline == ts.nominal_rig.baseline


@pytest.mark.sim
@pytest.mark.slow
def test_benchmark_rendered_subset_runs_the_external_method_on_the_arm(monkeypatch, tmp_path, capsys):
    """``--rendered``: E2's rendered subset on the PyBullet arm with the example plugin at velocity
    level beside 6D; one trial."""
    from test_plugins import register_example

    register_example(monkeypatch, tmp_path)
    out = tmp_path / "bench"
    assert main(["benchmark", "--method", "points-dls", "--quick", "--rendered", "--baselines", "6d", "--suites", "canonical",
                 "--set", "rendered.n_trials=1", "--out", str(out), "--no-progress"]) == 0
    r = json.loads((out / "summary.json").read_text())["metrics"]["rendered"]
    assert r["n_trials"] == 1 and list(r["methods"]) == ["points-dls", "6d"]
    mine = r["methods"]["points-dls"]
    assert mine["kind"] == "entry point" and mine["level"] == "velocity (EE twist)" and mine["statuses"] == {"completed": 1}
    # a rendered run ends within millimetres of the goal (E2's success thresholds: 5 mm, 1 deg)
    assert mine["success_rate"] == 1.0 and mine["median_final_position_error_m"] < 0.005
    assert "### rendered" in capsys.readouterr().out
    assert [row["suite"] for row in csv.DictReader((out / "benchmark.csv").open())][-2:] == ["rendered", "rendered"]
