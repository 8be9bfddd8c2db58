"""Tests of stereo6d.benchmark and ``stereo6d benchmark``: failure classes, the comparison table, and
an external method (the example plugin, found through its entry point) benchmarked."""

from __future__ import annotations

import csv
import json
import textwrap

import pytest

from stereo6d import benchmark, trial_suites
from stereo6d.cli import main
from test_trial_suites import suite_file  # noqa: F401 (the fixture of a small suite file)

#: In this process: the default, a worker process per CPU, spawns interpreters (tested apart).
SERIAL = ("--workers", "1")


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

        def camera(trial_set, trial, plant, options):
            law = Law(np.zeros(6))
            law.command_kind = CommandKind.CAMERA_TWIST
            return law

        class Broken(Law):
            def step(self, k, obs, joints, t, dt):
                c = np.zeros(6)
                return {"tuple": (c, k, {}), "array": c, "short": ControlOutput(c[:3], k, {}),
                        "log": ControlOutput(c, k, None), "nan_cond": ControlOutput(c, k, {"cond": float("nan")})}[self.how]

        class TwoArguments(Law):
            def step(self, k, obs):
                return ControlOutput(np.zeros(6), k, {})

        def broken(trial_set, trial, plant, options):
            if options["how"] == "signature":
                return TwoArguments(np.zeros(6))
            law = Broken(np.zeros(6))
            law.how = options["how"]
            return law

        def nan(trial_set, trial, plant, options):
            return Law([np.nan, 0.0, 0.0, 0.0, 0.0, 0.0])

        def huge(trial_set, trial, plant, options):
            return Law([1e6, 0.0, 0.0, 0.0, 0.0, 0.0])

        def late(trial_set, trial, plant, options):
            if trial.id == "g35_001":  # a later case than the first, which the config check builds
                raise RuntimeError("cannot build for this case")
            return Law(np.zeros(6))
    """))
    monkeypatch.syspath_prepend(str(tmp_path))


def test_failure_classes(laws, suite_file, tmp_path):
    from stereo6d.experiment import run_experiment

    rows = {}
    for method in ("bad_laws:still", "bad_laws:away", "bad_laws:nan", "bad_laws:huge"):
        config = benchmark.benchmark_config(method, baselines=[], suites=[str(suite_file)])
        out = tmp_path / method.replace(":", "_")
        summary = run_experiment(config, out, progress=False)
        assert summary["status"] == "completed"
        assert list(summary["metrics"]["suites"]["small_v1"]["methods"]) == [method]
        rows[method] = summary["metrics"]["suites"]["small_v1"]["methods"][method]
    assert rows["bad_laws:still"]["failures"]["local_minimum"] == 4 and rows["bad_laws:still"]["success_rate"] == 0.0
    assert rows["bad_laws:away"]["failures"]["diverged"] + rows["bad_laws:away"]["failures"]["features_lost"] == 4
    assert rows["bad_laws:nan"]["failures"]["invalid_command"] == 4 and rows["bad_laws:huge"]["failures"]["invalid_command"] == 4
    assert rows["bad_laws:nan"]["failures"]["diverged"] == 0 and rows["bad_laws:huge"]["failures"]["features_lost"] == 0


def test_invalid_commands_of_the_method_under_test_are_said_aloud(laws, suite_file, tmp_path, capsys):
    assert main(["benchmark", *SERIAL, "--method", "bad_laws:huge", "--baselines", "6d", "--suites", str(suite_file), "--out",
                 str(tmp_path / "h"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "bad_laws:huge gave an invalid command (non-finite, or beyond stereo6d.runner.MAX_COMMAND) on 4 of 4 cases of small_v1" in err


def test_a_method_that_raises_fails_the_run_after_writing_its_error_rows(laws, suite_file, tmp_path):
    from stereo6d.errors import MethodError
    from stereo6d.experiment import run_experiment

    config = benchmark.benchmark_config("bad_laws:crash", baselines=[], suites=[str(suite_file)])
    with pytest.raises(MethodError, match=r"method 'bad_laws:crash' on 4 of 4 cases of small_v1 \(small_v1.g5_000, .*\) failed; "
                                          r"the first: method 'bad_laws:crash' raised on trial g5_000: RuntimeError: numerical trouble"):
        run_experiment(config, tmp_path / "crash", progress=False)
    crash_rows = list(csv.DictReader((tmp_path / "crash" / "trials_small_v1_bad_laws_crash.csv").open()))
    assert crash_rows[0]["message"] == "method 'bad_laws:crash' raised on trial g5_000: RuntimeError: numerical trouble"
    assert crash_rows[0]["status"] == "error" and crash_rows[0]["failure"] == "error"
    assert json.loads((tmp_path / "crash" / "summary.json").read_text())["status"] == "failed"


@pytest.mark.parametrize("how, found", [("tuple", "step returned a tuple"), ("array", "step returned a ndarray"),
                                        ("short", "a command of shape (3,)"), ("log", "a log of type NoneType"),
                                        ("nan_cond", "log['cond'] = nan"), ("signature", "step(k, obs) cannot take them")])
def test_a_broken_step_contract_fails_benchmark_and_trials_run_alike(laws, suite_file, tmp_path, capsys, how, found):
    args = ["benchmark", *SERIAL, "--method", "bad_laws:broken", "--option", f"how={how!r}", "--baselines", "6d",
            "--suites", str(suite_file), "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "stereo6d benchmark: method 'bad_laws:broken' on 4 of 4 cases of small_v1 (small_v1.g5_000, small_v1.g5_001" in err
    assert "broke the controller contract on trial g5_000: step(state, obs, joints, t, dt) -> ControlOutput" in err
    assert found in err and "Traceback" not in err, err
    assert main([*args, "--out", str(tmp_path / "d"), "--debug"]) == 2
    err = capsys.readouterr().err
    assert "The failure, where it happened:\nTraceback" in err and "in run_trial" in err  # the traceback from the case
    # trials run stops on the first trial with the same contract message
    case = trial_suites.load_suite(suite_file)["cases"][0]
    (tmp_path / "case.json").write_text(json.dumps(case["trial_set"]))
    assert main(["trials", "run", "--method", "bad_laws:broken", "--option", f"how={how!r}", "--trials", str(tmp_path / "case.json"),
                 "--out", str(tmp_path / "t"), "--no-traces"]) == 2
    err = capsys.readouterr().err
    assert "stereo6d trials run: method 'bad_laws:broken' broke the controller contract on trial g5_000" in err and found in err, err


def test_a_factory_that_raises_on_a_later_case_fails_the_run_like_on_the_first(laws, suite_file, tmp_path, capsys):
    out = tmp_path / "late"
    assert main(["benchmark", *SERIAL, "--method", "bad_laws:late", "--baselines", "6d", "--suites", str(suite_file), "--out", str(out),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "method 'bad_laws:late' on 1 of 4 cases of small_v1 (small_v1.g35_001) failed; the first: trial g35_001: " \
           "method 'bad_laws:late': the factory raised RuntimeError: cannot build for this case" in err, err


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
    from stereo6d.sweep import machine_cpus

    # the default: a worker process per CPU
    assert json.loads((out / "config.resolved.json").read_text())["sweep"]["workers"] == machine_cpus()
    for name, s in summary["metrics"]["suites"].items():
        suite = trial_suites.load_suite(s["file"])
        groups = suite["groups"]
        assert list(s["methods"]) == ["points-dls", "6d"]
        mine = s["methods"]["points-dls"]
        assert mine["kind"] == "entry point" and mine["factory"] == "points-dls" and mine["runs"] == "per trial"
        assert mine["n"] == s["n_cases"] == len(groups)  # one case per group
        assert list(mine[f"success_rate_by_{s['group_key']}"]) == groups
        assert sum(mine["failures"].values()) == round(mine["n"] * (1 - mine["success_rate"]))
        assert (out / benchmark.trials_csv_name(name, "points-dls")).exists()
    table = (out / "benchmark.md").read_text()
    assert proc.stdout == table and "| **points-dls** | entry point | per trial | 3 | — |" in table
    assert "### e2 (suite version 1, 6 cases, quick run)" in table
    assert "The first case of each group, so each group's rate is that of one case." in table
    rows = list(csv.DictReader((out / "benchmark.csv").open()))
    assert [r["method"] for r in rows][:2] == ["points-dls", "6d"]
    for stem in ("success_by_group", "failures", "time_to_converge"):
        assert all((out / "figures" / f"{suite}_{stem}.png").stat().st_size > 1000 for suite in summary["metrics"]["suites"])


def test_benchmark_command_refuses_bad_methods_cleanly(laws, tmp_path, capsys, suite_file):
    suite = ["--suites", str(suite_file)]
    for argv, message in (
        (["--method", "nonexistent"], "method 'nonexistent' is unknown"),
        (["--method", "bad_laws:absent"], "has no attribute 'absent'"),
        (["--method", "bad_laws:camera"], "methods.bad_laws:camera on suite 'small_v1' (case g5_000): method 'bad_laws:camera': "
                                          "expected command_kind 'ee_twist' (what the plant takes), found 'camera_twist'"),
        (["--method", "6d", "--baselines", "7d"], "--baselines: expected keys of the built-in table"),
        (["--method", "6d", "--suites", "e3"], "or .json suite files, found 'e3'"),
        (["--method", "6d", "--suites", "absent.json"], "absent.json to exist"),
        (["--method", "bad_laws:still", "--option", "x"], "--option 'x': expected KEY=VALUE"),
        ([], "expected --method NAME"),
    ):
        out = tmp_path / "o"
        assert main(["benchmark", *argv, "--quick", "--out", str(out), *([] if "--suites" in argv else suite)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not out.exists()


def test_an_option_a_builtin_method_does_not_take_is_refused_before_any_work(laws, tmp_path, capsys, suite_file):
    from stereo6d.errors import ConfigError
    from stereo6d.experiment import validate

    out = tmp_path / "o"
    for argv, message in (
        (["--method", "6d", "--option", "bogus=1"],
         "--option bogus: method '6d' has no option 'bogus'; its options: rho, max_linear_speed, max_angular_speed"),
        (["--method", "6d-smc", "--option", "smc_kapa=2"], ("--option smc_kapa: method '6d-smc' has no option 'smc_kapa' "
                                                            "(did you mean 'smc_kappa' or 'smc_gamma'?); its options: rho,")),
        (["--method", "pbvs", "--option", "rho=100"], "--option rho: method 'pbvs' has no option 'rho'; it takes no options"),
    ):
        assert main(["benchmark", *SERIAL, *argv, "--suites", str(suite_file), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"stereo6d benchmark: {message}") and len(err.splitlines()) == 1, err
        assert not out.exists()
    # an external factory judges its own options: any are passed on
    assert main(["benchmark", *SERIAL, "--method", "bad_laws:still", "--option", "bogus=1", "--baselines", "6d", "--suites",
                 str(suite_file), "--out", str(out), "--no-progress"]) == 0
    # a benchmark config of one's own (stereo6d run): the [methods] entries' options, by their keys
    config = benchmark.benchmark_config("6d", suites=[str(suite_file)])
    config["methods"]["ibvs"]["options"] = {"dampin": 0.1}
    with pytest.raises(ConfigError, match=r"^methods\.ibvs\.options\.dampin: method 'ibvs' has no option 'dampin' "
                                          r"\(did you mean 'damping'\?\)"):
        validate(config)


def test_list_shows_builtin_and_installed_methods_and_the_suites(monkeypatch, tmp_path, capsys):
    from test_plugins import register_example

    register_example(monkeypatch, tmp_path)
    assert main(["benchmark", "--list"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed["methods"]["points-dls"] == {"kind": "entry point", "factory": "stereo6d_points_dls:make_controller"}
    assert listed["methods"]["6d"]["kind"] == "built-in"
    assert listed["suites"]["e2"]["n_cases"] == 120 and listed["suites"]["e2"]["groups"][0] == "0-30"


@pytest.mark.sim
@pytest.mark.slow
def test_benchmark_rendered_subset_runs_the_external_method_on_the_arm(monkeypatch, tmp_path, capsys):
    """``--rendered``: E2's rendered subset on the PyBullet arm with the example plugin at velocity
    level beside 6D; one trial."""
    from test_plugins import register_example

    register_example(monkeypatch, tmp_path)
    out = tmp_path / "bench"
    assert main(["benchmark", *SERIAL, "--method", "points-dls", "--quick", "--rendered", "--baselines", "6d", "--suites", "canonical",
                 "--set", "rendered.n_trials=1", "--out", str(out), "--no-progress"]) == 0
    r = json.loads((out / "summary.json").read_text())["metrics"]["rendered"]
    assert r["n_trials"] == 1 and list(r["methods"]) == ["points-dls", "6d"]
    mine = r["methods"]["points-dls"]
    assert mine["kind"] == "entry point" and mine["level"] == "velocity (EE twist)" and mine["statuses"] == {"completed": 1}
    # a rendered run ends within millimetres of the goal (E2's success thresholds: 5 mm, 1 deg)
    assert mine["success_rate"] == 1.0 and mine["median_final_position_error_m"] < 0.005
    assert "### rendered" in capsys.readouterr().out
    assert [row["suite"] for row in csv.DictReader((out / "benchmark.csv").open())][-2:] == ["rendered", "rendered"]


def test_batched_rows_equal_the_single_trial_rows(suite_file):
    """A method with a batched law runs a chunk of cases together (:func:`benchmark.run_cases`), and
    its rows are those of the single-trial runner: statuses, steps, failure classes, final errors
    and path metrics."""
    import numpy as np

    from stereo6d.diagnosis import DiagnosisSettings
    from stereo6d.trials import run_trial

    config = benchmark.benchmark_config("6d", baselines=[], suites=[str(suite_file)])
    cases = trial_suites.load_suite(suite_file)["cases"]
    assert benchmark.runs(cases[0], config["methods"]["6d"]) == "batched"
    trials = [{"id": f"small_v1.{c['id']}", "suite": "small_v1", "case": c["id"]} for c in cases]
    batched = [r["methods"]["6d"] for r in benchmark.run_cases(config, trials, [None] * len(trials))]
    settings = DiagnosisSettings(**config["diagnosis"])
    for case, row in zip(cases, batched):
        ts = benchmark.method_trial_set(case, config["methods"]["6d"])
        single = benchmark._row(ts, run_trial(ts, 0, "6d"), settings)
        assert (row["status"], row["steps"], row["failure"], row["success"]) == (single["status"], single["steps"], single["failure"], single["success"])
        for key in ("final_feature_error_px", "final_position_error_m", "final_rotation_error_deg", "depth_excursion_m",
                    "feature_excursion_px", "path_deviation_m", "path_length_m"):
            assert row[key] == pytest.approx(single[key], rel=1e-9, abs=1e-12), key
    assert np.isfinite([r["path_length_m"] for r in batched]).all()


SCALED = """
from stereo6d.control.sixd import make_controller as make_6d
from stereo6d.runner import ControlOutput

