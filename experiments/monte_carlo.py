"""E2: Monte Carlo study of the 6D methods against stacked stereo IBVS and stereo PBVS.

Every trial is one eye-to-hand trial set (:mod:`stereo6d.trials`) with its own nominal rig, run by
every method of ``[methods]`` through :func:`stereo6d.trials.run_trial`, so all methods see the
identical trial. Trial ``k``:

* the goal: the marker facing the left camera at ``scene.goal_depth_m`` on its optical axis;
* the initial pose: the goal rotated about the marker centroid by an angle uniform in
  [0, ``trials.max_rotation_deg``] about the x, y or z axis of the left camera (``k mod 3``), every
  ``trials.half_turn_every``-th trial exactly 180 deg about the optical axis (z), and the centroid
  moved uniformly in a ball of ``trials.max_translation_m``; redrawn until every point is in both
  images;
* the calibration: focal lengths, principal points, baseline and assumed rig orientation drawn from
  ``[calibration]``, redrawn until the convergence margin ``min eig (Q + Q^T)/2`` at the goal
  (:func:`stereo6d.visual_space.convergence_margin` with the exact ``J_img``) exceeds
  ``calibration.min_margin``.

Results folder (``results/e2_monte_carlo/``): ``trials/<id>.json`` (sweep records),
``trials_<method>.csv`` (one row per trial: the trial-set CSV row plus the trial's draws),
``conditioning.npz`` (``theta_s, sv_img, sv_stacked, cond_img, cond_stacked, depth_m`` over
``conditioning.n_poses`` poses), ``summary.json`` (metrics per method: success rate, success on the
180 deg trials, median time to converge, largest depth excursion, trials with features leaving an
image; the conditioning percentiles; ``paths``: the 6D-vs-PBVS comparison), ``paths.npz`` (its
path traces, :func:`paths_study`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping

import numpy as np

from stereo6d import schema, se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import as_array
from stereo6d.errors import ConfigError
from stereo6d.experiment import SWEEP, Progress, ResultsDir, named_tables
from stereo6d.runner import run as run_loop
from stereo6d.scene import SCENE, eye_to_hand_scene
from stereo6d.stereo import StereoRig
from stereo6d.sweep import run_sweep
from stereo6d.trials import (
    CSV_COLUMNS,
    EXTRA_COLUMNS,
    build_controller,
    make_plant,
    parse_trial_set,
    run_trial,
)
from stereo6d.visual_space import (
    VisualSpace,
    conditioning_numbers,
    convergence_margin,
    exact_image_jacobian,
    image_jacobian_inv,
    sample_marker_poses_in_view,
)

AXES = ("x", "y", "z")


def _increasing(a: np.ndarray, name: str) -> None:
    if not a[0] < a[1]:
        raise ConfigError(f"{name}: expected [low, high] with low < high, got {a.tolist()}")


#: ``[paths]``: the 6D-vs-PBVS path comparison on a few of the trials (:func:`paths_study`).
PATHS = schema.obj(
    {
        "n_trials": schema.integer(gt=0),
        "model_scales": schema.list_of(schema.number(gt=0), min_items=1),
        "model_spacing_rel": schema.number(gt=-1, lt=1),
        "model_point_offset_rel": schema.number(ge=0, lt=1),
        "model_max_steps": schema.integer(gt=0),
    }
)

#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "scene": SCENE,
    "methods": named_tables(
        schema.obj({"method": schema.METHOD, "gain": schema.number(gt=0), "options": schema.obj({}, extra=True, default={})})
    ),
    # the trial files' controller section; the gain is per method
    "controller": schema.obj({k: v for k, v in schema.TRIAL_CONTROLLER["keys"].items() if k != "gain"}, extra=True),
    "trials": schema.obj(
        {
            "n_trials": schema.integer(gt=0),
            "max_translation_m": schema.number(ge=0),
            "max_rotation_deg": schema.number(ge=0, le=180),
            "half_turn_every": schema.integer(ge=0),
            "max_attempts": schema.integer(gt=0),
        }
    ),
    "calibration": schema.obj(
        {
            "focal_rel": schema.number(ge=0, lt=1),
            "principal_point_px": schema.number(ge=0),
            "baseline_rel": schema.number(ge=0, lt=1),
            "rig_rotation_deg": schema.number(ge=0, le=180),
            "min_margin": schema.number(ge=0),
        }
    ),
    "conditioning": schema.obj(
        {
            "n_poses": schema.integer(gt=0),
            "depth_range_m": schema.array((2,), positive=True, checks=(_increasing,)),
            "max_tilt_deg": schema.number(ge=0, lt=90),
        }
    ),
    "sweep": SWEEP,
    "paths": PATHS,
}


def scene(config: Mapping) -> dict:
    """The true rig, its pose, the marker and the goal from ``[scene]``."""
    return eye_to_hand_scene(config["scene"])


def trial_set_dict(config: Mapping, trial: Mapping, method: str) -> dict:
    """The trial-set mapping of one trial for ``methods.<method>``."""
    sc = scene(config)
    rig, cam = sc["rig"], sc["rig"].left
    n = trial["nominal"]
    cam_n = {**cam.to_dict(), "fx": n["fx"], "fy": n["fy"], "cx": n["cx"], "cy": n["cy"]}
    T_initial = np.asarray(trial["T_b_ee_initial"], float)
    return {
        "setup": "eye_to_hand_stereo",
        "rig": {"left": cam.to_dict(), "right": cam.to_dict(), "T_b_cl": sc["T_b_cl"].tolist(), "T_cl_cr": rig.T_cl_cr.tolist()},
        "nominal_rig": {"left": cam_n, "right": cam_n, "T_b_cl": n["T_b_cl"],
                        "T_cl_cr": se3.make_T(np.eye(3), [n["baseline_m"], 0.0, 0.0]).tolist()},
        "marker_points": sc["P_ee"].tolist(),
        "controller": {**config["controller"], **config["methods"][method].get("options", {}),
                       "gain": float(config["methods"][method]["gain"])},
        "trials": [{"id": trial["id"], "T_b_ee_initial": T_initial.tolist(), "T_b_ee_desired": sc["T_b_goal"].tolist()}],
    }


# ------------------------------------------------------------------------------- generation
def _draw_calibration(config: Mapping, sc: dict, rng: np.random.Generator) -> dict:
    c, cam = config["calibration"], sc["rig"].left
    for _ in range(int(config["trials"]["max_attempts"])):
        f = cam.fx * (1.0 + rng.uniform(-1.0, 1.0) * float(c["focal_rel"]))
        cx, cy = cam.cx + rng.uniform(-1.0, 1.0, 2) * float(c["principal_point_px"])
        B = sc["rig"].baseline * (1.0 + rng.uniform(-1.0, 1.0) * float(c["baseline_rel"]))
        R_err = se3.random_rotation(rng, math.radians(float(c["rig_rotation_deg"])))
        T_b_cl_nominal = se3.make_T(sc["T_b_cl"][:3, :3] @ R_err, sc["T_b_cl"][:3, 3])
        space = VisualSpace(StereoRig.rectified(PinholeCamera(f, f, cx, cy, cam.width, cam.height), B))
        plant = make_plant_for_goal(sc)
        W = space.pose(*[v.uv for v in plant.features_at(sc["T_b_goal"]).views])
        J = exact_image_jacobian(space, sc["rig"], se3.inv(sc["T_b_cl"]), se3.transform_points(sc["T_b_goal"], sc["P_ee"]))
        margin = convergence_margin(J, image_jacobian_inv(W[3:], T_b_cl_nominal[:3, :3].T, space.rho))
        if margin > float(c["min_margin"]):
            return {"fx": f, "fy": f, "cx": float(cx), "cy": float(cy), "baseline_m": B, "T_b_cl": T_b_cl_nominal.tolist(),
                    "rig_rotation_error_deg": math.degrees(float(np.linalg.norm(se3.log_so3(R_err)))), "margin": margin}
    raise ConfigError("calibration: no draw inside min_margin in trials.max_attempts draws")


def make_plant_for_goal(sc: dict):
    from stereo6d.plants import FreeFlyingEndEffector

    return FreeFlyingEndEffector(sc["rig"], sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"])


def mc_trials(config: Mapping, rng: np.random.Generator) -> list[dict]:
    """The seeded trials (JSON-able): ``id, axis, angle_deg, T_b_ee_initial, nominal`` (module docstring)."""
    t = config["trials"]
    sc = scene(config)
    plant = make_plant_for_goal(sc)
    c_b = se3.transform_points(sc["T_b_goal"], sc["P_ee"].mean(axis=0)[None])[0]
    R_b_cl = sc["T_b_cl"][:3, :3]
    trials = []
    for k in range(int(t["n_trials"])):
        half_turn = int(t["half_turn_every"]) > 0 and k % int(t["half_turn_every"]) == 0
        axis = 2 if half_turn else k % 3
        for _ in range(int(t["max_attempts"])):
            angle = 180.0 if half_turn else rng.uniform(0.0, float(t["max_rotation_deg"]))
            direction = rng.normal(size=3)
            p_cl = direction / np.linalg.norm(direction) * float(t["max_translation_m"]) * rng.uniform() ** (1.0 / 3.0)
            # rotation about the left camera's axis, applied about the marker centroid (base frame)
            R_b = R_b_cl @ se3.exp_so3(math.radians(angle) * np.eye(3)[axis]) @ R_b_cl.T
            T_about_c = se3.make_T(R_b, c_b - R_b @ c_b + R_b_cl @ p_cl)
            T_initial = T_about_c @ sc["T_b_goal"]
            if plant.features_at(T_initial).all_visible:
                break
        else:
            raise ConfigError(f"trials: no visible initial pose for trial {k} in max_attempts draws")
        trials.append({"id": f"mc{k:04d}", "axis": AXES[axis], "angle_deg": angle,
                       "translation_m": float(np.linalg.norm(p_cl)), "T_b_ee_initial": T_initial.tolist(),
                       "nominal": _draw_calibration(config, sc, rng)})
    return trials


# ------------------------------------------------------------------------------------- tasks
def mc_trial(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task: one trial, every method; ``{"methods": {name: row}}`` (trial-set CSV rows)."""
    methods = {}
    for name, m in config["methods"].items():
        ts = parse_trial_set(trial_set_dict(config, trial, name))
        row = dict(run_trial(ts, 0, m["method"]).row)
        row["depth_excursion_m"] = row["max_distance_m"] - max(row["initial_distance_m"], row["final_distance_m"])
        methods[name] = row
    return {"methods": methods}


