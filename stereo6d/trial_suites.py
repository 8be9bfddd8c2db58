"""The versioned trial suites of the benchmark (:mod:`stereo6d.benchmark`): their file format, and the
recipes and generators that write them.

A suite is a JSON file in ``stereo6d/suites/`` (``<name>_v<version>.json``), written by
:func:`write_suites` from its recipe (``<name>_v<version>.toml``: the generator, its seed and its
parameters, :data:`RECIPE`) and never edited by hand, so that results stay comparable across
releases: a change of the draw is a new version, and the old file stays. Its format
(:data:`SUITE`)::

    {"suite": "e2", "version": 1, "description": "...", "group_key": "rotation_deg",
     "groups": ["0-30", "30-60", ...], "command": "stereo6d benchmark --write-suites",
     "cases": [{"id": "mc0000", "group": "0-30", "tags": {...}, "trial_set": {trial-set mapping}}, ...]}

Each case's ``trial_set`` is a complete one-trial set of :mod:`stereo6d.trials` (replayable alone
with ``stereo6d trials run``); its ``controller`` section gives the loop settings, and each method of
the benchmark sets its own ``gain`` and options on top. ``group`` is the column the table reports
success by (``group_key`` names it: the rotation bin of the E2 draw), one of ``groups`` (the table's
order). ``tags`` are the case's draws (JSON values), copied into the per-trial CSV. The text of a
file is a function of its content (:func:`suite_text`: floats at 12 significant digits, one case per
line).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d import schema, se3
from stereo6d.canonical import TASKS, CanonicalTasks, canonical_trials
from stereo6d.draws import ROTATION_BINS, CalibrationDraw, RotationDraw, draw_calibration, draw_trials, stereo_trial_set
from stereo6d.errors import ConfigError
from stereo6d.plants import FreeFlyingEndEffector
from stereo6d.results import write_text
from stereo6d.scene import SCENE, eye_to_hand_scene
from stereo6d.stereo import StereoRig
from stereo6d.trials import parse_trial_set

#: The folder of the suite files, their recipes and the benchmark's config.
SUITES_DIR = Path(__file__).parent / "suites"

#: A suite file (module docstring).
SUITE = schema.obj(
    {
        "suite": schema.string(),
        "version": schema.integer(ge=1),
        "description": schema.string(),
        "group_key": schema.string(),
        "groups": schema.list_of(schema.string(), min_items=1),
        "command": schema.string(),
        "cases": schema.list_of(
            schema.obj({"id": schema.string(), "group": schema.string(), "tags": schema.obj({}, extra=True),
                        "trial_set": schema.obj({}, extra=True)}),
            min_items=1,
        ),
    }
)


def _rounded(x: Any) -> Any:
    """JSON-able ``x`` with floats on 12 decimal places and at most 12 significant digits: the
    file's digits do not depend on the last bits of the machine that drew it (an entry that is 0
    up to rounding, 5e-17 on one machine and 6e-17 on another, is 0)."""
    if isinstance(x, Mapping):
        return {str(k): _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_rounded(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, (float, np.floating)):
        return float(f"{round(float(x), 12):.12g}") + 0.0  # + 0.0: no negative zero
    if isinstance(x, np.integer):
        return int(x)
    return x


def suite_text(suite: Mapping[str, Any]) -> str:
    """A suite as the text of its file: the header keys, then one case per line (stable diffs)."""
    suite = _rounded(suite)
    header = {k: v for k, v in suite.items() if k != "cases"}
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in header.items()]
    cases = ",\n".join("    " + json.dumps(c, separators=(",", ":")) for c in suite["cases"])
    return "{\n" + "\n".join(lines) + '\n  "cases": [\n' + cases + "\n  ]\n}\n"


def write_suite(path: str | Path, suite: Mapping[str, Any]) -> None:
    """Write a suite file atomically (validated first: a suite that would not load is not written)."""
    text = suite_text(suite)
    check_suite(json.loads(text), str(path))
    write_text(Path(path), text)


def check_suite(data: Any, where: str) -> dict:
    """Validate a suite mapping (:data:`SUITE`, unique case ids, every case a valid one-trial set);
    raises :class:`ConfigError` naming ``where`` and the key."""
    suite = schema.validate(data, SUITE, where)
    unknown = sorted({c["group"] for c in suite["cases"]} - set(suite["groups"]))
    if unknown:
        raise ConfigError(f"{where}.cases: expected groups of {suite['groups']}, found {unknown}")
    ids = [c["id"] for c in suite["cases"]]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{where}.cases: expected unique ids, found duplicates {sorted({i for i in ids if ids.count(i) > 1})}")
    for i, case in enumerate(suite["cases"]):
        try:
            ts = parse_trial_set(case["trial_set"])
        except ConfigError as exc:
            raise ConfigError(f"{where}.cases[{i}].trial_set.{exc}") from None
        if len(ts.trials) != 1:
            raise ConfigError(f"{where}.cases[{i}].trial_set.trials: expected one trial, found {len(ts.trials)}")
    return suite


@functools.lru_cache(maxsize=8)
def _load_suite(path: str) -> dict:
    return check_suite(schema.load_file(path), Path(path).name)


def load_suite(file: str | Path) -> dict:
    """A suite file (a name relative to :data:`SUITES_DIR`, or a path), validated; cached per
    process (the files are versioned, never changed in place)."""
    path = Path(file) if Path(file).is_absolute() else SUITES_DIR / file
    if not path.exists():
        raise ConfigError(f"suite file: expected {path} to exist, found no such file")
    return _load_suite(str(path))


def selected_cases(suite: Mapping[str, Any], cases_per_group: int) -> list[dict]:
    """The first ``cases_per_group`` cases of each group (all with 0), in file order."""
    seen: dict[str, int] = {}
    out = []
    for case in suite["cases"]:
        seen[case["group"]] = seen.get(case["group"], 0) + 1
        if cases_per_group == 0 or seen[case["group"]] <= cases_per_group:
            out.append(case)
    return out


def bins(edges: Sequence[float]) -> list[str]:
    """Group labels ``"lo-hi"`` of consecutive bin edges (``[0, 30, 60]`` -> ``["0-30", "30-60"]``)."""
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:])]


#: A suite recipe (``stereo6d/suites/<name>_v<version>.toml``): what :func:`write_suites` draws the
#: suite file from; the generator's own tables are checked by the generator.
RECIPE = schema.obj(
    {
        "suite": schema.string(),
        "version": schema.integer(ge=1),
        "description": schema.string(),
        "generator": schema.string(),
        "seed": schema.integer(ge=0),
    },
    extra=True,
)

def _unit(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


#: ``[draw]`` of the rig-error grid (:func:`rig_error_suite`).
RIG_ERROR_DRAW = schema.obj(
    {
        "rig_rotation_error_deg": schema.list_of(schema.number(ge=0, le=180), min_items=2),
        "cases_per_group": schema.integer(gt=0),
        "start_rotation_deg": schema.number(ge=0, le=90),
        "start_translation_m": schema.number(ge=0),
        "max_attempts": schema.integer(gt=0),
    }
)


def rig_error_suite(recipe: Mapping[str, Any], rng: np.random.Generator) -> dict:
    """The robustness grid: the rig's orientation assumed wrong, by an angle in each bin of
    ``draw.rig_rotation_error_deg``, on the ideal eye-to-hand plant of ``[scene]``.

    Case ``k`` of a bin: the start is the goal turned by ``draw.start_rotation_deg`` about a uniform
    random axis through the marker centroid and moved by ``draw.start_translation_m`` in a uniform
    random direction (redrawn until every point is in both images); the controller's rig is the
    true one (intrinsics, baseline) with the left camera's assumed orientation ``R_b_cl R_err``,
    ``R_err`` about a uniform random axis by an angle uniform in the bin. The theory of the 6D law
    (method.md) needs the assumed orientation within 90 deg of the true one; the grid runs past it.
    Tags: ``rig_rotation_error_deg``, ``start_rotation_deg``.

    Parameters
    ----------
    recipe : mapping
        ``[scene]`` (:data:`stereo6d.scene.SCENE`), ``[controller]`` (a trial set's, :data:`stereo6d.schema.TRIAL_CONTROLLER`),
        ``[draw]`` (:data:`RIG_ERROR_DRAW`) and the header keys of :data:`RECIPE`.
    rng : numpy.random.Generator
    """
    sc, true_rig, controller = _scene_rig(recipe)
    draw = schema.validate(recipe.get("draw"), RIG_ERROR_DRAW, "draw")
    edges = draw["rig_rotation_error_deg"]
    if any(b <= a for a, b in zip(edges[:-1], edges[1:])):
        raise ConfigError(f"draw.rig_rotation_error_deg: expected increasing bin edges, found {edges}")
    T_b_cl, P_ee, T_goal = sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"]
    rig = {"left": true_rig.left.to_dict(), "right": true_rig.right.to_dict(), "T_b_cl": T_b_cl.tolist(),
           "T_cl_cr": true_rig.T_cl_cr.tolist()}
    probe = FreeFlyingEndEffector(true_rig, T_b_cl, P_ee, T_goal)
    c_b = se3.transform_points(T_goal, P_ee.mean(axis=0)[None])[0]
    cases = []
    for group, lo, hi in zip(bins(edges), edges[:-1], edges[1:]):
        for k in range(draw["cases_per_group"]):
            for _ in range(draw["max_attempts"]):
                R = se3.exp_so3(math.radians(draw["start_rotation_deg"]) * _unit(rng))
                T_initial = se3.make_T(R, c_b - R @ c_b + draw["start_translation_m"] * _unit(rng)) @ T_goal
                if probe.features_at(T_initial).all_visible:
                    break
            else:
                raise ConfigError(f"draw: no start pose in view in {draw['max_attempts']} draws")
            error_deg = float(rng.uniform(lo, hi))
            R_err = se3.exp_so3(math.radians(error_deg) * _unit(rng))
            nominal = {**rig, "T_b_cl": se3.make_T(T_b_cl[:3, :3] @ R_err, T_b_cl[:3, 3]).tolist()}
            case_id = f"rig{group.replace('-', '_')}_{k:02d}"
            cases.append({"id": case_id, "group": group,
                          "tags": {"rig_rotation_error_deg": error_deg, "start_rotation_deg": float(draw["start_rotation_deg"])},
                          "trial_set": {"setup": "eye_to_hand_stereo", "rig": rig, "nominal_rig": nominal,
                                        "marker_points": P_ee.tolist(), "controller": controller,
                                        "trials": [{"id": case_id, "T_b_ee_initial": T_initial.tolist(),
                                                    "T_b_ee_desired": T_goal.tolist()}]}})
    return _suite(recipe, "rig_rotation_error_deg", bins(edges), cases)


def _scene_rig(recipe: Mapping[str, Any]) -> tuple[dict, StereoRig, dict]:
    sc = eye_to_hand_scene(schema.validate(recipe.get("scene"), SCENE, "scene"))
    controller = schema.validate(recipe.get("controller"), schema.TRIAL_CONTROLLER, "controller")
    return sc, sc["rig"], controller


def _suite(recipe: Mapping[str, Any], group_key: str, groups: Sequence[str], cases: list[dict]) -> dict:
    present = {c["group"] for c in cases}
    return {"suite": recipe["suite"], "version": recipe["version"], "description": recipe["description"],
            "group_key": group_key, "groups": [g for g in groups if g in present], "command": WRITE_COMMAND, "cases": cases}


def e2_suite(recipe: Mapping[str, Any], rng: np.random.Generator) -> dict:
    """E2's Monte Carlo as a suite: the general-rotation draw (:func:`stereo6d.draws.draw_trials`,
    ``[trials]``: :class:`~stereo6d.draws.RotationDraw`), then one nominal rig per trial
    (:func:`stereo6d.draws.draw_calibration` at the trial's goal, ``[calibration]``:
    :class:`~stereo6d.draws.CalibrationDraw`), in ``[scene]`` (:data:`stereo6d.scene.SCENE`) with the
    ``[controller]`` loop. Groups: the rotation bins (``rotation_bin``); tags: ``kind``
    (``general``/``half_turn``), ``angle_deg``, ``translation_m``, ``rig_rotation_error_deg``,
    ``margin``."""
    sc, rig, controller = _scene_rig(recipe)
    draw = RotationDraw.from_config(recipe.get("trials", {}))
    cal = CalibrationDraw.from_config(recipe.get("calibration", {}))
    trials = draw_trials(draw, rig, sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"], rng)
    cases = []
    for t in trials:
        nominal = draw_calibration(cal, rig, sc["T_b_cl"], sc["P_ee"], np.asarray(t["T_b_ee_desired"]), rng)
        tags = {"kind": t["kind"], "angle_deg": t["angle_deg"], "translation_m": t["translation_m"],
                "rig_rotation_error_deg": nominal["rig_rotation_error_deg"], "margin": nominal["margin"]}
        cases.append({"id": t["id"], "group": t["rotation_bin"], "tags": tags,
                      "trial_set": stereo_trial_set(rig, sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"], t, controller, nominal)})
    return _suite(recipe, "rotation_deg", ROTATION_BINS, cases)


def canonical_suite(recipe: Mapping[str, Any], rng: np.random.Generator) -> dict:
    """The canonical performance tasks as a suite (:func:`stereo6d.canonical.canonical_trials`,
    ``[canonical]``: :class:`~stereo6d.canonical.CanonicalTasks`) in ``[scene]`` with the exact rig
    (Gans, Hutchinson & Corke compare the laws themselves, calibrated). Groups: the task; tags:
    ``task``, ``value`` (deg or m). ``rng`` is unused (the tasks are fixed)."""
    sc, rig, controller = _scene_rig(recipe)
    tasks = CanonicalTasks.from_config(recipe.get("canonical", {}))
    cases = [{"id": t["id"], "group": t["task"], "tags": {"task": t["task"], "value": t["value"]},
              "trial_set": stereo_trial_set(rig, sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"], t, controller)}
             for t in canonical_trials(tasks, rig, sc["T_b_cl"], sc["P_ee"], sc["T_b_goal"])]
    return _suite(recipe, "task", TASKS, cases)


#: The command that writes every suite file from its recipe.
WRITE_COMMAND = "stereo6d benchmark --write-suites"


def generate_suite(recipe_path: str | Path) -> dict:
    """The suite of a recipe file (:data:`RECIPE`): its ``generator`` (``"module:function"``,
    ``(recipe, rng) -> suite``) with ``numpy.random.default_rng(seed)``."""
    from stereo6d.experiment import resolve

    recipe = schema.validate(schema.load_file(recipe_path), RECIPE, Path(recipe_path).name)
    suite = resolve(recipe["generator"], "generator")(recipe, np.random.default_rng(recipe["seed"]))
    return suite


def write_suites(out_dir: str | Path = SUITES_DIR) -> list[Path]:
    """Write the suite file of every recipe in :data:`SUITES_DIR` (``<name>_v<version>.toml`` ->
    ``<out_dir>/<name>_v<version>.json``); returns the files written."""
    written = []
    for recipe in sorted(SUITES_DIR.glob("*_v*.toml")):
        suite = generate_suite(recipe)
        if f"{suite['suite']}_v{suite['version']}" != recipe.stem:
            raise ConfigError(f"{recipe.name}: expected suite and version to match the file name, found "
                              f"{suite['suite']!r} version {suite['version']}")
        path = Path(out_dir) / f"{recipe.stem}.json"
        write_suite(path, suite)
        written.append(path)
    return written
