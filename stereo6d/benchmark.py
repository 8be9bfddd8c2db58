"""The benchmark: any method, built-in or external, run on the project's versioned trial suites beside
the built-in methods, and the comparison table (``stereo6d benchmark``; performance timings are
:mod:`stereo6d.bench`).

Suites
------
A suite is a versioned JSON file in ``stereo6d/suites/`` (``<name>_v<version>.json``), written by
:func:`write_suite` and never edited by hand, so that results stay comparable across releases: a
change of the draw is a new version, and the old file stays. Its format::

    {"suite": "e2", "version": 1, "description": "...", "group_key": "rotation_deg",
     "groups": ["0-30", "30-60", ...], "command": "stereo6d benchmark --write-suites",
     "cases": [{"id": "mc0000", "group": "0-30", "tags": {...}, "trial_set": {trial-set mapping}}, ...]}

Each case's ``trial_set`` is a complete one-trial set of :mod:`stereo6d.trials` (replayable alone
with ``stereo6d trials run``); its ``controller`` section gives the loop settings, and each method of
the benchmark sets its own ``gain`` and options on top. ``group`` is the column the table reports
success by (``group_key`` names it: the rotation bin of the E2 draw), one of ``groups`` (the table's
order). ``tags`` are the case's draws
(JSON values), copied into the per-trial CSV.

The study
---------
The benchmark is a study (:mod:`stereo6d.experiment`; config ``stereo6d/suites/benchmark.toml``,
entry :func:`run`): every case of every suite is one sweep trial (:func:`run_case`) that runs every
method of ``[methods]`` on the identical trial set, so ``--workers``, Ray and resuming work as for
any sweep. ``[suites.<name>]`` has ``file`` (relative to ``stereo6d/suites/``) and
``cases_per_group`` (the first that many cases of each group; 0: all). Results folder:
``summary.json`` (``metrics.suites.<suite>.methods.<name>``: the keys of :func:`method_metrics`),
``benchmark.md`` and ``benchmark.csv`` (the comparison table, :data:`TABLE_COLUMNS`),
``trials_<suite>_<method>.csv`` (one row per case: the trial-set CSV row, ``depth_excursion_m``,
``failure``, ``group`` and the case's tags).
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d import plugins, schema, se3
from stereo6d.canonical import TASKS, CanonicalTasks, canonical_trials, path_metrics
from stereo6d.diagnosis import FAILURE_CLASSES, DiagnosisSettings, classify_failure
from stereo6d.draws import ROTATION_BINS, CalibrationDraw, RotationDraw, draw_calibration, draw_trials, stereo_trial_set
from stereo6d.errors import ConfigError
from stereo6d.experiment import SWEEP, Progress, ResultsDir, named_tables
from stereo6d.plants import FreeFlyingEndEffector
from stereo6d.results import write_text
from stereo6d.scene import SCENE, eye_to_hand_scene
from stereo6d.stereo import StereoRig
from stereo6d.sweep import run_sweep
from stereo6d.trials import CSV_COLUMNS, EXTRA_COLUMNS, METHODS, build_controller, make_plant, parse_trial_set, run_trial
from stereo6d.visibility import facing_angles_deg

#: The folder of the suite files and the benchmark's config.
SUITES_DIR = Path(__file__).parent / "suites"

#: The benchmark's config.
CONFIG = SUITES_DIR / "benchmark.toml"

#: Failure classes of an unsuccessful trial, in table order: those of :mod:`stereo6d.diagnosis`
#: (:func:`failure_class`), and ``error``: an external method raised while it ran.
FAILURES = (*FAILURE_CLASSES, "error")

#: Path metrics of a run (:func:`stereo6d.canonical.path_metrics`) in the per-trial rows.
PATH_COLUMNS = ["feature_excursion_px", "path_deviation_m", "path_length_m", "path_length_ratio"]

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

#: The study's sections (checked before anything runs).
CONFIG_SCHEMA = {
    "methods": named_tables(
        schema.obj({"method": schema.METHOD, "gain": schema.number(gt=0), "options": schema.obj({}, extra=True, default={})})
    ),
    "suites": named_tables(schema.obj({"file": schema.string(), "cases_per_group": schema.integer(ge=0)})),
    # the thresholds of stereo6d.diagnosis.DiagnosisSettings
    "diagnosis": schema.obj({"command_ratio": schema.number(gt=0, lt=1), "min_residual_px": schema.number(ge=0),
                             "facing_lost_deg": schema.number(gt=0, le=180)}),
    # the method under test: its [methods] key (the table shows it first, in bold)
    "benchmark": schema.obj({"method": schema.string(default="")}),
    "rendered": schema.obj(
        {
            "enabled": schema.boolean(),
            "trials_function": schema.string(),
            "task_function": schema.string(),
            "n_trials": schema.integer(ge=0),
            "draw": schema.obj({}, extra=True),
            "calibration": schema.obj({}, extra=True),
            "methods": named_tables(schema.obj({"method": schema.METHOD, "gain": schema.number(gt=0),
                                                "options": schema.obj({}, extra=True, default={})}), min_items=0),
        },
        extra=True,
    ),
    "sweep": SWEEP,
}


# ------------------------------------------------------------------------------------------- suites
def _rounded(x: Any) -> Any:
    """JSON-able ``x`` with floats at 12 significant digits: the file's digits do not depend on the
    last bits of the machine that drew it."""
    if isinstance(x, Mapping):
        return {str(k): _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_rounded(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, (float, np.floating)):
        return float(f"{float(x):.12g}")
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


# -------------------------------------------------------------------------------------- one case
def method_trial_set(case: Mapping[str, Any], entry: Mapping[str, Any]):
    """The case's trial set for a ``[methods.<name>]`` entry: its gain and options set on the case's
    controller section."""
    d = dict(case["trial_set"])
    d["controller"] = {**d["controller"], **entry.get("options", {}), "gain": float(entry["gain"])}
    return parse_trial_set(d)


def failure_class(ts, outcome, settings: DiagnosisSettings) -> str:
    """The class of an unsuccessful trial of an eye-to-hand or eye-in-hand trial set
    (:func:`stereo6d.diagnosis.classify_failure` on the run's trace, with the marker's facing angles
    to the true cameras along its true path for eye-to-hand sets); ``""`` for a successful one."""
    trace = outcome.result.trace
    facing = None
    if ts.rig is not None:
        T_cl_ee = se3.inv(ts.T_b_cl) @ outcome.T_true
        facing = np.concatenate([facing_angles_deg(T_cl_ee, ts.points), facing_angles_deg(ts.rig.T_cr_cl @ T_cl_ee, ts.points)])
    n = len(trace.get("t", ()))
    c = classify_failure(outcome.row["status"], bool(outcome.row["success"]),
                         feature_error_px=trace.get("feature_error_px", np.zeros(0)),
                         command=trace.get("command", np.full((n, 6), np.nan)),
                         all_visible=trace.get("all_visible", np.ones(0, bool)), facing_deg=facing, settings=settings)
    return "" if c is None else c.value


def _error_row(case_id: str, exc: BaseException) -> dict:
    return {"id": case_id, "status": "error", "success": False, "failure": "error", "message": f"{type(exc).__name__}: {exc}"}


def run_case(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task: one case of one suite, every method of ``[methods]`` on the same trial set.

    Returns
    -------
    dict
        ``{"methods": {name: row}}``: the trial-set CSV row plus ``depth_excursion_m`` (largest
        camera-to-marker distance beyond the larger of the initial and final ones) [m],
        ``failure`` (:func:`failure_class`, ``""`` on success) and, for eye-to-hand sets,
        :data:`PATH_COLUMNS` (:func:`stereo6d.canonical.path_metrics` of the true path). An
        external method that raises while it runs gets the row of status and failure ``error``
        with the message."""
    suite = load_suite(config["suites"][trial["suite"]]["file"])
    case = next(c for c in suite["cases"] if c["id"] == trial["case"])
    settings = DiagnosisSettings(**config["diagnosis"])
    rows = {}
    for name, entry in config["methods"].items():
        external = entry["method"] not in METHODS
        try:
            ts = method_trial_set(case, entry)
            outcome = run_trial(ts, 0, entry["method"])
        except Exception as exc:  # the user's code: whatever it raises is that trial's outcome
            if not external:
                raise
            rows[name] = _error_row(case["id"], exc)
            continue
        row = dict(outcome.row)
        row["depth_excursion_m"] = row["max_distance_m"] - max(row["initial_distance_m"], row["final_distance_m"])
        row["failure"] = failure_class(ts, outcome, settings)
        if ts.rig is not None:
            row.update(path_metrics(outcome.T_true, ts.rig, ts.T_b_cl, ts.points, ts.trials[0].T_desired))
        rows[name] = row
    return {"methods": rows}


