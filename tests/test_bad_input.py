"""Bad input, fuzzed: every reader accepts a valid document or refuses it with a ConfigError that names
the key (or file), what was expected and what was found (harness: ``tests/fuzzing.py``)."""

from __future__ import annotations

import copy
import importlib
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzzing import DEFAULT_RUN, SLOW_RUN, Reader, all_finite_numbers, assert_clean_refusal, fuzz_reader, values
from stereo6d import schema, se3
from stereo6d.checks import as_transform
from stereo6d.errors import ConfigError
from stereo6d.experiment import load_config, parse_assignment, resolve, validate
from stereo6d.faults import Fault, faults_from_config
from stereo6d.trials import Setup, TrialSet, corke_ibvs_example, load_trial_set, run_trial, trial_set_to_dict

CONFIGS = sorted((Path(__file__).parents[1] / "experiments" / "configs").glob("*.toml"))
CAMERA = {"fx": 800.0, "fy": 800.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}


# ------------------------------------------------------------------------------------ trial sets
def mono_trial_set() -> dict:
    return json.loads(json.dumps(trial_set_to_dict(corke_ibvs_example())))


def stereo_trial_set() -> dict:
    T_b_cl = se3.look_at([1.0, -0.8, 0.9], [0.5, 0.0, 0.4])
    T_d = se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.5, 0.0, 0.4])
    T_0 = T_d @ se3.make_T(se3.exp_so3([0.2, -0.3, 0.5]), [0.05, -0.04, 0.03])
    rig = {"left": CAMERA, "right": CAMERA, "T_b_cl": T_b_cl.tolist(), "T_cl_cr": se3.make_T(np.eye(3), [0.12, 0, 0]).tolist()}
    return {
        "setup": "eye_to_hand_stereo", "rig": rig, "nominal_rig": copy.deepcopy(rig),
        "marker_points": [[-0.04, -0.04, 0.0], [-0.04, 0.04, 0.0], [0.04, 0.04, 0.0], [0.04, -0.04, 0.0]],
        "controller": {"gain": 0.1, "dt": 1.0, "max_steps": 600, "feature_tolerance_px": 0.05, "depth": "desired"},
        "pixel_noise_px": 0.1, "seed": 3,
        "trials": [{"id": "s0", "T_b_ee_initial": T_0.tolist(), "T_b_ee_desired": T_d.tolist()},
                   {"id": "s1", "T_b_ee_initial": T_d.tolist(), "T_b_ee_desired": T_d.tolist()}],
    }


def _camera_ok(cam) -> None:
    assert cam.fx > 0 and cam.fy > 0 and math.isfinite(cam.fx * cam.fy * cam.cx * cam.cy)
    assert isinstance(cam.width, int) and isinstance(cam.height, int) and cam.width > 0 and cam.height > 0


def trial_set_invariants(ts: TrialSet) -> None:
    """A parsed trial set is usable: typed, finite, rigid, in range; its first trial runs a few steps
    with every method (a method option it cannot use is refused cleanly)."""
    assert isinstance(ts.setup, Setup) and len(ts.trials) >= 1
    c = ts.controller
    assert math.isfinite(c.gain) and c.gain > 0 and math.isfinite(c.dt) and c.dt > 0
    assert isinstance(c.max_steps, int) and c.max_steps > 0 and c.feature_tolerance_px > 0
    assert c.on_features_lost in ("stop", "continue")
    assert ts.points.ndim == 2 and ts.points.shape[1] == 3 and len(ts.points) >= 4 and np.isfinite(ts.points).all()
    assert math.isfinite(ts.pixel_noise_px) and ts.pixel_noise_px >= 0 and isinstance(ts.seed, int) and ts.seed >= 0
    ids = [t.id for t in ts.trials]
    assert len(set(ids)) == len(ids) and all(isinstance(i, str) and i and "/" not in i for i in ids)
    for t in ts.trials:
        as_transform(t.T_initial, "T_initial")
        as_transform(t.T_desired, "T_desired")
    if ts.setup is Setup.EYE_IN_HAND_MONO:
        _camera_ok(ts.camera)
        _camera_ok(ts.nominal_camera)
    else:
        for rig, T_b_cl in ((ts.rig, ts.T_b_cl), (ts.nominal_rig, ts.T_b_cl_nominal)):
            _camera_ok(rig.left)
            _camera_ok(rig.right)
            as_transform(T_b_cl, "T_b_cl")
            as_transform(rig.T_cl_cr, "T_cl_cr")
            assert np.linalg.norm(rig.T_cl_cr[:3, 3]) > 0
    short = replace(ts, controller=replace(c, max_steps=min(c.max_steps, 3)))
    for method in ("ibvs", "pbvs", "6d", "6d-smc"):
        try:
            run_trial(short, 0, method)
        except ConfigError as exc:
            assert "expected" in str(exc), str(exc)


