"""The batched Monte Carlo path equals the single-trial runner, trial by trial."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.stereo import StereoRig
from stereo6d.trials import parse_trial_set, run_trial, run_trials_batched

CAM = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
T_B_CL = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
P_EE = 0.04 * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
T_GOAL = T_B_CL @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])
ROW_KEYS = ("final_position_error_m", "final_rotation_error_deg", "final_feature_error_px", "initial_distance_m",
            "max_distance_m", "final_distance_m")


def _rig(cam: PinholeCamera, baseline: float, T_b_cl: np.ndarray) -> dict:
    return {"left": cam.to_dict(), "right": cam.to_dict(), "T_b_cl": T_b_cl.tolist(),
            "T_cl_cr": se3.make_T(np.eye(3), [baseline, 0.0, 0.0]).tolist()}


def _initial_poses(rng: np.random.Generator, n: int, spread_m: float, max_angle_deg: float) -> list[np.ndarray]:
    """Large displacements about the left camera's axes, the first a half turn about the optical axis
    (a knife edge: rounding decides which way the angle error wraps)."""
    R_b_cl = T_B_CL[:3, :3]
    c_b = se3.transform_points(T_GOAL, P_EE.mean(axis=0)[None])[0]
    poses = []
    for k in range(n):
        angle = math.pi if k == 0 and max_angle_deg >= 180 else rng.uniform(0.0, math.radians(max_angle_deg))
        R_b = R_b_cl @ se3.exp_so3(angle * np.eye(3)[2 if k == 0 else k % 3]) @ R_b_cl.T
        p = rng.normal(size=3)
        p *= spread_m * rng.uniform() / np.linalg.norm(p)
        poses.append(se3.make_T(R_b, c_b - R_b @ c_b + R_b_cl @ p) @ T_GOAL)
    return poses


def _trial_sets(n: int, seed: int, *, noise: float = 0.0, max_steps: int = 400, lost: str = "continue", gain: float = 3.0,
                spread_m: float = 0.15, max_angle_deg: float = 180.0, **options) -> list:
    """One trial set per trial, each with its own drawn nominal rig (as E2): focal length, principal
    point, baseline and the assumed rig orientation wrong."""
    rng = np.random.default_rng(seed)
    sets = []
    for k, T_initial in enumerate(_initial_poses(rng, n, spread_m, max_angle_deg)):
        f = 800.0 * (1.0 + rng.uniform(-0.1, 0.1))
        nominal = PinholeCamera(f, f, 320.0 + rng.uniform(-20, 20), 240.0 + rng.uniform(-20, 20), 640, 480)
        T_b_cl_nominal = se3.make_T(T_B_CL[:3, :3] @ se3.random_rotation(rng, math.radians(20.0)), T_B_CL[:3, 3])
        sets.append(parse_trial_set({
            "setup": "eye_to_hand_stereo",
            "rig": _rig(CAM, 0.12, T_B_CL),
            "nominal_rig": _rig(nominal, 0.12 * (1.0 + rng.uniform(-0.1, 0.1)), T_b_cl_nominal),
            "marker_points": P_EE.tolist(),
            "controller": {"gain": gain, "dt": 0.01, "max_steps": max_steps, "feature_tolerance_px": 0.05,
                           "on_features_lost": lost, **options},
            "pixel_noise_px": noise, "seed": seed,
            "trials": [{"id": f"t{k:02d}", "T_b_ee_initial": T_initial.tolist(), "T_b_ee_desired": T_GOAL.tolist()}],
        }))
    return sets


def _assert_same(sets, method, options=None, traces=False):
    single = [run_trial(ts, 0, method, options) for ts in sets]
    batched = run_trials_batched([(ts, 0) for ts in sets], method, options, traces=traces)
    for a, b in zip(single, batched):
        assert (b.row["id"], b.row["status"], b.row["steps"]) == (a.row["id"], a.row["status"], a.row["steps"])
        assert b.row["features_left_image"] == a.row["features_left_image"]
        assert b.row["success"] == a.row["success"]
        for key in ROW_KEYS:
            assert b.row[key] == pytest.approx(a.row[key], abs=1e-9, rel=0, nan_ok=True), (a.row["id"], key)
        np.testing.assert_array_equal(b.T_true[-1], a.T_true[-1], err_msg=a.row["id"])  # the same arithmetic, to the bit
    return single, batched


@pytest.mark.parametrize("method, options", [
    ("6d", None),
    ("6d-smc", None),
    ("ibvs", None),
    ("ibvs-est", None),
    ("ibvs", {"interaction": "desired", "depth": "desired"}),
    ("ibvs-mean", None),
    ("ibvs", {"depth": "constant", "solver": "damped_least_squares", "damping": 5.0}),
    ("ibvs-partitioned", None),
    ("ibvs-partitioned", {"depth": "estimated"}),
    ("ibvs-partitioned", {"interaction": "desired", "depth": "desired"}),
    ("ibvs-partitioned", {"interaction": "mean", "solver": "damped_least_squares", "damping": 5.0}),
    ("pbvs", {}),
    ("2.5d", None),
])
def test_batched_trials_equal_single_trials(method, options):
    sets = _trial_sets(5, seed=11)
    if method == "pbvs":
        sets = [parse_trial_set({**_as_dict(ts), "controller": {**_as_dict(ts)["controller"], "gain": 0.03}}) for ts in sets]
    single, _ = _assert_same(sets, method, options)
    assert any(r.row["status"] == "converged" for r in single)


def test_statuses_other_than_converged_and_noise_are_the_same():
    """Features lost (stop), divergence and running out of steps, and pixel noise drawn per trial."""
    unstable = _trial_sets(6, seed=5, lost="stop", max_steps=150, gain=250.0, spread_m=0.5)
    single, _ = _assert_same(unstable, "ibvs")
    diverging, _ = _assert_same(_trial_sets(3, seed=6, max_steps=150, gain=250.0, spread_m=0.005, max_angle_deg=1.0), "ibvs")
    noisy = _trial_sets(3, seed=2, noise=0.3, max_steps=120)
    noisy, _ = _assert_same(noisy, "6d")
    statuses = {r.row["status"] for r in single + diverging + noisy}
    assert {"features_lost", "max_steps"} <= statuses and statuses & {"diverged", "singular"}, statuses


def test_partitioned_stops_and_traces_are_the_same():
    """Partitioned IBVS: features lost (stop), running out of steps and pixel noise, and its traces."""
    unstable, _ = _assert_same(_trial_sets(6, seed=5, lost="stop", max_steps=150, gain=250.0, spread_m=0.5), "ibvs-partitioned")
    noisy, batched = _assert_same(_trial_sets(3, seed=2, noise=0.3, max_steps=120), "ibvs-partitioned", traces=True)
    assert {"features_lost", "max_steps"} <= {r.row["status"] for r in unstable + noisy}
    for a, b in zip(noisy, batched):
        for key in ("command", "cond", "theta_z_error_rad", "log_sigma_ratio", "depth_mean_m"):
            np.testing.assert_allclose(b.result.trace[key], a.result.trace[key], rtol=0, atol=1e-9, err_msg=key)


def test_partitioned_octagon_marker_with_lost_features():
    """Eight marker points: a trial whose law is undefined (a point behind a camera) is masked out,
    not computed on a stand-in polygon whose points coincide."""
    k = np.arange(8) * np.pi / 4.0
    octagon = (0.05 * np.stack([np.cos(k), np.sin(k), np.zeros(8)], axis=1)).tolist()
    sets = [parse_trial_set({**_as_dict(ts), "marker_points": octagon})
            for ts in _trial_sets(6, seed=5, max_steps=150, gain=250.0, spread_m=0.5)]
    single, _ = _assert_same(sets, "ibvs-partitioned")
    assert any(r.row["status"] == "features_lost" for r in single)


def test_partitioned_trials_with_different_segments():
    """E2's draw: each trial its own goal, so its own longest desired segment (both diagonals occur)."""
    from stereo6d.bench import e2_trial_sets
    from stereo6d.control.partitioned import longest_pair
    from stereo6d.trials import make_plant

    sets = e2_trial_sets(16, {"gain": 3.0, "dt": 0.02, "max_steps": 300, "feature_tolerance_px": 0.005, "on_features_lost": "continue"})[9:]
    pairs = {longest_pair(make_plant(ts, ts.trials[0]).features_at(ts.trials[0].T_desired).views[0].uv) for ts in sets}
    assert len(pairs) > 1, pairs
    _assert_same(sets, "ibvs-partitioned")


