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
marker pose (labelled ``features = exact`` in the summary); ``"rendered"`` is the real pipeline.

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

from dataclasses import fields, replace
from typing import Any

import numpy as np

from stereo6d import runner, schema, se3
from stereo6d.control.sliding_mode import SlidingModeController, SlidingModeGains, SlidingModeVariant, from_trajectory
from stereo6d.errors import ConfigError
from stereo6d.experiment import Progress, ResultsDir, require
from stereo6d.plants import CommandKind, Observation
from stereo6d.trajectories import CircleTrajectory, SmoothStart
from stereo6d.visual_space import VisualSpace

FEATURES = ("rendered", "exact")


def _nonzero(a: np.ndarray, name: str) -> None:
    if not np.linalg.norm(a) > 0:
        raise ConfigError(f"{name}: expected a non-zero axis, got {a.tolist()}")


def _gain_names(gains: dict, name: str) -> None:
    known = [f.name for f in fields(SlidingModeGains) if f.name != "variant"]
    for key in gains:
        if key not in known:
            raise ConfigError(f"{name}.{key}: unknown gain (expected one of {known})")


#: ``[loop]`` of E3 and E6: the rates [s] and where the features come from.
LOOP_SCHEMA = schema.obj(
    {
        "control_period_s": schema.number(gt=0),
        "vision_period_s": schema.number(gt=0),
        "latency_frames": schema.integer(ge=0),
        "features": schema.string(choices=FEATURES),
    },
    checks=(schema.ordered("control_period_s", "vision_period_s"),),
)

#: ``[controller]`` of E3 and E6 (:func:`make_controller`, :func:`gains_from`).
CONTROLLER_SCHEMA = schema.obj(
    {
        "theta_scale": schema.number(gt=0),
        "rig_error_deg": schema.number(ge=0, le=180),
        "rig_error_axis": schema.array((3,), checks=(_nonzero,)),
        "gains": schema.obj({}, extra=True, default={}, checks=(_gain_names,)),
    }
)


def circle_schema(**keys: dict) -> dict:
    """Spec of a circle-tracking table (:func:`circle_desired`, :func:`tracking_metrics`) with the
    extra ``keys``."""
    return schema.obj(
        {
            "duration_s": schema.number(gt=0),
            "radius_m": schema.number(gt=0),
            "frequency_hz": schema.number(gt=0),
            "angle_amplitude_deg": schema.array((3,)),
            "blend_s": schema.number(ge=0),
            "rms_from_s": schema.number(ge=0),
            **keys,
        },
        checks=(schema.ordered("rms_from_s", "duration_s", strict=True),),
    )


#: The study's sections (checked by :func:`stereo6d.experiment.validate` before anything runs).
CONFIG_SCHEMA = {
    "loop": LOOP_SCHEMA,
    "controller": CONTROLLER_SCHEMA,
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
    "tracking": circle_schema(),
}


# ------------------------------------------------------------------------------- building blocks
class StudyPlant:
    """The PyBullet plant as the studies use it: frames rendered and detected, or (``exact``) the
    exact projections of the true marker pose; ``log()`` adds ``W_true`` (6,) [px, rad], the visual
    pose of the exact features of the true pose measured with the nominal ``space`` (the error the
    controller would see without detection noise). Everything else is the wrapped plant's."""

    def __init__(self, plant, exact: bool, space: VisualSpace):
        self._plant = plant
        self._exact = exact
        self._space = space

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    def observe(self) -> Observation:
        return self._plant.features_at(self._plant.true_pose()) if self._exact else self._plant.observe()

    def log(self) -> dict[str, np.ndarray]:
        return {"W_true": measured_pose(self._plant, self._space, self._plant.true_pose())}


def make_plant(config: dict, *, payload_kg: float = 0.0, command_kind: CommandKind = CommandKind.JOINT_TORQUE):
    """The PyBullet plant of the study (default rig, home pose), with ``payload_kg`` [kg] added to
    the flange link of the *simulated* arm only (``changeDynamics``: mass raised, centre of mass kept,
    inertia scaled by the mass ratio), and exact or rendered features per ``loop.features``."""
    from sim.plant import PyBulletPlant

    plant = PyBulletPlant(command_kind)
    if payload_kg > 0.0:
        client, body, link = plant.arm.client, plant.arm.body, plant.arm.flange
        mass, _, inertia = client.getDynamicsInfo(body, link)[:3]
        scale = (mass + payload_kg) / mass
        client.changeDynamics(body, link, mass=mass + payload_kg, localInertiaDiagonal=[scale * i for i in inertia])
    features = require(config, "loop.features", str)
    if features not in FEATURES:
        raise ConfigError(f"loop.features: expected one of {FEATURES}, got {features!r}")
    return StudyPlant(plant, features == "exact", VisualSpace(plant.rig))


