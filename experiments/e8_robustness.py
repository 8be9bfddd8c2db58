"""E8: a robustness map of the rig motions the 6D sliding-mode torque law survives, on the rendered
PyBullet arm (E5's scene), in three variants (:data:`VARIANTS`, gains in ``[variants]``):
``assumed``, the paper's law (the model rate in the surface, ``J_img_hat`` on the nominal rig
orientation: the law the 90 deg bound ``Q + Q^T > 0`` is about); ``assumed-measured``, the
measured-rate surface (:class:`stereo6d.estimation.VisualRateObserver`) on the nominal rig
orientation; ``estimated``, the rig orientation estimated online from the end-effector marker
(``SlidingModeGains.rig_rotation``).

Each run (one sweep trial, :func:`run_trial`): the task of E5 (the end-effector's pose relative to
the target, taught by showing) with a static or moving target, and one rig motion of a family of
``[motions]`` (:mod:`sim.rig_motion`): a hand move of the whole rig (rotation about a random axis
through the pivot, translation in a random direction, both drawn so that the workspace stays in
view), a constant-rate drift, a tremor, the right camera turned alone, or a zoom of the left camera.
What a seed changes is that draw (``draw_seed``: the move's rotation axis and translation
direction, the tremor's direction, the right camera's turn axis); the rendering and the plant are
deterministic, and a zoom draws nothing. Its outcome (:func:`stereo6d.robustness.run_outcome`,
ground truth): success (the run completed, position and rotation errors below ``success`` over the
whole final ``success.window_s``, the markers never lost longer than ``success.max_lost_s``),
recovery time (from the end of the motion; for drifts and tremors, which last to the end, from its
start), peak errors from the start of the motion.

Metrics: ``cells`` (:func:`stereo6d.robustness.cells` over ``CELL_KEYS``: ``variant``, ``motion``,
``kind``, ``rig_rotation_deg``, ``rig_translation_m``, ``duration_s``, ``zoom_factor``, ``target``,
then ``n``, ``success_rate``, ``success_ci95`` (Wilson), ``median_recovery_s``, ``peak_error_mm``,
``median_peak_error_mm``, ``n_lost``), ``bound`` (per variant, success rates and their Wilson
intervals of the plain ``[motions.move]`` runs below and above 90 deg), ``n_runs`` (fewer than
``n_runs_planned`` when reported with ``sweep.finished_only``), ``trial_wall_time_s`` and
``runs_per_hour_per_worker``, and ``worst`` (per variant, the run with the largest peak position
error, re-run to save its image trajectories in ``traces/worst_<variant>.npz``).
"""

from __future__ import annotations

import itertools
import zlib

import numpy as np

from stereo6d import runner, schema, se3
from stereo6d.control.sliding_mode import GAINS_TABLE, SlidingModeController, SlidingModeGains, gains_with_overrides
from stereo6d.detection import TARGET_COLOURS_RGB
from stereo6d.errors import ConfigError
from stereo6d.experiment import SWEEP, GroundTruthLog, Progress, ResultsDir, named_tables
from stereo6d.robustness import SuccessCriteria, cells, run_outcome
from stereo6d.statistics import wilson_interval
from stereo6d.runner import LoopSettings
from stereo6d.sweep import run_sweep
from stereo6d.target_tracking import TargetTracker, TrackingController, relative_pose_errors
from stereo6d.visual_space import VisualSpace, rig_orientation_errors

from sim.plant import MAX_SUPERSAMPLING

KINDS = ("move", "drift", "tremor", "right_camera", "zoom")
#: ``assumed``: the paper's law (model rate, the nominal rig orientation), which the 90 deg bound is
#: about; ``assumed-measured``: the measured-rate surface on the nominal rig orientation;
#: ``estimated``: the rig orientation estimated online (each variant's gains in ``[variants]``).
VARIANTS = ("assumed", "assumed-measured", "estimated")
TARGETS = ("static", "line")

#: The trial fields a cell is made of (the summary's ``cells`` carry them).
CELL_KEYS = ("variant", "motion", "kind", "rig_rotation_deg", "rig_translation_m", "duration_s", "zoom_factor", "target")


def _nonzero(a, name):
    if not np.linalg.norm(a) > 0:
        raise ConfigError(f"{name}: expected a non-zero direction, got {a.tolist()}")