def test_two_half_d_with_noise_lost_features_divergence_and_traces():
    """2.5d: pixel noise with the traces column by column; features leaving an image while the loop
    continues (the law's degenerate geometry ends those trials); divergence."""
    single, batched = _assert_same(_trial_sets(3, seed=2, noise=0.3, max_steps=120), "2.5d", traces=True)
    for a, b in zip(single, batched):
        assert a.result.trace.keys() == b.result.trace.keys()
        for key in a.result.trace:
            np.testing.assert_allclose(b.result.trace[key], a.result.trace[key], rtol=0, atol=1e-9, err_msg=key)
        np.testing.assert_allclose(b.T_true, a.T_true, rtol=0, atol=1e-12)
    lost, _ = _assert_same(_trial_sets(4, seed=5, max_steps=150, gain=250.0, spread_m=0.5), "2.5d")
    diverging, _ = _assert_same(_trial_sets(2, seed=6, max_steps=150, gain=250.0, spread_m=0.005, max_angle_deg=1.0), "2.5d")
    assert any(r.row["status"] == "features_lost" and r.row["steps"] > 1 for r in lost), [r.row["status"] for r in lost]
    assert {r.row["status"] for r in single} == {"max_steps"} and {r.row["status"] for r in diverging} == {"diverged"}


