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
