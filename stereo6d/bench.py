"""``stereo6d bench``: performance figures as one JSON object.

:data:`BENCHMARKS` names each figure's function by its import path; the library's figures are the
functions below (the simulator's live in :mod:`sim.plant`, the rendered studies' and the sweep's in
:mod:`experiments.bench_rendered`, the ideal sweep's in :mod:`experiments.e1_pi_rotation`). Keys are
a stable contract: add, never rename (``sweep_speedup_2_workers`` is measured on rendered tasks
now, the E1 figure it was is ``sweep_speedup_2_workers_ideal``).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable

import numpy as np

from stereo6d import schema, se3
from stereo6d.camera import PinholeCamera
from stereo6d.control.sixd import SixDController
from stereo6d.control.sliding_mode import SmcInputs, init_smc_state, make_smc_params, smc_torque_step
from stereo6d.dynamics import default_xarm6_urdf, load_arm
from stereo6d.errors import ConfigError
from stereo6d.plants import FreeFlyingEndEffector, Observation
from stereo6d.runner import LoopSettings, run
from stereo6d.scene import square_marker
from stereo6d.stereo import StereoRig
from stereo6d.trials import build_controller, corke_ibvs_example, make_plant
from stereo6d.visual_space import VisualSpace, image_jacobian

BENCHMARKS: dict[str, str] = {
    "ibvs_step_us": "stereo6d.bench:ibvs_step_us",
    "pbvs_step_us": "stereo6d.bench:pbvs_step_us",
    "visual_pose_us": "stereo6d.bench:visual_pose_us",
    "sixd_step_us": "stereo6d.bench:sixd_step_us",
    "ideal_loop_realtime_factor": "stereo6d.bench:ideal_loop_realtime_factor",
    "smc_step_us": "stereo6d.bench:smc_step_us",
    "render_stereo_ms": "sim.plant:bench_render_stereo_ms",
    "render_stereo_full_ms": "sim.plant:bench_render_stereo_full_ms",
    "detect_ms": "sim.plant:bench_detect_ms",
    "rendered_loop_realtime_factor": "sim.plant:bench_rendered_loop_realtime_factor",
    "rendered_loop_realtime_factor_camera_processes": "sim.plant:bench_rendered_loop_realtime_factor_camera_processes",
    "sweep_speedup_2_workers": "experiments.bench_rendered:sweep_speedup_2_workers",
    "sweep_speedup_2_workers_e8_map": "experiments.bench_rendered:sweep_speedup_2_workers_e8_map",
    "sweep_speedup_2_workers_ideal": "experiments.e1_pi_rotation:bench_sweep_speedup",
    "rendered_trial_realtime_factor": "experiments.bench_rendered:rendered_trial_realtime_factor",
    "rendered_runs_per_hour_2_workers": "experiments.bench_rendered:rendered_runs_per_hour_2_workers",
    "rendered_trial_realtime_factor_point_regions": "experiments.bench_rendered:rendered_trial_realtime_factor_point_regions",
    "rendered_runs_per_hour_2_workers_point_regions": "experiments.bench_rendered:rendered_runs_per_hour_2_workers_point_regions",
    "rendered_trial_realtime_factor_whole_regions": "experiments.bench_rendered:rendered_trial_realtime_factor_whole_regions",
    "rendered_runs_per_hour_2_workers_whole_regions": "experiments.bench_rendered:rendered_runs_per_hour_2_workers_whole_regions",
    "rendered_worker_imports_s": "experiments.bench_rendered:rendered_worker_imports_s",
    "e8_worker_imports_s": "experiments.bench_rendered:e8_worker_imports_s",
    "rendered_sweep_worker_imports_s": "experiments.bench_rendered:rendered_sweep_worker_imports_s",
    "e8_sweep_worker_imports_s": "experiments.bench_rendered:e8_sweep_worker_imports_s",
    "cpu_speedup_2_processes": "experiments.bench_rendered:cpu_speedup_2_processes",
    "mc_6d_trial_step_us": "stereo6d.bench:mc_6d_trial_step_us",
    "mc_ibvs_trial_step_us": "stereo6d.bench:mc_ibvs_trial_step_us",
    "e2_full_s": "experiments.monte_carlo:bench_full_s",
}


def median_us(fn: Callable[[], object], n: int = 1000, warmup: int = 20) -> float:
    """Median wall time of ``fn()`` over ``n`` calls [us], after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    samples = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return float(np.median(samples) * 1e6)


def run_benchmarks(keys: list[str] | None = None) -> dict[str, float]:
    """Run the named benchmarks (all by default) and return ``{key: value}``."""
    out: dict[str, float] = {}
    for key in keys or list(BENCHMARKS):
        module, func = BENCHMARKS[key].split(":")
        out[key] = float(getattr(importlib.import_module(module), func)())
    return out


