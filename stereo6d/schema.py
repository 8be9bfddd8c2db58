"""Declarative validation of configuration and trial files.

A schema is a nested dict built with the small constructors below (:func:`number`, :func:`integer`,
:func:`string`, :func:`boolean`, :func:`array`, :func:`transform`, :func:`obj`, :func:`list_of`,
:func:`tagged`). :func:`validate` walks the data against it and returns the *resolved* value:
defaults filled in, numbers as ``float``/``int``, arrays and transforms as ``numpy`` arrays. The
first problem raises :class:`~stereo6d.errors.ConfigError` naming the dotted key, what was expected
and what was found, e.g. ``controller.dt: expected a number > 0, got -1``.

Cross-field rules (4 distinct non-collinear marker points, ``vision_period >= control_period``,
``t_end > t_start``) are ``checks``: callables ``check(resolved, path)`` attached to an object or
array spec that raise :class:`ConfigError` themselves.

Why not ``jsonschema``: it is not a project dependency, and its messages name JSON-pointer paths and
schema keywords rather than the physical expectation (rigid transform, coplanar points) the
researcher needs to fix the file.
"""

from __future__ import annotations

import codecs
import json
import math
import re
import reprlib
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d.camera import MAX_INTRINSIC_PX
from stereo6d.checks import as_array, as_transform
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.plugins import check_method_name

_MISSING = object()

Check = Callable[[Any, str], None]


# --------------------------------------------------------------------------- spec constructors
def number(*, gt=None, ge=None, lt=None, le=None, default=_MISSING, nullable=False, checks: Sequence[Check] = ()) -> dict:
    """A finite real number (``bool`` is not a number), with optional bounds; resolves to float."""
    return {"type": "number", "gt": gt, "ge": ge, "lt": lt, "le": le, "default": default, "nullable": nullable, "checks": tuple(checks)}


def integer(*, gt=None, ge=None, lt=None, le=None, default=_MISSING, nullable=False) -> dict:
    """An integer (``3`` or ``3.0``, not ``3.5`` nor ``True``), with optional bounds; resolves to int."""
    return {"type": "integer", "gt": gt, "ge": ge, "lt": lt, "le": le, "default": default, "nullable": nullable, "checks": ()}


def string(*, choices: Sequence[str] | None = None, default=_MISSING, nullable=False, checks: Sequence[Check] = ()) -> dict:
    """A string, optionally one of ``choices``."""
    return {"type": "string", "choices": None if choices is None else tuple(choices), "default": default, "nullable": nullable,
            "checks": tuple(checks)}


def boolean(*, default=_MISSING) -> dict:
    """``true`` or ``false``."""
    return {"type": "boolean", "default": default, "nullable": False, "checks": ()}


def array(shape: Sequence[int | None], *, positive=False, default=_MISSING, nullable=False, checks: Sequence[Check] = ()) -> dict:
    """A finite numeric array of ``shape`` (``None`` = any length); resolves to a float ndarray."""
    return {"type": "array", "shape": tuple(shape), "positive": positive, "default": default, "nullable": nullable, "checks": tuple(checks)}