def test_batch_of_one_equals_batch_of_many_and_traces():
    sets = _trial_sets(3, seed=3, max_steps=200)
    many = run_trials_batched([(ts, 0) for ts in sets], "6d", traces=True)
    for ts, outcome in zip(sets, many):
        (one,) = run_trials_batched([(ts, 0)], "6d", traces=True)
        assert one.row.keys() == outcome.row.keys()
        for key, value in one.row.items():
            assert value == outcome.row[key] or (value != value and outcome.row[key] != outcome.row[key]), key
        single = run_trial(ts, 0, "6d")
        for key in ("t", "feature_error_px", "all_visible", "position_error_m", "command", "W_s", "dW", "cond"):
            np.testing.assert_allclose(outcome.result.trace[key], single.result.trace[key], rtol=0, atol=1e-9, err_msg=key)
        np.testing.assert_allclose(outcome.T_true, single.T_true, rtol=0, atol=1e-12)


def test_refused_batches_name_the_reason():
    sets = _trial_sets(2, seed=1)
    with pytest.raises(ConfigError, match="method"):
        run_trials_batched([(sets[0], 0)], "no-such-method")
    other = parse_trial_set({**_as_dict(sets[1]), "controller": {**_as_dict(sets[1])["controller"], "max_steps": 7}})
    with pytest.raises(ConfigError, match="max_steps"):
        run_trials_batched([(sets[0], 0), (other, 0)], "6d")


def test_prebuilt_controllers_step_as_built_ones():
    from stereo6d.trials import build_controller, make_plant

    sets = _trial_sets(3, seed=4, max_steps=150)
    sets = [parse_trial_set({**_as_dict(ts), "controller": {**_as_dict(ts)["controller"], "gain": 0.03}}) for ts in sets]
    built = [build_controller("pbvs", ts, ts.trials[0], make_plant(ts, ts.trials[0]), {}) for ts in sets]
    given = run_trials_batched([(ts, 0) for ts in sets], "pbvs", controllers=built)
    for a, b in zip(run_trials_batched([(ts, 0) for ts in sets], "pbvs"), given):
        assert a.row.keys() == b.row.keys()
        for key, value in a.row.items():
            assert b.row[key] == pytest.approx(value, abs=0, rel=0, nan_ok=True) if isinstance(value, float) else b.row[key] == value, key
    with pytest.raises(ConfigError, match="one controller per trial"):
        run_trials_batched([(ts, 0) for ts in sets], "pbvs", controllers=built[:2])
    with pytest.raises(ConfigError, match="PBVSStereo"):
        run_trials_batched([(ts, 0) for ts in sets], "pbvs", controllers=[build_controller("6d", ts, ts.trials[0], make_plant(ts, ts.trials[0]), {})
                                                                          for ts in sets])
    with pytest.raises(ConfigError, match="options"):
        run_trials_batched([(ts, 0) for ts in sets], "pbvs", {"gain": 0.1}, controllers=built)