# ----------------------------------------------------------------------- the baselines (Corke's example)
def _corke_iteration_us(method: str) -> float:
    # one closed-loop iteration on the ideal plant: observe, the method's step, integrate the pose
    trial_set = corke_ibvs_example()
    trial = trial_set.trials[0]
    plant = make_plant(trial_set, trial)
    controller = build_controller(method, trial_set, trial, plant, {})

    def iteration() -> None:
        out = controller.step(None, plant.observe(), None, plant.time, 1.0)
        plant.apply(out.command, 1.0)

    return median_us(iteration, n=2000)


def ibvs_step_us() -> float:
    """Median time [us] of one closed-loop iteration of Corke's 4-point monocular IBVS example on the
    ideal plant: observe (project), build ``L_hat`` (CURRENT, TRUE depth), solve, integrate the pose.
    Key ``ibvs_step_us``."""
    return _corke_iteration_us("ibvs")


def pbvs_step_us() -> float:
    """Median time [us] of one closed-loop iteration of monocular PBVS (SQPnP) on the ideal plant,
    Corke's 4-point example: observe, estimate the pose, interpolate, integrate the pose. Key
    ``pbvs_step_us``."""
    return _corke_iteration_us("pbvs")


# ------------------------------------------------------------------------------ the 6D laws
def ideal_eye_to_hand_setup() -> tuple[FreeFlyingEndEffector, SixDController, np.ndarray]:
    """A rectified rig 1.2 m in front of an 8 cm square marker, the rig orientation guessed 20 deg off,
    the goal 0.1 m and 30 deg away: the ideal plant, the proportional 6D law (gain 2, goal taught by
    showing) and ``T_b_ee_desired`` (4, 4)."""
    cam = PinholeCamera(800.0, 800.0, 320.0, 240.0, 640, 480)
    rig = StereoRig.rectified(cam, 0.12)
    T_b_cl = se3.look_at([1.2, 0.0, 0.8], [0.0, 0.0, 0.5])
    P_ee = square_marker(0.04)
    T_b_ee_desired = T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 1.0])
    T_b_ee = se3.make_T(se3.exp_so3([0.2, 0.4, 0.3]) @ T_b_ee_desired[:3, :3], T_b_ee_desired[:3, 3] + [0.05, 0.05, -0.05])
    plant = FreeFlyingEndEffector(rig, T_b_cl, P_ee, T_b_ee)
    R_assumed = se3.exp_so3([0.0, 0.0, np.radians(20.0)]) @ T_b_cl[:3, :3]
    controller = SixDController.teach_by_showing(VisualSpace(rig), R_assumed, plant.features_at(T_b_ee_desired), gain=2.0)
    return plant, controller, T_b_ee_desired


def visual_pose_us() -> float:
    """Median time [us] of one 6D visual pose, 16 pixel coordinates in, ``W_s`` out (rectified
    closed form, :meth:`stereo6d.visual_space.VisualSpace.pose`). Key ``visual_pose_us``."""
    plant, controller, _ = ideal_eye_to_hand_setup()
    obs = plant.observe()
    uv_l, uv_r = obs.views[0].uv, obs.views[1].uv
    return median_us(lambda: controller.space.pose(uv_l, uv_r), n=5000)


def sixd_step_us() -> float:
    """Median time [us] of one 6D control iteration on a fresh vision frame (the frame cache missed):
    ``W_s`` from the 16 pixel coordinates, ``J_img_hat^-1``, ``cond``, the proportional command.
    Observing and integrating the plant are not included (they belong to the plant). Key
    ``sixd_step_us`` (target <= 60)."""
    plant, controller, _ = ideal_eye_to_hand_setup()
    obs = plant.observe()
    state = controller.initial_state(obs, None)
    return median_us(lambda: controller.step(state, Observation(obs.t, obs.views), None, 0.0, 0.004), n=5000)


def ideal_loop_realtime_factor(duration_s: float = 4.0, runs: int = 5) -> float:
    """Simulated seconds per wall-clock second of the ideal eye-to-hand loop with the proportional 6D
    law through :func:`stereo6d.runner.run`: control 4 ms, vision 30 ms (zero-order hold), ground-truth
    pose errors logged; the median over ``runs`` runs of ``duration_s`` from the same start after one
    warm-up run, like the other keys (:func:`median_us`: a fresh process runs its first few thousand
    steps ~7 % slower). Key ``ideal_loop_realtime_factor`` (target >= 200)."""
    settings = LoopSettings(control_period=0.004, vision_period=0.030, max_steps=int(round(duration_s / 0.004)),
                            feature_tolerance_px=None)
    factors = []
    for _ in range(runs + 1):
        plant, controller, T_desired = ideal_eye_to_hand_setup()
        desired = plant.features_at(T_desired)
        t0 = time.perf_counter()
        result = run(plant, controller, settings, desired=desired, T_desired=T_desired)
        factors.append(result.steps * settings.control_period / (time.perf_counter() - t0))
    return float(np.median(factors[1:]))