def _method_metrics(rows: list[dict], trials: list[dict]) -> dict:
    half = [r for r, t in zip(rows, trials) if t["angle_deg"] == 180.0 and t["axis"] == "z"]
    times = [r["time_to_converge_s"] for r in rows if r["success"] and r["time_to_converge_s"] is not None
             and math.isfinite(r["time_to_converge_s"])]
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        "n": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])),
        # the ideal plant still projects points outside the image (as Corke's toolbox does); a real
        # camera would have lost them, so this rate counts such trials as failures
        "success_rate_in_view": float(np.mean([r["success"] and not r["features_left_image"] for r in rows])),
        "success_rate_half_turn_optical_axis": float(np.mean([r["success"] for r in half])) if half else None,
        "n_half_turn_optical_axis": len(half),
        "success_rate_by_axis": {a: float(np.mean([r["success"] for r, t in zip(rows, trials) if t["axis"] == a]))
                                 for a in AXES if any(t["axis"] == a for t in trials)},
        "median_time_to_converge_s": float(np.median(times)) if times else None,
        "max_depth_excursion_m": float(max(r["depth_excursion_m"] for r in rows)),
        "median_depth_excursion_m": float(np.median([r["depth_excursion_m"] for r in rows])),
        "trials_features_left_image": int(sum(bool(r["features_left_image"]) for r in rows)),
        "statuses": statuses,
    }


