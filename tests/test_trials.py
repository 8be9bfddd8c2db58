"""Tests of stereo6d.trials: validation errors name the key, round trip, seeded generation, outputs."""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Mapping

import numpy as np
import pytest

from stereo6d.errors import ConfigError
from stereo6d.trials import (
    CSV_COLUMNS, METHOD_OPTIONS, METHODS, check_options, corke_ibvs_example, generate_trials, load_trial_set, parse_trial_set, run_trials, save_trial_set,
    trial_set_to_dict, with_controller,
)
from test_ibvs import stereo_set


def base() -> dict:
    return trial_set_to_dict(corke_ibvs_example())


def broken(path, value=KeyError):
    d = base()
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


@pytest.mark.parametrize(
    "path, value, match",
    [
        (("setup",), "eye_on_hand", "setup"),
        (("camera", "fx"), 0, r"camera\.fx"),
        (("camera", "fy"), KeyError, r"camera\.fy"),
        (("camera", "width"), 10.5, r"camera\.width"),
        (("target_points",), [[0, 0, 1]] * 3, "target_points"),
        (("target_points",), [[0, 0]] * 4, "target_points"),
        (("controller", "gain"), float("nan"), r"controller\.gain"),
        (("controller", "max_steps"), KeyError, r"controller\.max_steps"),
        (("controller", "on_features_lost"), "ignore", "on_features_lost"),
        (("trials",), [], "trials"),
        (("trials", 0, "T_target_camera_initial"), [[1, 0, 0], [0, 1, 0]], r"trials\[0\]\.T_target_camera_initial"),
        (("trials", 0, "T_target_camera_desired"), KeyError, r"trials\[0\]\.T_target_camera_desired"),
        (("trials", 0, "T_target_camera_desired"), [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4.0], [0, 0, 0, 1]], "desired feature"),
    ],
)
def test_malformed_files_name_the_key(path, value, match):
    with pytest.raises(ConfigError, match=match):
        parse_trial_set(broken(path, value))


def test_unknown_method_and_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="method"):
        run_trials(corke_ibvs_example(), "magic", tmp_path, progress=False)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ConfigError, match="bad.json"):
        load_trial_set(tmp_path / "bad.json")


def test_round_trip_both_setups(tmp_path):
    for d in (base(), stereo_set()):
        ts = parse_trial_set(d)
        save_trial_set(tmp_path / "t.json", ts)
        again = load_trial_set(tmp_path / "t.json")
        assert trial_set_to_dict(again) == trial_set_to_dict(ts)


def test_with_controller_is_parsing_the_changed_section():
    d = stereo_set()
    controller = {**d["controller"], "gain": 0.7, "depth": "estimated"}
    swapped = with_controller(parse_trial_set(d), controller)
    assert trial_set_to_dict(swapped) == trial_set_to_dict(parse_trial_set({**d, "controller": controller}))
    with pytest.raises(ConfigError, match="controller.dt"):
        with_controller(swapped, {**controller, "dt": -1.0})


def test_generate_trials_seeded_and_visible():
    a = generate_trials(corke_ibvs_example(), 5, np.random.default_rng(7))
    b = generate_trials(corke_ibvs_example(), 5, np.random.default_rng(7))
    assert [t.id for t in a.trials] == ["r000", "r001", "r002", "r003", "r004"]
    for ta, tb in zip(a.trials, b.trials):
        np.testing.assert_array_equal(ta.T_initial, tb.T_initial)
    parse_trial_set(trial_set_to_dict(a))  # valid file


def test_run_trials_writes_contract(tmp_path):
    ts = generate_trials(corke_ibvs_example(), 3, np.random.default_rng(3), max_translation_m=0.2, max_rotation_deg=20)
    summary = run_trials(ts, "ibvs", tmp_path, progress=False)
    rows = list(csv.DictReader((tmp_path / "trials.csv").open()))
    assert list(rows[0])[: len(CSV_COLUMNS)] == CSV_COLUMNS and len(rows) == 3
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert {"method", "n", "converged", "success_rate"} <= set(saved) and saved["n"] == 3
    assert summary["success_rate"] == 1.0
    trace = np.load(tmp_path / "traces" / "r000.npz")
    assert {"t", "feature_error_px", "command", "cond", "all_visible", "T_true"} <= set(trace.files)


def test_noisy_trial_replays_exactly():
    d = stereo_set(noise=0.3)
    d["controller"]["max_steps"] = 20
    from stereo6d.trials import run_trial

    ts = parse_trial_set(d)
    a, b = run_trial(ts, 0, "ibvs"), run_trial(ts, 0, "ibvs")
    np.testing.assert_array_equal(a.T_true, b.T_true)


# ------------------------------------------------------------------------------- method options
class _ReadKeys(Mapping):
    """Empty options that record every key a factory looks up (``get``, ``in``, ``[]``)."""

    def __init__(self):
        self.read: set[str] = set()

    def __getitem__(self, key):
        self.read.add(key)
        raise KeyError(key)

    def __contains__(self, key):
        self.read.add(key)
        return False

    def __iter__(self):
        return iter(())

    def __len__(self):
        return 0


def _build(method, options):
    from stereo6d.trials import build_controller, make_plant

    ts = parse_trial_set(stereo_set())
    return build_controller(method, ts, ts.trials[0], make_plant(ts, ts.trials[0]), options)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_method_options_are_the_options_each_factory_reads(method):
    read = _ReadKeys()
    _build(method, read)
    if method in ("ibvs-est", "ibvs-mean"):  # a preset reads its fixed key, then hands a copy on to make_ibvs
        assert read.read < set(METHOD_OPTIONS[method]), read.read
    else:
        assert read.read == set(METHOD_OPTIONS[method])
    for key in METHOD_OPTIONS[method]:  # each one is read: a bad value is refused by name
        with pytest.raises(ConfigError, match=re.escape(f"method {method!r}: {key}: ")):
            _build(method, {key: -1})


def test_check_options_refuses_what_a_builtin_method_does_not_take_and_leaves_external_ones_alone():
    with pytest.raises(ConfigError) as exc:
        check_options("6d", {"rho": "--option rho", "rh": "--option rh"})
    assert str(exc.value) == ("--option rh: method '6d' has no option 'rh' (did you mean 'rho'?); "
                              "its options: rho, max_linear_speed, max_angular_speed")
    with pytest.raises(ConfigError, match="^--depth: method 'pbvs' has no option 'depth'; it takes no options$"):
        check_options("pbvs", {"depth": "--depth"})
    check_options("ibvs-partitioned", {"pair": "--option pair", "damping": "--option damping"})
    check_options("my_servo:make_controller", {"anything": "--option anything"})  # its factory's to judge
    check_options("points-dls", {"anything": "--option anything"})
