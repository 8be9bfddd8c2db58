"""Declarative validation of config and trial files: valid files resolve, malformed ones raise a
ConfigError that names the key, the expectation and what was found."""

import copy
import json

import numpy as np
import pytest

from stereo6d import schema, se3, trials
from stereo6d.errors import ConfigError
from stereo6d.schema import validate


def mono_file() -> dict:
    return json.loads(json.dumps(trials.trial_set_to_dict(trials.corke_ibvs_example())))


def stereo_file() -> dict:
    cam = {"fx": 800.0, "fy": 800.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    T_b_cl = se3.look_at([0.5, 0.0, 1.2], [0.5, 0.0, 0.2], up=[1.0, 0.0, 0.0])
    T_b_ee = se3.make_T(np.eye(3), [0.5, 0.0, 0.2])
    return {
        "setup": "eye_to_hand_stereo",
        "rig": {"left": cam, "right": cam, "T_b_cl": T_b_cl.tolist(), "T_cl_cr": se3.make_T(np.eye(3), [0.1, 0, 0]).tolist()},
        "marker_points": [[0.03, 0.03, 0.0], [-0.03, 0.03, 0.0], [-0.03, -0.03, 0.0], [0.03, -0.03, 0.0]],
        "controller": {"gain": 0.5, "dt": 0.004, "max_steps": 100, "depth": "estimated"},
        "trials": [{"id": "t0", "T_b_ee_initial": T_b_ee.tolist(), "T_b_ee_desired": T_b_ee.tolist()}],
    }


LOOP = {"physics_period": 0.001, "control_period": 0.004, "vision_period": 0.03, "latency_frames": 1}


def test_valid_files_resolve_with_defaults():
    mono = schema.validate_trial_set(mono_file())
    assert mono["controller"]["on_features_lost"] in ("stop", "continue")
    assert mono["trials"][0]["T_target_camera_initial"].shape == (4, 4)
    stereo = schema.validate_trial_set(stereo_file())
    assert stereo["pixel_noise_px"] == 0.0 and stereo["seed"] == 0 and stereo["nominal_rig"] is None
    assert stereo["controller"]["feature_tolerance_px"] == 0.5
    assert stereo["controller"]["depth"] == "estimated"  # method options pass through
    loop = validate(LOOP, schema.LOOP, "loop")
    assert loop["on_features_lost"] == "stop" and loop["latency_frames"] == 1
    safety = validate({}, schema.SAFETY, "safety")
    assert safety["cond_low"] < safety["cond_high"]


def test_the_schema_accepts_what_the_trial_parser_accepts():
    """Both the schema and trials.parse_trial_set accept the library's own trial set."""
    d = mono_file()
    trials.parse_trial_set(d)
    schema.validate_trial_set(d)


def test_methods_match_the_trial_registry():
    assert set(schema.METHODS) == set(trials.METHODS)


def _set(d: dict, dotted: str, value) -> dict:
    d = copy.deepcopy(d)
    *parents, last = dotted.replace("]", "").replace("[", ".").split(".")
    node = d
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if value is _DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


_DELETE = object()
_COLLINEAR = [[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]]
_DUPLICATE = [[0.03, 0.03, 0.0], [0.03, 0.03, 0.0], [-0.03, -0.03, 0.0], [0.03, -0.03, 0.0]]
_NONPLANAR = [[0.03, 0.03, 0.0], [-0.03, 0.03, 0.02], [-0.03, -0.03, 0.0], [0.03, -0.03, 0.0]]
_NOT_RIGID = (np.diag([2.0, 1.0, 1.0, 1.0])).tolist()

TRIAL_CASES = [
    # (file, key, new value, expected substring of the message)
    ("mono", "camera.fx", _DELETE, "camera.fx: missing"),
    ("mono", "camera.fx", 0.0, "camera.fx: expected a number > 0 and <= 10000000.0, got 0.0"),
    ("mono", "camera.fx", 8.05e302, "camera.fx: expected a number > 0 and <= 10000000.0, got 8.05e+302"),
    ("mono", "camera.fy", -800, "camera.fy: expected a number > 0"),
    ("mono", "camera.cx", float("nan"), "camera.cx: expected a finite number"),
    ("mono", "camera.width", 640.5, "camera.width: expected an integer"),
    ("mono", "camera.height", "480", "camera.height: expected an integer"),
    ("mono", "controller.dt", -1, "controller.dt: expected a number > 0, got -1"),
    ("mono", "controller.gain", True, "controller.gain: expected a number > 0, got True"),
    ("mono", "controller.max_steps", 0, "controller.max_steps: expected an integer > 0"),
    ("mono", "controller.on_features_lost", "hold", "controller.on_features_lost: expected one of ['stop', 'continue']"),
    ("mono", "target_points", [[0, 0, 0], [1, 1]], "target_points: expected a numeric array of shape (N, 3)"),
    ("mono", "target_points", [[0, 0], [1, 1], [2, 2], [3, 3]], "target_points: expected shape (N, 3), got (4, 2)"),
    ("mono", "target_points", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "target_points: expected at least 4 marker points, got 3"),
    ("mono", "target_points", _COLLINEAR, "target_points: expected points not all on one line"),
    ("mono", "target_points", [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, float("inf")]], "target_points[3][2]: expected a finite number"),
    ("mono", "trials", [], "trials: expected at least 1 entries, got 0"),
    ("mono", "trials[0].T_target_camera_initial", np.eye(3).tolist(), "trials[0].T_target_camera_initial: expected shape (4, 4)"),
    ("mono", "trials[0].T_target_camera_desired", _NOT_RIGID, "trials[0].T_target_camera_desired: expected a rotation block"),
    ("mono", "trials[0].id", "a/b", "trials[0].id: expected a non-empty string without '/'"),
    ("mono", "setup", "eye_in_hand_stereo", "setup: expected one of ['eye_in_hand_mono', 'eye_to_hand_stereo']"),
    ("mono", "pixel_noise_px", -0.1, "pixel_noise_px: expected a number >= 0"),
    ("mono", "camera.focal", 800, "camera.focal: unknown key"),
    ("stereo", "rig.T_cl_cr", np.eye(4).tolist(), "rig.T_cl_cr: expected a positive baseline"),
    ("stereo", "marker_points", _DUPLICATE, "marker_points: expected distinct points, got points 0 and 1 equal"),
    ("stereo", "marker_points", _NONPLANAR, "marker_points: expected coplanar points"),
    ("stereo", "rig.left.fx", 0, "rig.left.fx: expected a number > 0"),
    ("stereo", "rig", _DELETE, "rig: missing"),
    ("stereo", "trials[0].T_b_ee_initial", [[1, 0, 0, 0]] * 4, "trials[0].T_b_ee_initial: expected last row [0, 0, 0, 1]"),
]


