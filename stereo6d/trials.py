"""Trial sets: JSON files that pin down exact trials so anyone can replay them, the method registry,
and the runner of a whole set (CSV + summary + per-trial traces, written atomically).

File formats (metres; ``T_a_b`` is the pose of b in a, 4x4 row lists)::

    {"setup": "eye_in_hand_mono",
     "camera": {"fx": 800, "fy": 800, "cx": 500, "cy": 500, "width": 1000, "height": 1000},
     "nominal_camera": {...},                      # optional, default: camera
     "target_points": [[x, y, z], ...],            # target frame
     "controller": {"gain": 0.08, "dt": 1.0, "max_steps": 500, "feature_tolerance_px": 0.5,
                    "on_features_lost": "continue"},
     "pixel_noise_px": 0.0, "seed": 0,             # optional
     "trials": [{"id": "t000", "T_target_camera_initial": [[4x4]], "T_target_camera_desired": [[4x4]]}]}

    {"setup": "eye_to_hand_stereo",
     "rig": {"left": {camera}, "right": {camera}, "T_b_cl": [[4x4]], "T_cl_cr": [[4x4]]},
     "nominal_rig": {...},                         # optional, same keys, default: rig
     "marker_points": [[x, y, z], ...],            # end-effector frame
     "controller": {...}, "pixel_noise_px": 0.0, "seed": 0,
     "trials": [{"id": "t000", "T_b_ee_initial": [[4x4]], "T_b_ee_desired": [[4x4]]}]}

``controller`` requires ``gain``, ``dt`` [s], ``max_steps``; ``feature_tolerance_px`` defaults to 0.5
and ``on_features_lost`` to ``"stop"``. Any other key in it is a method option (below), which the
command line overrides. The formats are the schemas :data:`stereo6d.schema.MONO_TRIALS` and
:data:`stereo6d.schema.STEREO_TRIALS` (an optional top-level ``description`` string is allowed, any
other unknown key is an error).

Success: the final true pose is within 1 cm and 0.5 deg of the desired one (eye-in-hand) or 1 mm
and 0.1 deg (eye-to-hand), whatever the status.

Method registry
---------------
:data:`METHODS` maps a method name to ``"module:function"``, a factory with the signature::

    make_controller(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller

``plant`` is the plant the trial runs on (its ``features_at(trial.T_desired)`` gives the desired
features; a controller may read ground truth from it only where the method's definition allows,
e.g. TRUE depths: ``plant.depths()`` of the eye-in-hand plant). ``options`` are the method options as strings or numbers (from the file's
``controller`` section, overridden on the command line); a factory raises
:class:`~stereo6d.errors.ConfigError` for an option it does not know the value of. The controller's
``command_kind`` must match the plant's. Options of the baselines (:data:`METHOD_OPTIONS`; one
given on the command line or in a benchmark's ``[methods]`` that a built-in method does not take is
refused, :func:`check_options`):

* ``ibvs``: ``interaction`` (current|desired|mean, default current), ``depth``
  (true|constant|desired|estimated, default true), ``solver`` (pseudo_inverse|damped_least_squares),
  ``damping`` (mu, default 0), ``depth_constant_m`` (default: the mean true depth at the goal).
* ``ibvs-est``: ``ibvs`` with ``depth = "estimated"`` (triangulated with the nominal rig; stereo).
* ``ibvs-mean``: ``ibvs`` with ``interaction = "mean"`` (the mean of the current and the desired
  matrices, Chaumette & Hutchinson 2006 §IV-A; TRUE depths unless ``depth`` says otherwise).
  The two presets refuse a contradicting ``depth`` / ``interaction`` option.
* ``ibvs-partitioned``: Corke & Hutchinson's XY/Z-partitioned IBVS
  (:mod:`stereo6d.control.partitioned`); the options of ``ibvs`` for its point part and ``pair``.
* ``2.5d``: 2 1/2-D visual servoing, stereo (:mod:`stereo6d.control.two_half_d`); no options.
* ``pbvs``: none (the fraction ``lambda`` is ``controller.gain``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d import plugins, schema, se3
from stereo6d.batch import (BATCHED_METHODS, EndEffectorBatch, IBVSBatch, PartitionedBatch, PBVSBatch, SixDBatch,
                            TwoHalfDBatch, _feature_errors, run_batch)
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError, ContractError, MethodError, Stereo6dError
from stereo6d.linalg import norm3
from stereo6d.plants import FreeFlyingCamera, FreeFlyingEndEffector, Plant
from stereo6d.results import provenance, write_csv, write_json, write_npz
from stereo6d.runner import Controller, LoopSettings, RunResult, Status, feature_error_px, run
from stereo6d.stereo import StereoRig

METHODS: dict[str, str] = {
    "ibvs": "stereo6d.trials:make_ibvs",
    "ibvs-est": "stereo6d.trials:make_ibvs_estimated",
    "ibvs-mean": "stereo6d.trials:make_ibvs_mean",
    "ibvs-partitioned": "stereo6d.trials:make_partitioned",
    "2.5d": "stereo6d.trials:make_two_half_d",
    "pbvs": "stereo6d.trials:make_pbvs",
    "6d": "stereo6d.control.sixd:make_controller",
    "6d-smc": "stereo6d.control.sixd:make_smc_controller",
}

_IBVS_OPTIONS = ("interaction", "depth", "solver", "damping", "depth_constant_m")
_SIXD_OPTIONS = ("rho", "max_linear_speed", "max_angular_speed")
#: The options each built-in method's factory reads (module docstring): :func:`check_options`
#: refuses any other given for it.
METHOD_OPTIONS: dict[str, tuple[str, ...]] = {
    "ibvs": _IBVS_OPTIONS,
    "ibvs-est": _IBVS_OPTIONS,
    "ibvs-mean": _IBVS_OPTIONS,
    "ibvs-partitioned": (*_IBVS_OPTIONS, "pair"),
    "2.5d": (),
    "pbvs": (),
    "6d": _SIXD_OPTIONS,
    "6d-smc": (*_SIXD_OPTIONS, "smc_kappa", "smc_gamma", "smc_gamma_rot", "smc_lambda"),
}

#: The per-trial CSV columns (a contract: these names, in this order; extra columns follow).
CSV_COLUMNS = [
    "id",
    "status",
    "steps",
    "final_feature_error_px",
    "final_position_error_m",
    "final_rotation_error_deg",
    "features_left_image",
]
EXTRA_COLUMNS = ["success", "initial_distance_m", "max_distance_m", "final_distance_m", "time_to_converge_s", "message"]


class Setup(Enum):
    EYE_IN_HAND_MONO = "eye_in_hand_mono"
    EYE_TO_HAND_STEREO = "eye_to_hand_stereo"


#: Success thresholds per setup: (position [m], rotation [deg]).
SUCCESS_TOLERANCE = {Setup.EYE_IN_HAND_MONO: (0.01, 0.5), Setup.EYE_TO_HAND_STEREO: (0.001, 0.1)}
_POSE_KEYS = {
    Setup.EYE_IN_HAND_MONO: ("T_target_camera_initial", "T_target_camera_desired"),
    Setup.EYE_TO_HAND_STEREO: ("T_b_ee_initial", "T_b_ee_desired"),
}


@dataclass(frozen=True)
class ControllerSettings:
    """The ``controller`` section: loop settings, the gain, and method options (other keys)."""

    gain: float
    dt: float
    max_steps: int
    feature_tolerance_px: float = 0.5
    on_features_lost: str = "stop"
    options: Mapping[str, Any] = field(default_factory=dict)

    def loop_settings(self) -> LoopSettings:
        return LoopSettings(
            control_period=self.dt,
            max_steps=self.max_steps,
            feature_tolerance_px=self.feature_tolerance_px,
            on_features_lost=self.on_features_lost,
        )


@dataclass(frozen=True)
class Trial:
    """One trial: ``T_initial``/``T_desired`` (4, 4) are ``T_target_camera`` (eye-in-hand) or
    ``T_b_ee`` (eye-to-hand)."""

    id: str
    T_initial: np.ndarray
    T_desired: np.ndarray


@dataclass(frozen=True)
class TrialSet:
    """A parsed trial file (see the module docstring). Fields of the other setup are None."""

    setup: Setup
    controller: ControllerSettings
    trials: tuple[Trial, ...]
    points: np.ndarray  # (N, 3) m: target points (target frame) or marker points (EE frame)
    camera: PinholeCamera | None = None
    nominal_camera: PinholeCamera | None = None
    rig: StereoRig | None = None
    T_b_cl: np.ndarray | None = None
    nominal_rig: StereoRig | None = None
    T_b_cl_nominal: np.ndarray | None = None
    pixel_noise_px: float = 0.0
    seed: int = 0


# ----------------------------------------------------------------------------------------------- parsing
def _camera(d: Mapping[str, Any]) -> PinholeCamera:
    return PinholeCamera(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"])


def _rig(d: Mapping[str, Any]) -> tuple[StereoRig, np.ndarray]:
    return StereoRig(_camera(d["left"]), _camera(d["right"]), d["T_cl_cr"]), d["T_b_cl"]


def parse_trial_set(d: Mapping[str, Any]) -> TrialSet:
    """Validate a trial-set mapping (the parsed JSON) and build a :class:`TrialSet`.

    The file is checked against :data:`stereo6d.schema.MONO_TRIALS` or
    :data:`~stereo6d.schema.STEREO_TRIALS` (chosen by ``setup``); on top of the schema, every
    trial's desired features must be visible in every (true) camera.

    Raises
    ------
    ConfigError
        Naming the key, what was expected and what was found: missing or unknown keys, wrong shapes,
        non-finite values, ``f <= 0``, an unknown setup, a non-rigid transform, degenerate points,
        duplicate trial ids, desired features not all visible.
    """
    r = schema.validate_trial_set(d)
    setup = Setup(r["setup"])
    controller = _controller_settings(r["controller"])
    key_initial, key_desired = _POSE_KEYS[setup]
    trials = tuple(Trial(t["id"], t[key_initial], t[key_desired]) for t in r["trials"])
    common = dict(setup=setup, controller=controller, trials=trials, pixel_noise_px=r["pixel_noise_px"], seed=r["seed"])
    if setup is Setup.EYE_IN_HAND_MONO:
        camera = _camera(r["camera"])
        nominal = camera if r["nominal_camera"] is None else _camera(r["nominal_camera"])
        trial_set = TrialSet(points=r["target_points"], camera=camera, nominal_camera=nominal, **common)
    else:
        rig, T_b_cl = _rig(r["rig"])
        nominal_rig, T_b_cl_nominal = (rig, T_b_cl) if r["nominal_rig"] is None else _rig(r["nominal_rig"])
        trial_set = TrialSet(
            points=r["marker_points"], rig=rig, T_b_cl=T_b_cl, nominal_rig=nominal_rig, T_b_cl_nominal=T_b_cl_nominal, **common
        )
    # a rule across sections the schema cannot state: the goal must be observable
    for i, trial in enumerate(trial_set.trials):
        if not make_plant(trial_set, trial).features_at(trial.T_desired).all_visible:
            raise ConfigError(f"trials[{i}].{key_desired}: expected every desired feature inside every image, found some outside")
    return trial_set


def _controller_settings(c: Mapping[str, Any]) -> ControllerSettings:
    return ControllerSettings(c["gain"], c["dt"], c["max_steps"], c["feature_tolerance_px"], c["on_features_lost"],
                              {k: v for k, v in c.items() if k not in schema.TRIAL_CONTROLLER["keys"]})


def with_controller(trial_set: TrialSet, controller: Mapping[str, Any]) -> TrialSet:
    """``trial_set`` with its ``controller`` section replaced by ``controller`` (validated as in
    :func:`parse_trial_set`): one parsed set per trial serves several methods' gains and options.

    Raises
    ------
    ConfigError
        Naming the ``controller`` key at fault.
    """
    return dataclasses.replace(trial_set, controller=_controller_settings(schema.validate(controller, schema.TRIAL_CONTROLLER, "controller")))


def load_trial_set(path: str | Path) -> TrialSet:
    """Read and validate a trial file (JSON). Raises :class:`ConfigError` for an unreadable or
    malformed file, or a suite file (:mod:`stereo6d.trial_suites`), whose cases are trial sets."""
    d = schema.load_file(path)
    if isinstance(d, Mapping) and "cases" in d and "setup" not in d:
        raise ConfigError(f"{path}: expected a trial file, found a suite file (its 'cases' are trial sets): "
                          "replay one case with stereo6d trials run --suite FILE --case ID")
    return parse_trial_set(d)


def trial_set_to_dict(trial_set: TrialSet) -> dict:
    """The JSON mapping of a trial set (inverse of :func:`parse_trial_set`)."""
    c = trial_set.controller
    controller = {"gain": c.gain, "dt": c.dt, "max_steps": c.max_steps, "feature_tolerance_px": c.feature_tolerance_px,
                  "on_features_lost": c.on_features_lost, **c.options}
    key_initial, key_desired = _POSE_KEYS[trial_set.setup]
    d: dict[str, Any] = {"setup": trial_set.setup.value}
    if trial_set.setup is Setup.EYE_IN_HAND_MONO:
        d["camera"] = trial_set.camera.to_dict()
        if trial_set.nominal_camera != trial_set.camera:
            d["nominal_camera"] = trial_set.nominal_camera.to_dict()
        d["target_points"] = trial_set.points.tolist()
    else:
        def rig(r: StereoRig, T_b_cl: np.ndarray) -> dict:
            return {"left": r.left.to_dict(), "right": r.right.to_dict(), "T_b_cl": T_b_cl.tolist(), "T_cl_cr": r.T_cl_cr.tolist()}

        d["rig"] = rig(trial_set.rig, trial_set.T_b_cl)
        d["nominal_rig"] = rig(trial_set.nominal_rig, trial_set.T_b_cl_nominal)
        d["marker_points"] = trial_set.points.tolist()
    d.update(controller=controller, pixel_noise_px=trial_set.pixel_noise_px, seed=trial_set.seed)
    d["trials"] = [{"id": t.id, key_initial: t.T_initial.tolist(), key_desired: t.T_desired.tolist()} for t in trial_set.trials]
    return d


def save_trial_set(path: str | Path, trial_set: TrialSet) -> None:
    """Write a trial set as JSON, atomically."""
    write_json(Path(path), trial_set_to_dict(trial_set))


# ------------------------------------------------------------------------------------- plants, factories
def make_plant(trial_set: TrialSet, trial: Trial, rng: np.random.Generator | None = None) -> Plant:
    """The ideal plant of a trial at its initial pose (pixel noise drawn from ``rng``)."""
    noise = trial_set.pixel_noise_px
    if trial_set.setup is Setup.EYE_IN_HAND_MONO:
        return FreeFlyingCamera(trial_set.camera, trial_set.points, trial.T_initial, pixel_noise_px=noise, rng=rng)
    return FreeFlyingEndEffector(trial_set.rig, trial_set.T_b_cl, trial_set.points, trial.T_initial, pixel_noise_px=noise, rng=rng)


def true_depths(trial_set: TrialSet, T: np.ndarray, T_b_cl: np.ndarray | None = None) -> np.ndarray:
    """Ground-truth depths (n_views, N) [m] of the points at pose ``T`` (``T_target_camera`` or
    ``T_b_ee``), in each true camera (``T_b_cl`` overrides the trial set's left-camera pose)."""
    if trial_set.setup is Setup.EYE_IN_HAND_MONO:
        return se3.inv_transform_points(T, trial_set.points)[None, :, 2]
    T_b_cl = trial_set.T_b_cl if T_b_cl is None else T_b_cl
    P_cl = se3.inv_transform_points(T_b_cl, se3.transform_points(T, trial_set.points))
    return np.stack([P_cl[:, 2], se3.transform_points(trial_set.rig.T_cr_cl, P_cl)[:, 2]])


def _enum_option(options: Mapping[str, Any], key: str, enum: type[Enum], default: Enum) -> Enum:
    value = options.get(key, default.value)
    try:
        return enum(value)
    except ValueError:
        raise ConfigError(f"{key}: expected one of {[e.value for e in enum]}, found {value!r}") from None


def make_ibvs(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """Classical IBVS for a trial (factory of the ``"ibvs"`` method; options in the module docstring)."""
    from stereo6d.control.ibvs import IBVS, DepthMode, InteractionMatrix, Solver

    Z_desired = true_depths(trial_set, trial.T_desired)
    depth = _enum_option(options, "depth", DepthMode, DepthMode.TRUE)
    params = dict(
        gain=trial_set.controller.gain,
        interaction=_enum_option(options, "interaction", InteractionMatrix, InteractionMatrix.CURRENT),
        depth=depth,
        solver=_enum_option(options, "solver", Solver, Solver.PSEUDO_INVERSE),
        damping=schema.validate(options.get("damping", 0.0), schema.number(ge=0), "damping"),
        Z_constant=schema.validate(options.get("depth_constant_m", float(np.mean(Z_desired))), schema.number(gt=0), "depth_constant_m"),
        Z_desired=Z_desired,
    )
    desired = plant.features_at(trial.T_desired)
    if trial_set.setup is Setup.EYE_IN_HAND_MONO:
        if depth is DepthMode.TRUE:
            params["depth_provider"] = plant.depths
        return IBVS.eye_in_hand(trial_set.nominal_camera, desired.views[0].uv, **params)
    if depth is DepthMode.TRUE:
        # the depths the plant's own frame has (the rig may have moved)
        params["depth_provider"] = getattr(plant, "depths_in_cameras", None) or (lambda: true_depths(trial_set, plant.true_pose(), plant.T_b_cl))
    return IBVS.eye_to_hand_stereo(
        trial_set.nominal_rig, trial_set.T_b_cl_nominal, desired.views[0].uv, desired.views[1].uv, **params
    )


def _preset(options: Mapping[str, Any], key: str, value: str, method: str) -> dict:
    if options.get(key, value) != value:
        raise ConfigError(f"{key}: the {method} method fixes {key} = {value!r}, found {options[key]!r} (use method ibvs)")
    return {**options, key: value}


def make_ibvs_estimated(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """Factory of ``"ibvs-est"``: :func:`make_ibvs` with depths triangulated with the nominal rig."""
    return make_ibvs(trial_set, trial, plant, _preset(options, "depth", "estimated", "ibvs-est"))


def make_ibvs_mean(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """Factory of ``"ibvs-mean"``: :func:`make_ibvs` with the mean of the current and the desired matrices."""
    return make_ibvs(trial_set, trial, plant, _preset(options, "interaction", "mean", "ibvs-mean"))


def make_partitioned(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """Factory of the ``"ibvs-partitioned"`` method (:class:`stereo6d.control.partitioned.PartitionedIBVS`),
    eye-in-hand or eye-to-hand stereo. Options: those of ``ibvs`` (``interaction``, ``depth``,
    ``solver``, ``damping``, ``depth_constant_m``; defaults CURRENT matrix, TRUE depths as Corke's)
    for the point part, and ``pair`` (two point indices, default the longest desired segment of the
    left view)."""
    from stereo6d.control.partitioned import PartitionedIBVS

    pair = options.get("pair")
    if pair is not None and not (isinstance(pair, (list, tuple)) and len(pair) == 2 and all(isinstance(k, int) for k in pair)):
        raise ConfigError(f"pair: expected two point indices, found {pair!r}")
    return PartitionedIBVS(make_ibvs(trial_set, trial, plant, options), None if pair is None else tuple(pair))


def make_two_half_d(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """Factory of the ``"2.5d"`` method (:class:`stereo6d.control.two_half_d.TwoHalfDStereo`): stereo
    eye-to-hand only (the depth ratio and the rotation come from triangulation), the trial set's
    nominal rig and assumed ``T_b_cl``, goal taught by showing, ``lambda = controller.gain``; no
    options.

    Raises
    ------
    ConfigError
        Not an eye-to-hand stereo set, or a marker of other than 4 points.
    """
    from stereo6d.control.two_half_d import TwoHalfDStereo

    if trial_set.setup is not Setup.EYE_TO_HAND_STEREO:
        raise ConfigError(f"setup: the 2.5d method needs 'eye_to_hand_stereo', found {trial_set.setup.value!r}")
    if trial_set.points.shape[0] != 4:
        raise ConfigError(f"marker_points: the 2.5d method needs 4 points (a quadrilateral), found {trial_set.points.shape[0]}")
    desired = plant.features_at(trial.T_desired)
    return TwoHalfDStereo(trial_set.nominal_rig, trial_set.T_b_cl_nominal, desired.views[0].uv, desired.views[1].uv,
                          gain=trial_set.controller.gain)


def make_pbvs(trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """PBVS for a trial (factory of the ``"pbvs"`` method). Eye-in-hand: the goal is the trial's
    desired relative pose (Corke's ``pose_d``); eye-to-hand: estimated from the desired features."""
    from stereo6d.control.pbvs import PBVSEyeInHand, PBVSStereo

    if trial_set.setup is Setup.EYE_IN_HAND_MONO:
        return PBVSEyeInHand(trial_set.nominal_camera, trial_set.points, se3.inv(trial.T_desired), gain=trial_set.controller.gain)
    desired = plant.features_at(trial.T_desired)
    return PBVSStereo(
        trial_set.nominal_rig, trial_set.T_b_cl_nominal, trial_set.points, desired.views[0].uv, desired.views[1].uv,
        gain=trial_set.controller.gain,
    )


def check_options(method: str, given: Mapping[str, str]) -> None:
    """Refuse an option that a built-in method does not take, before any work (its factory would
    ignore it: a trial file's ``controller`` section may hold the options of other methods too).
    An external method's options are its factory's to judge: any are passed on.

    Parameters
    ----------
    method : str
        A method name (:mod:`stereo6d.plugins`).
    given : mapping of str to str
        The options given for ``method``: option name -> where it was given, for the message
        (``{"rh": "--option rh"}``).

    Raises
    ------
    ConfigError
        ``method`` is built in and an option is not one of its :data:`METHOD_OPTIONS`; the message
        names the option, the method, the nearest option names and those the method takes.
    """
    known = METHOD_OPTIONS.get(method)
    if known is None:
        return
    for key, where in given.items():
        if key not in known:
            takes = f"its options: {', '.join(known)}" if known else "it takes no options"
            raise ConfigError(f"{where}: method {method!r} has no option {key!r}{plugins.did_you_mean(key, known)}; {takes}")


def build_controller(method: str, trial_set: TrialSet, trial: Trial, plant: Plant, options: Mapping[str, Any]) -> Controller:
    """The controller of ``method`` for a trial, through its factory: ``method`` is a :data:`METHODS`
    key, ``package.module:function`` or an installed ``stereo6d.methods`` entry point
    (:mod:`stereo6d.plugins`). Raises :class:`ConfigError` for a name that resolves to nothing, a
    broken factory, or a controller of another command kind than the plant's."""
    factory = plugins.load_factory(method, METHODS)
    return plugins.call_factory(method, factory, (trial_set, trial, plant, options), plant.command_kind,
                                external=method not in METHODS)


# -------------------------------------------------------------------------------------------- running
@dataclass
class TrialOutcome:
    """One finished trial: the CSV row, the run, and the true poses (steps + 1, 4, 4) it went through."""

    row: dict
    result: RunResult
    T_true: np.ndarray


def _trial_rng(trial_set: TrialSet, index: int) -> np.random.Generator | None:
    # one stream per (seed, trial index): a trial replays alone exactly as within its set
    return np.random.default_rng([trial_set.seed, index]) if trial_set.pixel_noise_px > 0 else None


def _distance(trial_set: TrialSet, T: np.ndarray) -> float:
    """Camera-to-target-centroid distance (eye-in-hand) or left-camera-to-marker-centroid distance."""
    c = trial_set.points.mean(axis=0)
    if trial_set.setup is Setup.EYE_IN_HAND_MONO:
        return float(np.linalg.norm(T[:3, 3] - c))
    # norm3: the batched trials' distances round alike (stereo6d.batch)
    return float(norm3(se3.transform_points(T, c[None])[0] - trial_set.T_b_cl[:3, 3]))


@contextmanager
def method_failures(method: str, trial_id: str) -> Iterator[None]:
    """Errors of the block as errors of ``method`` on trial ``trial_id``: a refusal
    (:class:`~stereo6d.errors.Stereo6dError`) keeps its type and gains the trial's id; an external
    method's code that raises anything else becomes a :class:`~stereo6d.errors.MethodError`
    naming the method, the trial and the original exception (chained, for ``--debug``); a built-in
    method's exception stays a bug and propagates unchanged."""
    try:
        yield
    except ContractError as exc:
        raise ContractError(f"method {method!r} broke the controller contract on trial {trial_id}: {exc}") from exc
    except Stereo6dError as exc:
        raise type(exc)(f"trial {trial_id}: {exc}") from exc
    except Exception as exc:
        if method in METHODS:
            raise
        raise MethodError(f"method {method!r} raised on trial {trial_id}: {type(exc).__name__}: {exc}") from exc


def run_trial(trial_set: TrialSet, index: int, method: str, options: Mapping[str, Any] | None = None) -> TrialOutcome:
    """Run trial ``index`` of a set with ``method``; options override the file's controller options.

    Raises
    ------
    ConfigError
        The method or an option is refused (the message names the trial).
    MethodError
        An external method's factory or step raised, or the controller broke the step contract
        (:class:`~stereo6d.errors.ContractError`), on this trial (:func:`method_failures`).
    """
    trial = trial_set.trials[index]
    options = {**trial_set.controller.options, **(options or {})}
    plant = make_plant(trial_set, trial, _trial_rng(trial_set, index))
    with method_failures(method, trial.id):
        controller = build_controller(method, trial_set, trial, plant, options)
        desired = plant.features_at(trial.T_desired)
        poses = [plant.true_pose().copy()]
        result = run(
            plant, controller, trial_set.controller.loop_settings(), desired=desired, T_desired=trial.T_desired,
            on_step=lambda k, record: poses.append(plant.true_pose().copy()),
        )
    T_final = plant.true_pose()
    dp, dr = se3.pose_error(T_final, trial.T_desired)
    tol_p, tol_r = SUCCESS_TOLERANCE[trial_set.setup]
    distances = [_distance(trial_set, T) for T in poses]
    visible = result.trace.get("all_visible", np.ones(0, bool))
    row = {
        "id": trial.id,
        "status": result.status.value,
        "steps": result.steps,
        "final_feature_error_px": feature_error_px(plant.features_at(T_final), desired),
        "final_position_error_m": dp,
        "final_rotation_error_deg": math.degrees(dr),
        "features_left_image": bool(np.any(~visible)),
        "success": bool(dp < tol_p and math.degrees(dr) < tol_r),
        "initial_distance_m": distances[0],
        "max_distance_m": max(distances),
        "final_distance_m": distances[-1],
        "time_to_converge_s": result.final("t") if result.status is Status.CONVERGED else float("nan"),
        "message": result.message,
    }
    return TrialOutcome(row, result, np.array(poses))


#: Trials stepped together by :func:`run_trials` on the batched path (memory grows with it when
#: traces are kept: a trial of 2000 steps keeps about 0.5 MB).
BATCH_SIZE = 500


def is_batched(trial_set: TrialSet, method: str) -> bool:
    """Whether :func:`run_trials` steps the trials of ``trial_set`` together (:mod:`stereo6d.batch`):
    eye-to-hand sets with a method that has a batched law."""
    return trial_set.setup is Setup.EYE_TO_HAND_STEREO and method in BATCHED_METHODS


def run_trials(
    trial_set: TrialSet,
    method: str,
    out_dir: str | Path,
    options: Mapping[str, Any] | None = None,
    *,
    save_traces: bool = True,
    progress: bool = True,
) -> dict:
    """Run every trial of a set and write ``out_dir/trials.csv`` (:data:`CSV_COLUMNS` then
    :data:`EXTRA_COLUMNS`), ``out_dir/summary.json`` (``method, n, converged, success_rate`` and
    more), ``out_dir/trial_set.json`` (the resolved set) and, with ``save_traces``,
    ``out_dir/traces/<id>.npz`` (the runner's trace columns and ``T_true``), all atomically.
    Eye-to-hand sets with a batched method step :data:`BATCH_SIZE` trials together
    (:func:`run_trials_batched`, the same rows as :func:`run_trial`).

    Returns
    -------
    dict
        The summary.

    Raises
    ------
    ConfigError
        The method or an option refused for any trial: checked on every trial before anything is
        run or written, so a refused set leaves no results folder.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    merged = {**trial_set.controller.options, **(options or {})}
    for trial in trial_set.trials:
        with method_failures(method, trial.id):
            build_controller(method, trial_set, trial, make_plant(trial_set, trial), merged)
    rows = []
    n_trials = len(trial_set.trials)
    batched = is_batched(trial_set, method)
    chunk = BATCH_SIZE if batched else 1
    with tqdm(total=n_trials, desc=f"{method} trials", file=sys.stderr, disable=not progress) as bar:
        for start in range(0, n_trials, chunk):
            indices = range(start, min(start + chunk, n_trials))
            if batched:
                outcomes = run_trials_batched([(trial_set, i) for i in indices], method, options, traces=save_traces)
            else:
                outcomes = [run_trial(trial_set, i, method, options) for i in indices]
            for outcome in outcomes:
                rows.append(outcome.row)
                if save_traces:
                    write_npz(out_dir / "traces" / f"{outcome.row['id']}.npz", {**outcome.result.trace, "T_true": outcome.T_true})
            bar.update(len(indices))
    n = len(rows)
    summary = {
        "method": method,
        "n": n,
        "converged": sum(r["status"] == Status.CONVERGED.value for r in rows),
        "success_rate": sum(r["success"] for r in rows) / n,
        "setup": trial_set.setup.value,
        "options": {**trial_set.controller.options, **(options or {})},
        "statuses": {s.value: sum(r["status"] == s.value for r in rows) for s in Status if any(r["status"] == s.value for r in rows)},
        "provenance": provenance(trial_set.seed),
    }
    write_csv(out_dir / "trials.csv", rows, CSV_COLUMNS + EXTRA_COLUMNS)
    save_trial_set(out_dir / "trial_set.json", trial_set)
    write_json(out_dir / "summary.json", summary)
    return summary


# ------------------------------------------------------------------------------------------ generation
def generate_trials(
    template: TrialSet,
    n: int,
    rng: np.random.Generator,
    *,
    max_translation_m: float = 0.3,
    max_rotation_deg: float = 30.0,
    T_desired: np.ndarray | None = None,
    id_prefix: str = "r",
    max_attempts: int = 1000,
) -> TrialSet:
    """A trial set like ``template`` with ``n`` seeded random trials around one goal.

    Each initial pose is ``T_desired @ T_offset`` with ``T_offset`` a rotation of uniform axis and an
    angle uniform in [0, ``max_rotation_deg``] and a translation uniform in the ball of radius
    ``max_translation_m`` (offset in the camera frame for eye-in-hand, in the EE frame for
    eye-to-hand); draws whose initial features are not all visible are rejected.

    Parameters
    ----------
    template : TrialSet
    n : int
    rng : numpy.random.Generator
    T_desired : (4, 4), optional
        The goal; default: the template's first trial's.

    Raises
    ------
    ConfigError
        Fewer than ``n`` visible draws in ``max_attempts``.
    """
    T_goal = template.trials[0].T_desired if T_desired is None else schema.validate(T_desired, schema.transform(), "T_desired")
    probe = Trial("probe", T_goal, T_goal)
    trials = []
    for _ in range(max_attempts):
        if len(trials) == n:
            break
        direction = rng.normal(size=3)
        p = direction / np.linalg.norm(direction) * max_translation_m * rng.uniform() ** (1.0 / 3.0)
        R = se3.random_rotation(rng, math.radians(max_rotation_deg))
        T_initial = T_goal @ se3.make_T(R, p)
        if make_plant(template, probe).features_at(T_initial).all_visible:
            trials.append(Trial(f"{id_prefix}{len(trials):03d}", T_initial, T_goal))
    if len(trials) < n:
        raise ConfigError(f"generate_trials: expected {n} visible initial poses, found {len(trials)} in {max_attempts} draws")
    return replace(template, trials=tuple(trials))


def corke_ibvs_example() -> TrialSet:
    """Corke's standard 4-point IBVS example (RVC §15.2.2; MVTB ``IBVS``): the default camera
    (f = 8 mm, 10 um pixels: 800 px, 1000 x 1000, principal point (500, 500)), a 0.5 m square at
    z = 3 m (``mkgrid(2, 0.5, pose=SE3.Tz(3))``), the camera starting at ``SE3(1, 1, -3) * SE3.Rz(0.6)``,
    the goal the 400 px square ``200 [[-1, -1, 1, 1], [-1, 1, 1, -1]] + pp`` about the principal point,
    i.e. the camera at (0, 0, 2) facing the target; ``lambda = 0.08`` (MVTB's default), ``dt = 1``.
    The target frame is Corke's world frame."""
    P = [[-0.25, -0.25, 3.0], [-0.25, 0.25, 3.0], [0.25, 0.25, 3.0], [0.25, -0.25, 3.0]]
    T0 = se3.make_T(se3.exp_so3([0.0, 0.0, 0.6]), [1.0, 1.0, -3.0])
    return parse_trial_set(
        {
            "setup": "eye_in_hand_mono",
            "camera": {"fx": 800, "fy": 800, "cx": 500, "cy": 500, "width": 1000, "height": 1000},
            "target_points": P,
            "controller": {"gain": 0.08, "dt": 1.0, "max_steps": 500, "feature_tolerance_px": 0.5, "on_features_lost": "continue"},
            "trials": [{"id": "corke", "T_target_camera_initial": T0.tolist(), "T_target_camera_desired": se3.make_T(np.eye(3), [0, 0, 2.0]).tolist()}],
        }
    )


# ------------------------------------------------------------------------------ batched trials
def prepare_batch(items: Sequence[tuple[Any, int]], method: str, options: Mapping[str, Any] | None = None,
                  controllers: Sequence | None = None):
    """The batched plant, law and loop of trials ``items`` for :func:`run_batch`: ``(plant, law,
    settings, uv_desired, T_desired)`` (see :func:`run_trials_batched`, which runs them).
    ``controllers``: one single-trial controller of ``method`` per item, built by the caller (a PBVS
    with another marker model, say); default the method's factory with the sets' options.

    Raises
    ------
    ConfigError
        As :func:`run_trials_batched`.
    """
    if method not in BATCHED_METHODS:
        raise ConfigError(f"method: expected one of {list(BATCHED_METHODS)} for the batched path, found {method!r}")
    if not items:
        raise ConfigError("batch: expected at least one trial")
    sets = [ts for ts, _ in items]
    first = sets[0]
    for ts in sets:
        if ts.setup is not Setup.EYE_TO_HAND_STEREO:
            raise ConfigError(f"setup: the batched path runs 'eye_to_hand_stereo', found {ts.setup.value!r}")
        c, c0 = ts.controller, first.controller
        if (c.dt, c.max_steps, c.feature_tolerance_px, c.on_features_lost) != (c0.dt, c0.max_steps, c0.feature_tolerance_px, c0.on_features_lost):
            raise ConfigError("controller: the batched trials must share dt, max_steps, feature_tolerance_px and on_features_lost")
        if not np.array_equal(ts.points, first.points) or ts.pixel_noise_px != first.pixel_noise_px:
            raise ConfigError("marker_points, pixel_noise_px: the batched trials must share them")
    trials = [ts.trials[i] for ts, i in items]
    plants = [make_plant(ts, trial) for ts, trial in zip(sets, trials)]
    if controllers is None:
        controllers = [build_controller(method, ts, trial, plant, {**ts.controller.options, **(options or {})})
                       for ts, trial, plant in zip(sets, trials, plants)]
    else:
        if options:
            raise ConfigError("batch: options are the factory's; prebuilt controllers carry theirs")
        if len(controllers) != len(items):
            raise ConfigError(f"batch: expected one controller per trial ({len(items)}), got {len(controllers)}")
    desired = [plant.features_at(trial.T_desired) for plant, trial in zip(plants, trials)]
    uv_desired = np.stack([np.stack([v.uv for v in obs.views]) for obs in desired])
    T_desired = np.stack([trial.T_desired for trial in trials])
    T_c_b, intrinsics, size = (np.stack(arrays) for arrays in zip(*(p._cameras() for p in plants)))
    rngs = [_trial_rng(ts, i) for ts, i in items]
    plant = EndEffectorBatch(intrinsics, size, T_c_b, first.points, np.stack([t.T_initial for t in trials]),
                             first.pixel_noise_px, rngs, p_b_cl=np.stack([ts.T_b_cl[:3, 3] for ts in sets]))
    return plant, _batched_law(method, controllers), first.controller.loop_settings(), uv_desired, T_desired


def _batched_law(method: str, controllers: Sequence):
    """The batched law of ``method`` over its single-trial controllers (one per trial), which must be
    of the class the method's factory builds (prebuilt ones are checked: ConfigError)."""
    from stereo6d.control.ibvs import IBVS
    from stereo6d.control.partitioned import PartitionedIBVS
    from stereo6d.control.pbvs import PBVSStereo
    from stereo6d.control.sixd import SixDController
    from stereo6d.control.two_half_d import TwoHalfDStereo

    law, controller = {"6d": (SixDBatch, SixDController), "6d-smc": (SixDBatch, SixDController), "ibvs": (IBVSBatch, IBVS),
                       "ibvs-est": (IBVSBatch, IBVS), "ibvs-mean": (IBVSBatch, IBVS),
                       "ibvs-partitioned": (PartitionedBatch, PartitionedIBVS), "2.5d": (TwoHalfDBatch, TwoHalfDStereo),
                       "pbvs": (PBVSBatch, PBVSStereo)}[method]
    if not all(isinstance(c, controller) for c in controllers):
        raise ConfigError(f"batch: the controllers of {method!r} must be {controller.__name__} objects")
    return law(controllers)


def run_trials_batched(items: Sequence[tuple[Any, int]], method: str, options: Mapping[str, Any] | None = None,
                       *, traces: bool = False, controllers: Sequence | None = None,
                       trace_columns: Sequence[str] | None = None) -> list:
    """Run trials ``items`` (``(trial_set, index)`` pairs) with ``method`` stepped together
    (``controllers`` as :func:`prepare_batch`'s; ``trace_columns`` as :func:`stereo6d.batch.run_batch`'s).

    Returns
    -------
    list of TrialOutcome
        One per item, in order, rows as :func:`stereo6d.trials.run_trial` (see the module docstring).

    Raises
    ------
    ConfigError
        A method without a batched law, a setup other than eye-to-hand stereo, or items whose loop
        settings or marker differ.
    """
    if not items:
        return []
    plant, law, settings, uv_desired, T_desired = prepare_batch(items, method, options, controllers)
    sets = [ts for ts, _ in items]
    trials = [ts.trials[i] for ts, i in items]
    result = run_batch(plant, law, settings, uv_desired, T_desired, traces=traces, trace_columns=trace_columns)
    # rows as run_trial's
    everyone = np.arange(len(items))
    uv_final, _ = plant.features_at(result.T_final, everyone)
    final_errors = _feature_errors(uv_final, uv_desired)
    dp, dr = se3.pose_errors(result.T_final, T_desired)
    outcomes = []
    for i, (ts, trial) in enumerate(zip(sets, trials)):
        tol_p, tol_r = SUCCESS_TOLERANCE[ts.setup]
        T_path = result.poses[i] if result.poses is not None else None
        st = result.status[i]
        row = {
            "id": trial.id,
            "status": st.value,
            "steps": int(result.steps[i]),
            "final_feature_error_px": float(final_errors[i]),
            "final_position_error_m": float(dp[i]),
            "final_rotation_error_deg": math.degrees(dr[i]),
            "features_left_image": bool(result.left_image[i]),
            "success": bool(dp[i] < tol_p and math.degrees(dr[i]) < tol_r),
            "initial_distance_m": float(result.distance_initial[i]),
            "max_distance_m": float(result.distance_max[i]),
            "final_distance_m": float(result.distance_final[i]),
            "time_to_converge_s": float(result.t_last[i]) if st is Status.CONVERGED else float("nan"),
            "message": result.message[i],
        }
        trace = result.traces[i] if result.traces is not None else {}
        run_result = RunResult(st, int(result.steps[i]), trace, [], result.message[i])
        outcomes.append(TrialOutcome(row, run_result, T_path if T_path is not None else result.T_final[i][None]))
    return outcomes
