"""Tests of stereo6d.experiment: config resolution, results folders, interrupts (real signals)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.experiment import (
    LoggedPlant,
    ResultsDir,
    config_hash,
    load_config,
    load_trace,
    parse_assignment,
    require,
    run_experiment,
)
from stereo6d.plants import CommandKind, FreeFlyingCamera
from stereo6d.runner import ControlOutput, LoopSettings, Status
from stereo6d.runner import run as run_loop

TESTS = Path(__file__).parent
CAMERA = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
SQUARE = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])


class Drift:
    """A controller that commands a constant camera twist (a closed loop that never converges)."""

    command_kind = CommandKind.CAMERA_TWIST

    def initial_state(self, obs, joints):
        return 0

    def step(self, state, obs, joints, t, dt):
        return ControlOutput(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1e-3]), state + 1, {"cond": 1.0 + state})


def _plant():
    return FreeFlyingCamera(CAMERA, SQUARE, se3.make_T(np.eye(3), [0.0, 0.0, -1.0]))


# ---------------------------------------------------------------- studies named by the test configs
def tiny_study(config, out, rng, progress):
    """Runs the drifting loop for ``loop.steps`` steps and reports a random draw (seed check)."""
    plant = LoggedPlant(_plant())
    settings = LoopSettings(0.01, require(config, "loop.steps", int), feature_tolerance_px=None)
    with progress.bar(settings.max_steps, "tiny") as bar:
        result = run_loop(plant, Drift(), settings, on_step=progress.runner_callback(bar))
    outcome = out.save_run("drift", result, extra={"image_size": np.array([[640, 480]])})
    return {"metrics": {"drift": outcome, "draw": float(rng.uniform())}, "headline": ["drift.status"]}


def slow_study(config, out, rng, progress):
    """Runs the drifting loop (long enough to be signalled), touching ``loop.marker`` once it is running."""
    marker = Path(config["loop"]["marker"])

    def on_step(k, record):
        if k == 20:
            marker.write_text("running")

    out.metrics["started"] = True
    result = run_loop(_plant(), Drift(), LoopSettings(0.01, 200_000, feature_tolerance_px=None), on_step=on_step)
    out.save_run("slow", result)
    return {"metrics": {"never": "reached"}}


def broken_study(config, out, rng, progress):
    raise RuntimeError("boom")


def no_metrics_study(config, out, rng, progress):
    return {"status": "fine"}


def _config(tmp_path: Path, entry: str, body: str = "", quick: str = "") -> Path:
    text = f'[experiment]\nname = "tiny"\nentry = "{entry}"\nseed = 7\n\n[loop]\nsteps = 30\n{body}\n'
    if quick:
        text += f"\n[quick]\n{quick}\n"
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------------- config
def test_load_config_applies_quick_and_set_overrides(tmp_path):
    path = _config(tmp_path, "test_experiment:tiny_study", quick="[quick.loop]\nsteps = 5")
    assert load_config(path)["loop"]["steps"] == 30
    quick = load_config(path, quick=True)
    assert quick["loop"]["steps"] == 5 and quick["experiment"]["quick"] is True
    assert "quick" not in quick
    both = load_config(path, quick=True, overrides=[parse_assignment("loop.steps=9")])
    assert both["loop"]["steps"] == 9


@pytest.mark.parametrize(
    ("quick", "body", "key"),
    [
        ("[quick.loop]\nstepz = 5", "", "loop.stepz"),  # typo in an override
        ("loop = 3", "", "loop"),  # a table replaced by a scalar
        ("", "", None),
    ],
)
def test_load_config_names_the_bad_override(tmp_path, quick, body, key):
    path = _config(tmp_path, "test_experiment:tiny_study", body, quick)
    if key is None:
        load_config(path, quick=True)
        return
    with pytest.raises(ConfigError, match=rf"^{key}:"):
        load_config(path, quick=True)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[experiment]\nentry = "a:b"\n', "experiment.name"),
        ('[experiment]\nname = "x"\nentry = "no_colon"\n', "experiment.entry"),
        ('[experiment]\nname = "x"\nentry = "a:b"\nseed = -1\n', "experiment.seed"),
        ('[experiment]\nname = "x"\nentry = "a:b"\nseed = true\n', "experiment.seed"),
        ("[loop]\nsteps = 3\n", "experiment"),
        ("[experiment\n", None),
    ],
)
def test_load_config_rejects_malformed_files(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"^{key}:" if key else "expected valid TOML"):
        load_config(path)


def test_parse_assignment_reads_toml_values():
    assert parse_assignment("a.b=3") == {"a": {"b": 3}}
    assert parse_assignment("a=[1, 2.5]") == {"a": [1, 2.5]}
    assert parse_assignment("a.b=ray") == {"a": {"b": "ray"}}
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_assignment("novalue")


def test_require_names_the_key_and_type():
    c = {"a": {"b": 2, "flag": True}}
    assert require(c, "a.b", float) == 2.0 and isinstance(require(c, "a.b", float), float)
    with pytest.raises(ConfigError, match=r"^a\.c: missing"):
        require(c, "a.c", int)
    with pytest.raises(ConfigError, match=r"^a\.flag: expected int"):
        require(c, "a.flag", int)


def test_config_hash_ignores_excluded_keys_only():
    a = {"experiment": {"name": "x", "config_path": "/a"}, "sweep": {"workers": 1, "n": 3}}
    b = {"experiment": {"name": "x", "config_path": "/b"}, "sweep": {"workers": 2, "n": 3}}
    assert config_hash(a, ("sweep.workers",)) == config_hash(b, ("sweep.workers",))
    assert config_hash(a) != config_hash(b)
    assert config_hash(a, ("sweep.workers",)) != config_hash({**a, "sweep": {"workers": 1, "n": 4}}, ("sweep.workers",))


# ---------------------------------------------------------------------------------------------- runs
def test_run_experiment_writes_a_complete_results_folder(tmp_path):
    config = load_config(_config(tmp_path, "test_experiment:tiny_study"))
    summary = run_experiment(config, tmp_path / "out", progress=False)
    root = tmp_path / "out"
    assert summary["status"] == "completed"
    on_disk = json.loads((root / "summary.json").read_text())
    assert on_disk["status"] == "completed" and on_disk["metrics"]["drift"]["status"] == "completed"
    assert on_disk["metrics"]["drift"]["steps"] == 30
    assert on_disk["metrics"]["draw"] == pytest.approx(float(np.random.default_rng(7).uniform()))
    resolved = json.loads((root / "config.resolved.json").read_text())
    assert resolved["loop"]["steps"] == 30 and resolved["experiment"]["quick"] is False
    prov = json.loads((root / "provenance.json").read_text())
    assert prov["seed"] == 7 and "numpy" in prov["packages"] and "git_commit" in prov
    trace = load_trace(root / "traces" / "drift.npz")
    assert trace["status"] == "completed" and trace["uv"].shape == (30, 1, 4, 2)
    assert trace["image_size"].tolist() == [[640, 480]]
    assert sorted(on_disk["files"]) == ["config.resolved.json", "provenance.json", "summary.json", "traces/drift.npz"]
    assert not list(root.rglob("*.tmp"))  # atomic writes leave no temporaries
    assert set(on_disk["peak_memory_mb"]) == {"main", "largest_worker"}
    assert 10.0 < on_disk["peak_memory_mb"]["main"] and on_disk["peak_memory_mb"]["largest_worker"] >= 0.0


def _proc_status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1]) * 1024.0 / 1e6  # kB (KiB) -> 10^6 bytes
    raise KeyError(field)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="the kernel's own figures are read from /proc")
def test_peak_memory_is_the_kernels_high_water_mark_and_the_largest_child():
    from stereo6d.experiment import peak_memory_mb

    main = peak_memory_mb()["main"]
    # the kernel's high-water mark of this process, read independently of getrusage
    assert _proc_status_mb("VmHWM") - 5.0 <= main <= _proc_status_mb("VmHWM") + 0.01
    # a child that touches 300 MB: the largest finished child's peak includes it
    subprocess.run([sys.executable, "-c", "b = b'x' * 300_000_000"], check=True)
    assert peak_memory_mb()["largest_worker"] >= 300.0


def test_failed_study_writes_a_failed_summary_and_raises(tmp_path):
    config = load_config(_config(tmp_path, "test_experiment:broken_study"))
    with pytest.raises(RuntimeError, match="boom"):
        run_experiment(config, tmp_path / "out", progress=False)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["status"] == "failed" and "boom" in summary["message"]


@pytest.mark.parametrize(
    ("entry", "match"),
    [("test_experiment:no_metrics_study", "metrics"), ("no_such_module:run", "cannot import"), ("test_experiment:nothing", "no function")],
)
def test_bad_entries_are_config_errors(tmp_path, entry, match):
    config = load_config(_config(tmp_path, entry))
    with pytest.raises(ConfigError, match=match):
        run_experiment(config, tmp_path / "out", progress=False)


def test_save_run_reraises_an_interruption_after_saving(tmp_path):
    rd = ResultsDir(tmp_path)

    class Interrupting(Drift):
        def step(self, state, obs, joints, t, dt):
            if state == 5:
                raise KeyboardInterrupt
            return super().step(state, obs, joints, t, dt)

    result = run_loop(_plant(), Interrupting(), LoopSettings(0.01, 100, feature_tolerance_px=None))
    assert result.status is Status.INTERRUPTED
    with pytest.raises(KeyboardInterrupt):
        rd.save_run("partial", result)
    assert load_trace(tmp_path / "traces" / "partial.npz")["status"] == "interrupted"
    assert load_trace(tmp_path / "traces" / "partial.npz")["t"].shape == (5,)


def cli_env() -> dict:
    """The environment of a ``stereo6d`` subprocess that can import the test modules' studies."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}


def signal_cli(args: list[str], started, sig: int) -> int:
    """Run ``stereo6d ARGS`` in a subprocess, send it ``sig`` once ``started()`` is true, and return
    its exit code (the process is killed if anything goes wrong)."""
    proc = subprocess.Popen([sys.executable, "-m", "stereo6d.cli", *args], env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not started():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the command did not start"
            time.sleep(0.02)
        proc.send_signal(sig)
        return proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signalled_run_leaves_its_partial_trace_and_an_interrupted_summary(tmp_path, sig):
    marker = tmp_path / "marker"
    path = _config(tmp_path, "test_experiment:slow_study", f'marker = "{marker}"')
    out = tmp_path / "out"
    code = signal_cli(["run", str(path), "--out", str(out), "--no-progress"], marker.exists, sig)
    assert code == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert summary["metrics"] == {"started": True}
    trace = load_trace(out / "traces" / "slow.npz")
    assert trace["status"] == "interrupted" and len(trace["t"]) > 20