#: One ``[motions.<name>]`` table.
MOTION = schema.obj({
    "kind": schema.string(choices=KINDS),
    "rig_rotation_deg": schema.list_of(schema.number(ge=0), default=[0.0]),
    "rig_translation_m": schema.list_of(schema.number(ge=0), default=[0.0]),
    "duration_s": schema.list_of(schema.number(gt=0)),
    "zoom_factor": schema.list_of(schema.number(gt=0), default=[1.0]),
    "settle_s": schema.number(ge=0),
    "targets": schema.list_of(schema.string(choices=TARGETS)),
    "seeds": schema.integer(ge=1),
    "frequency_hz": schema.number(gt=0, default=8.0),
    "ramp_s": schema.number(ge=0, default=0.25),
    "pivot_cr_m": schema.array((3,), default=[0.0, 0.0, 1.0]),
})

CONFIG_SCHEMA = {
    "sweep": SWEEP,
    "scene": schema.obj({
        "baseline_m": schema.number(gt=0),
        "supersampling": schema.integer(ge=1, le=MAX_SUPERSAMPLING),
        # render only the spheres' boxes of each region (sim.plant.VisionSettings.point_regions)
        "point_regions": schema.boolean(default=False),
        "target_half_side_m": schema.number(gt=0),
        "control_period_s": schema.number(gt=0),
        "vision_period_s": schema.number(gt=0),
        "t_motion_s": schema.number(ge=0),
        "t_rig_s": schema.number(ge=0),
        "pivot_cl_m": schema.array((3,)),
        "only": schema.list_of(schema.string(), default=[]),
    }, checks=(schema.ordered("control_period_s", "vision_period_s"),)),
    "task": schema.obj({"shift_m": schema.array((3,)), "start_duration_s": schema.number(ge=0)}),
    "filter": schema.obj({
        "model": schema.string(choices=("cv", "ca")),
        "q_px": schema.number(gt=0),
        "q_rad": schema.number(gt=0),
        "pixel_sigma_px": schema.number(gt=0),
        "reset_after_gated": schema.integer(ge=1, default=5, nullable=True),
    }),
    "targets": schema.obj({"line_speed_m_s": schema.number(ge=0), "line_direction_b": schema.array((3,), checks=(_nonzero,))}),
    "gains": GAINS_TABLE,
    "variants": schema.obj({v: GAINS_TABLE for v in VARIANTS}),
    "success": schema.obj({"position_mm": schema.number(gt=0), "rotation_deg": schema.number(gt=0),
                           "max_lost_s": schema.number(gt=0), "window_s": schema.number(gt=0, default=0.5)}),
    "view": schema.obj({
        "margin_px": schema.number(ge=0),
        "depth_m": schema.array((2,)),
        "max_facing_deg": schema.number(gt=0, le=90),
        "min_height_m": schema.number(),
    }),
    "motions": named_tables(MOTION),
}


def validate_config(config: dict) -> None:
    """``scene.only`` names motions; the gains of every variant exist; the final window of the
    success criteria lies after the end of every motion that ends (``settle_s``)."""
    window = float(config["success"].get("window_s", 0.5))
    for name, m in selected_motions(config).items():
        if m["kind"] not in ("drift", "tremor") and window > float(m["settle_s"]):
            raise ConfigError(f"success.window_s: expected at most motions.{name}.settle_s = {m['settle_s']} s "
                              f"(the window would reach into the motion), got {window} s")
    for variant in VARIANTS:
        controller_gains(config, variant)


def selected_motions(config: dict) -> dict:
    """The ``[motions]`` tables named in ``scene.only`` (all when empty)."""
    motions, only = config["motions"], list(config["scene"].get("only", []))
    unknown = sorted(set(only) - set(motions))
    if unknown:
        raise ConfigError(f"scene.only: expected names of [motions] tables {sorted(motions)}, got unknown motions {unknown}")
    return {k: schema.validate(v, MOTION, f"motions.{k}") for k, v in motions.items() if not only or k in only}


def controller_gains(config: dict, variant: str) -> SlidingModeGains:
    """The library's gains with ``[gains]`` and then ``[variants.<variant>]`` on top."""
    return gains_with_overrides({**config.get("gains", {}), **config.get("variants", {}).get(variant, {})}, f"variants.{variant}")


