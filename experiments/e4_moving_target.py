"""E4: a moving target tracked with and without the Kalman feedforward of ``W_sd_dot`` (issue 6.3a,
6.3d), on the rendered PyBullet scene with the torque-level adaptive sliding-mode law.

Each case (:func:`sim.tracking_case.run_tracking_case`): the target moves along a scripted path (a
line at constant speed, a circle, a smooth random path), the task (the end-effector's pose relative
to the target, taught from the image pair of the start pose shifted by ``task.shift_m``) is tracked
by :class:`stereo6d.target_tracking.TargetTracker`, optionally with 30 % of the frames dropped
(:class:`stereo6d.faults.DropFrames`). Metrics per case over ``[t_motion + settle_s, end]``: the 6D
visual error between ``W_s`` and ``W_sd`` (px, deg), the ground-truth error of ``T_target_ee`` (mm,
deg), the lag of the end-effector behind its desired ground-truth position (s), and the same visual
error without detection errors (``true_*``). ``derived``: the error reduction of the feedforward per
target and the error ratio with dropped frames.
"""

from __future__ import annotations

import numpy as np

from stereo6d.experiment import Progress, ResultsDir

from sim.tracking_case import TRACKING_SECTIONS, run_tracking_case, selected_cases, validate_tracking_config

#: The study's config sections (checked before anything runs).
CONFIG_SCHEMA = TRACKING_SECTIONS


def validate_config(config: dict) -> None:
    """Cross-section checks the schema cannot express (:func:`sim.tracking_case.validate_tracking_config`)."""
    validate_tracking_config(config)


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    for name, case in selected_cases(config).items():
        out.metrics[name], _ = run_tracking_case(name, case, config, out, rng, progress)
    m = out.metrics
    derived = {}
    for kind in ("line", "circle", "random"):
        if f"{kind}_ff" in m and f"{kind}_no_ff" in m:
            derived[f"{kind}_ff_error_reduction"] = 1.0 - m[f"{kind}_ff"]["rms_tracking_error_px"] / m[f"{kind}_no_ff"]["rms_tracking_error_px"]
    if "line_ff_drop30" in m and "line_ff" in m:
        derived["drop30_error_ratio"] = m["line_ff_drop30"]["rms_tracking_error_px"] / m["line_ff"]["rms_tracking_error_px"]
    m["derived"] = derived
    return {"metrics": m, "headline": [f"derived.{k}" for k in derived]}
