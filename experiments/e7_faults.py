"""E7: injected faults and the safety envelope on the ideal eye-to-hand plant.

The proportional 6D law (:class:`stereo6d.control.sixd.SixDController`, calibrated rig, goal taught
by showing) wrapped in :class:`stereo6d.safety.SafetyEnvelope` (``[safety]``) servos a marker on the
ideal free-flying end-effector (:class:`stereo6d.plants.FreeFlyingEndEffector`, E2's ``[scene]``,
:func:`stereo6d.scene.eye_to_hand_scene`) from a start displaced by ``[start]`` (rotation vector
``rotation_deg`` and translation ``translation_m`` in the marker frame at the goal). One run per entry of the ``[[faults]]`` list (each
entry one :class:`stereo6d.faults.FaultyPlant` fault, built by
:func:`stereo6d.faults.faults_from_config`), plus a fault-free ``reference`` run. Every run lasts
``loop.max_steps`` control steps (the runner never stops at convergence, so every fault window is
passed); ``loop.feature_tolerance_px`` is the tolerance the final error is judged against.

Metrics (``summary.json`` → ``metrics``)
-----------------------------------------
``cases.<name>``  one per run, named after the fault's ``kind`` (``<kind>_<i>`` when a kind repeats):

    ``status``, ``steps``, ``final_feature_error_px``, ``final_position_error_mm``,
    ``final_rotation_error_deg``      the runner's outcome (:meth:`stereo6d.experiment.ResultsDir.save_run`);
                                      the ground-truth errors keep a rig bump's offset (the goal is an image)
    ``converged``                     final feature error < ``loop.feature_tolerance_px``
    ``nan_command``                   a non-finite command was sent (never wanted)
    ``time_held_s``                   time the envelope held (command replaced by the hold, scale 0)
    ``fault_cleared_s``               end of the fault window (one-off faults: their time)
    ``time_to_converge_after_fault_s`` from ``fault_cleared_s`` until the error stays below the
                                      tolerance (null when it never does)
    ``max_feature_error_px``          largest measured feature error after the fault started
    ``interventions``                 steps per :class:`stereo6d.safety.SafetyStatus` (``safety_summary``)
    ``safety_events``                 status changes ``{t, safety_status}``
    ``faults``                        :meth:`stereo6d.faults.FaultyPlant.summary`: the fault, its
                                      start/end/applied events and the counters
    ``loop_events``                   the runner's ``features_lost``/``features_recovered`` events

``all_recovered``  every case converged, completed and sent no non-finite command.
``n_cases``        number of fault cases (the reference run not counted).

Traces ``traces/<name>.npz``: the runner's columns (``safety_status`` per step, ``fault_<i>_<kind>``
flags) plus ``fault_window_s`` (2,) [s] (``[t, t]`` for one-off faults, ``t_end`` = end of run when
open) and ``control_period_s``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from stereo6d import schema, se3
from stereo6d.control.sixd import SixDController
from stereo6d.errors import ConfigError
from stereo6d.experiment import Progress, ResultsDir
from stereo6d.faults import FaultyPlant, faults_from_config
from stereo6d.metrics import time_to_converge
from stereo6d.plants import FreeFlyingEndEffector
from stereo6d.runner import LoopSettings, Status, run as run_loop
from stereo6d.safety import SafetyEnvelope, SafetyLimits, safety_summary
from stereo6d.scene import SCENE, eye_to_hand_scene
from stereo6d.visual_space import VisualSpace

#: The study's own sections; ``loop``, ``faults`` and ``safety`` have the shared formats
#: (:func:`stereo6d.schema.validate_sections`).
CONFIG_SCHEMA = {
    "scene": SCENE,
    "start": schema.obj({"rotation_deg": schema.array((3,)), "translation_m": schema.array((3,))}),
    "controller": schema.obj({"gain": schema.number(gt=0)}),
}


def validate_config(config: Mapping) -> None:
    """The sections this study needs beyond their formats: a run length and at least one fault."""
    loop = schema.validate(config.get("loop", {}), schema.LOOP, "loop")
    if loop["max_steps"] is None:
        raise ConfigError("loop.max_steps: expected an integer > 0 (the length of every run), got None")
    if loop["feature_tolerance_px"] is None:
        raise ConfigError("loop.feature_tolerance_px: expected a number > 0 (the convergence tolerance), got None")
    if not config.get("faults"):
        raise ConfigError("faults: expected at least one [[faults]] entry, got none")


def case_names(faults: list) -> list[str]:
    """Run names: each fault's ``kind``, ``<kind>_<i>`` for a kind listed more than once."""
    kinds = [f.kind for f in faults]
    return [k if kinds.count(k) == 1 else f"{k}_{i}" for i, k in enumerate(kinds)]


