"""E1: the pi-rotation conundrum and large-displacement positioning.

Methods (``[methods.<name>]`` tables): monocular eye-in-hand IBVS, stacked stereo eye-to-hand IBVS,
stereo PBVS and the proportional 6D law, all on the ideal kinematic plants of
:mod:`stereo6d.trials` with a calibrated rig (calibration errors are E2's subject).

Geometry: at the goal the 4-point square faces the (left) camera at ``scene.depth_m`` on its optical
axis, its frame aligned with the camera's. A displacement ``T_off`` (4, 4) moves the marker in its own
frame: eye-to-hand ``T_cl_ee = T_cl_ee* T_off``; eye-in-hand the target moves the same way relative
to the camera, ``T_c_target = T_c_target* T_off``, so the monocular image equals the left image.

1. ``[pi_rotation]``: ``T_off = Rz(angle)`` about the optical axis, for each ``angles_deg``. Known
   behaviour (method.md §5): at 180 deg monocular IBVS translates along the optical axis and
   retreats without converging; PBVS and 6D rotate in place; stereo IBVS converges, with a depth
   excursion. Metrics per method and angle: outcome, ``max_distance_ratio`` (largest / initial
   camera-to-marker distance).
2. ``[large_displacement]``: random ``T_off`` (uniform axis, angle uniform up to
   ``max_rotation_deg``, translation uniform in a ball of ``max_translation_m``), rejected unless
   every point is visible in every camera at the start; run as a resumable sweep (``[sweep]``).
   Metrics: success rate per method (:data:`stereo6d.trials.SUCCESS_TOLERANCE`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from stereo6d import schema, se3
from stereo6d.draws import ball_offset, unit_vector
from stereo6d.errors import ConfigError
from stereo6d.experiment import SWEEP, Progress, ResultsDir, named_tables
from stereo6d.metrics import camera_marker_distance
from stereo6d.sweep import run_sweep
from stereo6d.trials import TrialSet, is_batched, make_plant, parse_trial_set, run_trial, run_trials_batched

SETUPS = ("mono", "stereo")

#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "scene": schema.obj(
        {
            "depth_m": schema.number(gt=0),
            "marker_side_m": schema.number(gt=0),
            "baseline_m": schema.number(gt=0),
            "pixel_noise_px": schema.number(ge=0, default=0.0),
            "camera": schema.CAMERA,
            "T_b_cl": schema.transform(),
        }
    ),
    "methods": named_tables(
        schema.obj({"setup": schema.string(choices=SETUPS), "method": schema.METHOD, "controller": schema.TRIAL_CONTROLLER})
    ),
    "pi_rotation": schema.obj({"angles_deg": schema.list_of(schema.number(), min_items=1)}),
    "large_displacement": schema.obj(
        {
            "n_trials": schema.integer(gt=0),
            "max_rotation_deg": schema.number(ge=0, le=180),
            "max_translation_m": schema.number(ge=0),
            "max_attempts": schema.integer(gt=0),
        }
    ),
    "sweep": SWEEP,
}


# --------------------------------------------------------------------------------------- scene
def marker_points(side_m: float) -> np.ndarray:
    """The square marker (4, 3) [m] in its own frame, cyclic order, in the z = 0 plane."""
    h = 0.5 * side_m
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


def trial_set(config: Mapping, method: str, offsets: Mapping[str, np.ndarray]) -> TrialSet:
    """The trial set of ``methods.<method>`` with one trial per ``{id: T_off}``.

    Parameters
    ----------
    config : mapping
        Resolved E1 config.
    method : str
        A ``[methods]`` key.
    offsets : mapping id -> (4, 4)
        Marker displacements in the marker frame at the goal (module docstring).
    """
    scene, m = config["scene"], config["methods"][method]
    T_c_target_goal = se3.make_T(np.eye(3), [0.0, 0.0, float(scene["depth_m"])])
    P = marker_points(float(scene["marker_side_m"])).tolist()
    common = {"controller": dict(m["controller"]), "pixel_noise_px": float(scene.get("pixel_noise_px", 0.0))}
    if m["setup"] == "mono":
        trials = [
            {"id": tid, "T_target_camera_initial": se3.inv(T_c_target_goal @ T_off).tolist(),
             "T_target_camera_desired": se3.inv(T_c_target_goal).tolist()}
            for tid, T_off in offsets.items()
        ]
        return parse_trial_set({"setup": "eye_in_hand_mono", "camera": scene["camera"], "target_points": P, "trials": trials, **common})
    T_b_cl = np.asarray(scene["T_b_cl"], float)
    T_b_goal = T_b_cl @ T_c_target_goal
    rig = {"left": scene["camera"], "right": scene["camera"], "T_b_cl": T_b_cl.tolist(),
           "T_cl_cr": se3.make_T(np.eye(3), [float(scene["baseline_m"]), 0.0, 0.0]).tolist()}
    trials = [
        {"id": tid, "T_b_ee_initial": (T_b_goal @ T_off).tolist(), "T_b_ee_desired": T_b_goal.tolist()}
        for tid, T_off in offsets.items()
    ]
    return parse_trial_set({"setup": "eye_to_hand_stereo", "rig": rig, "marker_points": P, "trials": trials, **common})


def _outcome(ts: TrialSet, index: int, method: str) -> tuple[dict, Any]:
    """Run trial ``index`` with the registry ``method`` (``ibvs``, ``pbvs``, ``6d``...); the
    JSON-able outcome and the :class:`stereo6d.trials.TrialOutcome`."""
    run = run_trial(ts, index, method)
    return _summary(run), run


def _summary(run: Any) -> dict:
    """The JSON-able outcome of a :class:`stereo6d.trials.TrialOutcome` (its trace has ``cond``)."""
    row = run.row
    cond = run.result.trace.get("cond")
    outcome = {
        "status": row["status"],
        "success": row["success"],
        "steps": row["steps"],
        "final_position_error_mm": 1e3 * row["final_position_error_m"],
        "final_rotation_error_deg": row["final_rotation_error_deg"],
        "final_feature_error_px": row["final_feature_error_px"],
        "max_distance_ratio": row["max_distance_m"] / row["initial_distance_m"],
        "features_left_image": row["features_left_image"],
        "cond_max": float(np.nanmax(cond)) if cond is not None and np.any(np.isfinite(cond)) else None,
        "time_to_converge_s": row["time_to_converge_s"],
    }
    return outcome


# ---------------------------------------------------------------------------------- pi rotation
def pi_rotation(config: Mapping, out: ResultsDir, progress: Progress) -> dict:
    """Part 1: every method at every ``pi_rotation.angles_deg``; traces ``pi_<method>_<angle>``."""
    angles = [float(a) for a in config["pi_rotation"]["angles_deg"]]
    metrics: dict[str, dict] = {}
    with progress.bar(len(angles) * len(config["methods"]), "pi rotation") as bar:
        for name in config["methods"]:
            for angle in angles:
                tid = f"pi_{name}_{angle:g}"
                ts = trial_set(config, name, {tid: se3.make_T(se3.exp_so3([0.0, 0.0, math.radians(angle)]), np.zeros(3))})
                outcome, run = _outcome(ts, 0, config["methods"][name]["method"])
                trial = ts.trials[0]
                plant = make_plant(ts, trial)
                poses = run.T_true[: run.result.steps]
                uv = np.array([[v.uv for v in plant.features_at(T).views] for T in poses])
                desired = plant.features_at(trial.T_desired)
                cameras = [ts.camera] if ts.camera is not None else [ts.rig.left, ts.rig.right]
                out.save_run(tid, run.result, extra={
                    "uv": uv.reshape(len(poses), len(desired.views), -1, 2),
                    "uv_desired": np.array([v.uv for v in desired.views]),
                    "image_size": np.array([[c.width, c.height] for c in cameras]),
                    "distance_m": camera_marker_distance(run.T_true, ts.points, ts.T_b_cl)[: run.result.steps],
                })
                metrics.setdefault(name, {})[f"{angle:g}"] = outcome
                out.metrics.setdefault("pi_rotation", {})[name] = metrics[name]
                bar.update(1)
    return metrics


# --------------------------------------------------------------------------- large displacement
def large_displacement_trials(config: Mapping, rng: np.random.Generator) -> list[dict]:
    """Random marker displacements visible in every camera of every setup (the ``[sweep]``
    trial generator). Trial: ``{"id", "rotvec": (3,) rad, "p": (3,) m}``."""
    ld = config["large_displacement"]
    probes = {name: trial_set(config, name, {"probe": np.eye(4)}) for name in config["methods"]}
    trials: list[dict] = []
    for _ in range(int(ld["max_attempts"])):
        if len(trials) == int(ld["n_trials"]):
            break
        rotvec = unit_vector(rng) * math.radians(float(ld["max_rotation_deg"])) * rng.uniform()
        p = ball_offset(rng, float(ld["max_translation_m"]))
        T_off = se3.make_T(se3.exp_so3(rotvec), p)
        if all(_visible(ts, T_off) for ts in probes.values()):
            trials.append({"id": f"r{len(trials):03d}", "rotvec": rotvec.tolist(), "p": p.tolist()})
    if len(trials) < int(ld["n_trials"]):
        raise ConfigError(f"large_displacement.n_trials: found only {len(trials)} visible draws in max_attempts = {ld['max_attempts']}")
    return trials


def _visible(ts: TrialSet, T_off: np.ndarray) -> bool:
    goal = ts.trials[0].T_desired
    T = se3.inv(se3.inv(goal) @ T_off) if ts.T_b_cl is None else goal @ T_off
    return make_plant(ts, ts.trials[0]).features_at(T).all_visible


def large_displacement_trial(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task: one displacement, every method (``{"methods": {name: outcome}}``)."""
    return large_displacement_batch(config, [trial], [rng])[0]