@pytest.mark.parametrize("which, key, value, message", TRIAL_CASES, ids=[f"{c[0]}:{c[1]}:{c[3][:30]}" for c in TRIAL_CASES])
def test_malformed_trial_files_name_key_expected_and_found(which, key, value, message):
    d = _set(mono_file() if which == "mono" else stereo_file(), key, value)
    with pytest.raises(ConfigError) as info:
        schema.validate_trial_set(d)
    assert message in str(info.value)


def test_duplicate_trial_ids():
    d = mono_file()
    d["trials"].append(copy.deepcopy(d["trials"][0]))
    with pytest.raises(ConfigError, match=r"trials\[1\]\.id: expected a unique id"):
        schema.validate_trial_set(d)


SECTION_CASES = [
    ({"loop": {**LOOP, "vision_period": 0.002}}, "loop.vision_period: expected >= control_period (0.004), got 0.002"),
    ({"loop": {**LOOP, "control_period": 0.0}}, "loop.control_period: expected a number > 0"),
    ({"loop": {**LOOP, "physics_period": 0.003}}, "loop.control_period: expected an integer multiple of physics_period"),
    ({"loop": {**LOOP, "physics_period": 0.01}}, "loop.control_period: expected >= physics_period"),
    ({"loop": {**LOOP, "latency_frames": -1}}, "loop.latency_frames: expected an integer >= 0"),
    ({"loop": {**LOOP, "vision_period": -0.03}}, "loop.vision_period: expected a number > 0"),
    ({"safety": {"cond_low": 300.0, "cond_high": 200.0}}, "safety.cond_high: expected > cond_low (300.0), got 200.0"),
    ({"safety": {"vision_timeout": 0.0}}, "safety.vision_timeout: expected a number > 0"),
    ({"safety": {"resume": "restart"}}, "safety.resume: expected one of ['reinitialise', 'continue']"),
    ({"loop": LOOP, "safety": {"vision_timeout": 0.05}}, "safety.vision_timeout: expected > vision_period x (latency_frames + 1) = 0.06 s"),
    ({"faults": [{"kind": "sunspots"}]}, "faults[0].kind: expected one of ['occlude_point'"),
    ({"faults": [{"index": 0}]}, "faults[0].kind: missing"),
    ({"faults": [{"kind": "drop_frames", "probability": 1.5}]}, "faults[0].probability: expected a number >= 0 and <= 1, got 1.5"),
    ({"faults": [{"kind": "occlude_point", "index": 1, "t_start": 2.0, "t_end": 1.0}]}, "faults[0].t_end: expected > t_start (2.0), got 1.0"),
    ({"faults": [{"kind": "rig_bump", "t": 1.0, "axis": [0, 0, 0]}]}, "faults[0].axis: expected a non-zero rotation axis"),
    ({"faults": [{"kind": "delay_frames", "frames": 0}]}, "faults[0].frames: expected an integer >= 1"),
    ({"faults": [{"kind": "noise_burst", "t_start": 0.0, "t_end": 1.0}]}, "faults[0].sigma_px: missing"),
    ({"faults": {"kind": "noise_burst"}}, "faults: expected a list"),
]