# ------------------------------------------------------------------------------------ study configs
def _load_toml(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text())


def study_config_invariants(config: dict) -> None:
    """An accepted study config: every number finite, the shared sections resolve, and the parts the
    study builds from free-form tables (gains, faults) build."""
    all_finite_numbers(config, "config")
    own = getattr(importlib.import_module(config["experiment"]["entry"].partition(":")[0]), "CONFIG_SCHEMA", {})
    resolved = schema.validate_sections({k: v for k, v in config.items() if k not in own})
    if "faults" in resolved:
        for f in faults_from_config(config["faults"]):
            assert isinstance(f, Fault)
    exp = config["experiment"]
    assert isinstance(exp["name"], str) and exp["name"] and "/" not in exp["name"] and exp["name"] not in (".", "..")
    assert isinstance(exp["seed"], int) and exp["seed"] >= 0


def read_study(path: Path, quick: bool = False, overrides: list[str] = ()) -> dict:
    """What ``stereo6d run`` does before it makes the results folder."""
    config = load_config(path, quick=quick, overrides=[parse_assignment(s) for s in overrides])
    resolve(config["experiment"]["entry"])
    validate(config)
    return config


def _study_reader(path: Path, quick: bool) -> Reader:
    return Reader(f"{path.stem}{'_quick' if quick else ''}", base=lambda: _load_toml(path), fmt="toml",
                  read=lambda p: read_study(p, quick), check=study_config_invariants)


# ------------------------------------------------------------------------------------ faults
def e7_faults() -> dict:
    return {"faults": _load_toml(Path(__file__).parents[1] / "experiments" / "configs" / "e7_faults.toml")["faults"]}


def read_faults(path: Path) -> list:
    doc = schema.load_file(path)
    if not isinstance(doc, dict) or "faults" not in doc:
        raise ConfigError(f"{path}: expected a table with a faults list, got {type(doc).__name__}")
    return faults_from_config(schema.validate(doc["faults"], schema.FAULTS, "faults"))


def faults_invariants(faults: list) -> None:
    for f in faults:
        assert isinstance(f, Fault) and math.isfinite(f.t_start) and f.t_start >= 0
        assert f.t_end is None or (math.isfinite(f.t_end) and f.t_end > f.t_start)
        for k, v in f.__dict__.items():
            if isinstance(v, float):
                assert math.isfinite(v), (f, k)


READERS = [
    Reader("trials_mono", base=mono_trial_set, fmt="json", read=load_trial_set, check=trial_set_invariants),
    Reader("trials_stereo", base=stereo_trial_set, fmt="json", read=load_trial_set, check=trial_set_invariants),
    Reader("faults", base=e7_faults, fmt="toml", read=read_faults, check=faults_invariants),
    *[_study_reader(p, quick) for p in CONFIGS for quick in (False, True)],
]


def test_the_base_documents_are_accepted(tmp_path):
    from fuzzing import check_file, serialise

    for reader in READERS:
        assert check_file(reader, serialise(reader.base(), reader.fmt).encode(), tmp_path) == "accepted", reader.name


#: Examples per reader: the default run (a fixed budget, the same examples each run) and ``-m slow``.
DEFAULT_EXAMPLES, SLOW_EXAMPLES = 15, 400

for _reader in READERS:
    globals()[f"test_{_reader.name}_fuzzed"] = fuzz_reader(_reader, max_examples=DEFAULT_EXAMPLES)
    globals()[f"test_{_reader.name}_fuzzed_long"] = pytest.mark.slow(fuzz_reader(_reader, max_examples=SLOW_EXAMPLES, slow=True))