# ------------------------------------------------------------------------ the sliding-mode law
def smc_step_us(n_steps: int = 2000) -> float:
    """Median wall time [us] of one :func:`stereo6d.control.sliding_mode.smc_torque_step` (adaptive
    variant, Slotine-Li regressor included) on the xArm6 model of ``pybullet_data``, over
    ``n_steps`` >= 1000 steps of a fixed state (the surface and ``Theta_hat`` advance). Inputs are
    validated once, outside the loop, as :class:`stereo6d.control.sliding_mode.SlidingModeController`
    does. Key ``smc_step_us`` (target <= 100).
    """
    if n_steps < 1000:
        raise ConfigError(f"smc_step_us: expected n_steps >= 1000, got {n_steps}")
    dyn = load_arm(default_xarm6_urdf(), np.eye(4))
    q0 = np.array([0.0, -0.6, -1.2, 0.0, 1.3, 0.0])
    theta_hat0 = 0.5 * dyn.theta
    params = make_smc_params(dyn, q0, theta_hat0)
    state = init_smc_state(theta_hat0)
    J_img_hat = image_jacobian(np.array([0.1, -0.2, 0.3]), se3.exp_so3([0.3, -0.2, 0.1]), 6.7e3)
    inputs = SmcInputs.checked(q0, np.full(6, 0.1), np.ones(6), J_img_hat, np.zeros(6), np.zeros(6), np.zeros(6))
    times = np.empty(n_steps)
    for k in range(n_steps):
        t0 = time.perf_counter()
        _, state, _ = smc_torque_step(state, inputs, dyn, params, 0.004)
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


# ------------------------------------------------------------------------------- batched Monte Carlo
def e2_trial_sets(n_trials: int, controller: dict) -> list:
    """``n_trials`` trial sets of E2's draw (the recipe of the ``e2`` suite,
    ``stereo6d/suites/e2_v1.toml``: :func:`stereo6d.trial_suites.e2_suite`, one drawn nominal rig per
    trial, seeded) with the given ``controller`` section."""
    from stereo6d.trial_suites import SUITES_DIR, e2_suite
    from stereo6d.trials import parse_trial_set

    recipe = schema.load_file(SUITES_DIR / "e2_v1.toml")
    recipe["trials"] = {**recipe["trials"], "n_trials": int(n_trials)}
    recipe["controller"] = dict(controller)
    suite = e2_suite(recipe, np.random.default_rng(recipe["seed"]))
    return [parse_trial_set(case["trial_set"]) for case in suite["cases"]]


def mc_trial_step_us(method: str, gain: float, n_trials: int = 500, n_steps: int = 200) -> float:
    """Wall time [us] per trial per control step of ``n_trials`` E2 trials stepped together by
    :func:`stereo6d.batch.run_batch` (vision every step, no trace), the median of 3 runs of
    ``n_steps`` steps from the start after a warm-up run; the feature tolerance is never reached,
    so every trial steps every step unless it stops (the count is of the steps actually taken)."""
    from stereo6d.batch import run_batch
    from stereo6d.trials import prepare_batch

    controller = {"gain": gain, "dt": 0.01, "max_steps": n_steps, "feature_tolerance_px": 1e-12, "on_features_lost": "continue"}
    items = [(ts, 0) for ts in e2_trial_sets(n_trials, controller)]
    samples = []
    for _ in range(4):
        plant, law, settings, uv_desired, T_desired = prepare_batch(items, method)
        t0 = time.perf_counter()
        result = run_batch(plant, law, settings, uv_desired, T_desired)
        samples.append((time.perf_counter() - t0) / int(result.steps.sum()) * 1e6)
    return float(np.median(samples[1:]))


def mc_6d_trial_step_us() -> float:
    """Cost [us] per trial per control step of the proportional 6D law, 500 E2 trials stepping
    together (:func:`mc_trial_step_us`). Key ``mc_6d_trial_step_us``."""
    return mc_trial_step_us("6d", 3.0)


def mc_ibvs_trial_step_us() -> float:
    """Cost [us] per trial per control step of stacked stereo IBVS (current L, true depths), 500 E2
    trials stepping together (:func:`mc_trial_step_us`). Key ``mc_ibvs_trial_step_us``."""
    return mc_trial_step_us("ibvs", 3.0)
