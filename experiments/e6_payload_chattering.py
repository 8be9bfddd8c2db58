"""E6: an unknown payload (adaptive against non-adaptive) and chattering (this law against the
first-order sign law) on the simulated arm (PyBullet, torque control, physics 1 kHz, control 4 ms,
vision 30 ms, rig orientation assumed wrong). Plants, controllers and loop settings are E3's
(:mod:`sim.scene`); the metrics :func:`stereo6d.metrics.tracking_metrics` and
:func:`stereo6d.metrics.chattering_metrics`.

Runs
----
``payload_adaptive``, ``payload_non_adaptive``
    ``payload.mass_kg`` added to the flange link of the simulated arm (not to the controller's
    model; ``Theta_hat(0)`` is the payload-free model), tracking E3's visual circle
    (``[payload]`` table).
``chattering_adaptive``, ``chattering_first_order``
    Regulation to a goal ``chattering.offset_m`` away with the exact model (``theta_scale = 1``), so
    both laws converge and only the switching differs.

Metrics (``summary.json`` → ``metrics``)
-----------------------------------------
``payload.<run>.rms_tracking_error_px`` / ``_deg``   RMS after ``payload.rms_from_s`` (E3's definition)
``payload.payload_rms_reduction``   ``1 - rms_adaptive / rms_non_adaptive`` (position, px); >= 0.5 wanted
``chattering.<run>.torque_hf_energy``   sum over joints of ``|FFT(tau - mean)|^2`` above
                                        ``chattering.f_min_hz`` after ``chattering.t_from_s`` [(N m)^2]
``chattering.<run>.torque_hf_fraction`` that energy over the total (mean removed)
``chattering.<run>.final_position_error_px`` / ``final_orientation_error_deg``
``chattering.torque_hf_energy_ratio``   first-order sign law over this law; >= 10 wanted
"""

from __future__ import annotations

import numpy as np

from stereo6d import schema, se3
from stereo6d.control.sliding_mode import SlidingModeVariant
from stereo6d.experiment import Progress, ResultsDir
from stereo6d.metrics import chattering_metrics, tracking_metrics
from stereo6d.visual_space import VisualSpace

from sim import scene

ADAPTIVE = SlidingModeVariant.ADAPTIVE_SECOND_ORDER

#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "loop": scene.ARM_LOOP,
    "controller": scene.ARM_CONTROLLER,
    "payload": scene.circle_schema(mass_kg=schema.number(ge=0)),
    "chattering": schema.obj(
        {
            "duration_s": schema.number(gt=0),
            "offset_m": schema.array((3,)),
            "t_from_s": schema.number(ge=0),
            "f_min_hz": schema.number(gt=0),
        },
        checks=(schema.ordered("t_from_s", "duration_s", strict=True),),
    ),
}


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E6: payload runs then chattering runs; see the module docstring for the metrics."""
    loop, pay, cht = config["loop"], config["payload"], config["chattering"]
    out.metrics["features"] = loop["features"]
    # unknown payload: the simulated arm is heavier than the controller's model
    payload = {}
    settings = scene.loop_settings(loop, float(pay["duration_s"]))
    for name, variant in (("adaptive", ADAPTIVE), ("non_adaptive", SlidingModeVariant.NON_ADAPTIVE)):
        plant = scene.arm_plant(loop, payload_kg=float(pay["mass_kg"]))
        controller = scene.smc_controller(plant, config["controller"], scene.circle_desired(plant, pay), variant)
        result = progress.run(plant, controller, settings, f"payload_{name}")
        plant.close()
        payload[name] = {**out.save_run(f"payload_{name}", result, scene.trace_extra(loop)),
                         **tracking_metrics(result, float(pay["rms_from_s"]))}
        out.metrics["payload"] = payload
    payload["payload_rms_reduction"] = 1.0 - payload["adaptive"]["rms_tracking_error_px"] / payload["non_adaptive"]["rms_tracking_error_px"]
    # chattering: both laws on the exact model, regulation
    chattering = {}
    settings = scene.loop_settings(loop, float(cht["duration_s"]))
    exact_model = {**config["controller"], "theta_scale": 1.0}
    for name, variant in (("adaptive", ADAPTIVE), ("first_order", SlidingModeVariant.FIRST_ORDER_SIGN)):
        plant = scene.arm_plant(loop)
        T0 = plant.true_pose()
        T_desired = se3.make_T(T0[:3, :3], T0[:3, 3] + np.asarray(cht["offset_m"], float))
        W_sd = scene.measured_pose(plant, VisualSpace(plant.rig), T_desired)
        controller = scene.smc_controller(plant, exact_model, W_sd, variant)
        result = progress.run(plant, controller, settings, f"chattering_{name}", T_desired=T_desired)
        plant.close()
        chattering[name] = {**out.save_run(f"chattering_{name}", result, scene.trace_extra(loop)),
                            **chattering_metrics(result, float(cht["t_from_s"]), float(cht["f_min_hz"]))}
        out.metrics["chattering"] = chattering
    chattering["torque_hf_energy_ratio"] = chattering["first_order"]["torque_hf_energy"] / chattering["adaptive"]["torque_hf_energy"]
    return {"metrics": out.metrics, "headline": ["payload.payload_rms_reduction", "chattering.torque_hf_energy_ratio"]}