def trials(config: dict, rng: np.random.Generator) -> list[dict]:
    """One trial per motion table, combination of its lists, target, seed and variant, seed by seed
    (every cell's first seed before any cell's second: a sweep stopped early has covered every cell).
    The random draws of a motion (``draw_seed``) depend on the study seed and the motion's parameters
    only, so all variants and both targets meet the same draw where the view allows it. A cell
    whose motion draws nothing (a zoom, or neither rotation nor translation) runs its first seed
    only: the others would repeat it exactly."""
    seed = int(config["experiment"]["seed"])
    motions = selected_motions(config)
    out = []
    for k in range(max(int(m["seeds"]) for m in motions.values())):
        for name, m in motions.items():
            if k >= int(m["seeds"]):
                continue
            for rot, tr, dur, zoom in itertools.product(m["rig_rotation_deg"], m["rig_translation_m"], m["duration_s"], m["zoom_factor"]):
                if k > 0 and (m["kind"] == "zoom" or rot == 0 and tr == 0):
                    continue
                group = f"{name}-r{rot:g}-t{tr:g}-d{dur:g}-z{zoom:g}-s{k}"
                draw_seed = int(np.random.SeedSequence([seed, zlib.crc32(group.encode())]).generate_state(1)[0])
                for target, variant in itertools.product(m["targets"], VARIANTS):
                    out.append({"id": f"{group}-{target}-{variant}", "motion": name, "kind": m["kind"],
                                "rig_rotation_deg": float(rot), "rig_translation_m": float(tr), "duration_s": float(dur),
                                "zoom_factor": float(zoom), "target": target, "variant": variant, "seed": k,
                                "draw_seed": draw_seed})
    return out


def _motion(config: dict, trial: dict, rig, P_b: np.ndarray, n_b: np.ndarray, t_end: float):
    """``(rig_motion, pair, description)`` of a trial: the left camera's schedule, the pair over time
    (or the fixed rig) and what was drawn (JSON-able)."""
    from sim.plant import default_T_b_cl
    from sim.rig_motion import PairSchedule, RigSchedule, RigTremor, Zoom, draw_right_camera_turn, draw_rig_move

    scene, view_cfg = config["scene"], config["view"]
    m = selected_motions(config)[trial["motion"]]
    view = dict(margin_px=float(view_cfg["margin_px"]), depth_range_m=tuple(view_cfg["depth_m"]),
                max_facing_rad=np.radians(float(view_cfg["max_facing_deg"])), min_height_m=float(view_cfg["min_height_m"]))
    rng = np.random.default_rng(trial["draw_seed"])
    T_b_cl0, pivot = default_T_b_cl(), scene["pivot_cl_m"]
    t0, duration, kind = float(scene["t_rig_s"]), float(trial["duration_s"]), trial["kind"]
    rotation = np.radians(trial["rig_rotation_deg"])
    if kind in ("move", "drift"):
        move = draw_rig_move(rng, rig, T_b_cl0, pivot, P_b, rotation, trial["rig_translation_m"], t0, duration,
                             normals_b=n_b, profile="quintic" if kind == "move" else "linear", **view)
        return (RigSchedule(T_b_cl0, [move], p_cl_pivot=pivot), rig,
                {"rotvec_b": move.rotvec_b.tolist(), "translation_b": move.translation_b.tolist()})
    if kind == "tremor":
        direction = rng.normal(size=3)
        amplitude_b = trial["rig_translation_m"] * direction / np.linalg.norm(direction)
        tremor = RigTremor(amplitude_b, float(m["frequency_hz"]), t0, duration, float(m["ramp_s"]))
        return RigSchedule(T_b_cl0, tremor=tremor), rig, {"amplitude_b": amplitude_b.tolist()}
    if kind == "right_camera":
        turn = draw_right_camera_turn(rng, rig, T_b_cl0, m["pivot_cr_m"], P_b, rotation, t0, duration, normals_b=n_b, **view)
        return T_b_cl0, PairSchedule(rig, [turn], p_cr_pivot=m["pivot_cr_m"]), {"rotvec_cl": turn.rotvec_b.tolist()}
    return T_b_cl0, PairSchedule(rig, zooms=[Zoom("left", t0, duration, trial["zoom_factor"])]), {}