# ------------------------------------------------------------------------------------ --set overrides
def _dotted_keys(doc: dict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in doc.items():
        keys.append(prefix + k)
        if isinstance(v, dict):
            keys += _dotted_keys(v, prefix + k + ".")
    return keys


@st.composite
def assignments(draw, config: dict) -> str:
    """``KEY=VALUE`` texts: a key of the config (or a mangled one), a TOML value of any type (or
    any text)."""
    key = draw(st.one_of(st.sampled_from(_dotted_keys(config)), st.text(max_size=10)))
    value = draw(st.one_of(values("toml").map(_toml_value), st.text(max_size=20),
                           st.sampled_from(["", "[1, 2", "'abc'", '"1.5"', "nan", "-inf", "1979-05-27", "{a = 1}", "1\nb = 2"])))
    return f"{key}={value}"


def _toml_value(x) -> str:
    from fuzzing import _toml_value as write

    return write(x)


def _check_overrides(path: Path, data) -> None:
    texts = data.draw(st.lists(assignments(_load_toml(path)), min_size=1, max_size=3))
    try:
        config = read_study(path, quick=data.draw(st.booleans()), overrides=texts)
    except ConfigError as exc:
        assert_clean_refusal(exc)
        return
    study_config_invariants(config)


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
@settings(max_examples=DEFAULT_EXAMPLES, **DEFAULT_RUN)
@given(data=st.data())
def test_set_overrides_fuzzed(path, data):
    _check_overrides(path, data)


@pytest.mark.slow
@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
@settings(max_examples=SLOW_EXAMPLES, **SLOW_RUN)
@given(data=st.data())
def test_set_overrides_fuzzed_long(path, data):
    _check_overrides(path, data)


# ------------------------------------------------------------------------------------ sweep state files
def tiny_task(config, trial, rng):
    """A sweep task for the state-file tests: a pure function of the trial and its generator."""
    return {"y": 2.0 * trial["x"], "draw": float(rng.uniform()), "methods": {"m": {"status": "converged"}}}


SWEEP_CONFIG = {"experiment": {"name": "tiny", "entry": "stereo6d.sweep:run", "seed": 5}, "sweep": {"task": "test_bad_input:tiny_task"}}
SWEEP_TRIALS = [{"id": f"t{i}", "x": float(i)} for i in range(3)]


def _sweep(out: Path) -> list[dict]:
    from stereo6d.experiment import ResultsDir
    from stereo6d.sweep import run_sweep

    return run_sweep(SWEEP_CONFIG, ResultsDir(out), trials=SWEEP_TRIALS)


def _reference_sweep() -> tuple[dict, list]:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        records = _sweep(Path(tmp))
        return json.loads((Path(tmp) / "trials" / "t1.json").read_text()), [(r["id"], r["result"]) for r in records]


REFERENCE_RECORD, REFERENCE_RESULTS = _reference_sweep()


def read_sweep_state(path: Path) -> list:
    """The sweep resumed on a results folder whose ``trials/t1.json`` holds the file at ``path``."""
    out = path.parent / "out"
    (out / "trials").mkdir(parents=True, exist_ok=True)
    _sweep(out)  # every trial finished
    (out / "trials" / "t1.json").write_bytes(path.read_bytes())
    return _sweep(out)


def sweep_state_invariants(records: list) -> None:
    """Resumed: every trial is there with the result a fresh run gives (a damaged file was rerun, an
    intact one kept), except that a file without a digest (as written before digests) is kept on its
    key as it is."""
    got = [(r["id"], r["result"]) for r in records]
    legacy = "sha256" not in records[1]
    assert got == REFERENCE_RESULTS or (legacy and got[::2] == REFERENCE_RESULTS[::2] and records[1]["key"] == REFERENCE_RECORD["key"])


SWEEP_READER = Reader("sweep_state", base=lambda: copy.deepcopy(REFERENCE_RECORD), fmt="json", read=read_sweep_state,
                      check=sweep_state_invariants)
test_sweep_state_fuzzed = fuzz_reader(SWEEP_READER, max_examples=DEFAULT_EXAMPLES)
test_sweep_state_fuzzed_long = pytest.mark.slow(fuzz_reader(SWEEP_READER, max_examples=SLOW_EXAMPLES, slow=True))


# ------------------------------------------------------------------------------------ the command line
def _short_trials(tmp_path: Path, doc: dict | None = None) -> Path:
    d = mono_trial_set() if doc is None else doc
    d["controller"]["max_steps"] = 5
    path = tmp_path / "t.json"
    path.write_text(json.dumps(d))
    return path


@pytest.mark.parametrize(
    ("mangle", "message"),
    [
        (lambda d: d.update(setup=["eye_in_hand_mono"]), "setup: expected one of"),
        (lambda d: d.update(setup={"a": 1}), "setup: expected one of"),
        (lambda d: d["camera"].update(fx="800"), "camera.fx: expected a number > 0 and <= 10000000.0, got '800'"),
        (lambda d: d.update(target_points=[["0", 0, 3]] * 4), "target_points[0][0]: expected a number"),
        (lambda d: d["trials"][0].update(T_target_camera_initial=[[1e400] * 4] * 4), "expected a finite number"),
    ],
)
def test_trials_run_refuses_bad_files_with_exit_2_and_no_results(tmp_path, capsys, mangle, message):
    from stereo6d.cli import main

    d = mono_trial_set()
    mangle(d)
    path = _short_trials(tmp_path, d)
    assert main(["trials", "run", "--method", "ibvs", "--trials", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\xff\xfe\x00{",
        b"\x00\x01garbage",
        b"{" * 50000,
        b"[" * 3000 + b"]" * 3000,
        b'{"setup": "eye_in_hand_mono", "setup": "eye_to_hand_stereo"}',
        b'{"seed": 1' + b"0" * 5000 + b"}",
    ],
    ids=["empty", "utf16-truncated", "stray-bytes", "unclosed", "deep", "duplicate-key", "long-int"],
)
def test_trials_run_refuses_unreadable_bytes(tmp_path, capsys, data):
    from stereo6d.cli import main

    path = tmp_path / "t.json"
    path.write_bytes(data)
    assert main(["trials", "run", "--method", "ibvs", "--trials", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "expected" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_a_utf16_trial_file_with_a_bom_is_read(tmp_path, capsys):
    from stereo6d.cli import main

    d = mono_trial_set()
    d["controller"]["max_steps"] = 5
    path = tmp_path / "t.json"
    path.write_bytes(json.dumps(d).encode("utf-16"))  # what a Windows shell's '>' writes
    assert main(["trials", "run", "--method", "ibvs", "--trials", str(path), "--out", str(tmp_path / "o"), "--no-traces"]) == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["n"] == 1


def test_a_library_error_exits_2_and_an_unexpected_one_1_with_the_traceback_only_under_debug(tmp_path, capsys, monkeypatch):
    import stereo6d.trials
    from stereo6d.cli import main
    from stereo6d.errors import DegenerateGeometryError

    path = _short_trials(tmp_path)
    args = ["trials", "run", "--method", "ibvs", "--trials", str(path), "--out", str(tmp_path / "o")]

    def degenerate(*a, **k):
        raise DegenerateGeometryError("points: expected points in front of the camera, got depth -1")

    monkeypatch.setattr(stereo6d.trials, "run_trials", degenerate)
    assert main(args) == 2
    assert capsys.readouterr().err.strip() == "stereo6d trials run: points: expected points in front of the camera, got depth -1"

    def bug(*a, **k):
        raise RuntimeError("something broke\nsecond line")

    monkeypatch.setattr(stereo6d.trials, "run_trials", bug)
    assert main(args) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "RuntimeError: something broke" in err and "--debug" in err
    for debug in (["--debug", *args], [*args, "--debug"]):
        assert main(debug) == 1
        err = capsys.readouterr().err
        assert "Traceback" in err and "raise RuntimeError" in err and err.strip().endswith("RuntimeError: something broke")


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["gains.alpha=fast"], "gains.alpha: expected a number"),
        (["gains.alpha=[1, 2]"], "gains.alpha: expected a number"),
        (["gains.alpha=-1"], "gains.alpha: expected a finite value > 0"),
        (["cases.static_ff_measured_rate.gains.rate_source=5"], "cases.static_ff_measured_rate.gains.rate_source: expected one of"),
        (["scene.duration_s=1979-05-27"], "scene.duration_s: expected a number"),
        (["scnee.duration_s=3"], "scnee: unknown key"),
        (["experiment.name=../elsewhere"], "experiment.name: expected a folder name"),
        (["scene.only=" + "[" * 40 + "]" * 40], "expected tables and lists nested at most"),
    ],
)
def test_run_refuses_bad_overrides_with_exit_2_and_no_results(tmp_path, capsys, sets, message):
    from stereo6d.cli import main

    config = Path(__file__).parents[1] / "experiments" / "configs" / "e5_rig_moved.toml"
    args = ["run", str(config), "--out", str(tmp_path / "o"), "--no-progress"]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------ rig files
def _rig() -> "StereoRig":
    from stereo6d.camera import PinholeCamera
    from stereo6d.stereo import StereoRig

    return StereoRig(PinholeCamera(800.0, 810.0, 320.0, 240.0, 640, 480), PinholeCamera(805.0, 805.0, 318.0, 242.0, 640, 480),
                     se3.make_T(se3.exp_so3([0.01, -0.02, 0.005]), [0.12, 0.001, -0.002]))


def _opencv_rig_text(suffix: str) -> str:
    import tempfile

    from stereo6d.rig_file import write_opencv_rig

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"rig{suffix}"
        write_opencv_rig(path, _rig(), D_left=[0.1, -0.02, 0.001, 0.0, 0.003])
        return path.read_text()


def rig_invariants(calibrated) -> None:
    """A rig file read: two pinhole cameras, a rigid ``T_cl_cr`` with a baseline, finite distortion of
    an OpenCV length; undistorting pixels runs."""
    from stereo6d.rig_file import DISTORTION_LENGTHS

    rig = calibrated.rig
    _camera_ok(rig.left)
    _camera_ok(rig.right)
    as_transform(rig.T_cl_cr, "T_cl_cr")
    assert np.linalg.norm(rig.T_cl_cr[:3, 3]) > 0
    if calibrated.T_b_cl is not None:
        as_transform(calibrated.T_b_cl, "T_b_cl")
    for D in (calibrated.D_left, calibrated.D_right):
        assert D.size in DISTORTION_LENGTHS and np.isfinite(D).all()
    uv = np.array([[0.0, 0.0], [320.0, 240.0], [639.0, 479.0]])
    for camera in (0, 1):
        assert calibrated.undistort(uv, camera).shape == (3, 2)


def _read_rig(path: Path):
    from stereo6d.rig_file import load_rig

    return load_rig(path)


_JSON_RIG = {"left": CAMERA, "right": {**CAMERA, "fx": 805.0}, "T_b_cl": se3.look_at([1.0, -0.8, 0.9], [0.5, 0.0, 0.4]).tolist(),
             "T_cl_cr": se3.make_T(np.eye(3), [0.12, 0.0, 0.0]).tolist()}
RIG_READERS = [
    Reader("rig_json", base=lambda: copy.deepcopy(_JSON_RIG), fmt="json", read=_read_rig, check=rig_invariants),
    Reader("rig_opencv_yaml", base=lambda: _opencv_rig_text(".yml"), fmt="text", read=_read_rig, check=rig_invariants, suffix=".yml"),
    Reader("rig_opencv_xml", base=lambda: _opencv_rig_text(".xml"), fmt="text", read=_read_rig, check=rig_invariants, suffix=".xml"),
]

for _reader in RIG_READERS:
    globals()[f"test_{_reader.name}_fuzzed"] = fuzz_reader(_reader, max_examples=DEFAULT_EXAMPLES)
    globals()[f"test_{_reader.name}_fuzzed_long"] = pytest.mark.slow(fuzz_reader(_reader, max_examples=SLOW_EXAMPLES, slow=True))


def test_the_rig_files_are_accepted(tmp_path):
    from fuzzing import check_file, serialise

    for reader in RIG_READERS:
        text = reader.base() if reader.fmt == "text" else serialise(reader.base(), reader.fmt)
        assert check_file(reader, text.encode(), tmp_path) == "accepted", reader.name
