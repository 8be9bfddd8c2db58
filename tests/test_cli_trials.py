"""Tests of ``stereo6d trials run`` (through cli.main)."""

from __future__ import annotations

import csv
import json

from stereo6d.cli import main
from stereo6d.trials import corke_ibvs_example, save_trial_set


def test_trials_run_ibvs_and_pbvs(tmp_path, capsys):
    save_trial_set(tmp_path / "t.json", corke_ibvs_example())
    for method in ("ibvs", "pbvs"):
        out = tmp_path / method
        assert main(["trials", "run", "--method", method, "--trials", str(tmp_path / "t.json"), "--out", str(out)]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["method"] == method and summary["success_rate"] == 1.0
        assert next(csv.DictReader((out / "trials.csv").open()))["status"] == "converged"
        assert (out / "traces" / "corke.npz").exists()


def test_trials_run_options_and_bad_file(tmp_path, capsys):
    save_trial_set(tmp_path / "t.json", corke_ibvs_example())
    args = ["trials", "run", "--method", "ibvs", "--trials", str(tmp_path / "t.json"), "--out", str(tmp_path / "o")]
    assert main(args + ["--interaction", "mean", "--depth", "desired"]) == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["options"] == {"interaction": "mean", "depth": "desired"}
    (tmp_path / "bad.json").write_text(json.dumps({"setup": "eye_in_hand_mono"}))
    args[5] = str(tmp_path / "bad.json")
    assert main(args) == 2
    assert "controller" in capsys.readouterr().err


def test_trials_run_every_method_on_an_eye_to_hand_stereo_set(tmp_path, capsys):
    from test_ibvs import stereo_set

    # continuous-time laws at 10 ms steps (the sliding surface's kappa = 10 1/s needs dt << 0.1 s);
    # PBVS's gain is its fraction per step
    for method, gain in (("6d", 3.0), ("6d-smc", 3.0), ("ibvs", 3.0), ("ibvs-est", 3.0), ("ibvs-mean", 3.0),
                         ("ibvs-partitioned", 3.0), ("2.5d", 3.0), ("pbvs", 0.03)):
        d = stereo_set()
        d["controller"].update(gain=gain, dt=0.01, feature_tolerance_px=0.005, max_steps=3000)
        (tmp_path / f"{method}.json").write_text(json.dumps(d))
        out = tmp_path / method
        assert main(["trials", "run", "--method", method, "--trials", str(tmp_path / f"{method}.json"), "--out", str(out)]) == 0
        row = next(csv.DictReader((out / "trials.csv").open()))
        assert list(row)[:7] == ["id", "status", "steps", "final_feature_error_px", "final_position_error_m",
                                 "final_rotation_error_deg", "features_left_image"]
        # eye-to-hand success: within 1 mm and 0.1 deg
        assert float(row["final_position_error_m"]) < 1e-3 and float(row["final_rotation_error_deg"]) < 0.1, (method, row)
        assert json.loads((out / "summary.json").read_text())["success_rate"] == 1.0


def test_every_builtin_method_replays_a_suite_case_as_the_benchmark_ran_it(tmp_path, capsys):
    import math

    from stereo6d import benchmark
    from stereo6d.trials import METHODS

    config = benchmark.benchmark_config("6d", suites=["e2"])
    rows = benchmark.run_case(config, {"id": "e2.mc0003", "suite": "e2", "case": "mc0003"}, None)["methods"]
    assert set(rows) == set(METHODS)
    for method, row in rows.items():
        out = tmp_path / method
        assert main(["trials", "run", "--suite", "e2_v1", "--case", "mc0003", "--method", method, "--out", str(out),
                     "--no-traces"]) == 0, capsys.readouterr().err
        replayed = next(csv.DictReader((out / "trials.csv").open()))
        assert (replayed["status"], int(replayed["steps"])) == (row["status"], row["steps"]), method
        assert math.isclose(float(replayed["final_position_error_m"]), row["final_position_error_m"], rel_tol=1e-6, abs_tol=1e-12)
    # PBVS with the benchmark's fraction per step, not the case's gain 3 (1/s)
    assert json.loads((tmp_path / "pbvs" / "trial_set.json").read_text())["controller"]["gain"] == 0.03


def test_a_suite_file_given_as_trials_and_unknown_cases_are_refused_with_the_way_out(tmp_path, capsys):
    from stereo6d.trial_suites import SUITES_DIR

    out = ["--out", str(tmp_path / "o")]
    for argv, message in (
        (["--trials", str(SUITES_DIR / "e2_v1.json")], "found a suite file (its 'cases' are trial sets): replay one case with "
                                                       "stereo6d trials run --suite FILE --case ID"),
        (["--suite", "e2", "--case", "mc999"], "--case: expected a case id of e2_v1.json (120 cases, mc0000 ... mc0119), found 'mc999'"),
        (["--suite", "e2v1", "--case", "mc0000"], "--suite: expected a benchmark suite"),
        (["--suite", "e2v1", "--case", "mc0000"], "found 'e2v1' (did you mean 'e2_v1' or 'e2'?)"),
        (["--suite", "e2"], "expected either --trials FILE or --suite SUITE --case ID"),
        (["--suite", "e2", "--case", "mc0000", "--option", "gain=0.03"], "--option gain: the gain is not a method option"),
    ):
        assert main(["trials", "run", "--method", "pbvs", *argv, *out]) == 2
        err = capsys.readouterr().err
        assert message in err, err
    assert not (tmp_path / "o").exists()


def test_gain_sets_the_trial_files_controller_gain(tmp_path, capsys):
    save_trial_set(tmp_path / "t.json", corke_ibvs_example())
    assert main(["trials", "run", "--method", "pbvs", "--trials", str(tmp_path / "t.json"), "--gain", "0.5", "--out",
                 str(tmp_path / "o"), "--no-traces"]) == 0
    assert json.loads((tmp_path / "o" / "trial_set.json").read_text())["controller"]["gain"] == 0.5


def test_an_option_a_builtin_method_does_not_take_is_refused_before_any_work(tmp_path, capsys):
    trials = tmp_path / "t.json"
    save_trial_set(trials, corke_ibvs_example())
    out = tmp_path / "o"
    for argv, message in (
        (["--method", "ibvs", "--trials", str(trials), "--option", "dampnig=0.1"],
         ("--option dampnig: method 'ibvs' has no option 'dampnig' (did you mean 'damping'?); "
          "its options: interaction, depth, solver, damping, depth_constant_m")),
        (["--method", "pbvs", "--trials", str(trials), "--depth", "constant"],
         "--depth: method 'pbvs' has no option 'depth'; it takes no options"),
        (["--method", "6d", "--suite", "e2", "--case", "mc0000", "--option", "bogus=1"],
         "--option bogus: method '6d' has no option 'bogus'; its options: rho, max_linear_speed, max_angular_speed"),
    ):
        assert main(["trials", "run", *argv, "--out", str(out)]) == 2
        assert capsys.readouterr().err == f"stereo6d trials run: {message}\n"
        assert not out.exists()
    # a trial file's controller section may hold other methods' options: not the command line's, not refused
    d = json.loads(trials.read_text())
    d["controller"]["interaction"] = "mean"
    trials.write_text(json.dumps(d))
    assert main(["trials", "run", "--method", "pbvs", "--trials", str(trials), "--out", str(out), "--no-traces"]) == 0