def gains_from(config: dict, variant: SlidingModeVariant) -> SlidingModeGains:
    """The library's default gains with the overrides of ``[controller.gains]``."""
    overrides = dict(config.get("controller", {}).get("gains", {}))
    if "gamma_theta_floor" in overrides:
        overrides["gamma_theta_floor"] = tuple(overrides["gamma_theta_floor"])
    try:
        return replace(SlidingModeGains(**overrides), variant=variant)
    except TypeError as exc:
        raise ConfigError(f"controller.gains: {exc}") from exc


def assumed_rig_rotation(plant, config: dict) -> np.ndarray:
    """``R_b_cl`` the controller assumes: the true one rotated by ``controller.rig_error_deg`` about
    ``controller.rig_error_axis`` (base axes)."""
    axis = np.asarray(require(config, "controller.rig_error_axis", list), float)
    angle = np.radians(require(config, "controller.rig_error_deg", float))
    return se3.exp_so3(angle * axis / np.linalg.norm(axis)) @ plant.T_b_cl[:3, :3]


def make_controller(plant, config: dict, desired, variant: SlidingModeVariant = SlidingModeVariant.ADAPTIVE_SECOND_ORDER,
                    command_kind: CommandKind = CommandKind.JOINT_TORQUE) -> SlidingModeController:
    """The sliding-mode controller: nominal rig = the plant's intrinsics and baseline, rig orientation
    assumed wrong, the plant's own arm model (marker frame included) with
    ``Theta_hat(0) = controller.theta_scale * Theta``."""
    dynamics = plant.dynamics
    theta_hat0 = require(config, "controller.theta_scale", float) * dynamics.theta
    return SlidingModeController(dynamics, VisualSpace(plant.rig), assumed_rig_rotation(plant, config), desired,
                                 gains=gains_from(config, variant), theta_hat0=theta_hat0, command_kind=command_kind,
                                 marker_points=plant.P_ee)


def loop_settings(config: dict, duration_s: float) -> runner.LoopSettings:
    dt = require(config, "loop.control_period_s", float)
    return runner.LoopSettings(control_period=dt, vision_period=require(config, "loop.vision_period_s", float),
                               latency_frames=require(config, "loop.latency_frames", int),
                               max_steps=int(round(duration_s / dt)), feature_tolerance_px=None, on_features_lost="continue")


def measured_pose(plant, space: VisualSpace, T_b_ee: np.ndarray) -> np.ndarray:
    """``W_s`` (6,) of the exact features the plant would give at ``T_b_ee`` (teach by showing)."""
    obs = plant.features_at(T_b_ee)
    return space.pose(obs.views[0].uv, obs.views[1].uv)


def run_closed_loop(plant, controller, settings, progress: Progress, name: str, T_desired=None):
    with progress.bar(settings.max_steps, name) as bar:
        return runner.run(plant, controller, settings, T_desired=T_desired, on_step=progress.runner_callback(bar))