def transform(*, default=_MISSING) -> dict:
    """A (4, 4) rigid homogeneous transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    return {"type": "transform", "default": default, "nullable": False, "checks": ()}


def obj(keys: Mapping[str, dict], *, checks: Sequence[Check] = (), extra: bool = False, default=_MISSING) -> dict:
    """A mapping with the given keys; unknown keys are an error unless ``extra`` (they catch typos)."""
    return {"type": "object", "keys": dict(keys), "extra": extra, "default": default, "nullable": False, "checks": tuple(checks)}


def list_of(items: dict, *, min_items: int = 0, default=_MISSING, checks: Sequence[Check] = ()) -> dict:
    """A list whose every element matches ``items``."""
    return {"type": "list", "items": items, "min_items": min_items, "default": default, "nullable": False, "checks": tuple(checks)}


def tagged(tag: str, variants: Mapping[str, dict], *, default=_MISSING) -> dict:
    """A mapping whose ``tag`` key selects which object spec of ``variants`` applies."""
    return {"type": "tagged", "tag": tag, "variants": dict(variants), "default": default, "nullable": False, "checks": ()}


def overrides_of(cls: type, *, exclude: Sequence[str] = (), default=_MISSING) -> dict:
    """A table overriding fields of the frozen dataclass ``cls`` (e.g. a study's ``[gains]``), each
    key typed by the field's default: a number (float), an integer, true/false, one of an Enum's
    values, an array for a tuple of numbers; unknown keys are errors. The check builds
    ``cls(**table)`` so the class's own range checks run when the config is validated, their
    messages naming the table's key (``gains.alpha: ...``) instead of the class."""
    import dataclasses
    from enum import Enum

    keys: dict[str, dict] = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name in exclude:
            continue
        d = f.default
        if isinstance(d, Enum):
            spec = string(choices=[e.value for e in type(d)], default=d.value)
        elif isinstance(d, bool):
            spec = boolean(default=d)
        elif isinstance(d, int):
            spec = integer(default=d)
        elif isinstance(d, float):
            spec = number(default=d)
        elif isinstance(d, tuple) and all(_is_real(v) for v in d):
            spec = array((len(d),), default=list(d))
        else:
            continue
        keys[f.name] = spec

    def builds(table: Mapping, name: str) -> None:
        values = {k: tuple(v.tolist()) if isinstance(v, np.ndarray) else v for k, v in table.items()}
        try:
            cls(**values)
        except ConfigError as exc:
            text = str(exc)
            raise ConfigError(f"{name}.{text.removeprefix(cls.__name__ + '.')}" if text.startswith(cls.__name__ + ".")
                              else f"{name}: {text}") from None

    return obj(keys, checks=(builds,), default=default)


# --------------------------------------------------------------------------- the validator
def validate(data: Any, schema: dict, path: str = "") -> Any:
    """Check ``data`` against ``schema`` and return the resolved value.

    Parameters
    ----------
    data : Any
        Parsed JSON/TOML content (dicts, lists, numbers, strings).
    schema : dict
        A spec built with this module's constructors.
    path : str
        Dotted name of ``data`` in the file, prefixed to every message.

    Returns
    -------
    Any
        For an object spec a new dict with every declared key (defaults filled in); arrays and
        transforms as float ndarrays.

    Raises
    ------
    ConfigError
        ``"<path>: expected <what>, got <found>"`` for the first violation.
    """
    name = path or "<root>"
    if data is None and schema["nullable"]:
        return None
    kind = schema["type"]
    value = _VALIDATORS[kind](data, schema, name)
    for check in schema["checks"]:
        check(value, name)
    return value


#: ``repr`` of a refused value, bounded in depth and length (a plain ``repr`` recurses once per
#: nesting level of an in-process document).
_GOT_REPR = reprlib.Repr()
_GOT_REPR.maxlevel, _GOT_REPR.maxstring, _GOT_REPR.maxother = 3, 50, 50


def _got(x: Any) -> str:
    text = _GOT_REPR.repr(x)
    return text if len(text) <= 60 else text[:57] + "..."


_PLAIN_KEY = re.compile(r"^[A-Za-z0-9_+-]+$")


def key_text(key: Any) -> str:
    """A key as a message names it: bare when plain (letters, digits, ``_+-``), quoted otherwise (an
    empty key, spaces, dots, control characters)."""
    return key if isinstance(key, str) and _PLAIN_KEY.match(key) else repr(key)


def _bounds_text(s: dict) -> str:
    parts = [f"{op} {s[key]}" for key, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")) if s[key] is not None]
    return " " + " and ".join(parts) if parts else ""


def _check_bounds(x: float, s: dict, name: str, what: str) -> None:
    ok = (
        (s["gt"] is None or x > s["gt"])
        and (s["ge"] is None or x >= s["ge"])
        and (s["lt"] is None or x < s["lt"])
        and (s["le"] is None or x <= s["le"])
    )
    if not ok:
        raise ConfigError(f"{name}: expected {what}{_bounds_text(s)}, got {_got(x)}")


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _as_float(x: Any) -> float:
    """``float(x)`` of a real number; an integer beyond the float range is infinite (not OverflowError)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _number(x: Any, s: dict, name: str) -> float:
    if not _is_real(x):
        raise ConfigError(f"{name}: expected a number{_bounds_text(s)}, got {_got(x)}")
    value = _as_float(x)
    if not math.isfinite(value):
        raise ConfigError(f"{name}: expected a finite number{_bounds_text(s)}, got {_got(x)}")
    _check_bounds(value, s, name, "a number")
    return value


def _integer(x: Any, s: dict, name: str) -> int:
    if not _is_real(x) or not math.isfinite(_as_float(x)) or _as_float(x) != int(x):
        raise ConfigError(f"{name}: expected an integer{_bounds_text(s)}, got {_got(x)}")
    _check_bounds(int(x), s, name, "an integer")
    return int(x)


def one_of(x: Any, choices: Sequence[str], name: str) -> str:
    """``x`` if it is one of the strings ``choices``; anything else (another string, a number, a
    list or table) raises :class:`ConfigError` naming ``name``."""
    if not isinstance(x, str) or x not in choices:
        raise ConfigError(f"{name}: expected one of {list(choices)}, got {_got(x)}")
    return x


def _string(x: Any, s: dict, name: str) -> str:
    if s["choices"] is not None:
        return one_of(x, s["choices"], name)
    if not isinstance(x, str):
        raise ConfigError(f"{name}: expected a string, got {_got(x)}")
    return x


def _boolean(x: Any, s: dict, name: str) -> bool:
    if not isinstance(x, (bool, np.bool_)):
        raise ConfigError(f"{name}: expected true or false, got {_got(x)}")
    return bool(x)


def _numeric_leaves(x: Any, name: str, what: str) -> None:
    """Every entry of the nested lists ``x`` is a real number (``np.asarray`` would read ``"1.5"``
    and ``true`` as numbers, and overflow on a huge integer)."""
    stack = [(x, name)]
    while stack:
        node, where = stack.pop()
        if isinstance(node, (list, tuple)):
            stack.extend(reversed([(v, f"{where}[{i}]") for i, v in enumerate(node)]))  # the first bad entry first
        elif isinstance(node, np.ndarray) and node.dtype.kind in "biuf":
            if node.dtype.kind == "b":
                raise ConfigError(f"{where}: expected {what}, got a boolean array")
        elif not _is_real(node):
            raise ConfigError(f"{where}: expected a number (in {what}), got {_got(node)}")
        elif not math.isfinite(_as_float(node)):
            raise ConfigError(f"{where}: expected a finite number (in {what}), got {_got(node)}")


def _array(x: Any, s: dict, name: str) -> np.ndarray:
    _numeric_leaves(x, name, _describe(s))
    try:
        a = as_array(x, name, s["shape"])
    except ShapeError as exc:
        raise ConfigError(str(exc)) from None
    if s["positive"] and np.any(a <= 0):
        raise ConfigError(f"{name}: expected entries > 0, got {a.tolist()}")
    return a


def _transform(x: Any, s: dict, name: str) -> np.ndarray:
    _numeric_leaves(x, name, "a 4x4 rigid transform")
    try:
        return as_transform(x, name)
    except ShapeError as exc:
        raise ConfigError(f"{exc} (expected a 4x4 rigid transform)") from None


def _object(x: Any, s: dict, name: str) -> dict:
    if not isinstance(x, Mapping):
        raise ConfigError(f"{name}: expected a table with keys {list(s['keys'])}, got {_got(x)}")
    prefix = "" if name == "<root>" else name + "."
    unknown = [k for k in x if k not in s["keys"]]
    if unknown and not s["extra"]:
        raise ConfigError(f"{prefix}{key_text(unknown[0])}: unknown key (expected one of {list(s['keys'])})")
    out = {k: x[k] for k in unknown}
    for key, spec in s["keys"].items():
        if key in x:
            out[key] = validate(x[key], spec, prefix + key)
        elif spec["default"] is not _MISSING:
            out[key] = _resolved_default(spec)
        else:
            raise ConfigError(f"{prefix}{key}: missing (expected {_describe(spec)})")
    return out


def _resolved_default(spec: dict) -> Any:
    d = spec["default"]
    if d is None:
        return None
    if spec["type"] in ("array", "transform"):
        return np.array(d, dtype=float)
    if spec["type"] == "object":
        return validate(d, spec)
    if isinstance(d, (list, dict)):
        return json.loads(json.dumps(d))  # a fresh copy, never the schema's own object
    return d


def _list(x: Any, s: dict, name: str) -> list:
    if not isinstance(x, (list, tuple)):
        raise ConfigError(f"{name}: expected a list, got {_got(x)}")
    if len(x) < s["min_items"]:
        raise ConfigError(f"{name}: expected at least {s['min_items']} entries, got {len(x)}")
    return [validate(v, s["items"], f"{name}[{i}]") for i, v in enumerate(x)]


def _tagged(x: Any, s: dict, name: str) -> dict:
    tag = s["tag"]
    if not isinstance(x, Mapping) or tag not in x:
        raise ConfigError(f"{name}.{tag}: missing (expected one of {list(s['variants'])})")
    one_of(x[tag], list(s["variants"]), f"{name}.{tag}")
    spec = s["variants"][x[tag]]
    rest = {k: v for k, v in x.items() if k != tag}
    return {tag: x[tag], **validate(rest, spec, name)}


def _describe(spec: dict) -> str:
    kind = spec["type"]
    if kind in ("number", "integer"):
        return ("a number" if kind == "number" else "an integer") + _bounds_text(spec)
    if kind == "string":
        return "a string" if spec["choices"] is None else f"one of {list(spec['choices'])}"
    if kind == "array":
        return "an array of shape (" + ", ".join("N" if n is None else str(n) for n in spec["shape"]) + ")"
    if kind == "transform":
        return "a 4x4 rigid transform"
    if kind == "object":
        return f"a table with keys {list(spec['keys'])}"
    if kind == "tagged":
        return f"a table with {spec['tag']!r} one of {list(spec['variants'])}"
    return {"boolean": "true or false", "list": "a list"}[kind]


_VALIDATORS: dict[str, Callable[[Any, dict, str], Any]] = {
    "number": _number,
    "integer": _integer,
    "string": _string,
    "boolean": _boolean,
    "array": _array,
    "transform": _transform,
    "object": _object,
    "list": _list,
    "tagged": _tagged,
}


# --------------------------------------------------------------------------- reusable checks
def marker_points(*, coplanar: bool, min_points: int = 4, rel_tol: float = 1e-6) -> Check:
    """Check for a marker point set ``P`` (N, 3) [m]: at least ``min_points`` points, pairwise
    distinct, not all on one line and, when ``coplanar``, all on one plane.

    Tolerances are relative to the set's size ``d = max |P_i - P_j|``: distinct means
    ``|P_i - P_j| > rel_tol d``, non-collinear means the second singular value of the centred points
    exceeds ``rel_tol d``, coplanar means the third is below ``1e-3 d`` (a printed marker).
    """

    def check(P: np.ndarray, name: str) -> None:
        if len(P) < min_points:
            raise ConfigError(f"{name}: expected at least {min_points} marker points, got {len(P)}")
        # the tests are scale-free: on the set scaled to unit size, huge coordinates cannot overflow
        scale = max(float(np.abs(P).max()), 1e-300)
        Q = P / scale
        dist = np.linalg.norm(Q[:, None, :] - Q[None, :, :], axis=-1)
        size = float(dist.max())
        i, j = np.unravel_index(np.argmin(dist + np.eye(len(Q)) * (size + 1.0)), dist.shape)
        if dist[i, j] <= rel_tol * max(size, 1e-12):
            raise ConfigError(f"{name}: expected distinct points, got points {int(i)} and {int(j)} equal ({P[i].tolist()})")
        sv = np.linalg.svd(Q - Q.mean(axis=0), compute_uv=False)
        if sv[1] <= rel_tol * size:
            raise ConfigError(f"{name}: expected points not all on one line, got collinear points {P.tolist()}")
        if coplanar and sv[2] > 1e-3 * size:
            raise ConfigError(f"{name}: expected coplanar points, got an out-of-plane spread of {sv[2] * scale:.3g} m")

    return check


def ordered(smaller: str, larger: str, *, strict: bool = False) -> Check:
    """Check on an object: ``value[smaller] <= value[larger]`` (``<`` when ``strict``), skipped when
    either is None (``t_end`` null means "until the end")."""

    def check(d: Mapping, name: str) -> None:
        a, b = d.get(smaller), d.get(larger)
        if a is None or b is None:
            return
        if (a >= b) if strict else (a > b):
            op = ">" if strict else ">="
            raise ConfigError(f"{name}.{larger}: expected {op} {smaller} ({a}), got {b}")

    return check


def _integer_multiple(d: Mapping, name: str) -> None:
    physics, control = d.get("physics_period"), d["control_period"]
    if physics is not None and abs(control / physics - round(control / physics)) > 1e-6:
        raise ConfigError(f"{name}.control_period: expected an integer multiple of physics_period ({physics} s), got {control}")


# --------------------------------------------------------------------------- the project's schemas
#: Controller methods a config may name: the keys of :data:`stereo6d.trials.METHODS` (not imported:
#: the schema sits below the trial runner; a test keeps the two equal).
METHODS = ("ibvs", "ibvs-est", "ibvs-mean", "ibvs-partitioned", "2.5d", "pbvs", "6d", "6d-smc")

#: A ``method`` key of an experiment config: a built-in name, ``package.module:function`` or an
#: installed entry point's name (:mod:`stereo6d.plugins`), resolved to its factory when validated.
METHOD = {**string(), "checks": (check_method_name(METHODS),)}

CAMERA = obj(
    {
        "fx": number(gt=0, le=MAX_INTRINSIC_PX),
        "fy": number(gt=0, le=MAX_INTRINSIC_PX),
        "cx": number(ge=-MAX_INTRINSIC_PX, le=MAX_INTRINSIC_PX),
        "cy": number(ge=-MAX_INTRINSIC_PX, le=MAX_INTRINSIC_PX),
        "width": integer(gt=0),
        "height": integer(gt=0),
    }
)

#: Loop rates and stopping rules; the keys of :class:`stereo6d.runner.LoopSettings` plus
#: ``physics_period`` (simulator only) [s].
LOOP = obj(
    {
        "physics_period": number(gt=0, default=None, nullable=True),
        "control_period": number(gt=0),
        "vision_period": number(gt=0, default=None, nullable=True),
        "latency_frames": integer(ge=0, default=0),
        "max_steps": integer(gt=0, default=None, nullable=True),
        "feature_tolerance_px": number(gt=0, default=0.5, nullable=True),
        "on_features_lost": string(choices=("stop", "continue"), default="stop"),
        "divergence_factor": number(gt=1, default=20.0),
        "cond_limit": number(gt=1, default=1e8),
    },
    checks=(ordered("control_period", "vision_period"), ordered("physics_period", "control_period"), _integer_multiple),
)

_WINDOW = {"t_start": number(ge=0, default=0.0), "t_end": number(gt=0, default=None, nullable=True)}
_window_check = ordered("t_start", "t_end", strict=True)


def _window(keys: Mapping[str, dict]) -> dict:
    return obj({**_WINDOW, **keys}, checks=(_window_check,))


def _nonzero_axis(a: np.ndarray, name: str) -> None:
    if np.linalg.norm(a) < 1e-9:
        raise ConfigError(f"{name}: expected a non-zero rotation axis, got {a.tolist()}")


_AXIS = array((3,), default=[0.0, 1.0, 0.0], checks=(_nonzero_axis,))

#: One fault of the ``faults`` list (see :mod:`stereo6d.faults` for the behaviour of each kind).
FAULT = tagged(
    "kind",
    {
        "occlude_point": _window({"index": integer(ge=0), "camera": integer(ge=0, default=None, nullable=True)}),
        "lose_all_points": obj({"t_start": number(ge=0), "duration": number(gt=0, default=0.5)}),
        "target_leaves_view": _window({"angle_deg": number(gt=0, le=180, default=40.0), "axis": _AXIS}),
        "rig_bump": obj({"t": number(ge=0), "angle_deg": number(gt=0, le=180, default=5.0), "axis": _AXIS}),
        "pixel_outliers": _window({"probability": number(ge=0, le=1), "magnitude_px": number(gt=0)}),
        "noise_burst": _window({"sigma_px": number(gt=0)}),
        "drop_frames": _window({"probability": number(ge=0, le=1)}),
        "delay_frames": _window({"frames": integer(ge=1)}),
        "nan_measurement": obj({"t": number(ge=0), "camera": integer(ge=0, default=0), "index": integer(ge=0, default=0)}),
        "saturate_command": _window({"limit": number(gt=0)}),
    },
)

FAULTS = list_of(FAULT)

#: The ``safety`` section (see :class:`stereo6d.safety.SafetyLimits`).
SAFETY = obj(
    {
        "vision_timeout": number(gt=0, default=0.2, nullable=True),
        "cond_low": number(ge=1, default=50.0),
        "cond_high": number(ge=1, default=200.0),
        "joint_margin": number(ge=0, default=0.05),
        "velocity_limit": number(gt=0, default=None, nullable=True),
        "torque_limit": number(gt=0, default=None, nullable=True),
        "hold_damping": number(ge=0, default=5.0),
        "max_feature_jump_px": number(gt=0, default=None, nullable=True),
        "min_depth_m": number(gt=0, default=None, nullable=True),
        "max_depth_m": number(gt=0, default=None, nullable=True),
        "resume": string(choices=("reinitialise", "continue"), default="reinitialise"),
        "probe_dt": number(gt=0, default=0.05),
    },
    checks=(ordered("cond_low", "cond_high", strict=True), ordered("min_depth_m", "max_depth_m", strict=True)),
)

#: The trial files' ``controller`` section; keys beyond these are method options (passed through).
TRIAL_CONTROLLER = obj(
    {
        "gain": number(gt=0),
        "dt": number(gt=0),
        "max_steps": integer(gt=0),
        "feature_tolerance_px": number(gt=0, default=0.5),
        "on_features_lost": string(choices=("stop", "continue"), default="stop"),
    },
    extra=True,
)

RIG = obj(
    {"left": CAMERA, "right": CAMERA, "T_b_cl": transform(), "T_cl_cr": transform()},
    checks=(lambda rig, name: _positive_baseline(rig, name),),
)


def _positive_baseline(rig: Mapping, name: str) -> None:
    baseline = float(np.linalg.norm(rig["T_cl_cr"][:3, 3]))
    if baseline <= 1e-9:
        raise ConfigError(f"{name}.T_cl_cr: expected a positive baseline |p_cl_cr| [m], got {baseline}")


def _trials(key_initial: str, key_desired: str) -> dict:
    trial = obj({"id": string(), key_initial: transform(), key_desired: transform()}, checks=(_trial_id,))
    return list_of(trial, min_items=1, checks=(lambda trials, name: _unique_ids(trials, name),))


def _trial_id(trial: Mapping, name: str) -> None:
    if not trial["id"] or "/" in trial["id"]:
        raise ConfigError(f"{name}.id: expected a non-empty string without '/', got {trial['id']!r}")


# Checked before the setup's own sections, so a bare file first hears about its controller.
_COMMON = {
    "controller": TRIAL_CONTROLLER,
    "pixel_noise_px": number(ge=0, default=0.0),
    "seed": integer(ge=0, default=0),
    "description": string(default=""),
}

#: ``eye_in_hand_mono`` trial files (format: :mod:`stereo6d.trials`).
MONO_TRIALS = obj(
    {
        "setup": string(choices=("eye_in_hand_mono",)),
        **_COMMON,
        "camera": CAMERA,
        "nominal_camera": obj(CAMERA["keys"], default=None),
        "target_points": array((None, 3), checks=(marker_points(coplanar=False),)),
        "trials": _trials("T_target_camera_initial", "T_target_camera_desired"),
    }
)

#: ``eye_to_hand_stereo`` trial files (format: :mod:`stereo6d.trials`).
STEREO_TRIALS = obj(
    {
        "setup": string(choices=("eye_to_hand_stereo",)),
        **_COMMON,
        "rig": RIG,
        "nominal_rig": obj(RIG["keys"], checks=RIG["checks"], default=None),
        "marker_points": array((None, 3), checks=(marker_points(coplanar=True),)),
        "trials": _trials("T_b_ee_initial", "T_b_ee_desired"),
    }
)

TRIAL_SETS = {"eye_in_hand_mono": MONO_TRIALS, "eye_to_hand_stereo": STEREO_TRIALS}


def _unique_ids(trials: list, name: str) -> None:
    seen: dict[str, int] = {}
    for i, trial in enumerate(trials):
        if trial["id"] in seen:
            raise ConfigError(f"{name}[{i}].id: expected a unique id, got {trial['id']!r} (also trials[{seen[trial['id']]}])")
        seen[trial["id"]] = i


# --------------------------------------------------------------------------- entry points
def validate_trial_set(data: Any, path: str = "") -> dict:
    """Validate a trial-set file's content, choosing the schema by its ``setup`` key.

    Returns the resolved dict (transforms and points as ndarrays). Raises :class:`ConfigError`.
    """
    prefix = path + "." if path else ""
    check_depth(data, path or "<trial set>")  # an in-process document is not bounded by a file reader
    if not isinstance(data, Mapping) or "setup" not in data:
        raise ConfigError(f"{prefix}setup: missing (expected one of {list(TRIAL_SETS)})")
    one_of(data["setup"], list(TRIAL_SETS), prefix + "setup")
    return validate(data, TRIAL_SETS[data["setup"]], path)


def validate_sections(config: Mapping, path: str = "") -> dict:
    """Validate the ``loop``, ``faults`` and ``safety`` sections of an experiment config, those that
    are present, plus the rule across them: ``safety.vision_timeout`` must exceed the age a frame
    reaches without any fault, ``vision_period * (latency_frames + 1)``.

    Returns a shallow copy of ``config`` with those sections resolved; other keys pass through.
    """
    prefix = path + "." if path else ""
    out = dict(config)
    for key, spec in (("loop", LOOP), ("faults", FAULTS), ("safety", SAFETY)):
        if key in config:
            out[key] = validate(config[key], spec, prefix + key)
    loop, safety = out.get("loop"), out.get("safety")
    if loop is not None and safety is not None and safety["vision_timeout"] is not None:
        frame_age = (loop["vision_period"] or loop["control_period"]) * (loop["latency_frames"] + 1)
        if safety["vision_timeout"] <= frame_age:
            raise ConfigError(
                f"{prefix}safety.vision_timeout: expected > vision_period x (latency_frames + 1) = {frame_age:.6g} s, "
                f"got {safety['vision_timeout']}"
            )
    return out


#: Deepest nesting of tables and lists a config or trial file may have (the project's own files
#: nest at most 5 levels; parsers and writers recurse per level).
MAX_DEPTH = 32

# Byte-order marks, longest first (the UTF-32-LE mark starts with the UTF-16-LE one).
_BOMS = (
    (codecs.BOM_UTF32_LE, "utf-32-le"),
    (codecs.BOM_UTF32_BE, "utf-32-be"),
    (codecs.BOM_UTF8, "utf-8"),
    (codecs.BOM_UTF16_LE, "utf-16-le"),
    (codecs.BOM_UTF16_BE, "utf-16-be"),
)


def decode(data: bytes, source: str) -> str:
    """The text of a file's bytes: UTF-8, or UTF-8/16/32 after a byte-order mark (what a Windows
    shell's ``>`` writes); anything else raises :class:`ConfigError` naming ``source`` and the first
    byte that is not valid text."""
    encoding = "utf-8"
    for bom, name in _BOMS:
        if data.startswith(bom):
            data, encoding = data[len(bom):], name
            break
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        bad = data[exc.start:exc.start + 1]
        raise ConfigError(
            f"{source}: expected {encoding.upper()} text, got byte 0x{bad.hex()} at offset {exc.start} that is not "
            f"{encoding.upper()} (save the file as UTF-8)"
        ) from None


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise ConfigError(f"{key}: expected each key once in its table, got it twice")
        out[key] = value
    return out


def check_depth(data: Any, source: str, max_depth: int = MAX_DEPTH) -> Any:
    """``data`` if its tables and lists nest at most ``max_depth`` levels; else :class:`ConfigError`
    naming the first key that lies deeper. Iterative: works on any depth the parser produced."""
    stack = [(data, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if isinstance(node, Mapping):
            items = ((f"{where}.{k}" if where else str(k), v) for k, v in node.items())
        elif isinstance(node, list):
            items = ((f"{where}[{i}]", v) for i, v in enumerate(node))
        else:
            continue
        if depth >= max_depth:
            name = where if len(where) <= 80 else where[:40] + "..." + where[-37:]
            raise ConfigError(f"{name or source}: expected tables and lists nested at most {max_depth} levels deep, got deeper")
        stack.extend(reversed([(v, k, depth + 1) for k, v in items]))
    return data


def loads(text: str, fmt: str, source: str) -> Any:
    """Parse JSON or TOML text (``fmt`` ``"json"`` or ``"toml"``) with the checks every reader needs:
    a syntax error, a JSON key given twice, an integer too long to read, or nesting beyond
    :data:`MAX_DEPTH` raise :class:`ConfigError` naming ``source`` (or the key) and the position."""
    try:
        if fmt == "toml":
            data = tomllib.loads(text)
        else:
            data = json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{source}: expected valid {fmt.upper()}, got {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{source}: expected tables and lists nested at most {MAX_DEPTH} levels deep, got "
                          f"more than the parser can read") from None
    except ValueError as exc:  # Python's limit on the digits of an integer
        raise ConfigError(f"{source}: expected valid {fmt.upper()}, got {exc}") from None
    return check_depth(data, source)


def load_file(path: str | Path) -> Any:
    """Parse a JSON (``.json``) or TOML (``.toml``) file (:func:`decode`, then :func:`loads`); an
    unreadable file, undecodable bytes, a syntax error or too deep a nesting raise
    :class:`ConfigError` naming the file and what was wrong."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise ConfigError(f"{path}: expected a .json or .toml file, got suffix {path.suffix!r}")
    try:
        data = path.read_bytes()
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise ConfigError(f"{path}: expected a readable file, got {getattr(exc, 'strerror', None) or exc}") from None
    return loads(decode(data, str(path)), suffix[1:], str(path))