def _scene(config: dict, trial: dict) -> dict:
    """The world, rig, target motion, task and rig motion of a trial (no simulator started)."""
    from sim.plant import Q_HOME, default_rig, default_T_b_target
    from sim.scene import target_motion
    from sim.world import MarkerDesign, WorldSettings
    from stereo6d.dynamics import default_xarm6_urdf, load_arm

    scene, task = config["scene"], config["task"]
    m = selected_motions(config)[trial["motion"]]
    t_rig, duration = float(scene["t_rig_s"]), float(trial["duration_s"])
    t_end = t_rig + duration + float(m["settle_s"])
    T_b_target0 = default_T_b_target()
    # the line at constant speed to the end of the run
    target = target_motion(trial["target"], {**config["targets"], "line_duration_s": t_end}, T_b_target0,
                           float(scene["t_motion_s"]), None)
    world = WorldSettings(target_marker=MarkerDesign(TARGET_COLOURS_RGB, half_side_m=float(scene["target_half_side_m"])))
    rig = default_rig(baseline_m=float(scene["baseline_m"]))
    # the workspace the rig must keep in view: both markers at the start, the goal and the end of the target's path
    T_b_ee0 = load_arm(default_xarm6_urdf(), world.T_flange_ee).marker_pose(Q_HOME)
    T_b_ee_desired = se3.make_T(T_b_ee0[:3, :3], T_b_ee0[:3, 3] + np.asarray(task["shift_m"], float))
    T_target_ee_desired = se3.inv(T_b_target0) @ T_b_ee_desired
    T_b_target1 = target(t_end)
    poses = [(T_b_target0, world.target_marker), (T_b_target1, world.target_marker), (T_b_ee0, world.ee_marker),
             (T_b_ee_desired, world.ee_marker), (T_b_target1 @ T_target_ee_desired, world.ee_marker)]
    P_b = np.concatenate([se3.transform_points(T, d.P_marker) for T, d in poses])
    n_b = np.concatenate([np.tile(T[:3, 2], (4, 1)) for T, _ in poses])
    rig_motion, pair, drawn = _motion(config, trial, rig, P_b, n_b, t_end)
    return {"world": world, "rig": rig, "pair": pair, "rig_motion": rig_motion, "drawn": drawn, "target": target,
            "T_b_ee_desired": T_b_ee_desired, "T_target_ee_desired": T_target_ee_desired, "t_rig": t_rig,
            "duration": duration, "t_end": t_end}


def simulate(config: dict, trial: dict) -> tuple[dict, dict]:
    """One run: ``(result, trace)``; ``result`` is JSON-able (:func:`run_trial`)."""
    from sim.scene import tracking_plant
    from sim.tracking_case import filter_config

    scene, task, flt = config["scene"], config["task"], config["filter"]
    dt = float(scene["control_period_s"])
    sc = _scene(config, trial)
    rig, t_rig, duration = sc["rig"], sc["t_rig"], sc["duration"]
    T_b_ee_desired, T_target_ee_desired, drawn = sc["T_b_ee_desired"], sc["T_target_ee_desired"], sc["drawn"]

    # the process's plant of this scene, reset: a worker builds the world, models and detector once
    raw = tracking_plant(scene, sc["target"], rig_motion=sc["rig_motion"], rig=sc["pair"], reused=True)
    plant = GroundTruthLog(raw)
    space = VisualSpace(raw.rig)
    desired_obs = raw.features_at(T_b_ee_desired)
    tracker = TargetTracker.teach_by_showing(space, desired_obs, filter_config=filter_config(flt), feedforward=True,
                                             start_duration=float(task["start_duration_s"]),
                                             pixel_sigma_px=float(flt["pixel_sigma_px"]))
    law = SlidingModeController(raw.dynamics, space, raw.T_b_cl[:3, :3], tracker, gains=controller_gains(config, trial["variant"]),
                                marker_points=raw.P_ee)
    settings = LoopSettings(dt, int(round(sc["t_end"] / dt)), vision_period=float(scene["vision_period_s"]),
                            feature_tolerance_px=None, on_features_lost="continue")
    result = runner.run(plant, TrackingController(law, tracker), settings)
    uv_desired = np.stack([v.uv for v in desired_obs.views])
    tr = result.trace
    t = tr["t"]
    dp, dr = relative_pose_errors(tr["T_b_target"], tr["T_b_ee"], T_target_ee_desired)
    # every point of both markers in both views (the detections are NaN where not visible)
    measured = np.asarray(tr["all_visible"], bool) & np.isfinite(tr["uv_target"]).all(axis=(1, 2, 3))
    continuous = trial["kind"] in ("drift", "tremor")
    ok = config["success"]
    criteria = SuccessCriteria(1e-3 * float(ok["position_mm"]), np.radians(float(ok["rotation_deg"])), float(ok["max_lost_s"]),
                               float(ok.get("window_s", 0.5)))
    outcome = run_outcome(t, dp, dr, measured, t_rig, criteria, t_recovered_from=t_rig if continuous else t_rig + duration,
                          completed=result.steps == settings.max_steps)
    T0, T1 = tr["T_b_cl"][0], tr["T_b_cl"][-1]
    res = {**outcome, "status": result.status.value, "steps": result.steps, "t_end_s": float(t[-1]), "drawn": drawn,
           "rig_rotation_done_deg": float(np.degrees(np.linalg.norm(se3.log_so3(T0[:3, :3].T @ T1[:3, :3])))),
           "rig_displacement_done_m": float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))}
    if "R_V_b_hat" in tr:  # how well the law's online estimate followed the rig
        err = np.degrees(rig_orientation_errors(space.frame.R_V_cl, tr["T_b_cl"][:, :3, :3], tr["R_V_b_hat"]))
        res.update(peak_rig_estimate_error_deg=float(np.nanmax(err[t >= t_rig])), final_rig_estimate_error_deg=float(err[-1]))
    trace = {"t": t, "fresh_frame": tr["fresh_frame"], "uv": tr["uv"], "uv_target": tr.get("uv_target"),
             "uv_desired": uv_desired, "image_size": np.array([[c.width, c.height] for c in (rig.left, rig.right)]),
             "position_error_m": dp, "rotation_error_rad": dr, "T_b_cl": tr["T_b_cl"], "measured": measured,
             "t_motion": np.array([t_rig, t_rig + duration])}
    return res, {k: v for k, v in trace.items() if v is not None}