@pytest.mark.parametrize("config, message", SECTION_CASES, ids=[c[1][:40] for c in SECTION_CASES])
def test_malformed_sections(config, message):
    with pytest.raises(ConfigError) as info:
        schema.validate_sections(config)
    assert message in str(info.value)


def test_unknown_method_name():
    assert validate("6d", schema.METHOD, "method") == "6d"
    with pytest.raises(ConfigError, match=r"method: method 'sixd' is unknown: expected a built-in method \['2.5d', '6d', '6d-smc', 'ibvs', 'ibvs-est', 'ibvs-mean', 'ibvs-partitioned', 'pbvs'\]"):
        validate("sixd", schema.METHOD, "method")


def test_sections_resolve_and_pass_other_keys_through():
    out = schema.validate_sections({"loop": LOOP, "faults": [{"kind": "lose_all_points", "t_start": 1.0}], "scene": {"x": 1}})
    assert out["scene"] == {"x": 1}
    assert out["faults"][0] == {"kind": "lose_all_points", "t_start": 1.0, "duration": 0.5}


def test_defaults_are_fresh_copies():
    a = validate({"kind": "rig_bump", "t": 1.0}, schema.FAULT, "f")
    a["axis"][0] = 99.0
    assert validate({"kind": "rig_bump", "t": 1.0}, schema.FAULT, "f")["axis"][0] == 0.0


def test_load_file_reports_syntax_errors(tmp_path):
    good = tmp_path / "a.toml"
    good.write_text("[loop]\ncontrol_period = 0.004\n")
    assert schema.load_file(good) == {"loop": {"control_period": 0.004}}
    bad = tmp_path / "b.json"
    bad.write_text('{"setup": ')
    with pytest.raises(ConfigError, match="b.json: expected valid JSON"):
        schema.load_file(bad)
    with pytest.raises(ConfigError, match="expected a readable file"):
        schema.load_file(tmp_path / "missing.json")


def _nested(depth: int):
    node: dict = {}
    for _ in range(depth):
        node = {"a": node}
    return node


def test_in_process_documents_nested_too_deep_are_refused_not_recursed():
    # a file reader stops at 32 levels; a dict built in Python reaches the validator directly, and
    # formatting it in the message used to recurse once per level (RecursionError at ~1,000)
    d = stereo_file()
    d["seed"] = _nested(2000)
    with pytest.raises(ConfigError, match=r"^seed\.a\.a.*: expected tables and lists nested at most 32 levels"):
        trials.parse_trial_set(d)
    from stereo6d.experiment import validate as validate_config

    with pytest.raises(ConfigError, match="nested at most 32 levels"):
        validate_config({"experiment": {"entry": "experiments.e1_pi_rotation:run"}, "x": _nested(2000)})


def test_a_refused_value_is_shown_bounded():
    d = stereo_file()
    d["seed"] = _nested(20)  # within the depth limit: the message shows a bounded excerpt
    with pytest.raises(ConfigError) as info:
        trials.parse_trial_set(d)
    text = str(info.value)
    assert text.startswith("seed: expected an integer") and len(text) < 140 and "{'a': {'a'" in text