# -------------------------------------------------------------------------------------- metrics
def _median(values: Sequence[float]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def method_metrics(rows: Sequence[Mapping[str, Any]], groups: Sequence[str], group_key: str,
                   order: Sequence[str] | None = None) -> dict:
    """One method's metrics on one suite.

    Returns
    -------
    dict
        ``n``, ``success_rate``, ``success_rate_by_<group_key>`` (group -> rate, the groups present
        in the order of ``order``, default first seen), ``failures`` (class -> count, every class of :data:`FAILURES`),
        ``median_time_to_converge_s``, ``max_depth_excursion_m``, ``median_depth_excursion_m``,
        ``max_feature_excursion_px`` (from the principal point), ``max_path_deviation_m`` (of the
        marker centroid from the straight line) and ``median_path_length_ratio`` (path length over
        the straight line's, trials moving the centroid at least 1 mm), all over the successful
        trials (a failed run's excursion is its failure; None without any), and
        ``trials_features_left_image`` (over all).
    """
    by_group: dict[str, list[bool]] = {g: [] for g in (order or ()) if g in groups}
    for r, g in zip(rows, groups):
        by_group.setdefault(g, []).append(bool(r["success"]))
    ok = [r for r in rows if r["success"]]
    excursions = [r["depth_excursion_m"] for r in ok]

    def largest(key: str) -> float | None:
        values = [r[key] for r in ok if r.get(key) is not None and math.isfinite(r[key])]
        return float(max(values)) if values else None

    return {
        "n": len(rows),
        "success_rate": float(np.mean([bool(r["success"]) for r in rows])),
        f"success_rate_by_{group_key}": {g: float(np.mean(v)) for g, v in by_group.items()},
        "failures": {f: sum(r.get("failure") == f for r in rows) for f in FAILURES},
        "median_time_to_converge_s": _median([r.get("time_to_converge_s") for r in rows if r["success"]]),
        "max_depth_excursion_m": float(max(excursions)) if excursions else None,
        "median_depth_excursion_m": _median(excursions),
        "trials_features_left_image": int(sum(bool(r.get("features_left_image")) for r in rows)),
        "max_feature_excursion_px": largest("feature_excursion_px"),
        "max_path_deviation_m": largest("path_deviation_m"),
        "median_path_length_ratio": _median([r.get("path_length_ratio") for r in ok]),
    }


def method_kind(method: str) -> str:
    """``built-in``, ``module:function`` or ``entry point`` (:func:`stereo6d.plugins.method_kind`)."""
    return plugins.method_kind(method, METHODS)


def trials_csv_name(suite: str, method: str) -> str:
    """``trials_<suite>_<method>.csv``, the method's name with every character but letters, digits
    and ``_.+-`` as ``_`` (``pkg.mod:f`` -> ``pkg.mod_f``)."""
    return f"trials_{suite}_{re.sub(r'[^A-Za-z0-9_.+-]', '_', method)}.csv"


# -------------------------------------------------------------------------------------- tables
#: Columns of ``benchmark.csv`` before the per-group and per-failure ones: ``success_<group>`` per
#: group of the suite, then ``failures_<class>`` per :data:`FAILURES`, then the timing and excursions.
TABLE_COLUMNS = ["suite", "method", "factory", "kind", "runs", "n", "success_rate"]
TABLE_TAIL = ["median_time_to_converge_s", "max_depth_excursion_m", "median_depth_excursion_m", "max_feature_excursion_px",
              "max_path_deviation_m", "median_path_length_ratio", "trials_features_left_image"]


def table_rows(metrics: Mapping[str, Any]) -> tuple[list[dict], list[str]]:
    """The rows of ``benchmark.csv`` (one per suite and method, then the rendered subset's with its
    median final errors) and their columns."""
    rows, columns = [], list(TABLE_COLUMNS)
    for suite, s in metrics["suites"].items():
        key = f"success_rate_by_{s['group_key']}"
        for name, m in s["methods"].items():
            row = {"suite": suite, "method": name, "factory": m["factory"], "kind": m["kind"], "runs": m["runs"],
                   "n": m["n"], "success_rate": m["success_rate"]}
            for g, v in m[key].items():
                row[f"success_{g}"] = v
                if f"success_{g}" not in columns:
                    columns.append(f"success_{g}")
            row.update({f"failures_{f}": m["failures"][f] for f in FAILURES})
            row.update({k: m[k] for k in TABLE_TAIL})
            rows.append(row)
    columns += [f"failures_{f}" for f in FAILURES] + TABLE_TAIL
    if "rendered" in metrics:
        for name, m in metrics["rendered"]["methods"].items():
            row = {"suite": "rendered", "method": name, "factory": m["factory"], "kind": m["kind"], "runs": "per trial",
                   "n": m["n"], "success_rate": m["success_rate"],
                   **{f"success_{g}": v for g, v in m["success_rate_by_rotation_deg"].items()},
                   "median_final_position_error_m": m["median_final_position_error_m"],
                   "median_final_rotation_error_deg": m["median_final_rotation_error_deg"]}
            columns += [c for c in row if c not in columns]
            rows.append(row)
    return rows, columns


def _cell(x: Any, fmt: str) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def markdown_table(metrics: Mapping[str, Any], highlight: str | None = None) -> str:
    """The comparison as Markdown: one table per suite, one row per method (``highlight`` in bold),
    success overall and by group, failure counts, median time to converge, depth excursions."""
    out = []
    for suite, s in metrics["suites"].items():
        key = f"success_rate_by_{s['group_key']}"
        groups = list(next(iter(s["methods"].values()))[key])
        out.append(f"### {suite} (v{s['version']}, {s['n_cases']} cases)\n")
        out.append(f"{s['description']}\n")
        head = ["method", "kind", "runs", "success"] + [f"{s['group_key']} {g}" for g in groups] + list(FAILURES)
        # over the successful trials
        head += ["median t_conv [s]", "max depth exc. [mm]", "max feature exc. [px]", "max path dev. [mm]", "median path ratio"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for name, m in s["methods"].items():
            label = f"**{name}**" if name == highlight else name
            cells = [label, m["kind"], m["runs"], _cell(m["success_rate"], ".0%")]
            cells += [_cell(m[key].get(g), ".0%") for g in groups]
            cells += [str(m["failures"][f]) for f in FAILURES]
            mm = {k: None if m[k] is None else 1e3 * m[k] for k in ("max_depth_excursion_m", "max_path_deviation_m")}
            cells += [_cell(m["median_time_to_converge_s"], ".2f"), _cell(mm["max_depth_excursion_m"], ".1f"),
                      _cell(m["max_feature_excursion_px"], ".0f"), _cell(mm["max_path_deviation_m"], ".1f"),
                      _cell(m["median_path_length_ratio"], ".2f")]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    out.append("Success: final true pose within the trial set's tolerance of the goal (stereo6d.trials.SUCCESS_TOLERANCE). "
               "Failure classes: stereo6d.diagnosis (`error`: the method raised). Times, excursions and path ratios: "
               "over the successful trials (feature excursion from the principal point, path deviation of the marker "
               "centroid from the straight line, path length over the straight line's). `runs`: per trial (each trial "
               "through the single-trial runner).")
    return "\n".join(out) + "\n"


# -------------------------------------------------------------------------------------- rendered
def _e2_config(config: Mapping, methods: Mapping[str, Mapping]) -> dict:
    """The part of an E2 config E2's rendered functions read, from ``[rendered]``."""
    r = config["rendered"]
    rendered = {k: v for k, v in r.items() if k not in ("enabled", "trials_function", "task_function", "draw", "calibration")}
    return {"trials": dict(r["draw"]), "calibration": dict(r["calibration"]), "rendered": {**rendered, "methods": dict(methods)}}


def rendered_methods(config: Mapping) -> dict:
    """The methods of the rendered subset: the method under test (its ``[methods]`` entry, at
    velocity level), then ``rendered.methods``."""
    mine = config["benchmark"]["method"]
    others = dict(config["rendered"]["methods"])
    return ({mine: config["methods"][mine]} if mine and mine not in others else {}) | others


def run_rendered_case(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task of the rendered subset: one of E2's rendered trials, every method of
    :func:`rendered_methods` through E2's ``rendered.task_function`` (one method at a time, so that an
    external method that raises gets an ``error`` row and the others still run)."""
    from stereo6d.experiment import resolve

    task = resolve(config["rendered"]["task_function"], "rendered.task_function")
    rows = {}
    for name, entry in rendered_methods(config).items():
        try:
            rows.update(task(_e2_config(config, {name: entry}), trial, rng)["methods"])
        except Exception as exc:  # the user's code: whatever it raises is that trial's outcome
            if entry["method"] in METHODS:
                raise
            rows[name] = _error_row(trial["id"], exc)
    return {"methods": rows}


def rendered_metrics(rows: Sequence[Mapping[str, Any]], trials: Sequence[Mapping[str, Any]]) -> dict:
    """One method's metrics on the rendered subset: ``n``, ``success_rate``,
    ``success_rate_by_rotation_deg`` (the bins present), ``median_final_position_error_m``,
    ``median_final_rotation_error_deg`` (over all its trials), ``statuses`` (status -> count)."""
    by_bin: dict[str, list[bool]] = {b: [] for b in ROTATION_BINS if any(t["rotation_bin"] == b for t in trials)}
    for r, t in zip(rows, trials):
        by_bin[t["rotation_bin"]].append(bool(r["success"]))
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        "n": len(rows),
        "success_rate": float(np.mean([bool(r["success"]) for r in rows])) if rows else None,
        "success_rate_by_rotation_deg": {b: float(np.mean(v)) for b, v in by_bin.items()},
        "median_final_position_error_m": _median([r.get("final_position_error_m") for r in rows]),
        "median_final_rotation_error_deg": _median([r.get("final_rotation_error_deg") for r in rows]),
        "statuses": statuses,
    }


def _rendered(config: Mapping, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    from stereo6d.experiment import resolve

    methods = rendered_methods(config)
    trials = resolve(config["rendered"]["trials_function"], "rendered.trials_function")(_e2_config(config, methods), rng)
    records = run_sweep(config, out, trials=trials, task="stereo6d.benchmark:run_rendered_case", progress=progress,
                        subdir="rendered")
    ordered = [r["trial"] for r in records]
    result = {"n_trials": len(records), "methods": {}}
    for name, entry in methods.items():
        rows = [{"rotation_bin": t["rotation_bin"], "angle_deg": t["angle_deg"], **r["result"]["methods"][name]}
                for r, t in zip(records, ordered)]
        out.write_csv(trials_csv_name("rendered", name), rows, ["id", "rotation_bin", "angle_deg", "status", "success",
                      "final_position_error_m", "final_rotation_error_deg", "final_feature_error_px", "message"])
        result["methods"][name] = {"factory": entry["method"], "kind": method_kind(entry["method"]),
                                   "level": "joint torque" if entry["method"] == "6d-smc" else "velocity (EE twist)",
                                   **rendered_metrics(rows, ordered)}
    return result


def rendered_table(r: Mapping[str, Any], highlight: str | None = None) -> str:
    """The rendered subset as Markdown: one row per method."""
    bins_present = list(next(iter(r["methods"].values()))["success_rate_by_rotation_deg"]) if r["methods"] else []
    head = ["method", "kind", "level", "success"] + [f"rotation_deg {b}" for b in bins_present]
    head += ["median final position error [mm]", "median final rotation error [deg]", "statuses"]
    out = [f"### rendered (E2's subset on the PyBullet xArm6, {r['n_trials']} trials)\n",
           "Rendered images and detection; success: the final ground-truth error within rendered.success_position_m "
           "and rendered.success_rotation_deg. Runs per trial.\n",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in r["methods"].items():
        p = m["median_final_position_error_m"]
        cells = [f"**{name}**" if name == highlight else name, m["kind"], m["level"], _cell(m["success_rate"], ".0%")]
        cells += [_cell(m["success_rate_by_rotation_deg"].get(b), ".0%") for b in bins_present]
        cells += [_cell(None if p is None else 1e3 * p, ".2f"), _cell(m["median_final_rotation_error_deg"], ".2f"),
                  ", ".join(f"{k} {v}" for k, v in m["statuses"].items())]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n\n"


# ------------------------------------------------------------------------------------------ study
def validate_config(config: Mapping) -> None:
    """Checks across sections before anything runs: every suite file loads, and every method builds
    its controller on the first case of every suite (a factory that refuses a suite's setup, or
    raises, is reported here by name instead of as a table of errors)."""
    for name, s in config["suites"].items():
        try:
            suite = load_suite(s["file"])
        except ConfigError as exc:
            raise ConfigError(f"suites.{name}.file: {exc}") from None
        case = suite["cases"][0]
        for mname, entry in config["methods"].items():
            ts = method_trial_set(case, entry)
            plant = make_plant(ts, ts.trials[0])
            try:
                build_controller(entry["method"], ts, ts.trials[0], plant, {**ts.controller.options})
            except ConfigError as exc:
                raise ConfigError(f"methods.{mname} on suite {name!r} (case {case['id']}): {exc}") from None


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """The benchmark study (module docstring); returns the metrics and the headline."""
    selected = {name: selected_cases(load_suite(s["file"]), int(s["cases_per_group"])) for name, s in config["suites"].items()}
    trials = [{"id": f"{name}.{c['id']}", "suite": name, "case": c["id"]} for name, cases in selected.items() for c in cases]
    records = {r["id"]: r for r in run_sweep(config, out, trials=trials, progress=progress)}
    metrics: dict[str, Any] = {"suites": {}}
    for name, cases in selected.items():
        suite = load_suite(config["suites"][name]["file"])
        groups = [c["group"] for c in cases]
        methods = {}
        for mname, entry in config["methods"].items():
            rows = [{**c["tags"], "group": c["group"], **records[f"{name}.{c['id']}"]["result"]["methods"][mname]} for c in cases]
            out.write_csv(trials_csv_name(name, mname), rows,
                          CSV_COLUMNS + EXTRA_COLUMNS + ["depth_excursion_m", "failure", *PATH_COLUMNS, "group", *cases[0]["tags"]])
            methods[mname] = {"factory": entry["method"], "kind": method_kind(entry["method"]), "runs": "per trial",
                              **method_metrics(rows, groups, suite["group_key"], suite["groups"])}
        metrics["suites"][name] = {"version": suite["version"], "file": config["suites"][name]["file"],
                                   "description": suite["description"], "group_key": suite["group_key"],
                                   "n_cases": len(cases), "methods": methods}
    if config["rendered"]["enabled"] and int(config["rendered"]["n_trials"]) > 0:
        metrics["rendered"] = _rendered(config, out, rng, progress)
    out.metrics.update(metrics)
    rows, columns = table_rows(metrics)
    out.write_csv("benchmark.csv", rows, columns)
    mine = config["benchmark"]["method"]
    out.write_text("benchmark.md", markdown_table(metrics, mine) + (rendered_table(metrics["rendered"], mine) if "rendered" in metrics else ""))
    headline = [f"suites.{s}.methods.{m}.success_rate" for s, v in metrics["suites"].items() for m in v["methods"]]
    return {"metrics": out.metrics, "headline": headline}


def catalogue() -> dict:
    """What the benchmark can run: ``methods`` (every name a method may take: the built-in ones and
    the installed entry points, name -> ``{"kind", "factory"}``) and ``suites`` (the config's
    ``[suites]``, name -> ``{"file", "version", "n_cases", "groups"}``)."""
    from stereo6d.experiment import load_config

    methods = {name: {"kind": "built-in", "factory": target} for name, target in METHODS.items()}
    methods.update({name: {"kind": "entry point", "factory": target}
                    for name, target in plugins.installed_methods().items() if name not in METHODS})
    suites = {}
    for name, s in load_config(CONFIG)["suites"].items():
        suite = load_suite(s["file"])
        suites[name] = {"file": s["file"], "version": suite["version"], "n_cases": len(suite["cases"]), "groups": suite["groups"]}
    return {"methods": methods, "suites": suites}


def benchmark_config(method: str, *, gain: float | None = None, options: Mapping[str, Any] | None = None,
                     baselines: Sequence[str] | None = None, suites: Sequence[str] | None = None, rendered: bool = False,
                     quick: bool = False, overrides: Sequence[Mapping] = ()) -> dict:
    """The resolved benchmark config for the method under test (what ``stereo6d benchmark`` runs).

    Parameters
    ----------
    method : str
        A built-in name, ``package.module:function`` or an installed entry point's name; its
        ``[methods]`` key is the name itself, first in the table. A key of the built-in table
        (``ibvs-est``) with neither ``gain`` nor ``options`` given runs as the table has it.
    gain : float, optional
        The method's ``controller.gain``; default 3 (1/s: the built-in velocity laws' gain at the
        suites' dt = 10 ms).
    options : mapping, optional
        The method's options.
    baselines : sequence of str, optional
        The built-in ``[methods]`` keys to compare with (on the rendered subset: those of
        ``rendered.methods``); default all.
    suites : sequence of str, optional
        ``[suites]`` keys to run, or paths of suite files (``*.json``: every case, named by the
        file's stem); default every ``[suites]`` entry.
    rendered : bool
        Also E2's rendered subset on the PyBullet arm (``[rendered]``).
    quick : bool
        The config's ``[quick]`` overrides.
    overrides : sequence of mapping
        Further nested overrides (``stereo6d.experiment.parse_assignment``).

    Raises
    ------
    ConfigError
        A baseline that is not a key of the built-in table, a suite that is neither a ``[suites]``
        key nor a ``.json`` file.
    """
    from stereo6d.experiment import load_config

    config = load_config(CONFIG, quick=quick, overrides=list(overrides))
    table = config["methods"]
    unknown = [b for b in (baselines or ()) if b not in table]
    if unknown:
        raise ConfigError(f"baselines: expected keys of the built-in table {sorted(table)}, found {unknown}")
    kept = {k: v for k, v in table.items() if baselines is None or k in baselines}
    if baselines is not None:
        config["rendered"]["methods"] = {k: v for k, v in config["rendered"]["methods"].items() if k in baselines}
    entry = table[method] if method in table and options is None and gain is None else \
        {"method": method, "gain": 3.0 if gain is None else gain, "options": dict(options or {})}
    config["methods"] = {method: entry, **{k: v for k, v in kept.items() if k != method}}
    config["benchmark"]["method"] = method
    config["rendered"]["enabled"] = config["rendered"]["enabled"] or rendered
    if suites is not None:
        chosen = {}
        for name in suites:
            if name in config["suites"]:
                chosen[name] = config["suites"][name]
            elif name.endswith(".json"):
                chosen[Path(name).stem] = {"file": str(Path(name).resolve()), "cases_per_group": 0}
            else:
                raise ConfigError(f"suites: expected keys of [suites] {sorted(config['suites'])} or .json suite files, found {name!r}")
        config["suites"] = chosen
    return config