def test_chosen_trace_columns_are_the_full_traces_columns():
    sets = _trial_sets(3, seed=8, max_steps=120)
    full = run_trials_batched([(ts, 0) for ts in sets], "ibvs", traces=True)
    some = run_trials_batched([(ts, 0) for ts in sets], "ibvs", traces=True, trace_columns=("command", "all_visible"))
    for a, b in zip(full, some):
        assert set(b.result.trace) == {"t", "command", "all_visible"}
        for key in b.result.trace:
            np.testing.assert_array_equal(b.result.trace[key], a.result.trace[key])
        np.testing.assert_array_equal(b.T_true, a.T_true)
    with pytest.raises(ConfigError, match="comand"):
        run_trials_batched([(ts, 0) for ts in sets], "ibvs", traces=True, trace_columns=("comand",))


def test_cross3_is_numpys_cross():
    from stereo6d.linalg import cross3

    rng = np.random.default_rng(9)
    a, b = rng.normal(size=(7, 2, 3)), rng.normal(size=(2, 3))
    np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))


def _as_dict(ts) -> dict:
    from stereo6d.trials import trial_set_to_dict

    return trial_set_to_dict(ts)


def test_batched_maths_at_one_and_many():
    """The batch-axis functions at B = 1 and B > 1 give the same rows (kornia's test)."""
    from stereo6d.control.ibvs import stereo_interaction_matrix
    from stereo6d.control.pbvs import rigid_align_batch
    from stereo6d.visual_space import image_jacobian_inv, visual_error, visual_orientations

    rng = np.random.default_rng(0)
    theta = rng.uniform(-1.0, 1.0, (7, 3))
    R = np.stack([se3.random_rotation(rng) for _ in range(7)])
    rho = rng.uniform(500.0, 900.0, 7)
    many = image_jacobian_inv(theta, R, rho)
    for i in range(7):
        np.testing.assert_array_equal(image_jacobian_inv(theta[i], R[i], rho[i]), many[i])
        np.testing.assert_array_equal(image_jacobian_inv(theta[i:i + 1], R[i:i + 1], rho[i:i + 1])[0], many[i])
    W = rng.normal(size=(7, 6)) * 4
    np.testing.assert_array_equal(visual_error(W[2], W[4]), visual_error(W, W[::-1])[2])
    X = rng.normal(size=(7, 4, 3))
    R_s, ok = visual_orientations(X)
    assert ok.all()
    np.testing.assert_array_equal(visual_orientations(X[4])[0], R_s[4])
    P_b = rng.normal(size=(7, 4, 3))
    T = rigid_align_batch(P_b, se3.transform_points(np.stack([se3.make_T(r, rng.normal(size=3)) for r in R]), P_b))
    np.testing.assert_allclose(T[:, :3, :3], R, atol=1e-12)
    np.testing.assert_array_equal(rigid_align_batch(P_b[5:6], se3.transform_points(T[5], P_b[5])[None])[0], rigid_align_batch(
        P_b, se3.transform_points(T, P_b))[5])
    uv = rng.uniform(100, 500, (7, 2, 4, 2))
    Z = rng.uniform(0.5, 2.0, (7, 2, 4))
    P = rng.normal(size=(7, 2, 4, 3))
    intr = np.tile([800.0, 810.0, 320.0, 240.0], (7, 2, 1))
    R_c_b = np.stack([R, R[::-1]], axis=1)
    J = stereo_interaction_matrix(uv, Z, P, intr, R_c_b)
    assert J.shape == (7, 16, 6)
    np.testing.assert_array_equal(stereo_interaction_matrix(uv[6], Z[6], P[6], intr[6], R_c_b[6]), J[6])