def large_displacement_batch(config: Mapping, trials: list[Mapping], rngs: list[np.random.Generator]) -> list[dict]:
    """The batch task (``sweep.batch_task``): the displacements of a chunk, every method; the
    eye-to-hand methods step the chunk's trials together (:mod:`stereo6d.batch`), the others run
    them one by one. One result per trial, as :func:`large_displacement_trial`'s."""
    offsets = {t["id"]: se3.make_T(se3.exp_so3(np.asarray(t["rotvec"], float)), np.asarray(t["p"], float)) for t in trials}
    results = [{"rotation_deg": math.degrees(float(np.linalg.norm(t["rotvec"]))), "translation_m": float(np.linalg.norm(t["p"])),
                "methods": {}} for t in trials]
    for name in config["methods"]:
        ts = trial_set(config, name, offsets)
        method = config["methods"][name]["method"]
        if is_batched(ts, method):
            runs = run_trials_batched([(ts, i) for i in range(len(trials))], method, traces=True)
        else:
            runs = [run_trial(ts, i, method) for i in range(len(trials))]
        for result, run in zip(results, runs):
            result["methods"][name] = _summary(run)
    return results


def _rates(records: list[dict]) -> dict[str, float]:
    names = records[0]["result"]["methods"] if records else {}
    return {m: float(np.mean([r["result"]["methods"][m]["success"] for r in records])) for m in names}