SCALE = {scale}


class Scaled:
    def __init__(self, inner):
        self.inner, self.command_kind = inner, inner.command_kind

    def initial_state(self, obs, joints):
        return self.inner.initial_state(obs, joints)

    def step(self, state, obs, joints, t, dt):
        out = self.inner.step(state, obs, joints, t, dt)
        return ControlOutput(SCALE * out.command, out.state, out.log)


def make(trial_set, trial, plant, options):
    return Scaled(make_6d(trial_set, trial, plant, options))
"""


def test_a_rerun_after_a_code_edit_reruns_and_says_so(monkeypatch, tmp_path, capsys, suite_file):
    import sys

    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out"
    argv = ["benchmark", *SERIAL, "--method", "scaled_law:make", "--baselines", "6d", "--suites", str(suite_file), "--out", str(out),
            "--no-progress"]

    def bench(*extra, scale=None):
        if scale is not None:
            (tmp_path / "scaled_law.py").write_text(SCALED.format(scale=scale))
        sys.modules.pop("scaled_law", None)  # each command is a new process
        assert main([*argv, *extra]) == 0
        summary = json.loads((out / "summary.json").read_text())
        return summary["metrics"]["suites"]["small_v1"]["methods"]["scaled_law:make"], capsys.readouterr().err

    first, err = bench(scale=1.0)
    assert "not reused" not in err

    def written():
        return {p.name: p.stat().st_mtime_ns for p in (out / "trials").glob("*.json")}

    before = written()
    again, err = bench()
    # nothing changed: the finished cases are reused, not rewritten
    assert again == first and "not reused" not in err and written() == before
    slow, err = bench(scale=0.2)
    assert "the finished cases in" in err and "are not reused, they run again: method 'scaled_law:make': source_sha256" in err, err
    assert slow["median_time_to_converge_s"] > 3 * first["median_time_to_converge_s"]
    _, err = bench("--gain", "1.5")
    assert "method 'scaled_law:make': gain 3.0 -> 1.5" in err, err
    _, err = bench("--gain", "1.5", "--fresh")
    assert "--fresh: 4 finished cases" in err and "not reused" not in err


def test_an_edit_in_a_module_the_factory_imports_reruns_and_nothing_edited_reuses(monkeypatch, tmp_path, capsys, suite_file):
    """The factory's module imports a package of the researcher's own whose module imports another
    (relatively): an edit two imports away reruns every case and names the module; no edit reuses them."""
    import sys

    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # a same-size edit within a second: no stale .pyc
    (tmp_path / "helped_law.py").write_text(SCALED.replace("SCALE = {scale}", "from law_parts.scale import SCALE"))
    (tmp_path / "law_parts").mkdir()
    (tmp_path / "law_parts" / "__init__.py").write_text("")
    (tmp_path / "law_parts" / "scale.py").write_text("from .base import BASE\n\nSCALE = BASE\n")
    out = tmp_path / "out"
    argv = ["benchmark", *SERIAL, "--method", "helped_law:make", "--baselines", "6d", "--suites", str(suite_file), "--out",
            str(out), "--no-progress"]

    def bench(base=None):
        if base is not None:
            (tmp_path / "law_parts" / "base.py").write_text(f"BASE = {base}\n")
        for name in ("helped_law", "law_parts", "law_parts.scale", "law_parts.base"):
            sys.modules.pop(name, None)  # each command is a new process
        assert main(argv) == 0
        summary = json.loads((out / "summary.json").read_text())
        records = {p.name: p.read_bytes() for p in (out / "trials").glob("*.json")}
        return summary["metrics"]["suites"]["small_v1"]["methods"]["helped_law:make"], records, capsys.readouterr().err

    first, records, _ = bench(base=1.0)
    again, records_again, err = bench()
    assert again == first and records_again == records and "not reused" not in err, err
    slow, records_slow, err = bench(base=0.2)
    assert "are not reused, they run again: method 'helped_law:make': source_sha256" in err and \
           "modules edited law_parts.base" in err, err
    assert records_slow.keys() == records.keys() and all(records_slow[k] != records[k] for k in records)
    assert slow["median_time_to_converge_s"] > 3 * first["median_time_to_converge_s"]


def test_fresh_forgets_the_finished_cases_only_after_everything_is_checked(suite_file, tmp_path, capsys):
    out = tmp_path / "f"
    argv = ["benchmark", *SERIAL, "--method", "6d", "--baselines", "pbvs", "--suites", str(suite_file), "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()

    def records():
        return {p.name: p.read_bytes() for p in (out / "trials").glob("*.json")}

    before = records()
    assert len(before) == 4
    for bad, said in ((["--option", "max_angular_speed=-1"], "max_angular_speed: expected a positive number"),
                      (["--option", "max_angular_sped=1"], "method '6d' has no option 'max_angular_sped'"),
                      (["--set", "sweep.batch_size=0"], "sweep.batch_size"),
                      (["--set", "sweep.backend='ray'", "--set", "sweep.address='127.0.0.1:9'"], "sweep.")):
        assert main([*argv, "--fresh", *bad]) == 2
        err = capsys.readouterr().err
        assert said in err and "forgotten" not in err, err
        assert records() == before
    assert main([*argv, "--fresh"]) == 0
    assert "--fresh: 4 finished cases" in capsys.readouterr().err


def test_workers_default_to_a_worker_per_cpu(monkeypatch, suite_file, tmp_path, capsys):
    """Without --workers a worker per CPU of this machine."""
    from stereo6d import experiment, sweep

    ran = []

    def run_experiment(config, out, progress):  # what the benchmark would run with, without running it
        ran.append(config["sweep"]["workers"])
        return {"status": "interrupted", "wall_time_s": 0.0}

    monkeypatch.setattr(sweep, "machine_cpus", lambda: 5)
    monkeypatch.setattr(experiment, "run_experiment", run_experiment)
    argv = ["benchmark", "--method", "6d", "--baselines", "pbvs", "--suites", str(suite_file), "--out", str(tmp_path / "w")]
    for extra in ([], ["--workers", "3"]):
        assert main([*argv, *extra]) == 130
    assert ran == [5, 3]
    assert "benchmark: 5 worker processes (this machine's CPUs; --workers N to choose)" in capsys.readouterr().err


def test_identity_of_an_entry_point_names_its_distribution(monkeypatch, tmp_path):
    from test_plugins import register_example

    from stereo6d import plugins
    from stereo6d.trials import METHODS

    register_example(monkeypatch, tmp_path)
    identity = plugins.method_identity("points-dls", METHODS)
    assert identity["kind"] == "entry point" and identity["distribution"].startswith("stereo6d-points-dls ")
    assert identity["factory"] == "stereo6d_points_dls:make_controller" and len(identity["source_sha256"]) == 16


def test_path_metrics_over_the_trials_every_method_solved():
    def row(i, ok, t):
        return {"id": f"c{i}", "success": ok, "time_to_converge_s": t, "depth_excursion_m": 0.001 * t}

    rows = {"a": [row(1, True, 1.0), row(2, True, 2.0), row(3, False, float("nan"))],
            "b": [row(1, False, float("nan")), row(2, True, 4.0), row(3, True, 9.0)]}
    ids, common = benchmark.common_successes(rows)
    assert ids == ["c2"]
    assert common["a"]["median_time_to_converge_s"] == 2.0 and common["b"]["median_time_to_converge_s"] == 4.0
    # over its own successes each method's median is over other trials
    assert benchmark.path_summary([r for r in rows["b"] if r["success"]])["median_time_to_converge_s"] == 6.5


def test_the_table_says_what_it_compares(laws, suite_file, tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["benchmark", *SERIAL, "--method", "bad_laws:still", "--option", "damping=0.1", "--gain", "2", "--baselines", "6d", "pbvs",
                 "--suites", str(suite_file), "--quick", "--out", str(out), "--no-progress"]) == 0
    md = (out / "benchmark.md").read_text()
    # a suite file runs every case, quick or not
    assert "### small_v1 (suite version 1, 4 cases, quick run)" in md and "of each group" not in md
    assert "| method | kind | runs | gain | options | success | 0-30 | 30-60 | failures |" in md
    assert "| **bad_laws:still** | module:function | per trial | 2 | damping=0.1 | 0% | 0% | 0% | local_minimum 4 |" in md
    assert "| pbvs | built-in | batched | 0.03 | — | 100% |" in md
    assert "over the 0 trials every method above solved" in md  # the method under test solved none
    rows = {r["method"]: r for r in csv.DictReader((out / "benchmark.csv").open())}
    assert (rows["bad_laws:still"]["gain"], rows["bad_laws:still"]["options"], rows["pbvs"]["gain"]) == ("2.0", '{"damping": 0.1}', "0.03")
    assert rows["6d"]["quick"] == "True" and rows["6d"]["suite_version"] == "1" and rows["6d"]["common_n"] == "0"
    t = rows["6d"]["median_time_to_converge_s"]
    assert float(t) > 0 and len(t.partition(".")[2]) <= 3, t  # seconds to the millisecond, no float noise
    for r in rows.values():
        assert all(len(r[k].partition(".")[2]) <= 4 for k in r if k.startswith("success") and r[k]), r
    for r in csv.DictReader((out / "trials_small_v1_6d.csv").open()):  # no float noise in the per-trial rows
        assert float(r["time_to_converge_s"]) > 0 and len(r["time_to_converge_s"].partition(".")[2]) <= 2, r


def test_the_rendered_subset_runs_as_e2_runs_it():
    """``--rendered`` runs E2's rendered trials with E2's settings (gains, damper, rendering,
    runaway rules, thresholds): only the trial count, the draw's overrides and the methods are the
    benchmark's own."""
    from experiments import config_path
    from experiments.monte_carlo import _rendered_section
    from stereo6d.experiment import load_config

    config = benchmark.benchmark_config("6d", suites=["canonical"])
    mine = _rendered_section(benchmark._e2_config(config, benchmark.rendered_methods(config)))
    e2 = load_config(config_path("e2_monte_carlo"))["rendered"]
    differ = {k: (mine[k], e2[k]) for k in e2 if k not in ("n_trials", "trials", "methods") and mine[k] != e2[k]}
    assert differ == {}
