"""Every shipped study config validates (full and quick); malformed variants are refused by
stereo6d.experiment.validate before anything runs, naming the key, and leave no results folder."""

from __future__ import annotations

import copy
import re

import pytest

from experiments import STUDIES, config_path
from stereo6d import schema
from stereo6d.errors import ConfigError
from stereo6d.experiment import load_config, run_experiment, validate


@pytest.mark.parametrize("quick", [False, True])
@pytest.mark.parametrize("study", STUDIES)
def test_every_shipped_config_validates(study, quick):
    validate(load_config(config_path(study), quick=quick))


def _set(config: dict, dotted: str, value) -> None:
    node = config
    *parents, leaf = dotted.split(".")
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    node[leaf] = value


def _delete(config: dict, dotted: str) -> None:
    node = config
    *parents, leaf = dotted.split(".")
    for p in parents:
        node = node[p]
    del node[leaf]


MISSING = object()

# (study, dotted key, new value or MISSING, the message must match)
MALFORMED = [
    ("e1_pi_rotation", "scene.depth_m", MISSING, r"scene\.depth_m: missing \(expected a number > 0\)"),
    ("e1_pi_rotation", "methods.sixd.method", "7d", r"methods\.sixd\.method: method '7d' is unknown: expected a built-in method"),
    ("e1_pi_rotation", "methods.ibvs_mono.setup", "trinocular", r"methods\.ibvs_mono\.setup: expected one of \['mono', 'stereo'\]"),
    ("e1_pi_rotation", "methods.pbvs.controller.dt", 0.0, r"methods\.pbvs\.controller\.dt: expected a number > 0, got 0\.0"),
    ("e1_pi_rotation", "scene.T_b_cl", [[2.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], r"scene\.T_b_cl"),
    ("e1_pi_rotation", "sweep.workers", 0, r"sweep\.workers: expected an integer >= 1, got 0"),
    ("e2_monte_carlo", "controller.max_steps", 2.5, r"controller\.max_steps: expected an integer > 0, got 2\.5"),
    ("e2_monte_carlo", "methods.ibvs.gain", float("inf"), r"methods\.ibvs\.gain: expected a finite number"),
    ("e2_monte_carlo", "calibration.focal_rel", "big", r"calibration\.focal_rel: expected a number .*got 'big'"),
    ("e2_monte_carlo", "conditioning.depth_range_m", [2.0, 0.5], r"conditioning\.depth_range_m: expected \[low, high\]"),
    ("e2_monte_carlo", "scene.eye_m", [1.2, 0.0], r"scene\.eye_m"),
    ("e3_smc", "loop.control_period_s", 0.0, r"loop\.control_period_s: expected a number > 0, got 0\.0"),
    ("e3_smc", "loop.vision_period_s", 0.001, r"loop\.vision_period_s: expected >= control_period_s"),
    ("e3_smc", "loop.features", "rendred", r"loop\.features: expected one of \['rendered', 'exact'\], got 'rendred'"),
    ("e3_smc", "controller.gains.alpah", 3.0, r"controller\.gains\.alpah: unknown key"),
    ("e3_smc", "tracking.rms_from_s", 20.0, r"tracking\.duration_s: expected > rms_from_s"),
    ("e6_payload_chattering", "payload.mass_kg", float("nan"), r"payload\.mass_kg: expected a finite number"),
    ("e6_payload_chattering", "chattering.f_min_hz", MISSING, r"chattering\.f_min_hz: missing"),
    ("e6_payload_chattering", "controller.rig_error_axis", [0.0, 0.0, 0.0], r"controller\.rig_error_axis: expected a non-zero axis"),
    ("e7_faults", "faults.0.kind", "meteor", r"faults\[0\]\.kind: expected one of .*got 'meteor'"),
    ("e7_faults", "faults.1.duration", -0.5, r"faults\[1\]\.duration: expected a number > 0, got -0\.5"),
    ("e7_faults", "loop.control_period", -1.0, r"loop\.control_period: expected a number > 0, got -1\.0"),
    ("e7_faults", "loop.max_steps", MISSING, r"loop\.max_steps: expected an integer > 0"),
    ("e7_faults", "safety.vision_timeout", 0.02, r"safety\.vision_timeout: expected > vision_period"),
    ("e7_faults", "safety.resume", "restart", r"safety\.resume: expected one of"),
    ("e7_faults", "controller.gian", 3.0, r"controller\.gian: unknown key"),
    # sizes that would exhaust memory at render time
    ("e5_rig_moved", "scene.supersampling", 10**9, r"scene\.supersampling: expected an integer >= 1 and <= 8, got"),
    ("e5_rig_moved", "animation.width", 10**9, r"animation\.width: expected an integer > 0 and <= 4096, got"),
    ("e8_robustness", "scene.supersampling", 64, r"scene\.supersampling: expected an integer >= 1 and <= 8, got"),
]


@pytest.mark.parametrize("study, key, value, match", MALFORMED, ids=[f"{s}:{k}" for s, k, _, _ in MALFORMED])
def test_malformed_configs_are_refused_before_anything_runs(tmp_path, study, key, value, match):
    config = copy.deepcopy(load_config(config_path(study), quick=True))
    if value is MISSING:
        _delete(config, key)
    else:
        _set(config, key, value)
    out = tmp_path / "results"
    with pytest.raises(ConfigError, match=match):
        run_experiment(config, out, progress=False)
    assert not out.exists()


def test_malformed_variants_cover_every_owned_study():
    owned = {"e1_pi_rotation", "e2_monte_carlo", "e3_smc", "e6_payload_chattering", "e7_faults"}
    assert owned <= {s for s, *_ in MALFORMED}
    assert len(MALFORMED) >= 10


def test_a_study_declaring_its_own_loop_format_is_not_held_to_the_shared_one():
    """E3's ``[loop]`` has keys of its own (``control_period_s``...): its spec replaces
    stereo6d.schema.LOOP, which would refuse them."""
    config = load_config(config_path("e3_smc"))
    with pytest.raises(ConfigError, match=re.escape("loop.control_period_s: unknown key")):
        schema.validate_sections(config)
    validate(config)