# ------------------------------------------------------------------------------------------ study
def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E1 (both parts); returns the metrics and the README headline."""
    pi = pi_rotation(config, out, progress)
    records = run_sweep(config, out, trials=large_displacement_trials(config, rng), progress=progress)
    out.write_json("large_displacement.json", [{"id": r["id"], "trial": r["trial"], "result": r["result"]} for r in records])
    rates = _rates(records)
    out.metrics.update(pi_rotation=pi, success_rate=rates, n_trials=len(records))
    worst = max(float(a) for a in config["pi_rotation"]["angles_deg"])
    headline = [f"pi_rotation.{m}.{worst:g}.{k}" for m in pi for k in ("status", "max_distance_ratio")]
    headline += [f"success_rate.{m}" for m in rates] + ["n_trials"]
    return {"metrics": out.metrics, "headline": headline}


def bench_sweep_speedup(n_trials: int = 12) -> float:
    """Wall-time speed-up of the large-displacement sweep from 1 to 2 local worker processes (the
    quick config with ``n_trials`` trials, fresh folders; every trial runs every method)."""
    import tempfile
    import time

    from experiments import config_path
    from stereo6d.experiment import load_config, parse_assignment
    from stereo6d.sweep import SweepSettings

    config = load_config(config_path("e1_pi_rotation"), quick=True,
                         overrides=[parse_assignment(f"large_displacement.n_trials={n_trials}")])
    trials = large_displacement_trials(config, np.random.default_rng(config["experiment"]["seed"]))
    seconds = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            t0 = time.perf_counter()
            run_sweep(config, ResultsDir(f"{tmp}/w{workers}"), trials=trials, settings=SweepSettings(workers=workers))
            seconds.append(time.perf_counter() - t0)
    return seconds[0] / seconds[1]
