"""E6: an unknown payload (adaptive against non-adaptive) and chattering (this law against the
first-order sign law) on the simulated arm (PyBullet, torque control, physics 1 kHz, control 4 ms,
vision 30 ms, rig orientation assumed wrong). Plants, controllers and loop settings are E3's
(:mod:`experiments.e3_smc_regulation_tracking`).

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

from experiments.e3_smc_regulation_tracking import (
    CONTROLLER_SCHEMA,
    LOOP_SCHEMA,
    circle_desired,
    circle_schema,
    errors,
    loop_settings,
    make_controller,
    make_plant,
    measured_pose,
    run_closed_loop,
    trace_extra,
    tracking_metrics,
)
from stereo6d import schema, se3
from stereo6d.control.sliding_mode import SlidingModeVariant
from stereo6d.experiment import Progress, ResultsDir, require
from stereo6d.visual_space import VisualSpace

ADAPTIVE = SlidingModeVariant.ADAPTIVE_SECOND_ORDER

#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "loop": LOOP_SCHEMA,
    "controller": CONTROLLER_SCHEMA,
    "payload": circle_schema(mass_kg=schema.number(ge=0)),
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


def torque_spectrum(t: np.ndarray, tau: np.ndarray, t_from: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided power spectrum of the joint torques after ``t_from`` [s]: frequencies (F,) [Hz] and
    ``|FFT(tau - mean)|^2`` summed over joints (F,) [(N m)^2]; ``t`` (T,) uniformly spaced."""
    window = t >= t_from
    x = tau[window]
    dt = float(np.median(np.diff(t)))
    X = np.fft.rfft(x - x.mean(axis=0), axis=0)
    return np.fft.rfftfreq(len(x), dt), (np.abs(X) ** 2).sum(axis=1)


def chattering_metrics(result, t_from: float, f_min: float) -> dict[str, float]:
    trace = result.trace
    f, power = torque_spectrum(trace["t"], trace["tau"], t_from)
    _, e_px, e_deg = errors(trace)
    hf = float(power[f > f_min].sum())
    return {"torque_hf_energy": hf, "torque_hf_fraction": hf / float(power.sum()),
            "final_position_error_px": float(e_px[-1]), "final_orientation_error_deg": float(e_deg[-1])}


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E6: payload runs then chattering runs; see the module docstring for the metrics."""
    out.metrics["features"] = require(config, "loop.features", str)
    # unknown payload: the simulated arm is heavier than the controller's model
    payload = {}
    mass = require(config, "payload.mass_kg", float)
    settings = loop_settings(config, require(config, "payload.duration_s", float))
    for name, variant in (("adaptive", ADAPTIVE), ("non_adaptive", SlidingModeVariant.NON_ADAPTIVE)):
        plant = make_plant(config, payload_kg=mass)
        controller = make_controller(plant, config, circle_desired(plant, config, "payload"), variant)
        result = run_closed_loop(plant, controller, settings, progress, f"payload_{name}")
        plant.close()
        payload[name] = {**out.save_run(f"payload_{name}", result, trace_extra(config)),
                         **tracking_metrics(result, require(config, "payload.rms_from_s", float))}
        out.metrics["payload"] = payload
    payload["payload_rms_reduction"] = 1.0 - payload["adaptive"]["rms_tracking_error_px"] / payload["non_adaptive"]["rms_tracking_error_px"]
    # chattering: both laws on the exact model, regulation
    chattering = {}
    settings = loop_settings(config, require(config, "chattering.duration_s", float))
    t_from, f_min = require(config, "chattering.t_from_s", float), require(config, "chattering.f_min_hz", float)
    for name, variant in (("adaptive", ADAPTIVE), ("first_order", SlidingModeVariant.FIRST_ORDER_SIGN)):
        plant = make_plant(config)
        T0 = plant.true_pose()
        T_desired = se3.make_T(T0[:3, :3], T0[:3, 3] + np.asarray(require(config, "chattering.offset_m", list), float))
        W_sd = measured_pose(plant, VisualSpace(plant.rig), T_desired)
        controller = make_controller(plant, {**config, "controller": {**config["controller"], "theta_scale": 1.0}}, W_sd, variant)
        result = run_closed_loop(plant, controller, settings, progress, f"chattering_{name}", T_desired)
        plant.close()
        chattering[name] = {**out.save_run(f"chattering_{name}", result, trace_extra(config)),
                            **chattering_metrics(result, t_from, f_min)}
        out.metrics["chattering"] = chattering
    chattering["torque_hf_energy_ratio"] = chattering["first_order"]["torque_hf_energy"] / chattering["adaptive"]["torque_hf_energy"]
    return {"metrics": out.metrics, "headline": ["payload.payload_rms_reduction", "chattering.torque_hf_energy_ratio"]}
