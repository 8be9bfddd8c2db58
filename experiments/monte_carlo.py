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
image; the conditioning percentiles).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.experiment import Progress, ResultsDir, require
from stereo6d.stereo import StereoRig
from stereo6d.sweep import run_sweep
from stereo6d.trials import CSV_COLUMNS, EXTRA_COLUMNS, make_plant, parse_trial_set, run_trial
from stereo6d.visual_space import (
    VisualSpace,
    conditioning_numbers,
    convergence_margin,
    exact_image_jacobian,
    image_jacobian_inv,
    sample_marker_poses_in_view,
)

AXES = ("x", "y", "z")


def validate_config(config: Mapping) -> None:
    """Check the study tables (keys named in the errors)."""
    for key, kind in (("scene.camera", Mapping), ("scene.baseline_m", float), ("scene.eye_m", list),
                      ("scene.look_at_m", list), ("scene.marker_half_size_m", float), ("scene.goal_depth_m", float),
                      ("methods", Mapping), ("controller", Mapping), ("trials.n_trials", int),
                      ("trials.max_translation_m", float), ("trials.max_rotation_deg", float),
                      ("trials.half_turn_every", int), ("trials.max_attempts", int), ("calibration.focal_rel", float),
                      ("calibration.principal_point_px", float), ("calibration.baseline_rel", float),
                      ("calibration.rig_rotation_deg", float), ("calibration.min_margin", float),
                      ("conditioning.n_poses", int), ("conditioning.depth_range_m", list),
                      ("conditioning.max_tilt_deg", float)):
        require(config, key, kind)
    for name in config["methods"]:
        require(config, f"methods.{name}.method", str)
        require(config, f"methods.{name}.gain", float)


# ------------------------------------------------------------------------------------ scene
def scene(config: Mapping) -> dict:
    """The true rig, its pose, the marker and the goal from ``[scene]``."""
    s = config["scene"]
    cam = PinholeCamera.from_dict(s["camera"])
    h = float(s["marker_half_size_m"])
    T_b_cl = se3.look_at(s["eye_m"], s["look_at_m"])
    return {
        "rig": StereoRig.rectified(cam, float(s["baseline_m"])),
        "T_b_cl": T_b_cl,
        "P_ee": h * np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]]),
        "T_b_goal": T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, float(s["goal_depth_m"])]),
    }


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
        "controller": {**config["controller"], "gain": float(config["methods"][method]["gain"])},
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
    """E2: the conditioning study, then the Monte Carlo sweep; returns the metrics and the headline."""
    validate_config(config)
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
    headline = [f"methods.{m}.{k}" for m in methods for k in ("success_rate", "success_rate_half_turn_optical_axis")]
    headline += ["conditioning.cond_img.p100", "conditioning.cond_stacked.p50"]
    return {"metrics": out.metrics, "headline": headline}
