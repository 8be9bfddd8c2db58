"""E2, the decisive comparison: the 6D methods against the strongest classical baselines on general
rotations, with failure diagnosis, the canonical performance tasks and a rendered subset on the arm.

Trials (the library draws them; this script only wires config to library):

* ``[trials]``: the general-rotation draw of :func:`stereo6d.draws.draw_trials` (random axis, angle
  stratified in 30 deg bins up to 180 deg, a drawn goal and offset, the marker facing the left camera
  within ``facing_max_deg`` at start and goal and inside both images with ``image_margin_px``; every
  ``half_turn_every``-th trial exactly 180 deg about the left optical axis), each with its own
  nominal rig from :func:`stereo6d.draws.draw_calibration` (``[calibration]``);
* ``[canonical]``: the canonical tasks of :mod:`stereo6d.canonical` (Gans, Hutchinson & Corke), with
  the exact rig;
* ``[rendered]``: ``rendered.n_trials`` trials of the same draw (its ranges overridden by
  ``rendered.trials``) on the PyBullet xArm6 with rendered images and detection, the goal the home
  marker pose, the start reached by inverse kinematics; ``6d-smc`` at torque level, the others at
  velocity level (the resolved-rate ``EE_TWIST`` plant), each run for ``rendered.duration_s`` and
  judged by the final ground-truth errors against ``rendered.success_position_m`` and
  ``rendered.success_rotation_deg``.

Every method of ``[methods]`` runs every ideal-plant trial, a chunk of ``sweep.batch_size`` trials
per task (:func:`mc_batch`): the methods with a batched law step the chunk together
(:mod:`stereo6d.batch`, rows equal to :func:`stereo6d.trials.run_trial`'s), the others run trial by
trial; each unsuccessful run gets a failure class (:mod:`stereo6d.diagnosis`, ``[diagnosis]``). All three
sets run through the sweep engine (``[sweep]``; processes or Ray), resumably.

Results folder (``results/e2_monte_carlo/``): ``trials/``, ``canonical/``, ``rendered/`` (sweep
records), ``trials_<method>.csv`` (one row per trial: the trial-set CSV row, the failure class, the
path metrics and the trial's draws), ``canonical.csv``, ``rendered.csv``, ``conditioning.npz``,
``local_minimum.npz`` (the image trajectories of the first IBVS local minimum and of 6D on the same
trial), ``paths.npz`` (:func:`paths_study`) and ``summary.json``: ``metrics.n_trials``;
``methods.<name>.success_rate``, ``.success_rate_by_rotation_deg`` (keys
:data:`stereo6d.draws.ROTATION_BINS`: geodesic angle between start and goal), ``.failures``
(:data:`stereo6d.diagnosis.FAILURE_CLASSES`) and more; ``canonical.<task>.<method>.*``;
``rendered.n_trials``, ``rendered.methods.<name>.success_rate`` and the final errors; the
conditioning percentiles; ``paths``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
# the rendered runs' Euler angles (stereo6d.se3 imports scipy.spatial when first used, for the
# processes that never need it): imported with the study, so that its rendered sweep's forked
# workers inherit it (stereo6d.sweep.worker_start_method)
import scipy.spatial.transform  # noqa: F401

from sim.plant import Q_HOME, VisionSettings, default_rig, default_T_b_cl, reused_plant
from sim.world import WorldSettings
from stereo6d import schema, se3
from stereo6d.arm_failures import (ArmDiagnosisSettings, ArmRun, classify_arm_failure, count_arm_failures, lost_cause,
                                   min_singular_values)
from stereo6d.canonical import CANONICAL_TASKS, CanonicalTasks, canonical_trials, path_metrics
from stereo6d.checks import as_array
from stereo6d.control.pbvs import PBVSStereo
from stereo6d.control.sliding_mode import SlidingModeController, SlidingModeGains, from_trajectory
from stereo6d.diagnosis import DiagnosisSettings, classify_failure, count_failures
from stereo6d.draws import (
    CALIBRATION_DRAW,
    ROTATION_BINS,
    ROTATION_DRAW,
    CalibrationDraw,
    RotationDraw,
    draw_calibration,
    draw_trials,
    stereo_trial_set,
)
from stereo6d.dynamics import default_xarm6_urdf, load_arm
from stereo6d.errors import ConfigError, DegenerateGeometryError
from stereo6d.experiment import SWEEP, Progress, ResultsDir, named_tables
from stereo6d.planning import MotionLimits, plan_to_goal
from stereo6d.plants import CommandKind
from stereo6d.resolution import pose_resolution, resolution_thresholds
from stereo6d.runner import LoopSettings
from stereo6d.runner import run as run_loop
from stereo6d.scene import SCENE, eye_to_hand_scene
from stereo6d.statistics import wilson_interval
from stereo6d.sweep import run_sweep
from stereo6d.trials import (
    CSV_COLUMNS,
    EXTRA_COLUMNS,
    build_controller,
    is_batched,
    make_plant,
    parse_trial_set,
    run_trial,
    run_trials_batched,
    trial_set_to_dict,
    with_controller,
)
from stereo6d.visibility import facing_angles_deg
from stereo6d.visual_space import VisualSpace, conditioning_numbers, sample_marker_poses_in_view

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

METHOD_TABLE = schema.obj({"method": schema.METHOD, "gain": schema.number(gt=0), "options": schema.obj({}, extra=True, default={})})

#: ``[rendered]``: the subset on the PyBullet arm (:func:`rendered_trial`).
RENDERED = schema.obj(
    {
        "n_trials": schema.integer(ge=0),
        "duration_s": schema.number(gt=0),
        "control_period_s": schema.number(gt=0),
        "vision_period_s": schema.number(gt=0),
        "success_position_m": schema.number(gt=0),
        "success_rotation_deg": schema.number(gt=0),
        "success_feature_px": schema.number(gt=0, default=2.0),
        "pixel_sigma_px": schema.number(gt=0, default=0.3),
        "resolution_k": schema.number(gt=0, default=2.0),
        "settle_s": schema.number(ge=0, default=1.5),
        "runaway_s": schema.number(gt=0, default=0.5),
        "max_error_growth_m": schema.number(gt=0, default=0.08),
        "max_error_growth_deg": schema.number(gt=0, default=25.0),
        "max_joint_speed_scale": schema.number(gt=0, default=1.2),
        "joint_speed_fraction": schema.number(gt=0, le=1, default=0.6),
        "kd_scale": schema.number(gt=0, default=25.0),
        "joint_limit_influence_rad": schema.number(gt=0, default=None, nullable=True),
        # render only the spheres' boxes of each region (sim.plant.VisionSettings.point_regions)
        "point_regions": schema.boolean(default=False),
        "theta_scale": schema.number(gt=0),
        "trials": schema.obj({}, extra=True, default={}),
        "methods": named_tables(METHOD_TABLE),
    }
)

#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "scene": SCENE,
    "methods": named_tables(METHOD_TABLE),
    # the trial files' controller section; the gain is per method
    "controller": schema.obj({k: v for k, v in schema.TRIAL_CONTROLLER["keys"].items() if k != "gain"}, extra=True),
    "trials": ROTATION_DRAW,
    "calibration": CALIBRATION_DRAW,
    "diagnosis": schema.obj({"command_ratio": schema.number(gt=0, lt=1), "min_residual_px": schema.number(ge=0),
                             "facing_lost_deg": schema.number(gt=0, le=180)}),
    "canonical": CANONICAL_TASKS,
    "rendered": RENDERED,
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
    """The true rig, its pose, the marker and the reference goal from ``[scene]``
    (:func:`stereo6d.scene.eye_to_hand_scene`)."""
    return eye_to_hand_scene(config["scene"])


def _scene_args(sc: Mapping) -> tuple:
    return sc["rig"], sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"]


def _controller(config: Mapping, table: Mapping) -> dict:
    return {**config["controller"], **table.get("options", {}), "gain": float(table["gain"])}


def trial_set_dict(config: Mapping, trial: Mapping, method: str, *, calibrated: bool = False, sc: Mapping | None = None) -> dict:
    """The trial-set mapping of one trial for ``methods.<method>`` (the trial's nominal rig unless
    ``calibrated`` or the trial has none); ``sc`` the :func:`scene` when the caller has it."""
    nominal = None if calibrated else trial.get("nominal")
    return stereo_trial_set(*_scene_args(sc or scene(config)), trial, _controller(config, config["methods"][method]), nominal)


def dominant_axis(axis_cl) -> str:
    """``"x"``, ``"y"`` or ``"z"``: the left-camera axis nearest a rotation axis (3,)."""
    return AXES[int(np.argmax(np.abs(np.asarray(axis_cl, float))))]


# ------------------------------------------------------------------------------- generation
def mc_trials(config: Mapping, rng: np.random.Generator) -> list[dict]:
    """The seeded Monte Carlo trials (JSON-able): :func:`stereo6d.draws.draw_trials` plus ``axis``
    (:func:`dominant_axis`) and ``nominal`` (:func:`stereo6d.draws.draw_calibration` at the trial's goal)."""
    sc = scene(config)
    cal = CalibrationDraw.from_config(config["calibration"])
    trials = draw_trials(RotationDraw.from_config(config["trials"]), *_scene_args(sc), rng)
    for t in trials:
        t["axis"] = dominant_axis(t["axis_cl"])
        t["nominal"] = draw_calibration(cal, sc["rig"], sc["T_b_cl"], sc["P_ee"], np.array(t["T_b_ee_desired"]), rng)
    return trials


# ------------------------------------------------------------------------------------- tasks
def _facing_deg(T_true: np.ndarray, sc: Mapping) -> np.ndarray:
    """Facing angles (2T,) [deg] of the marker to the left and the right camera over a run."""
    T_cl = np.einsum("ij,tjk->tik", se3.inv(sc["T_b_cl"]), T_true)
    return facing_angles_deg(np.concatenate([T_cl, np.einsum("ij,tjk->tik", sc["rig"].T_cr_cl, T_cl)]), sc["P_ee"])


#: The trace columns a row is made of (the failure class; the path metrics use the poses).
TRACE_COLUMNS = ("feature_error_px", "command", "all_visible")


def _run_row(config: Mapping, sc: Mapping, ts, out, diagnosis: DiagnosisSettings) -> dict:
    """The CSV row of a finished trial (a :class:`stereo6d.trials.TrialOutcome` with its trace) with
    the failure class and the path metrics."""
    row = dict(out.row)
    tr = out.result.trace
    facing = _facing_deg(out.T_true, sc)
    # every run records the loop's columns; the command only once its law has stepped
    failure = classify_failure(row["status"], row["success"], feature_error_px=tr["feature_error_px"],
                               command=tr.get("command", np.zeros((0, 6))), all_visible=tr["all_visible"],
                               facing_deg=facing, settings=diagnosis)
    row["failure"] = "" if failure is None else failure.value
    row["max_facing_deg"] = float(np.max(facing))
    row["depth_excursion_m"] = row["max_distance_m"] - max(row["initial_distance_m"], row["final_distance_m"])
    metrics = path_metrics(out.T_true, sc["rig"], sc["T_b_cl"], sc["P_ee"], ts.trials[0].T_desired)
    row.update({k: metrics[k] for k in ("feature_excursion_px", "path_deviation_m", "path_length_m", "path_length_ratio")})
    return row


def mc_trial(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task of the Monte Carlo and the canonical trials: one trial, every method;
    ``{"methods": {name: row}}`` (trial-set CSV rows with the failure class and path metrics).
    Canonical trials (``kind == "canonical"``) run with the exact rig."""
    return mc_batch(config, [trial], [rng])[0]


def mc_batch(config: Mapping, trials: list[Mapping], rngs: list[np.random.Generator]) -> list[dict]:
    """The batch task (``sweep.batch_task``): a chunk of trials, every method, one result per trial
    as :func:`mc_trial`'s. A method with a batched law steps the chunk's trials together
    (:func:`stereo6d.trials.run_trials_batched`, equal to the single-trial runner per trial); the
    others run them one by one."""
    sc = scene(config)
    diagnosis = DiagnosisSettings(**config["diagnosis"])
    results: list[dict] = [{"methods": {}} for _ in trials]
    first = next(iter(config["methods"]))
    parsed = [parse_trial_set(trial_set_dict(config, t, first, calibrated=t.get("kind") == "canonical", sc=sc)) for t in trials]
    for name, m in config["methods"].items():
        # the methods' sets differ in their controller section only
        sets = [with_controller(ts, _controller(config, m)) for ts in parsed]
        if is_batched(sets[0], m["method"]):
            outcomes = run_trials_batched([(ts, 0) for ts in sets], m["method"], traces=True, trace_columns=TRACE_COLUMNS)
        else:
            outcomes = [run_trial(ts, 0, m["method"]) for ts in sets]
        for result, ts, out in zip(results, sets, outcomes):
            result["methods"][name] = _run_row(config, sc, ts, out, diagnosis)
    return results


# ----------------------------------------------------------------------------- rendered subset
def rendered_scene() -> dict:
    """The arm's scene: the simulator's default rig and left-camera pose, the world's end-effector
    marker, the reference goal the home marker pose, and the arm model (inverse kinematics)."""
    world = WorldSettings()
    arm = load_arm(default_xarm6_urdf(), world.T_flange_ee)
    return {"rig": default_rig(), "T_b_cl": default_T_b_cl(), "P_ee": world.ee_marker.P_marker,
            "T_b_goal": arm.marker_pose(Q_HOME), "arm": arm, "q_home": Q_HOME}


def rendered_trials(config: Mapping, rng: np.random.Generator) -> list[dict]:
    """``rendered.n_trials`` trials of the general-rotation draw on the arm's scene (``[trials]``
    with ``rendered.trials`` overriding its ranges, no half turns unless asked), accepted when the
    arm reaches both poses (:meth:`stereo6d.dynamics.ArmDynamics.inverse_kinematics` from home),
    each with ``q_initial`` and a nominal rig from ``[calibration]``."""
    r = config["rendered"]
    if int(r["n_trials"]) == 0:
        return []
    sc = rendered_scene()
    arm, q_home = sc["arm"], sc["q_home"]

    def reach(T_b_ee: np.ndarray) -> np.ndarray | None:
        try:
            return arm.inverse_kinematics(T_b_ee, q_home)
        except DegenerateGeometryError:
            return None

    draw = RotationDraw.from_config({**config["trials"], **r["trials"], "n_trials": int(r["n_trials"])})
    trials = draw_trials(draw, *_scene_args(sc), rng, id_prefix="r",
                         accept=lambda T0, Td: reach(T0) is not None and reach(Td) is not None)
    cal = CalibrationDraw.from_config(config["calibration"])
    for t in trials:
        t["axis"] = dominant_axis(t["axis_cl"])
        t["q_initial"] = reach(np.array(t["T_b_ee_initial"])).tolist()
        t["nominal"] = draw_calibration(cal, sc["rig"], sc["T_b_cl"], sc["P_ee"], np.array(t["T_b_ee_desired"]), rng)
    return trials


def _rendered_section(config: Mapping) -> dict:
    # the section with its defaults (a caller may hand over a section it did not validate: the benchmark)
    return schema.validate(dict(config["rendered"]), RENDERED, "rendered")


def rendered_thresholds(config: Mapping) -> tuple[float, float]:
    """The rendered runs' ground-truth success thresholds ``(position [m], rotation [rad])`` at the
    marker's resolution: ``rendered.resolution_k`` standard deviations of the pose that
    ``rendered.pixel_sigma_px`` of pixel noise leaves at the scene's reference goal
    (:func:`stereo6d.resolution.pose_resolution`), at least 1 mm and 0.5 deg."""
    r, sc = _rendered_section(config), rendered_scene()
    resolution = pose_resolution(sc["rig"], sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"], float(r["pixel_sigma_px"]))
    return resolution_thresholds(resolution, k=float(r["resolution_k"]))


def rendered_trial(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task of the rendered subset: one trial, every method of ``rendered.methods`` on the
    process's PyBullet plant, reset for each run (:func:`sim.plant.reused_plant`; rendered images,
    detection). ``6d-smc`` is the adaptive sliding-mode TORQUE law
    (:class:`stereo6d.control.sliding_mode.SlidingModeController`, ``Theta_hat(0) =
    rendered.theta_scale Theta``, anti-windup on: the torques are limited, ``K_d =
    rendered.kd_scale H(q0)``, its joint reference within ``rendered.joint_speed_fraction`` of the
    arm's speed limits and slowed near the position limits by the velocity damper of
    ``rendered.joint_limit_influence_rad``) tracking the planned
    trajectory from the first measured ``W_s`` onto the taught goal
    (:func:`stereo6d.planning.plan_to_goal`, timed by the arm's limits at the start); every other
    method is its registry controller at velocity level (``EE_TWIST``), regulating onto the goal
    taught by showing. Every run of a trial lasts the plan plus ``rendered.settle_s``, at least
    ``rendered.duration_s``, under the runaway rules (``rendered.runaway_s``; a run is stopped when its
    errors grow by ``rendered.max_error_growth_m`` or ``_deg``, so none wanders off, or a joint moves
    faster than ``rendered.max_joint_speed_scale`` times its velocity limit).

    The images are whole regions of interest, or only the spheres' boxes in them with
    ``rendered.point_regions`` (:class:`sim.plant.VisionSettings`).

    Returns ``{"methods": {name: row}, "plan_s", "duration_s"}``; a row has ``status``, ``message``,
    ``success`` (converged in the image, final feature error below ``rendered.success_feature_px``,
    and within :func:`rendered_thresholds`), ``success_fixed_thresholds`` (within
    ``rendered.success_position_m`` and ``rendered.success_rotation_deg``), the initial and final
    ground-truth errors, ``error_growth_m`` and ``error_growth_deg`` (final minus initial) and
    ``failure`` (:mod:`stereo6d.arm_failures`, None on success)."""
    r = _rendered_section(config)
    dt = float(r["control_period_s"])
    T_d, q0 = np.array(trial["T_b_ee_desired"]), np.array(trial["q_initial"])
    position_threshold, rotation_threshold = rendered_thresholds(config)
    diagnosis = ArmDiagnosisSettings(image_threshold_px=float(r["success_feature_px"]))

    def scene(torque: bool):
        plant = reused_plant(CommandKind.JOINT_TORQUE if torque else CommandKind.EE_TWIST, q0=q0,
                             vision=VisionSettings(point_regions=bool(r["point_regions"])))
        return plant, plant.features_at(T_d)

    # the plan, once per trial: what the sliding-mode law tracks, and how long every method runs
    plant, desired = scene(True)
    ts = parse_trial_set(stereo_trial_set(plant.rig, plant.T_b_cl, plant.P_ee, T_d, trial, {"gain": 1.0, "dt": dt, "max_steps": 1},
                                          trial["nominal"]))
    space = VisualSpace(ts.nominal_rig)
    first = plant.observe()
    try:
        W_start = space.pose(first.views[0].uv, first.views[1].uv)
    except DegenerateGeometryError:  # the start is not measured whole: the goal is the plan's start too
        W_start = space.pose(desired.views[0].uv, desired.views[1].uv)
    plan = plan_to_goal(space, W_start, space.pose(desired.views[0].uv, desired.views[1].uv),
                        MotionLimits.of_arm(plant.dynamics, q0))
    duration = max(float(r["duration_s"]), plan.duration + float(r["settle_s"]))
    settings = LoopSettings(control_period=dt, vision_period=float(r["vision_period_s"]), max_steps=round(duration / dt),
                            feature_tolerance_px=None, on_features_lost="continue", runaway_s=float(r["runaway_s"]),
                            max_error_growth_m=float(r["max_error_growth_m"]), max_error_growth_deg=float(r["max_error_growth_deg"]),
                            max_joint_speed=float(r["max_joint_speed_scale"]) * plant.dynamics.v_max)
    rows = {}
    for name, m in r["methods"].items():
        torque = m["method"] == "6d-smc"
        plant, desired = scene(torque)  # the process's plant, reset: a worker builds the world, models and detector once
        controller_section = {"gain": float(m["gain"]), "dt": dt, "max_steps": settings.max_steps, **m.get("options", {})}
        ts = parse_trial_set(stereo_trial_set(plant.rig, plant.T_b_cl, plant.P_ee, T_d, trial, controller_section, trial["nominal"]))
        if torque:
            controller = SlidingModeController(plant.dynamics, space, ts.T_b_cl_nominal[:3, :3], from_trajectory(plan),
                                               gains=SlidingModeGains(anti_windup=True, kd_scale=float(r["kd_scale"]),
                                                                      joint_speed_fraction=float(r["joint_speed_fraction"]),
                                                                      joint_limit_influence_rad=r["joint_limit_influence_rad"]),
                                               theta_hat0=float(r["theta_scale"]) * plant.dynamics.theta)
        elif m["method"] == "pbvs":  # built for the loop's frame period (its fraction is per frame)
            controller = PBVSStereo(ts.nominal_rig, ts.T_b_cl_nominal, ts.points, desired.views[0].uv, desired.views[1].uv,
                                    gain=float(m["gain"]), vision_period=settings.vision_period)
        else:
            controller = build_controller(m["method"], ts, ts.trials[0], plant, ts.controller.options)
        # joints and true poses at each step's observation: the start, then after each applied step
        q_steps, T_steps, speed_ratio = [plant.joint_state().q], [plant.true_pose()], [0.0]

        def on_step(k, row):
            state = plant.joint_state()
            q_steps.append(state.q)
            T_steps.append(plant.true_pose())
            speed_ratio.append(float(np.max(np.abs(state.dq) / plant.dynamics.v_max)))

        dp0, dr0 = se3.pose_error(T_steps[0], T_d)
        result = run_loop(plant, controller, settings, desired=desired, T_desired=T_d, on_step=on_step)
        dp, dr = se3.pose_error(plant.true_pose(), T_d)
        final_px = result.final("feature_error_px")
        success = bool(final_px < float(r["success_feature_px"]) and dp < position_threshold and dr < rotation_threshold)
        tr, n = result.trace, result.steps
        lost = np.flatnonzero(~tr["all_visible"])
        cause = lost_cause(plant.rig, se3.inv(plant.T_b_cl) @ T_steps[lost[0]], plant.P_ee) if lost.size else None
        q = np.array(q_steps[:n])
        failure = classify_arm_failure(ArmRun(
            result.status.value, result.message, success, tr["t"], tr["feature_error_px"], tr["all_visible"], cause,
            q, plant.dynamics.q_lower, plant.dynamics.q_upper, min_singular_values(plant.dynamics, q),
            np.asarray(tr.get("saturated", np.zeros(n, bool)), bool)), diagnosis)
        rows[name] = {"status": result.status.value, "message": result.message, "success": success,
                      "success_fixed_thresholds": bool(dp < float(r["success_position_m"]) and math.degrees(dr) < float(r["success_rotation_deg"])),
                      "initial_position_error_m": dp0, "initial_rotation_error_deg": math.degrees(dr0),
                      "final_position_error_m": dp, "final_rotation_error_deg": math.degrees(dr), "final_feature_error_px": final_px,
                      "error_growth_m": dp - dp0, "error_growth_deg": math.degrees(dr - dr0),
                      "failure": failure.value if failure is not None else None,
                      "max_joint_speed_ratio": max(speed_ratio),
                      "min_abs_cos_beta_s": _min_abs(tr.get("cos_beta_s"))}
    return {"methods": rows, "plan_s": plan.duration, "duration_s": duration}


#: A run is over a joint's speed limit when it exceeds it by more than this fraction: the velocity
#: plant clips its joint targets to the limits, and its servo overshoots a clipped target by up to
#: 0.06 % (measured on E2's rendered runs), which is not a run over its limit.
SPEED_LIMIT_TOLERANCE = 0.01


def _min_abs(values) -> float | None:
    """The least finite ``|value|`` of a trace column, None without one (a method that does not log it)."""
    if values is None:
        return None
    a = np.abs(np.asarray(values, float))
    a = a[np.isfinite(a)]
    return float(a.min()) if a.size else None


# ----------------------------------------------------------------------------------- metrics
def _rate(rows: list[dict]) -> float | None:
    return float(np.mean([r["success"] for r in rows])) if rows else None


def _method_metrics(rows: list[dict], trials: list[dict]) -> dict:
    half = [r for r, t in zip(rows, trials) if t["kind"] == "half_turn"]
    times = [r["time_to_converge_s"] for r in rows if r["success"] and r["time_to_converge_s"] is not None
             and math.isfinite(r["time_to_converge_s"])]
    # every bin of the contract, empty ones too (rate None), then any other bin width's
    bins = list(ROTATION_BINS) + sorted({t["rotation_bin"] for t in trials} - set(ROTATION_BINS))
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    ratios = [r["path_length_ratio"] for r in rows if r["success"] and r["path_length_ratio"] is not None]
    return {
        "n": len(rows),
        "success_rate": _rate(rows),
        "success_rate_by_rotation_deg": {b: _rate([r for r, t in zip(rows, trials) if t["rotation_bin"] == b]) for b in bins},
        "n_by_rotation_deg": {b: sum(t["rotation_bin"] == b for t in trials) for b in bins},
        "failures": count_failures(r["failure"] or None for r in rows),
        "failures_by_rotation_deg": {b: count_failures(r["failure"] or None for r, t in zip(rows, trials) if t["rotation_bin"] == b)
                                     for b in bins},
        # the ideal plant still projects points outside the image (as Corke's toolbox does); a real
        # camera would have lost them, so this rate counts such trials as failures
        "success_rate_in_view": float(np.mean([r["success"] and not r["features_left_image"] for r in rows])),
        "success_rate_half_turn_optical_axis": _rate(half),
        "n_half_turn_optical_axis": len(half),
        "success_rate_by_axis": {a: _rate([r for r, t in zip(rows, trials) if t["axis"] == a]) for a in AXES
                                 if any(t["axis"] == a for t in trials)},
        "median_time_to_converge_s": float(np.median(times)) if times else None,
        "max_depth_excursion_m": float(max(r["depth_excursion_m"] for r in rows)),
        "median_depth_excursion_m": float(np.median([r["depth_excursion_m"] for r in rows])),
        "median_path_length_ratio": float(np.median(ratios)) if ratios else None,
        "median_feature_excursion_px": float(np.median([r["feature_excursion_px"] for r in rows])),
        "trials_features_left_image": int(sum(bool(r["features_left_image"]) for r in rows)),
        "statuses": statuses,
    }


#: Per canonical task and method: the metrics kept in the summary.
CANONICAL_KEYS = ("success", "status", "failure", "time_to_converge_s", "feature_excursion_px", "path_deviation_m",
                  "path_length_m", "path_length_ratio", "depth_excursion_m")


def _finite_or_none(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _canonical_metrics(records: list[dict]) -> dict:
    return {r["id"]: {m: {k: _finite_or_none(row[k]) for k in CANONICAL_KEYS} for m, row in r["result"]["methods"].items()}
            for r in records}


def _rendered_metrics(records: list[dict], config: Mapping) -> dict:
    """``metrics.rendered``: per method the success rate with its Wilson 95 % interval, by rotation
    bin, under the fixed thresholds too, the failure classes on the arm, the worst error growth and
    the final errors, the largest joint speed over its limit (``max_joint_speed_ratio``) and the
    number of runs above a limit by more than :data:`SPEED_LIMIT_TOLERANCE` (``n_over_speed_limit``),
    for the 6D laws the least
    ``|cos beta_s|`` of any run; the thresholds the study used."""
    if not records:
        return {"n_trials": 0, "methods": {}}
    position_threshold, rotation_threshold = rendered_thresholds(config)
    r = _rendered_section(config)
    names = list(records[0]["result"]["methods"])
    bins = list(ROTATION_BINS) + sorted({x["trial"]["rotation_bin"] for x in records} - set(ROTATION_BINS))
    out = {}
    for m in names:
        rows = [x["result"]["methods"][m] for x in records]
        dp = [row["final_position_error_m"] for row in rows]
        dr = [row["final_rotation_error_deg"] for row in rows]
        statuses: dict[str, int] = {}
        for row in rows:
            statuses[row["status"]] = statuses.get(row["status"], 0) + 1
        wins, fixed = sum(row["success"] for row in rows), sum(row["success_fixed_thresholds"] for row in rows)
        out[m] = {"success_rate": wins / len(rows), "success_ci95": list(wilson_interval(wins, len(rows))),
                  "success_rate_fixed_thresholds": fixed / len(rows),
                  "success_ci95_fixed_thresholds": list(wilson_interval(fixed, len(rows))),
                  "success_rate_by_rotation_deg": {b: _rate([row for row, x in zip(rows, records) if x["trial"]["rotation_bin"] == b])
                                                   for b in bins},
                  "n_by_rotation_deg": {b: sum(x["trial"]["rotation_bin"] == b for x in records) for b in bins},
                  "failures": count_arm_failures(row["failure"] for row in rows),
                  "max_final_error_growth_m": float(max(row["error_growth_m"] for row in rows)),
                  "max_final_error_growth_deg": float(max(row["error_growth_deg"] for row in rows)),
                  "median_final_position_error_m": float(np.median(dp)), "max_final_position_error_m": float(np.max(dp)),
                  "median_final_rotation_error_deg": float(np.median(dr)), "max_final_rotation_error_deg": float(np.max(dr)),
                  "statuses": statuses,
                  "max_joint_speed_ratio": float(max(row["max_joint_speed_ratio"] for row in rows)),
                  "n_over_speed_limit": sum(row["max_joint_speed_ratio"] > 1.0 + SPEED_LIMIT_TOLERANCE for row in rows)}
        cos_beta = [row["min_abs_cos_beta_s"] for row in rows if row["min_abs_cos_beta_s"] is not None]
        if cos_beta:
            out[m]["min_abs_cos_beta_s"] = float(min(cos_beta))
    return {"n_trials": len(records), "methods": out,
            "thresholds": {"position_m": position_threshold, "rotation_deg": math.degrees(rotation_threshold),
                           "feature_px": float(r["success_feature_px"]), "pixel_sigma_px": float(r["pixel_sigma_px"]),
                           "resolution_k": float(r["resolution_k"]), "fixed_position_m": float(r["success_position_m"]),
                           "fixed_rotation_deg": float(r["success_rotation_deg"])},
            "median_duration_s": float(np.median([x["result"]["duration_s"] for x in records]))}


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


#: Which failed method's local minimum the example shows, by preference.
EXAMPLE_METHODS = ("ibvs", "ibvs-est", "ibvs-mean", "ibvs-partitioned")


def local_minimum_example(config: Mapping, out: ResultsDir, trials: list[dict], rows: Mapping[str, list[dict]]) -> dict | None:
    """The first trial (id order) where a method of :data:`EXAMPLE_METHODS` (in that order) ended in
    a local minimum, replayed with it and with ``methods.6d``: ``local_minimum.npz`` holds per
    method ``<m>.uv_l``, ``<m>.uv_r`` (T, N, 2) px (exact pixels of the true poses), ``<m>.t`` (T,)
    s, ``<m>.feature_error_px`` (T,), ``<m>.command_norm`` (T,), and ``uv_l_desired``,
    ``uv_r_desired`` (N, 2). Returns ``{"trial", "method"}`` or None when there is none."""
    for m in EXAMPLE_METHODS:
        if m not in rows or "6d" not in config["methods"]:
            continue
        hit = next((t for t, r in zip(trials, rows[m]) if r["failure"] == "local_minimum"), None)
        if hit is None:
            continue
        arrays: dict[str, np.ndarray] = {}
        for name in (m, "6d"):
            ts = parse_trial_set(trial_set_dict(config, hit, name))
            o = run_trial(ts, 0, config["methods"][name]["method"])
            plant = make_plant(ts, ts.trials[0])
            views = [plant.features_at(T).views for T in o.T_true]
            arrays[f"{name}.uv_l"] = np.array([v[0].uv for v in views])
            arrays[f"{name}.uv_r"] = np.array([v[1].uv for v in views])
            arrays[f"{name}.t"] = o.result.trace["t"]
            arrays[f"{name}.feature_error_px"] = o.result.trace["feature_error_px"]
            arrays[f"{name}.command_norm"] = np.linalg.norm(o.result.trace["command"], axis=1)
            desired = plant.features_at(ts.trials[0].T_desired).views
        arrays["uv_l_desired"], arrays["uv_r_desired"] = desired[0].uv, desired[1].uv
        out.write_npz("local_minimum.npz", arrays)
        return {"trial": hit["id"], "method": m, "angle_deg": hit["angle_deg"], "rotation_bin": hit["rotation_bin"]}
    return None


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E2: the conditioning study, the Monte Carlo, the canonical tasks and the rendered subset (each
    a sweep), the local-minimum example and the 6D-vs-PBVS paths; returns the metrics and the
    headline. The config was validated against :data:`CONFIG_SCHEMA` before this runs."""
    out.metrics["conditioning"] = conditioning(config, out, rng)
    trials = mc_trials(config, rng)
    records = run_sweep(config, out, trials=trials, progress=progress)
    by_id = {t["id"]: t for t in trials}
    ordered = [by_id[r["id"]] for r in records]
    draws = [{"kind": t["kind"], "rotation_bin": t["rotation_bin"], "angle_deg": t["angle_deg"], "axis": t["axis"],
              "axis_cl": " ".join(f"{a:.4f}" for a in t["axis_cl"]), "translation_m": t["translation_m"],
              "facing_initial_deg": t["facing_initial_deg"], "facing_desired_deg": t["facing_desired_deg"],
              "rig_rotation_error_deg": t["nominal"]["rig_rotation_error_deg"], "margin": t["nominal"]["margin"],
              "nominal_fx": t["nominal"]["fx"], "nominal_baseline_m": t["nominal"]["baseline_m"]} for t in ordered]
    extra = ["failure", "max_facing_deg", "depth_excursion_m", "feature_excursion_px", "path_deviation_m", "path_length_m",
             "path_length_ratio"]
    methods, rows_by_method = {}, {}
    for name in config["methods"]:
        rows = [{**r["result"]["methods"][name], **d} for r, d in zip(records, draws)]
        rows_by_method[name] = rows
        out.write_csv(f"trials_{name}.csv", rows, CSV_COLUMNS + EXTRA_COLUMNS + extra + list(draws[0]) if draws else CSV_COLUMNS)
        methods[name] = _method_metrics(rows, ordered)
    out.metrics.update(methods=methods, n_trials=len(records))
    sc = scene(config)
    canonical = canonical_trials(CanonicalTasks.from_config(config["canonical"]), *_scene_args(sc))
    c_records = run_sweep(config, out, trials=canonical, progress=progress, subdir="canonical") if canonical else []
    out.metrics["canonical"] = _canonical_metrics(c_records)
    if c_records:
        out.write_csv("canonical.csv", [{"task": r["id"], "method": m, **{k: row[k] for k in CANONICAL_KEYS}}
                                        for r in c_records for m, row in r["result"]["methods"].items()], ["task", "method", *CANONICAL_KEYS])
    rendered = rendered_trials(config, rng)
    r_records = run_sweep(config, out, trials=rendered, task="experiments.monte_carlo:rendered_trial", progress=progress,
                          subdir="rendered") if rendered else []
    out.metrics["rendered"] = _rendered_metrics(r_records, config)
    if r_records:
        out.write_csv("rendered.csv", [{"id": r["id"], "method": m, "angle_deg": r["trial"]["angle_deg"], "rotation_bin": r["trial"]["rotation_bin"],
                                        "kind": r["trial"]["kind"], "duration_s": r["result"]["duration_s"], **row}
                                       for r in r_records for m, row in r["result"]["methods"].items()],
                      ["id", "method", "status", "success", "final_position_error_m", "final_rotation_error_deg", "final_feature_error_px",
                       "success_fixed_thresholds", "failure", "angle_deg", "rotation_bin", "kind", "initial_position_error_m",
                       "initial_rotation_error_deg", "error_growth_m", "error_growth_deg", "duration_s", "message",
                       "max_joint_speed_ratio", "min_abs_cos_beta_s"])
    out.metrics["local_minimum_example"] = local_minimum_example(config, out, ordered, rows_by_method)
    out.metrics["paths"] = paths_study(config, out, ordered)
    if config["experiment"].get("quick"):
        out.metrics["note"] = (f"Smoke run: {len(records)} trials say nothing about a Monte Carlo; the full run "
                               f"(docs/results/full/e2_monte_carlo) is the comparison.")
    headline = ["note"] if "note" in out.metrics else []
    headline += ["n_trials"] + [f"methods.{m}.success_rate" for m in methods]
    headline += [f"methods.{m}.failures.local_minimum" for m in methods]
    headline += ["rendered.n_trials"] + [f"rendered.methods.{m}.success_rate" for m in out.metrics["rendered"]["methods"]]
    headline += ["conditioning.cond_img.p100", "conditioning.cond_stacked.p50", "paths.finding"]
    return {"metrics": out.metrics, "headline": headline}


#: The two calibrations of the path comparison: the exact rig, and the trial's drawn nominal rig.
PATH_CALIBRATIONS = ("calibrated", "miscalibrated")
#: The two methods compared (names of ``[methods]``).
PATH_METHODS = ("6d", "pbvs")


def path_trials(trials: list[dict], n: int) -> list[dict]:
    """``n`` trials for the path comparison, by priority: the first exact half turn about the optical
    axis, then the largest rotation about an axis nearest y, x (tilts) and z (:func:`dominant_axis`),
    then the largest translation, then the others in id order."""
    def largest(key, pool):
        return max(pool, key=key) if pool else None

    half = [t for t in trials if t["kind"] == "half_turn"]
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


def _servo(sets: list, method: str, controllers: list | None = None, max_steps: int | None = None) -> list[tuple[np.ndarray, str]]:
    """Run trial 0 of each set in ``sets`` with ``method`` stepped together (``controllers`` built
    by the caller, else the method's factory; at most ``max_steps``, default the sets'); per set
    ``(T_b_ee (steps + 1, 4, 4), status)``, the true poses from the initial one on."""
    if max_steps is not None:
        sets = [with_controller(ts, {**trial_set_to_dict(ts)["controller"], "max_steps": int(max_steps)}) for ts in sets]
    outcomes = run_trials_batched([(ts, 0) for ts in sets], method, traces=True, controllers=controllers)
    return [(out.T_true, out.row["status"]) for out in outcomes]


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


def _metric_goal_controller(ts, P_model: np.ndarray, T_cl_ee_desired: np.ndarray):
    """PBVS with the goal given metrically: the desired pixels are those its model ``P_model`` would
    have at ``T_cl_ee_desired`` through its nominal rig."""
    uv_l, uv_r = ts.nominal_rig.project(se3.transform_points(T_cl_ee_desired, P_model))
    return PBVSStereo(ts.nominal_rig, ts.T_b_cl_nominal, P_model, uv_l, uv_r, gain=ts.controller.gain)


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
    p, sc = config["paths"], scene(config)
    c_ee = sc["P_ee"].mean(axis=0)
    arrays: dict[str, np.ndarray] = {}
    per_trial: dict[str, dict] = {}
    chosen = path_trials(trials, int(p["n_trials"]))
    sets = {}  # (trial id, calibration, method) -> trial set
    for trial in chosen:
        for cal in PATH_CALIBRATIONS:
            for m in PATH_METHODS:
                d = trial_set_dict(config, trial, m, sc=sc)
                if cal == "calibrated":
                    d["nominal_rig"] = d["rig"]
                sets[trial["id"], cal, m] = parse_trial_set(d)
    ids = [t["id"] for t in chosen]
    # every run of the study, stepped together by kind: (a), (b) per calibration and method, then (c)
    runs = {}
    for cal in PATH_CALIBRATIONS:
        for m in PATH_METHODS:
            for tid, run in zip(ids, _servo([sets[tid, cal, m] for tid in ids], config["methods"][m]["method"])):
                runs[tid, cal, m] = run
    models = marker_models(sc["P_ee"], p)
    taught, metric = [], []  # (key, trial set, controller)
    for tid in ids:
        ts_mis, ts_cal = sets[tid, "miscalibrated", "pbvs"], sets[tid, "calibrated", "pbvs"]
        T_desired = ts_cal.trials[0].T_desired
        desired = make_plant(ts_mis, ts_mis.trials[0]).features_at(T_desired)
        T_cl_ee_desired = se3.inv(sc["T_b_cl"]) @ T_desired
        metric += [((tid, "true", "metric_calibrated"), ts_cal, _metric_goal_controller(ts_cal, sc["P_ee"], T_cl_ee_desired)),
                   ((tid, "true", "metric_miscalibrated"), ts_mis, _metric_goal_controller(ts_mis, sc["P_ee"], T_cl_ee_desired))]
        for name, P_model in models.items():
            taught.append(((tid, name, "taught_miscalibrated"), ts_mis,
                           PBVSStereo(ts_mis.nominal_rig, ts_mis.T_b_cl_nominal, P_model, desired.views[0].uv, desired.views[1].uv,
                                      gain=ts_mis.controller.gain)))
            metric.append(((tid, name, "metric_calibrated"), ts_cal, _metric_goal_controller(ts_cal, P_model, T_cl_ee_desired)))
    for group, max_steps in ((taught, None), (metric, int(p["model_max_steps"]))):
        for (key, ts, _), run in zip(group, _servo([ts for _, ts, _ in group], "pbvs", [c for _, _, c in group], max_steps)):
            runs[key] = run
    for trial in chosen:
        tid = trial["id"]
        T_initial, T_desired = sets[tid, "calibrated", "6d"].trials[0].T_initial, sets[tid, "calibrated", "6d"].trials[0].T_desired
        record: dict = {"axis": trial["axis"], "angle_deg": trial["angle_deg"], "translation_m": trial["translation_m"],
                        "rig_rotation_error_deg": trial["nominal"]["rig_rotation_error_deg"]}
        for cal in PATH_CALIBRATIONS:
            record[cal], traced = _compare({m: runs[tid, cal, m] for m in PATH_METHODS}, T_initial, T_desired, c_ee)
            arrays |= {f"{tid}.{cal}.{k}": v for k, v in traced.items()}
            arrays[f"{tid}.{cal}.t"] = float(config["controller"]["dt"]) * np.arange(len(traced["centroid_distance_m"]))
        arrays[f"{tid}.T_b_ee_desired"] = T_desired
        arrays[f"{tid}.c_b_desired"] = se3.transform_points(T_desired, c_ee[None])[0]
        # (c) the marker model
        model = {"6d (no model)": {"taught_miscalibrated": record["miscalibrated"]["final"]["6d"]},
                 "true": {"taught_miscalibrated": record["miscalibrated"]["final"]["pbvs"],
                          "metric_calibrated": _final_errors(runs[tid, "true", "metric_calibrated"], T_desired),
                          "metric_miscalibrated": _final_errors(runs[tid, "true", "metric_miscalibrated"], T_desired)}}
        for name in models:
            model[name] = {goal: _final_errors(runs[tid, name, goal], T_desired) for goal in ("taught_miscalibrated", "metric_calibrated")}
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
        f"{cal['geodesic_deviation_max_deg']['6d']:.0f} deg (largest by the camera axis nearest the trial's rotation axis: "
        f"{by_axis}), the two orientations up to {cal['max_angle_between_deg']:.0f} deg apart: a turn about a general axis "
        f"changes all three ZYX angles, which then do not stay in step. With the drawn rig-orientation errors neither path is geodesic "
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


def bench_full_s(n_trials: int | None = None) -> float:
    """Wall time [s] of the full E2 (its config, the rendered subset off, ``n_trials`` trials when
    given) into a fresh folder, workers and batches as configured. Key ``e2_full_s``."""
    import tempfile
    import time

    from experiments import config_path
    from stereo6d.experiment import load_config, parse_assignment, run_experiment

    overrides = ["rendered.n_trials=0"] + ([f"trials.n_trials={int(n_trials)}"] if n_trials is not None else [])
    config = load_config(config_path("e2_monte_carlo"), overrides=[parse_assignment(o) for o in overrides])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_experiment(config, tmp, progress=False)
        return time.perf_counter() - t0