def run_case(name: str, faults: list, config: dict, sections: dict, out: ResultsDir, rng: np.random.Generator,
             progress: Progress) -> dict:
    """One closed-loop run with ``faults`` (empty for the reference); saves ``traces/<name>.npz`` and
    returns the case's metrics (module docstring). ``sections`` are the resolved ``loop`` and
    ``safety`` (:func:`stereo6d.schema.validate_sections`)."""
    loop, sc, start = sections["loop"], eye_to_hand_scene(config["scene"]), config["start"]
    T_off = se3.make_T(se3.exp_so3(np.radians(np.asarray(start["rotation_deg"], float))),
                       np.asarray(start["translation_m"], float))
    plant = FreeFlyingEndEffector(sc["rig"], sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"] @ T_off)
    desired = plant.features_at(sc["T_b_goal"])
    law = SixDController.teach_by_showing(VisualSpace(sc["rig"]), sc["T_b_cl"][:3, :3], desired,
                                          gain=float(config["controller"]["gain"]))
    controller = SafetyEnvelope(law, SafetyLimits.from_config(sections.get("safety", {})), rig=sc["rig"])
    faulty = FaultyPlant(plant, faults, rng)
    tol = loop["feature_tolerance_px"]
    settings = LoopSettings(
        loop["control_period"], loop["max_steps"], vision_period=loop["vision_period"],
        latency_frames=loop["latency_frames"], feature_tolerance_px=None, on_features_lost=loop["on_features_lost"],
        divergence_factor=loop["divergence_factor"], cond_limit=loop["cond_limit"],
    )
    with progress.bar(settings.max_steps, name) as bar:
        result = run_loop(faulty, controller, settings, desired=desired, T_desired=sc["T_b_goal"],
                          on_step=progress.runner_callback(bar))
    tr = result.trace
    t, err = tr["t"], tr["feature_error_px"]
    t_run_end = float(t[-1]) if len(t) else 0.0
    windows = [f.window(t_run_end) for f in faults]
    t0 = min((w[0] for w in windows), default=0.0)
    t_cleared = max((w[1] for w in windows), default=0.0)
    outcome = out.save_run(name, result, extra={
        "fault_window_s": np.array([t0, t_cleared]),
        "control_period_s": np.array(settings.control_period),
    })
    commands = tr.get("command", np.zeros((0, 6)))
    after = err[t >= t0]
    final = outcome["final_feature_error_px"]
    safety = safety_summary(tr)
    return {
        **outcome,
        "converged": bool(math.isfinite(final) and final < tol),
        "nan_command": bool(not np.all(np.isfinite(commands))),
        "time_held_s": float(np.count_nonzero(tr["safety_scale"] == 0.0) * settings.control_period),
        "fault_cleared_s": t_cleared,
        "time_to_converge_after_fault_s": time_to_converge(t, err, t_cleared, tol),
        "max_feature_error_px": float(np.nanmax(after)) if np.any(np.isfinite(after)) else None,
        "interventions": safety["steps"],
        "safety_events": safety["events"],
        "faults": faulty.summary(),
        "loop_events": result.events,
    }


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E7: the reference run, then one run per ``[[faults]]`` entry; see the module docstring."""
    sections = schema.validate_sections(config)
    faults = faults_from_config(config["faults"])
    names = case_names(faults)
    rngs = rng.spawn(len(faults) + 1)
    out.metrics["reference"] = run_case("reference", [], config, sections, out, rngs[0], progress)
    cases: dict[str, dict] = {}
    out.metrics["cases"] = cases
    for name, fault, case_rng in zip(names, faults, rngs[1:]):
        cases[name] = run_case(name, [fault], config, sections, out, case_rng, progress)
    out.metrics["n_cases"] = len(cases)
    out.metrics["all_recovered"] = all(
        c["converged"] and not c["nan_command"] and c["status"] == Status.COMPLETED.value for c in cases.values()
    )
    headline = ["all_recovered"] + [f"cases.{n}.time_to_converge_after_fault_s" for n in names]
    return {"metrics": out.metrics, "headline": headline}
