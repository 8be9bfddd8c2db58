"""E3: the adaptive second-order sliding-mode torque law on the simulated arm (PyBullet, torque
control, physics 1 kHz, control 4 ms, vision 30 ms), the rig orientation assumed wrong.

Runs
----
``regulation``  from a large 6D error (``regulation.offset_m`` and ``regulation.rotation_deg`` about
                the marker normal) to a pose taught by showing (``W_sd`` measured with the nominal
                rig from the exact features at the goal).
``tracking``    a time-varying desired visual trajectory: a circle of ``tracking.radius_m`` [m]
                (``rho radius_m`` px in the visual x-y plane) at ``tracking.frequency_hz`` with a
                sinusoid of ``tracking.angle_amplitude_deg`` on the angles, blended in from the
                initial pose (:class:`stereo6d.trajectories.SmoothStart`).

``loop.features = "exact"`` replaces rendering and detection by the exact projections of the true
marker pose (labelled ``features = exact`` in the summary); ``"rendered"`` is the real pipeline. The
scene, the plant and the controller are :mod:`sim.scene`'s (:func:`sim.scene.arm_plant`,
:func:`sim.scene.smc_controller`); the metrics :func:`stereo6d.metrics.regulation_metrics` and
:func:`stereo6d.metrics.tracking_metrics`.

Metrics (``summary.json`` → ``metrics``)
-----------------------------------------
``regulation.final_position_error_px``   |x_s, y_s, z_s error| at the end [px] (measured ``W_s``)
``regulation.final_orientation_error_deg`` largest |angle error| at the end [deg]
``regulation.steady_position_error_px``  mean of |error| over the last ``steady_window_s`` [px]
``regulation.steady_orientation_error_deg`` the same for the angles [deg]
``regulation.steady_mean_position_offset_px`` |mean error vector| over that window [px] (the offset
                                         without the detection noise, which the |.| above keeps)
``regulation.steady_mean_orientation_offset_deg`` largest |mean angle error| over it [deg]
``*.true_*``                             the same errors of ``W_true`` (exact features of the true
                                         pose, nominal rig) against ``W_sd``: control accuracy
                                         without detection noise
``regulation.final_position_error_mm``, ``final_rotation_error_deg``  ground truth (marker pose)
``regulation.steady_position_error_mm``, ``steady_rotation_error_deg``  their means over the last
                                         ``steady_window_s`` (on rendered features the final value
                                         is one sample of the detection noise's motion)
``regulation.convergence_rate_per_s``    slope of ``-log |position error|`` fitted while it falls from
                                         30 % of its start to ``rate_floor_px`` (1/s); ``..._rot_per_s``
                                         for the angles, down to ``rate_floor_deg``
``regulation.initial_position_error_px``, ``initial_orientation_error_deg``
``tracking.rms_tracking_error_px``       RMS position error [px] after ``tracking.rms_from_s``
``tracking.rms_tracking_error_deg``      RMS of the largest angle error [deg] over the same window
``tracking.max_tracking_error_px``       largest position error in that window [px]
``*.saturated_fraction``                 fraction of steps with a joint at its torque limit
``*.status``                             the runner's status (``completed`` when it ran the duration)
"""

from __future__ import annotations

import numpy as np

from stereo6d import schema, se3
from stereo6d.experiment import Progress, ResultsDir
from stereo6d.metrics import regulation_metrics, tracking_metrics
from stereo6d.visual_space import VisualSpace

from sim import scene

#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "loop": scene.ARM_LOOP,
    "controller": scene.ARM_CONTROLLER,
    "regulation": schema.obj(
        {
            "duration_s": schema.number(gt=0),
            "offset_m": schema.array((3,)),
            "rotation_deg": schema.number(),
            "steady_window_s": schema.number(gt=0),
            "rate_floor_px": schema.number(gt=0),
            "rate_floor_deg": schema.number(gt=0),
        },
        checks=(schema.ordered("steady_window_s", "duration_s"),),
    ),
    "tracking": scene.circle_schema(),
}


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E3: regulation and tracking runs; see the module docstring for the metrics."""
    loop, reg, trk = config["loop"], config["regulation"], config["tracking"]
    # regulation
    plant = scene.arm_plant(loop)
    T0 = plant.true_pose()
    offset = np.asarray(reg["offset_m"], float)
    rotation = np.radians(float(reg["rotation_deg"]))
    T_desired = se3.make_T(T0[:3, :3] @ se3.exp_so3([0.0, 0.0, rotation]), T0[:3, 3] + offset)
    W_sd = scene.measured_pose(plant, VisualSpace(plant.rig), T_desired)
    controller = scene.smc_controller(plant, config["controller"], W_sd)
    settings = scene.loop_settings(loop, float(reg["duration_s"]))
    result = progress.run(plant, controller, settings, "regulation", T_desired=T_desired)
    plant.close()
    out.metrics["regulation"] = {**out.save_run("regulation", result, scene.trace_extra(loop)),
                                 **regulation_metrics(result, float(reg["steady_window_s"]), float(reg["rate_floor_px"]),
                                                      float(reg["rate_floor_deg"]))}
    # tracking
    plant = scene.arm_plant(loop)
    controller = scene.smc_controller(plant, config["controller"], scene.circle_desired(plant, trk))
    result = progress.run(plant, controller, scene.loop_settings(loop, float(trk["duration_s"])), "tracking")
    plant.close()
    out.metrics["tracking"] = {**out.save_run("tracking", result, scene.trace_extra(loop)),
                               **tracking_metrics(result, float(trk["rms_from_s"]))}
    out.metrics["features"] = loop["features"]
    return {"metrics": out.metrics, "headline": [
        "regulation.final_position_error_px", "regulation.final_orientation_error_deg",
        "regulation.convergence_rate_per_s", "tracking.rms_tracking_error_px"]}