def test_batched_log_and_exp_match_pinocchio():
    rng = np.random.default_rng(4)
    w = np.concatenate([rng.normal(size=(20, 3)), 1e-9 * rng.normal(size=(3, 3)),
                        [[np.pi, 0.0, 0.0], [0.0, 0.0, np.pi - 1e-6], [1e-14, 0.0, 0.0]]])
    R = se3.exp_so3(w)
    for i in range(len(w)):
        np.testing.assert_allclose(R[i], se3.exp_so3(w[i]), atol=1e-15)
        np.testing.assert_allclose(se3.exp_so3(se3.log_so3(R[i:i + 1])[0]), R[i], atol=1e-12)
        np.testing.assert_allclose(se3.log_so3(R[i:i + 1])[0], se3.log_so3(R[i]), atol=1e-8)


# ---------------------------------------------------------------- sweeps whose task is a batch of trials
def sweep_trials(config, rng):
    return [{"id": f"t{k:02d}", "k": k} for k in range(config["sweep"]["n_trials"])]


def _sweep_sets(config):
    return _trial_sets(config["sweep"]["n_trials"], seed=21, max_steps=120)


def sweep_task(config, trial, rng):
    return run_trial(_sweep_sets(config)[trial["k"]], 0, "6d").row


def sweep_batch_task(config, trials, rngs):
    sets = _sweep_sets(config)
    return [o.row for o in run_trials_batched([(sets[t["k"]], 0) for t in trials], "6d")]


@pytest.mark.slow
def test_a_sweep_of_batches_on_processes_and_ray_gives_the_single_trial_rows(tmp_path):
    from stereo6d.experiment import ResultsDir, load_config
    from stereo6d.sweep import SweepSettings, run_sweep

    path = tmp_path / "mc.toml"
    path.write_text('[experiment]\nname = "mc"\nentry = "stereo6d.sweep:run"\nseed = 1\n[sweep]\n'
                    'trials = "test_batch:sweep_trials"\ntask = "test_batch:sweep_task"\n'
                    'batch_task = "test_batch:sweep_batch_task"\nbatch_size = 2\nn_trials = 4\n')
    config = load_config(path)
    single = run_sweep(config, ResultsDir(tmp_path / "single"), task="test_batch:sweep_task")
    runs = [run_sweep(config, ResultsDir(tmp_path / "local"), settings=SweepSettings(workers=2, batch_size=2))]
    if pytest.importorskip("ray"):  # a local Ray instance
        runs.append(run_sweep(config, ResultsDir(tmp_path / "ray"), settings=SweepSettings(workers=2, backend="ray", batch_size=2)))
    for records in runs:
        assert [r["id"] for r in records] == [r["id"] for r in single]
        for a, b in zip(single, records):
            assert (b["result"]["status"], b["result"]["steps"]) == (a["result"]["status"], a["result"]["steps"])
            for key in ROW_KEYS:
                assert b["result"][key] == pytest.approx(a["result"][key], abs=1e-9, nan_ok=True)


def test_a_start_at_mean_depth_zero_stops_as_the_runner_does():
    """The marker edge-on through the left camera's centre (point depths +-0.04 m, mean exactly 0:
    a camera frame of exact entries): no depth scale to diverge from. The runner's rule (a depth
    ratio of 1) holds in the batch too, without a 0/0."""
    import warnings

    R_b_cl = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_b_cl = se3.make_T(R_b_cl, [0.0, 0.0, 0.0])
    R_edge_on = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    d = _as_dict(_trial_sets(1, seed=3)[0])
    d["rig"]["T_b_cl"] = d["nominal_rig"]["T_b_cl"] = T_b_cl.tolist()
    d["trials"][0]["T_b_ee_desired"] = (T_b_cl @ se3.make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0])).tolist()
    d["trials"][0]["T_b_ee_initial"] = (T_b_cl @ se3.make_T(R_edge_on, [0.0, 0.0, 0.0])).tolist()
    ts = parse_trial_set(d)
    for method in ("6d", "ibvs", "2.5d"):
        single = run_trial(ts, 0, method)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the old batch divided 0 by 0 here
            batched = run_trials_batched([(ts, 0)], method)[0]
        assert single.row["status"] == batched.row["status"] == "features_lost", method
        assert single.row["steps"] == batched.row["steps"]