# ------------------------------------------------------------------------------------- study
def conditioning(config: Mapping, out: ResultsDir, rng: np.random.Generator) -> dict:
    """The conditioning study: ``conditioning.npz`` and its percentiles."""
    c, sc = config["conditioning"], scene(config)
    T_cl_ee = sample_marker_poses_in_view(sc["rig"], sc["P_ee"], rng, int(c["n_poses"]),
                                          depth_range_m=tuple(c["depth_range_m"]), max_tilt_deg=float(c["max_tilt_deg"]))
    numbers = conditioning_numbers(sc["rig"], T_cl_ee, sc["P_ee"])
    out.write_npz("conditioning.npz", {**numbers, "T_cl_ee": T_cl_ee})
    pct = (0, 1, 50, 99, 100)
    return {k: dict(zip([f"p{p}" for p in pct], np.percentile(numbers[k], pct).tolist()))
            for k in ("cond_img", "cond_stacked")} | {"n_poses": int(c["n_poses"])}


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E2: the conditioning study, then the Monte Carlo sweep; returns the metrics and the headline.
    The config was validated against :data:`CONFIG_SCHEMA` before this runs."""
    out.metrics["conditioning"] = conditioning(config, out, rng)
    trials = mc_trials(config, rng)
    records = run_sweep(config, out, trials=trials, progress=progress)
    by_id = {t["id"]: t for t in trials}
    ordered = [by_id[r["id"]] for r in records]
    draws = [{"axis": t["axis"], "angle_deg": t["angle_deg"], "translation_m": t["translation_m"],
              "rig_rotation_error_deg": t["nominal"]["rig_rotation_error_deg"], "margin": t["nominal"]["margin"],
              "nominal_fx": t["nominal"]["fx"], "nominal_baseline_m": t["nominal"]["baseline_m"]} for t in ordered]
    methods = {}
    for name in config["methods"]:
        rows = [{**r["result"]["methods"][name], **d} for r, d in zip(records, draws)]
        out.write_csv(f"trials_{name}.csv", rows, CSV_COLUMNS + EXTRA_COLUMNS + ["depth_excursion_m", *draws[0]])
        methods[name] = _method_metrics(rows, ordered)
    out.metrics.update(methods=methods, n_trials=len(records))
    out.metrics["paths"] = paths_study(config, out, ordered)
    headline = [f"methods.{m}.{k}" for m in methods
                for k in ("success_rate", "success_rate_in_view", "success_rate_half_turn_optical_axis", "max_depth_excursion_m")]
    headline += ["conditioning.cond_img.p100", "conditioning.cond_stacked.p50"]
    headline += ["paths.summary.calibrated.centroid_max_distance_m", "paths.summary.miscalibrated.centroid_max_distance_m",
                 "paths.finding"]
    return {"metrics": out.metrics, "headline": headline}


#: The two calibrations of the path comparison: the exact rig, and the trial's drawn nominal rig.
PATH_CALIBRATIONS = ("calibrated", "miscalibrated")
#: The two methods compared (names of ``[methods]``).
PATH_METHODS = ("6d", "pbvs")


def path_trials(trials: list[dict], n: int) -> list[dict]:
    """``n`` trials for the path comparison, by priority: the first exact half turn about the optical
    axis, then the largest rotation about y, about x (tilts) and about z, then the largest
    translation, then the others in id order."""
    def largest(key, pool):
        return max(pool, key=key) if pool else None

    half = [t for t in trials if t["angle_deg"] == 180.0 and t["axis"] == "z"]
    other = [t for t in trials if t not in half]
    picks = [half[0] if half else None]
    # y first: a tilt about the camera's y axis past 90 deg crosses the ZYX pitch range of theta_s
    picks += [largest(lambda t: t["angle_deg"], [t for t in other if t["axis"] == a]) for a in ("y", "x", "z")]
    picks.append(largest(lambda t: t["translation_m"], other))
    chosen: list[dict] = []
    for t in [p for p in picks if p is not None] + trials:
        if len(chosen) < n and all(t["id"] != c["id"] for c in chosen):
            chosen.append(t)
    return chosen


def geodesic_deviation_deg(R_b_ee: np.ndarray, R_b_initial: np.ndarray, R_b_desired: np.ndarray) -> np.ndarray:
    """Angle [deg] of each orientation of a path from the geodesic between two orientations.

    With ``R0^T R_d = exp(theta [n])``, the geodesic is ``G(phi) = R0 exp(phi [n])``, ``phi`` in
    ``[0, theta]`` (``[-pi, pi]`` for a half turn, which has two). For ``Q = R0^T R``,
    ``trace(G(phi)^T R) = a cos(phi) + c sin(phi) + b`` with ``b = n^T Q n``, ``a = trace(Q) - b``,
    ``c = -trace([n] Q)``, largest at ``phi* = atan2(c, a)`` or at an end of the interval; the
    deviation is ``arccos((max trace - 1) / 2)``, in closed form.

    Parameters
    ----------
    R_b_ee : (T, 3, 3)
        The path (orientations in the base frame).
    R_b_initial, R_b_desired : (3, 3)

    Returns
    -------
    (T,) deg
    """
    Q = np.einsum("ji,tjk->tik", R_b_initial, as_array(R_b_ee, "R_b_ee", (None, 3, 3)))
    w = se3.log_so3(R_b_initial.T @ R_b_desired)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:  # the geodesic is one orientation
        trace = np.einsum("tii->t", Q)
    else:
        n = w / theta
        b = np.einsum("i,tij,j->t", n, Q, n)
        a = np.einsum("tii->t", Q) - b
        c = -np.einsum("ij,tji->t", se3.skew(n), Q)
        lo = -theta if theta > math.pi - 1e-9 else 0.0
        phi = np.stack([np.full_like(a, lo), np.full_like(a, theta), np.clip(np.arctan2(c, a), lo, theta)])
        trace = np.max(a * np.cos(phi) + c * np.sin(phi) + b, axis=0)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def _servo(ts, controller, max_steps: int | None = None) -> tuple[np.ndarray, str]:
    """Run trial 0 of ``ts`` with ``controller`` (at most ``max_steps``, default the set's);
    ``(T_b_ee (steps + 1, 4, 4), status)``, the true poses from the initial one on."""
    trial = ts.trials[0]
    plant = make_plant(ts, trial)
    settings = ts.controller.loop_settings()
    if max_steps is not None:
        settings = dataclasses.replace(settings, max_steps=max_steps)
    poses = [plant.true_pose().copy()]
    result = run_loop(plant, controller, settings, desired=plant.features_at(trial.T_desired), T_desired=trial.T_desired,
                      on_step=lambda k, record: poses.append(plant.true_pose().copy()))
    return np.array(poses), result.status.value


def _held(path: np.ndarray, n: int) -> np.ndarray:
    # a run that stopped leaves the marker at rest: hold its last pose to compare at equal times
    return np.concatenate([path, np.repeat(path[-1:], n - len(path), axis=0)])


def marker_models(P_ee: np.ndarray, p: Mapping) -> dict[str, np.ndarray]:
    """The wrong marker models given to PBVS (EE frame, (N, 3) m): ``P_ee`` scaled by each of
    ``model_scales``; its x coordinates scaled by ``1 + model_spacing_rel``; point 0 moved along x
    by ``model_point_offset_rel`` times the marker's half size."""
    half = float(np.max(np.abs(P_ee[:, 0])))
    models = {f"scale {s:g}": float(s) * P_ee for s in p["model_scales"]}
    models[f"x spacing {float(p['model_spacing_rel']):+.0%}"] = P_ee * [1.0 + float(p["model_spacing_rel"]), 1.0, 1.0]
    moved = P_ee.copy()
    moved[0, 0] += float(p["model_point_offset_rel"]) * half
    models[f"point 0 moved {float(p['model_point_offset_rel']):.0%} of half size"] = moved
    return models


def _final_errors(run: tuple[np.ndarray, str], T_desired: np.ndarray) -> dict:
    dp, dr = se3.pose_error(run[0][-1], T_desired)
    return {"final_position_error_m": dp, "final_rotation_error_deg": math.degrees(dr), "status": run[1]}


def _metric_goal_errors(ts, P_model: np.ndarray, *, T_cl_ee_desired: np.ndarray, T_desired: np.ndarray, max_steps: int) -> dict:
    """PBVS with the goal given metrically: the desired pixels are those its model ``P_model`` would
    have at ``T_cl_ee_desired`` through its nominal rig; the final pose errors."""
    from stereo6d.control.pbvs import PBVSStereo

    uv_l, uv_r = ts.nominal_rig.project(se3.transform_points(T_cl_ee_desired, P_model))
    controller = PBVSStereo(ts.nominal_rig, ts.T_b_cl_nominal, P_model, uv_l, uv_r, gain=ts.controller.gain)
    return _final_errors(_servo(ts, controller, max_steps), T_desired)


def _compare(runs: dict, T_initial: np.ndarray, T_desired: np.ndarray, c_ee: np.ndarray) -> tuple[dict, dict]:
    """Measures (a), (b) of :func:`paths_study` for one trial and calibration, and the held paths."""
    common = min(len(runs[m][0]) for m in PATH_METHODS)
    n = max(len(runs[m][0]) for m in PATH_METHODS)
    T = {m: _held(runs[m][0], n) for m in PATH_METHODS}
    c = {m: T[m][:, :3, :3] @ c_ee + T[m][:, :3, 3] for m in PATH_METHODS}
    gap = np.linalg.norm(c["6d"] - c["pbvs"], axis=1)
    between = np.degrees(np.arccos(np.clip((np.einsum("tij,tij->t", T["6d"][:, :3, :3], T["pbvs"][:, :3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    dev = {m: geodesic_deviation_deg(T[m][:, :3, :3], T_initial[:3, :3], T_desired[:3, :3]) for m in PATH_METHODS}
    metrics = {
        # while both run; after the first stop the other still moves by its residual error
        "centroid_max_distance_m": float(gap[:common].max()),
        "centroid_max_distance_held_m": float(gap.max()),
        "max_angle_between_deg": float(between.max()),
        "geodesic_deviation_max_deg": {m: float(dev[m].max()) for m in PATH_METHODS},
        "final": {m: _final_errors(runs[m], T_desired) for m in PATH_METHODS},
    }
    arrays = {f"{m}.{k}": v for m in PATH_METHODS for k, v in (("T_b_ee", T[m]), ("c_b", c[m]), ("geodesic_deviation_deg", dev[m]))}
    return metrics, arrays | {"centroid_distance_m": gap, "angle_between_deg": between, "n_common": np.array(common)}


def paths_study(config: Mapping, out: ResultsDir, trials: list[dict]) -> dict:
    """6D against stereo PBVS on a few trials (``[paths]``), measured:

    (a) the marker-centroid paths of ``methods.6d`` and ``methods.pbvs`` at equal times, with the
        exact rig (calibrated) and the trial's nominal rig (miscalibrated): the largest distance
        between them while both run;
    (b) the rotation paths: the largest angle of each from the geodesic between the initial and the
        desired orientation (:func:`geodesic_deviation_deg`), and the largest angle between the two;
    (c) the marker model: PBVS with the wrong models of :func:`marker_models`, its goal taught by
        showing (miscalibrated rig, like the trials) or given metrically as the desired marker pose
        in the left camera (desired pixels synthesised from PBVS's model and nominal rig; exact rig,
        and for the true model also the miscalibrated one), at most ``model_max_steps`` steps; 6D
        has no model and its goal is an image. The final pose errors.

    Writes ``paths.npz``: per trial ``<id>.T_b_ee_desired`` (4, 4), ``<id>.c_b_desired`` (3,) m
    and, per calibration ``<cal>``, ``<id>.<cal>.t`` (T,) s, ``<id>.<cal>.<method>.T_b_ee``
    (T, 4, 4), ``.c_b`` (T, 3) m (the marker centroid, base frame) and ``.geodesic_deviation_deg``
    (T,), ``<id>.<cal>.centroid_distance_m`` and ``.angle_between_deg`` (T,) (a stopped run held at
    its last pose), ``<id>.<cal>.n_common`` (samples while both run). Returns ``metrics.paths``: ``trials`` (per trial), ``summary`` (the extremes over
    trials) and ``finding`` (a paragraph of the measured numbers).
    """
    from stereo6d.control.pbvs import PBVSStereo

    p, sc = config["paths"], scene(config)
    c_ee = sc["P_ee"].mean(axis=0)
    arrays: dict[str, np.ndarray] = {}
    per_trial: dict[str, dict] = {}
    for trial in path_trials(trials, int(p["n_trials"])):
        tid = trial["id"]
        sets = {}
        for cal in PATH_CALIBRATIONS:
            for m in PATH_METHODS:
                d = trial_set_dict(config, trial, m)
                if cal == "calibrated":
                    d["nominal_rig"] = d["rig"]
                sets[cal, m] = parse_trial_set(d)
        T_initial, T_desired = sets["calibrated", "6d"].trials[0].T_initial, sets["calibrated", "6d"].trials[0].T_desired
        record: dict = {"axis": trial["axis"], "angle_deg": trial["angle_deg"], "translation_m": trial["translation_m"],
                        "rig_rotation_error_deg": trial["nominal"]["rig_rotation_error_deg"]}
        for cal in PATH_CALIBRATIONS:
            runs = {}
            for m in PATH_METHODS:
                ts = sets[cal, m]
                runs[m] = _servo(ts, build_controller(config["methods"][m]["method"], ts, ts.trials[0],
                                                      make_plant(ts, ts.trials[0]), ts.controller.options))
            record[cal], traced = _compare(runs, T_initial, T_desired, c_ee)
            arrays |= {f"{tid}.{cal}.{k}": v for k, v in traced.items()}
            arrays[f"{tid}.{cal}.t"] = float(config["controller"]["dt"]) * np.arange(len(traced["centroid_distance_m"]))
        arrays[f"{tid}.T_b_ee_desired"] = T_desired
        arrays[f"{tid}.c_b_desired"] = se3.transform_points(T_desired, c_ee[None])[0]
        # (c) the marker model
        ts_mis, ts_cal = sets["miscalibrated", "pbvs"], sets["calibrated", "pbvs"]
        desired = make_plant(ts_mis, ts_mis.trials[0]).features_at(T_desired)
        T_cl_ee_desired = se3.inv(sc["T_b_cl"]) @ T_desired
        metric_goal = functools.partial(_metric_goal_errors, T_cl_ee_desired=T_cl_ee_desired, T_desired=T_desired,
                                        max_steps=int(p["model_max_steps"]))
        model = {"6d (no model)": {"taught_miscalibrated": record["miscalibrated"]["final"]["6d"]},
                 "true": {"taught_miscalibrated": record["miscalibrated"]["final"]["pbvs"],
                          "metric_calibrated": metric_goal(ts_cal, sc["P_ee"]),
                          "metric_miscalibrated": metric_goal(ts_mis, sc["P_ee"])}}
        for name, P_model in marker_models(sc["P_ee"], p).items():
            taught = PBVSStereo(ts_mis.nominal_rig, ts_mis.T_b_cl_nominal, P_model, desired.views[0].uv, desired.views[1].uv,
                                gain=ts_mis.controller.gain)
            model[name] = {"taught_miscalibrated": _final_errors(_servo(ts_mis, taught), T_desired),
                           "metric_calibrated": metric_goal(ts_cal, P_model)}
        record["model"] = model
        per_trial[tid] = record
    out.write_npz("paths.npz", arrays)
    summary = _paths_summary(per_trial)
    return {"trials": per_trial, "summary": summary, "finding": paths_finding(summary, config)}


def _paths_summary(per_trial: dict) -> dict:
    recs = list(per_trial.values())
    out: dict = {"n_trials": len(recs)}
    for cal in PATH_CALIBRATIONS:
        out[cal] = {
            "centroid_max_distance_m": max(r[cal]["centroid_max_distance_m"] for r in recs),
            "max_angle_between_deg": max(r[cal]["max_angle_between_deg"] for r in recs),
            "geodesic_deviation_max_deg": {m: max(r[cal]["geodesic_deviation_max_deg"][m] for r in recs) for m in PATH_METHODS},
            "max_final_position_error_m": {m: max(r[cal]["final"][m]["final_position_error_m"] for r in recs) for m in PATH_METHODS},
            "max_final_rotation_error_deg": {m: max(r[cal]["final"][m]["final_rotation_error_deg"] for r in recs) for m in PATH_METHODS},
        }
    out["calibrated"]["geodesic_deviation_6d_by_axis_deg"] = {
        a: max(r["calibrated"]["geodesic_deviation_max_deg"]["6d"] for r in recs if r["axis"] == a)
        for a in AXES if any(r["axis"] == a for r in recs)}
    out["model"] = {name: {goal: {"max_final_position_error_m": max(r["model"][name][goal]["final_position_error_m"] for r in recs),
                                  "max_final_rotation_error_deg": max(r["model"][name][goal]["final_rotation_error_deg"] for r in recs)}
                           for goal in recs[0]["model"][name]}
                    for name in recs[0]["model"]}
    return out


def paths_finding(summary: Mapping, config: Mapping) -> str:
    """The paragraph of :func:`paths_study`'s measured numbers (``metrics.paths.finding``)."""
    cal, mis, model = summary["calibrated"], summary["miscalibrated"], summary["model"]
    lam, frac = float(config["methods"]["6d"]["gain"]), float(config["methods"]["pbvs"]["gain"])
    dt = float(config["controller"]["dt"])
    names = list(marker_models(scene(config)["P_ee"], config["paths"]))
    moved, symmetric = names[-1], names[:-1]  # marker_models puts the moved point last
    step = (f"the same fraction lambda dt = {lam * dt:g} per step of the same triangulated marker centroid"
            if math.isclose(lam * dt, frac) else
            f"steps lambda dt = {lam * dt:g} (6D) and {frac:g} (PBVS) of the same triangulated marker centroid")
    taught_p = max(model[k]["taught_miscalibrated"]["max_final_position_error_m"] for k in names)
    taught_r = max(model[k]["taught_miscalibrated"]["max_final_rotation_error_deg"] for k in names)
    sym_p = max(model[k]["metric_calibrated"]["max_final_position_error_m"] for k in symmetric)
    by_axis = ", ".join(f"{a} {v:.2g} deg" if v < 1.0 else f"{a} {v:.0f} deg" for a, v in cal["geodesic_deviation_6d_by_axis_deg"].items())
    final_p = max(max(c["max_final_position_error_m"].values()) for c in (cal, mis))
    final_r = max(max(c["max_final_rotation_error_deg"].values()) for c in (cal, mis))
    return (
        f"With the virtual frame at the left camera and rho_hat = f_hat/B_hat, the 6D translation law (lambda = {lam:g} 1/s, "
        f"dt = {dt:g} s) and stereo PBVS (fraction {frac:g}) command {step}, so over the {summary['n_trials']} trials "
        f"compared their centroid paths at equal times were at most {cal['centroid_max_distance_m']:.1e} m apart with the "
        f"exact rig and {mis['centroid_max_distance_m']:.1e} m with the drawn calibration errors: the same path up to "
        f"rounding, hence E2's identical depth excursions. They differ in the rotation. PBVS turns along the estimated "
        f"geodesic and with the exact rig never left it by more than {cal['geodesic_deviation_max_deg']['pbvs']:.1g} deg; "
        f"6D lets each ZYX angle of theta_s decay on its own and left it by up to "
        f"{cal['geodesic_deviation_max_deg']['6d']:.0f} deg (largest by the trial's rotation axis: {by_axis}), the two "
        f"orientations up to {cal['max_angle_between_deg']:.0f} deg apart: a turn about one camera axis changes one ZYX "
        f"angle unless a tilt about y carries beta_s past 90 deg, where all three jump. With the drawn rig-orientation errors neither path is geodesic "
        f"(largest deviation 6D {mis['geodesic_deviation_max_deg']['6d']:.0f} deg, PBVS "
        f"{mis['geodesic_deviation_max_deg']['pbvs']:.0f} deg). Every run of both ended within {final_p * 1e3:.2g} mm and "
        f"{final_r:.2g} deg of the goal. PBVS needs a metric marker model and 6D does not, but with the goal taught by "
        f"showing, as in E2, the model does not matter at convergence: with the model scaled, its x spacing wrong or one "
        f"point moved, PBVS still ended within {taught_p * 1e3:.2g} mm and {taught_r:.2g} deg. It matters for a metric "
        f"goal (the desired marker pose in the camera frame, which 6D cannot take without a model): with the exact rig a "
        f"scaled or evenly stretched model still reached it (within {sym_p * 1e3:.2g} mm; the Kabsch rotation is "
        f"scale-free and the position is the triangulated centroid), one moved point left PBVS "
        f"{model[moved]['metric_calibrated']['max_final_position_error_m'] * 1e3:.2g} mm and "
        f"{model[moved]['metric_calibrated']['max_final_rotation_error_deg']:.2g} deg off, and the drawn calibration "
        f"errors, with the true model, up to {model['true']['metric_miscalibrated']['max_final_position_error_m'] * 1e3:.0f} mm off."
    )