def run_trial(config: dict, trial: dict, rng: np.random.Generator) -> dict:
    """The sweep task: one run's outcome (:func:`stereo6d.robustness.run_outcome` fields, ``status``,
    ``steps``, ``t_end_s``, what was drawn, the rig rotation and displacement done, and for the
    estimated variant the peak and final error of its rig estimate [deg])."""
    return simulate(config, trial)[0]


def bound_rates(runs: list[dict]) -> dict:
    """Per variant, the success rates of the plain moves (``motion == "move"``: the
    ``[motions.move]`` grid, not its other durations) below and above 90 deg of rig rotation, their
    numbers of runs and Wilson 95 % intervals (None where no run)."""
    bound = {}
    for variant in VARIANTS:
        moves = [r for r in runs if r["variant"] == variant and r["motion"] == "move"]
        sides = {"below": [bool(r["success"]) for r in moves if r["rig_rotation_deg"] < 90.0],
                 "above": [bool(r["success"]) for r in moves if r["rig_rotation_deg"] > 90.0]}
        bound[variant] = {}
        for side, ok in sides.items():
            bound[variant].update({f"success_rate_{side}_90_deg": sum(ok) / len(ok) if ok else None, f"n_{side}": len(ok),
                                   f"success_ci95_{side}_90_deg": list(wilson_interval(sum(ok), len(ok))) if ok else None})
    return bound


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    planned = trials(config, rng)
    records = run_sweep(config, out, trials=planned, progress=progress)
    runs = [{**r["trial"], **r["result"]} for r in records]
    out.write_json("results.json", [{"id": r["id"], "trial": r["trial"], "result": r["result"], "wall_time_s": r["wall_time_s"]}
                                    for r in records])
    wall = float(sum(r["wall_time_s"] for r in records))
    metrics = {"cells": cells(runs, CELL_KEYS), "n_runs": len(runs), "n_runs_planned": len(planned), "trial_wall_time_s": wall,
               "runs_per_hour_per_worker": 3600.0 * len(runs) / wall if wall > 0 else None}
    metrics["bound"] = bound = bound_rates(runs)
    out.metrics.update(metrics)
    worst = {}
    for variant in VARIANTS:
        mine = [r for r in runs if r["variant"] == variant]
        if not mine:
            continue
        w = max(mine, key=lambda r: r["peak_error_mm"])
        trial = next(rec["trial"] for rec in records if rec["id"] == w["id"])
        again, trace = simulate(config, trial)  # deterministic: the same run, now with its trace kept
        out.write_npz(f"traces/worst_{variant}.npz", trace)
        worst[variant] = {"id": w["id"], "peak_error_mm": w["peak_error_mm"], "rerun_peak_error_mm": again["peak_error_mm"],
                          "success": w["success"], "failure": w["failure"]}
    metrics["worst"] = worst
    headline = [f"bound.{v}.{k}" for v in bound for k in ("success_rate_below_90_deg", "success_rate_above_90_deg")]
    return {"metrics": metrics, "headline": headline}