# --------------------------------------------------------------------------------------- metrics
def errors(trace: dict, true: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``t`` (T,) [s], position error norm (T,) [px] and largest angle error (T,) [deg] of a trace:
    of the measured ``W_s`` (``dW``), or with ``true`` of the exact features of the true pose
    (``W_true - W_sd``, angles wrapped)."""
    if true:
        dW = trace["W_true"] - trace["W_sd"]
        dW[:, 3:] = np.pi - np.remainder(np.pi - dW[:, 3:], 2.0 * np.pi)
    else:
        dW = trace["dW"]
    return trace["t"], np.linalg.norm(dW[:, :3], axis=1), np.degrees(np.abs(dW[:, 3:]).max(axis=1))


def convergence_rate(t: np.ndarray, e: np.ndarray, floor: float) -> float:
    """Slope [1/s] of ``-log e`` fitted (least squares) while ``e`` falls from 30 % of its initial value
    to ``floor`` (NaN when it never gets there)."""
    ok = np.isfinite(e)
    t, e = t[ok], e[ok]
    if len(e) < 3:
        return float("nan")
    i0 = int(np.argmax(e < 0.3 * e[0]))
    below = np.flatnonzero(e[i0:] < floor)
    i1 = i0 + (int(below[0]) if len(below) else len(e) - 1 - i0)
    if i1 - i0 < 5:
        return float("nan")
    return float(-np.polyfit(t[i0:i1], np.log(e[i0:i1]), 1)[0])


def regulation_metrics(result: runner.RunResult, steady_window_s: float, floor_px: float, floor_deg: float) -> dict[str, float]:
    t, e_px, e_deg = errors(result.trace)
    _, true_px, true_deg = errors(result.trace, true=True)
    steady = t >= t[-1] - steady_window_s
    dW = result.trace["dW"][steady]
    return {
        "true_final_position_error_px": float(true_px[-1]),
        "true_final_orientation_error_deg": float(true_deg[-1]),
        "true_steady_position_error_px": float(np.nanmean(true_px[steady])),
        "true_steady_orientation_error_deg": float(np.nanmean(true_deg[steady])),
        "steady_mean_position_offset_px": float(np.linalg.norm(np.nanmean(dW[:, :3], axis=0))),
        "steady_mean_orientation_offset_deg": float(np.degrees(np.abs(np.nanmean(dW[:, 3:], axis=0)).max())),
        "initial_position_error_px": float(e_px[0]),
        "initial_orientation_error_deg": float(e_deg[0]),
        "final_position_error_px": float(e_px[-1]),
        "final_orientation_error_deg": float(e_deg[-1]),
        "steady_position_error_px": float(np.nanmean(e_px[steady])),
        "steady_orientation_error_deg": float(np.nanmean(e_deg[steady])),
        "final_position_error_mm": 1e3 * result.final("position_error_m"),
        "final_rotation_error_deg": result.final("rotation_error_deg"),
        "convergence_rate_per_s": convergence_rate(t, e_px, floor_px),
        "convergence_rate_rot_per_s": convergence_rate(t, e_deg, floor_deg),
        "saturated_fraction": float(np.mean(result.trace["saturated"])),
    }


def tracking_metrics(result: runner.RunResult, rms_from_s: float) -> dict[str, float]:
    t, e_px, e_deg = errors(result.trace)
    _, true_px, true_deg = errors(result.trace, true=True)
    window = t >= rms_from_s
    return {
        "true_rms_tracking_error_px": float(np.sqrt(np.nanmean(true_px[window] ** 2))),
        "true_rms_tracking_error_deg": float(np.sqrt(np.nanmean(true_deg[window] ** 2))),
        "rms_tracking_error_px": float(np.sqrt(np.nanmean(e_px[window] ** 2))),
        "rms_tracking_error_deg": float(np.sqrt(np.nanmean(e_deg[window] ** 2))),
        "max_tracking_error_px": float(np.nanmax(e_px[window])),
        "saturated_fraction": float(np.mean(result.trace["saturated"])),
    }


def circle_desired(plant, config: dict, section: str):
    """The tracking trajectory of ``[section]`` as a desired provider, blended in from the initial
    measured ``W_s``: a visual circle centred on the initial pose (radius ``rho radius_m`` px)."""
    space = VisualSpace(plant.rig)
    W0 = measured_pose(plant, space, plant.true_pose())
    radius_px = space.rho * require(config, f"{section}.radius_m", float)
    amplitude = np.radians(np.asarray(require(config, f"{section}.angle_amplitude_deg", list), float))
    f = require(config, f"{section}.frequency_hz", float)
    # centre chosen so that the circle passes through the start at phase 0
    circle = CircleTrajectory(W0 - np.r_[radius_px, 0.0, 0.0, 0.0, 0.0, 0.0], radius_px, f, amplitude, f)
    return from_trajectory(SmoothStart(W0, circle, 0.0, require(config, f"{section}.blend_s", float)))


def trace_extra(config: dict) -> dict[str, np.ndarray]:
    return {"features_exact": np.array(require(config, "loop.features", str) == "exact")}


# ------------------------------------------------------------------------------------------- study
def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """E3: regulation and tracking runs; see the module docstring for the metrics."""
    features = require(config, "loop.features", str)
    # regulation
    plant = make_plant(config)
    T0 = plant.true_pose()
    offset = np.asarray(require(config, "regulation.offset_m", list), float)
    rotation = np.radians(require(config, "regulation.rotation_deg", float))
    T_desired = se3.make_T(T0[:3, :3] @ se3.exp_so3([0.0, 0.0, rotation]), T0[:3, 3] + offset)
    W_sd = measured_pose(plant, VisualSpace(plant.rig), T_desired)
    controller = make_controller(plant, config, W_sd)
    duration = require(config, "regulation.duration_s", float)
    result = run_closed_loop(plant, controller, loop_settings(config, duration), progress, "regulation", T_desired)
    plant.close()
    out.metrics["regulation"] = {**out.save_run("regulation", result, trace_extra(config)),
                                 **regulation_metrics(result, require(config, "regulation.steady_window_s", float),
                                                    require(config, "regulation.rate_floor_px", float),
                                                    require(config, "regulation.rate_floor_deg", float))}
    # tracking
    plant = make_plant(config)
    controller = make_controller(plant, config, circle_desired(plant, config, "tracking"))
    result = run_closed_loop(plant, controller, loop_settings(config, require(config, "tracking.duration_s", float)),
                             progress, "tracking")
    plant.close()
    out.metrics["tracking"] = {**out.save_run("tracking", result, trace_extra(config)),
                               **tracking_metrics(result, require(config, "tracking.rms_from_s", float))}
    out.metrics["features"] = features
    return {"metrics": out.metrics, "headline": [
        "regulation.final_position_error_px", "regulation.final_orientation_error_deg",
        "regulation.convergence_rate_per_s", "tracking.rms_tracking_error_px"]}
