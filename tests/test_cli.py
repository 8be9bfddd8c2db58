"""Tests of the study commands of the ``stereo6d`` CLI: run, sweep, figures, reproduce (E1, shrunk);
and of its exit on a closed standard output."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import experiments
from paper_figures.readme import BEGIN, END
from stereo6d.cli import build_parser, main

E1 = experiments.config_path("e1_pi_rotation")
#: E1 shrunk to a few seconds: the 180 deg case only, 2 random trials, 1 worker.
TINY = ["--set", "pi_rotation.angles_deg=[180.0]", "--set", "large_displacement.n_trials=2", "--set", "sweep.workers=1"]


@pytest.mark.parametrize("command", ["run", "sweep", "reproduce", "figures", "bench"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([command, "--help"])
    assert exc.value.code == 0
    assert "usage: stereo6d " + command in capsys.readouterr().out


def test_every_listed_study_has_a_config():
    for name in experiments.STUDIES:
        assert experiments.config_path(name).exists(), name


def test_a_malformed_config_is_reported_with_its_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[experiment]\nname = "x"\nentry = "experiments.e1_pi_rotation:run"\nseed = 0\n[scene]\ndepth_m = "far"\n')
    assert main(["run", str(bad), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "scene.depth_m: expected a number > 0, got 'far'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # rejected before anything was written


def test_sweep_needs_a_sweep_table(tmp_path, capsys):
    cfg = tmp_path / "nosweep.toml"
    cfg.write_text('[experiment]\nname = "x"\nentry = "stereo6d.sweep:run"\n')
    assert main(["sweep", str(cfg), "--workers", "2", "--out", str(tmp_path / "o")]) == 2
    assert "no [sweep] table" in capsys.readouterr().err


@pytest.fixture(scope="module")
def e1_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("e1") / "e1_pi_rotation"
    assert main(["run", str(E1), "--quick", "--out", str(out), "--no-progress", *TINY]) == 0
    return out


def test_e1_shows_the_pi_rotation_conundrum(e1_results):
    summary = json.loads((e1_results / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["quick"] is True
    pi = summary["metrics"]["pi_rotation"]
    # monocular IBVS retreats along the optical axis instead of rotating (method.md section 5)
    assert not pi["ibvs_mono"]["180"]["success"] and pi["ibvs_mono"]["180"]["max_distance_ratio"] > 10
    # PBVS and 6D rotate in place
    for m in ("pbvs", "sixd"):
        assert pi[m]["180"]["success"] and pi[m]["180"]["max_distance_ratio"] < 1.01
    assert summary["metrics"]["n_trials"] == 2 and set(summary["metrics"]["success_rate"]) == set(pi)
    assert sorted(p.name for p in (e1_results / "trials").iterdir()) == ["r000.json", "r001.json"]
    assert json.loads((e1_results / "provenance.json").read_text())["seed"] == 0


def test_figures_command_draws_e1(e1_results, capsys):
    assert main(["figures", str(e1_results)]) == 0
    stems = {p.stem for p in (e1_results / "figures").glob("*.png")}
    assert {"pi_rotation_180_images", "pi_rotation_180_errors", "large_displacement"} <= stems
    assert all((e1_results / "figures" / f"{s}.pdf").exists() for s in stems)


def test_a_rerun_sweep_reuses_the_finished_trials(e1_results, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in (e1_results / "trials").iterdir()}
    assert main(["sweep", str(E1), "--quick", "--workers", "2", "--out", str(e1_results), "--no-progress", *TINY]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (e1_results / "trials").iterdir()} == before


def test_reproduce_runs_studies_draws_figures_and_updates_the_readme(tmp_path, monkeypatch):
    text = E1.read_text()
    tiny = text.replace("[quick.pi_rotation]\nangles_deg = [170.0, 180.0]", "[quick.pi_rotation]\nangles_deg = [180.0]")
    tiny = tiny.replace("[quick.large_displacement]\nn_trials = 3", "[quick.large_displacement]\nn_trials = 1")
    assert tiny.count("n_trials = 1\n") == 1 and "angles_deg = [180.0]" in tiny  # the quick tables changed shape
    (tmp_path / "e1_pi_rotation.toml").write_text(tiny)
    monkeypatch.setattr(experiments, "config_path", lambda name: tmp_path / f"{name}.toml")
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{BEGIN}\n{END}\n")
    results = tmp_path / "results"
    code = main(["reproduce", "--quick", "--results", str(results), "--readme", str(readme), "--no-progress", "--only", "e1_pi_rotation"])
    assert code == 0
    assert (results / "e1_pi_rotation" / "figures" / "pi_rotation_180_images.png").exists()
    section = readme.read_text()
    assert "### e1_pi_rotation" in section and "`success_rate.sixd`" in section
    assert "](results/e1_pi_rotation/figures/pi_rotation_180_images.png)" in section


def test_every_command_says_what_it_does_with_an_example_that_parses(capsys):
    import argparse
    import shlex

    from stereo6d.cli import build_parser

    parser = build_parser()
    assert "``" not in parser.format_help() and "Uncalibrated stereo 6D visual servoing" in parser.format_help()

    def commands(p, name=""):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for command, sub in action.choices.items():
                    yield f"{name} {command}".strip(), sub
                    yield from commands(sub, f"{name} {command}".strip())

    seen = dict(commands(parser))
    assert {"bench", "trials run", "measure", "benchmark", "run", "sweep", "reproduce", "figures"} <= set(seen)
    for name, sub in seen.items():
        text = sub.format_help()
        assert sub.description and "``" not in text, name
        example = sub.epilog.removeprefix("example: ")
        assert sub.epilog.startswith("example: stereo6d ") and example.split()[1:1 + len(name.split())] == name.split(), name
        if name != "trials":  # a group: its example is its subcommand's
            build_parser().parse_args(shlex.split(example)[1:])  # the example is a valid command line


def _with_closed_stdout(args: list[str], buffered: bool) -> subprocess.CompletedProcess:
    """Run ``args`` (a Python command line) with standard output a pipe whose reader is gone before
    the first byte: every write to it fails (EPIPE), as after ``| head`` has read its lines."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"} | ({} if buffered else {"PYTHONUNBUFFERED": "1"})
    try:
        return subprocess.run([sys.executable, *args], stdout=write_end, stderr=subprocess.PIPE, text=True, env=env, timeout=120,
                              check=False)
    finally:
        os.close(write_end)


# unbuffered: a print within the command fails; buffered: the flush of what was printed (the help:
# argparse's, which drops a failed write of its own when unbuffered)
@pytest.mark.parametrize("command, buffered", [(["benchmark", "--list"], False), (["benchmark", "--list"], True),
                                               (["--help"], True)], ids=["benchmark-list", "benchmark-list-buffered", "help-buffered"])
def test_a_closed_stdout_ends_the_command_quietly(command, buffered):
    done = _with_closed_stdout(["-m", "stereo6d.cli", *command], buffered)
    assert (done.returncode, done.stderr) == (141, ""), done.stderr  # 128 + SIGPIPE, as `| head` leaves a Unix tool


def test_a_broken_pipe_of_anything_else_stays_an_unexpected_error():
    # standard output is open (read by this test): a BrokenPipeError from the command's work is an error
    code = ("import sys, stereo6d.cli as cli\n"
            "def work(args):\n    raise BrokenPipeError(32, 'Broken pipe')\n"
            "cli._cmd_bench = work\nsys.exit(cli.main(['bench']))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 1
    assert "stereo6d bench: unexpected BrokenPipeError: [Errno 32] Broken pipe" in done.stderr
