"""The benchmark: any method, built-in or external, run on the project's versioned trial suites
(:mod:`stereo6d.trial_suites`) beside the built-in methods, and the comparison table
(``stereo6d benchmark``; performance timings are :mod:`stereo6d.bench`).

The study
---------
The benchmark is a study (:mod:`stereo6d.experiment`; config ``stereo6d/suites/benchmark.toml``,
entry :func:`run`): every case of every suite is one sweep trial that runs every method of
``[methods]`` on the identical trial set, so ``--workers``, Ray and resuming work as for any sweep;
the sweep's batch task (:func:`run_cases`) takes ``sweep.batch_size`` cases at a time, and a method
with a batched law (:func:`stereo6d.trials.is_batched`) steps them together
(:func:`stereo6d.trials.run_trials_batched`) while the others, external methods among them, run
them one by one (the table's ``runs`` column). ``[suites.<name>]`` has ``file`` (relative to ``stereo6d/suites/``) and
``cases_per_group`` (the first that many cases of each group; 0: all). Results folder:
``summary.json`` (``metrics.suites.<suite>.methods.<name>``: the keys of :func:`method_metrics`),
``benchmark.md`` and ``benchmark.csv`` (the comparison table, :data:`TABLE_COLUMNS`),
``trials_<suite>_<method>.csv`` (one row per case: the trial-set CSV row, ``depth_excursion_m``,
``failure``, the path metrics, ``group`` and the case's tags). With ``rendered.enabled``
(``--rendered``) E2's rendered subset on the PyBullet arm runs as well, through E2's own functions
named in ``[rendered]`` (:func:`run_rendered_case`): ``metrics.rendered`` and
``trials_rendered_<method>.csv``.
"""

from __future__ import annotations

import math
import re
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d import plugins, schema, se3
from stereo6d.canonical import path_metrics
from stereo6d.diagnosis import FAILURE_CLASSES, DiagnosisSettings, classify_failure
from stereo6d.draws import ROTATION_BINS
from stereo6d.errors import ConfigError, MethodError, Stereo6dError
from stereo6d.experiment import SWEEP, Progress, ResultsDir, named_tables
from stereo6d.sweep import run_sweep
from stereo6d.trial_suites import SUITES_DIR, load_suite, selected_cases
from stereo6d.trials import (
    CSV_COLUMNS,
    EXTRA_COLUMNS,
    METHODS,
    build_controller,
    check_options,
    is_batched,
    make_plant,
    method_failures,
    parse_trial_set,
    run_trial,
    run_trials_batched,
)
from stereo6d.visibility import facing_angles_deg

#: The benchmark's config.
CONFIG = SUITES_DIR / "benchmark.toml"

#: Failure classes of an unsuccessful trial, in table order: those of :mod:`stereo6d.diagnosis`
#: (:func:`failure_class`), and ``error``: an external method's factory or step raised, or it broke
#: the controller contract, on that case (the run then fails naming the cases, :func:`failed_cases_error`).
FAILURES = (*FAILURE_CLASSES, "error")

#: Path metrics of a run (:func:`stereo6d.canonical.path_metrics`) in the per-trial rows.
PATH_COLUMNS = ["feature_excursion_px", "path_deviation_m", "path_length_m", "path_length_ratio"]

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
    # identity: [methods] key -> plugins.method_identity, part of the finished cases' key (:func:`identities`)
    "benchmark": schema.obj({"method": schema.string(default=""), "identity": schema.obj({}, extra=True, default={})}),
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
    """The row of a case on which an external method failed (:class:`~stereo6d.errors.MethodError`
    or a refusal of its factory): its message, and the traceback text for ``--debug``."""
    return {"id": case_id, "status": "error", "success": False, "failure": "error", "message": str(exc),
            "traceback": "".join(traceback.format_exception(exc))}


def _row(ts, outcome, settings: DiagnosisSettings) -> dict:
    """A trial's row: the trial-set CSV row, ``depth_excursion_m``, ``failure`` and the path metrics."""
    row = dict(outcome.row)
    row["depth_excursion_m"] = row["max_distance_m"] - max(row["initial_distance_m"], row["final_distance_m"])
    row["failure"] = failure_class(ts, outcome, settings)
    if ts.rig is not None:
        row.update(path_metrics(outcome.T_true, ts.rig, ts.T_b_cl, ts.points, ts.trials[0].T_desired))
    return row


def runs(case: Mapping[str, Any], entry: Mapping[str, Any]) -> str:
    """How a ``[methods]`` entry runs a suite whose first case is ``case``: ``"batched"`` (its
    trials stepped together, :func:`stereo6d.trials.run_trials_batched`) or ``"per trial"``."""
    return "batched" if is_batched(method_trial_set(case, entry), entry["method"]) else "per trial"


def _method_rows(cases: Sequence[Mapping[str, Any]], entry: Mapping[str, Any], settings: DiagnosisSettings) -> list[dict]:
    sets = [method_trial_set(c, entry) for c in cases]
    if is_batched(sets[0], entry["method"]):
        outcomes = run_trials_batched([(ts, 0) for ts in sets], entry["method"], traces=True)
        return [_row(ts, o, settings) for ts, o in zip(sets, outcomes)]
    rows = []
    for case, ts in zip(cases, sets):
        try:
            rows.append(_row(ts, run_trial(ts, 0, entry["method"]), settings))
        except Stereo6dError as exc:  # the user's code failed on this case (run_trial names it)
            if entry["method"] in METHODS:
                raise
            rows.append(_error_row(case["id"], exc))
    return rows


def failed_cases_error(metrics_rows: Mapping[str, Sequence[Mapping[str, Any]]]) -> MethodError | None:
    """One error for every case on which an external method failed (the ``error`` rows of
    ``metrics_rows``: ``"<suite>/<method>"`` -> rows), or None: the methods, how many cases each,
    the first few case ids and the first message; ``detail`` is that case's traceback text."""
    failed = {key: [r for r in rows if r.get("failure") == "error"] for key, rows in metrics_rows.items()}
    failed = {key: rows for key, rows in failed.items() if rows}
    if not failed:
        return None
    parts = []
    for key, rows in failed.items():
        suite, method = key.split("/", 1)
        ids = ", ".join(f"{suite}.{r['id']}" for r in rows[:5]) + (", ..." if len(rows) > 5 else "")
        parts.append(f"method {method!r} on {len(rows)} of {len(metrics_rows[key])} cases of {suite} ({ids})")
    first = next(iter(failed.values()))[0]
    error = MethodError(f"{'; '.join(parts)} failed; the first: {first['message']}")
    error.detail = first.get("traceback")
    return error


def run_cases(config: Mapping, trials: Sequence[Mapping], rngs: Sequence[np.random.Generator]) -> list[dict]:
    """The sweep's batch task: a chunk of cases, every method of ``[methods]`` on the same trial
    sets; a method with a batched law steps the chunk's cases of one suite together
    (:func:`stereo6d.trials.run_trials_batched`, the rows of the single-trial runner), the others run
    them one by one.

    Returns
    -------
    list of dict
        Per case ``{"methods": {name: row}}``: the trial-set CSV row plus ``depth_excursion_m``
        (largest camera-to-marker distance beyond the larger of the initial and final ones) [m],
        ``failure`` (:func:`failure_class`, ``""`` on success) and, for eye-to-hand sets,
        :data:`PATH_COLUMNS` (:func:`stereo6d.canonical.path_metrics` of the true path). An
        external method that raises while it runs gets the row of status and failure ``error``
        with the message."""
    settings = DiagnosisSettings(**config["diagnosis"])
    results: list[dict] = [{"methods": {}} for _ in trials]
    by_suite: dict[str, list[int]] = {}
    for k, t in enumerate(trials):
        by_suite.setdefault(t["suite"], []).append(k)
    for suite_name, indices in by_suite.items():
        by_id = {c["id"]: c for c in load_suite(config["suites"][suite_name]["file"])["cases"]}
        cases = [by_id[trials[k]["case"]] for k in indices]
        for name, entry in config["methods"].items():
            for k, row in zip(indices, _method_rows(cases, entry, settings)):
                results[k]["methods"][name] = row
    return results


def run_case(config: Mapping, trial: Mapping, rng: np.random.Generator) -> dict:
    """The sweep task of one case (:func:`run_cases` of one)."""
    return run_cases(config, [trial], [rng])[0]


# -------------------------------------------------------------------------------------- metrics
def _median(values: Sequence[float]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def path_summary(ok: Sequence[Mapping[str, Any]]) -> dict:
    """The path metrics of a set of successful trials' rows: ``median_time_to_converge_s``,
    ``max_depth_excursion_m``, ``median_depth_excursion_m``, ``max_feature_excursion_px`` (from the
    principal point), ``max_path_deviation_m`` (of the marker centroid from the straight line) and
    ``median_path_length_ratio`` (path length over the straight line's, trials moving the centroid at
    least 1 mm); None for a metric without any value."""
    excursions = [r["depth_excursion_m"] for r in ok]

    def largest(key: str) -> float | None:
        values = [r[key] for r in ok if r.get(key) is not None and math.isfinite(r[key])]
        return float(max(values)) if values else None

    return {
        "median_time_to_converge_s": _median([r.get("time_to_converge_s") for r in ok]),
        "max_depth_excursion_m": float(max(excursions)) if excursions else None,
        "median_depth_excursion_m": _median(excursions),
        "max_feature_excursion_px": largest("feature_excursion_px"),
        "max_path_deviation_m": largest("path_deviation_m"),
        "median_path_length_ratio": _median([r.get("path_length_ratio") for r in ok]),
    }


def method_metrics(rows: Sequence[Mapping[str, Any]], groups: Sequence[str], group_key: str,
                   order: Sequence[str] | None = None) -> dict:
    """One method's metrics on one suite.

    Returns
    -------
    dict
        ``n``, ``success_rate``, ``success_rate_by_<group_key>`` (group -> rate, the groups present
        in the order of ``order``, default first seen), ``failures`` (class -> count, every class of
        :data:`FAILURES`), the :func:`path_summary` of its successful trials (a failed run's
        excursion is its failure), and ``trials_features_left_image`` (over all).
    """
    by_group: dict[str, list[bool]] = {g: [] for g in (order or ()) if g in groups}
    for r, g in zip(rows, groups):
        by_group.setdefault(g, []).append(bool(r["success"]))
    summary = path_summary([r for r in rows if r["success"]])
    return {
        "n": len(rows),
        "success_rate": float(np.mean([bool(r["success"]) for r in rows])),
        f"success_rate_by_{group_key}": {g: float(np.mean(v)) for g, v in by_group.items()},
        "failures": {f: sum(r.get("failure") == f for r in rows) for f in FAILURES},
        "median_time_to_converge_s": summary["median_time_to_converge_s"],
        "max_depth_excursion_m": summary["max_depth_excursion_m"],
        "median_depth_excursion_m": summary["median_depth_excursion_m"],
        "trials_features_left_image": int(sum(bool(r.get("features_left_image")) for r in rows)),
        "max_feature_excursion_px": summary["max_feature_excursion_px"],
        "max_path_deviation_m": summary["max_path_deviation_m"],
        "median_path_length_ratio": summary["median_path_length_ratio"],
    }


def common_successes(rows_by_method: Mapping[str, Sequence[Mapping[str, Any]]]) -> tuple[list[str], dict[str, dict]]:
    """The trials every method solved (their ids, in row order) and each method's
    :func:`path_summary` over exactly those: medians that compare like with like (each method's
    own successes are different trials)."""
    solved = [{r["id"] for r in rows if r["success"]} for rows in rows_by_method.values()]
    common = set.intersection(*solved) if solved else set()
    ids = [r["id"] for r in next(iter(rows_by_method.values()), []) if r["id"] in common]
    return ids, {m: path_summary([r for r in rows if r["id"] in common]) for m, rows in rows_by_method.items()}


def method_kind(method: str) -> str:
    """``built-in``, ``module:function`` or ``entry point`` (:func:`stereo6d.plugins.method_kind`)."""
    return plugins.method_kind(method, METHODS)


def trials_csv_name(suite: str, method: str) -> str:
    """``trials_<suite>_<method>.csv``, the method's name with every character but letters, digits
    and ``_.+-`` as ``_`` (``pkg.mod:f`` -> ``pkg.mod_f``)."""
    return f"trials_{suite}_{re.sub(r'[^A-Za-z0-9_.+-]', '_', method)}.csv"


# -------------------------------------------------------------------------------------- tables
#: Columns of ``benchmark.csv`` before the per-group and per-failure ones: ``success_<group>`` per
#: group of the suite, then ``failures_<class>`` per :data:`FAILURES`, then the timing and excursions
#: (:data:`TABLE_TAIL`), then what the row ran (:data:`TABLE_RUN`) and the path metrics over the
#: trials every method solved (``common_<metric>``, :data:`COMMON_COLUMNS`).
TABLE_COLUMNS = ["suite", "method", "factory", "kind", "runs", "n", "success_rate"]
TABLE_TAIL = ["median_time_to_converge_s", "max_depth_excursion_m", "median_depth_excursion_m", "max_feature_excursion_px",
              "max_path_deviation_m", "median_path_length_ratio", "trials_features_left_image"]
#: What a row ran: the method's gain and options (JSON), a quick or full run, the suite's version.
TABLE_RUN = ["gain", "options", "quick", "suite_version"]
#: :func:`path_summary` over the trials every method of the suite solved (``common_n`` of them).
COMMON_COLUMNS = ["common_n", *(f"common_{k}" for k in ("median_time_to_converge_s", "max_depth_excursion_m",
                                                          "median_depth_excursion_m", "max_feature_excursion_px",
                                                          "max_path_deviation_m", "median_path_length_ratio"))]

#: Decimals of ``benchmark.csv``'s numbers by what they are: rates to 0.01 %, times to 1 ms (the
#: suites step at 10 ms), distances to 1 um, pixels to 0.01 px, ratios to 1e-4.
DECIMALS = {"_rate": 4, "success_": 4, "_s": 3, "_m": 6, "_px": 2, "_ratio": 4, "_deg": 3}


def _rounded(column: str, value: Any) -> Any:
    if not isinstance(value, float) or not math.isfinite(value):
        return value
    digits = next((d for suffix, d in DECIMALS.items() if column.endswith(suffix) or column.startswith(suffix)), None)
    return value if digits is None else round(value, digits)


def _significant(row: Mapping[str, Any]) -> dict:
    """A per-trial row with its floats to 10 significant digits: a time of 585 steps of 10 ms reads
    5.85, not 5.8500000000000005, and a final error of 1e-10 m keeps its value."""
    return {k: float(f"{v:.10g}") if isinstance(v, float) and math.isfinite(v) else v for k, v in row.items()}


def table_rows(metrics: Mapping[str, Any]) -> tuple[list[dict], list[str]]:
    """The rows of ``benchmark.csv`` (one per suite and method, then the rendered subset's with its
    median final errors) and their columns, numbers rounded to what they mean (:data:`DECIMALS`)."""
    import json

    rows, columns = [], list(TABLE_COLUMNS)
    quick = metrics.get("quick")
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
            row.update(gain=m.get("gain"), options=json.dumps(m.get("options", {}), sort_keys=True), quick=quick,
                       suite_version=s["version"], common_n=s.get("n_common_successes"))
            row.update({f"common_{k}": v for k, v in m.get("common_successes", {}).items()})
            rows.append(row)
    columns += [f"failures_{f}" for f in FAILURES] + TABLE_TAIL + TABLE_RUN + COMMON_COLUMNS
    if "rendered" in metrics:
        for name, m in metrics["rendered"]["methods"].items():
            row = {"suite": "rendered", "method": name, "factory": m["factory"], "kind": m["kind"], "runs": "per trial",
                   "n": m["n"], "success_rate": m["success_rate"],
                   **{f"success_{g}": v for g, v in m["success_rate_by_rotation_deg"].items()},
                   "median_final_position_error_m": m["median_final_position_error_m"],
                   "median_final_rotation_error_deg": m["median_final_rotation_error_deg"], "quick": quick}
            columns += [c for c in row if c not in columns]
            rows.append(row)
    return [{k: _rounded(k, v) for k, v in row.items()} for row in rows], columns


def _cell(x: Any, fmt: str) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _options_text(options: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(options.items())) or "—"


def _path_cells(p: Mapping[str, Any]) -> list[str]:
    mm = {k: None if p[k] is None else 1e3 * p[k] for k in ("max_depth_excursion_m", "max_path_deviation_m")}
    return [_cell(p["median_time_to_converge_s"], ".2f"), _cell(mm["max_depth_excursion_m"], ".1f"),
            _cell(p["max_feature_excursion_px"], ".0f"), _cell(mm["max_path_deviation_m"], ".1f"),
            _cell(p["median_path_length_ratio"], ".2f")]


def markdown_table(metrics: Mapping[str, Any], highlight: str | None = None) -> str:
    """The comparison as Markdown, per suite two tables, one row per method (``highlight`` in bold):
    what ran (kind, how, gain, options), success overall and by group and the failures; then the
    path metrics (time to converge, depth, feature and path excursions, path ratio) over each
    method's own successes and over the trials every method solved."""
    quick = metrics.get("quick")
    run = {True: ", quick run", False: ", full run", None: ""}[quick]
    out = []
    for suite, s in metrics["suites"].items():
        key = f"success_rate_by_{s['group_key']}"
        groups = list(next(iter(s["methods"].values()))[key])
        out.append(f"### {suite} (suite version {s['version']}, {s['n_cases']} cases{run})\n")
        out.append(f"{s['description']}\n")
        per_group = s.get("cases_per_group", 0)
        if per_group:
            out.append("The first case of each group, so each group's rate is that of one case.\n" if per_group == 1
                       else f"The first {per_group} cases of each group.\n")
        out.append(f"Success overall and by {s['group_key']}, and the failure classes of the other trials:\n")
        head = ["method", "kind", "runs", "gain", "options", "success", *groups, "failures"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for name, m in s["methods"].items():
            failures = ", ".join(f"{f} {m['failures'][f]}" for f in FAILURES if m["failures"][f]) or "—"
            cells = [f"**{name}**" if name == highlight else name, m["kind"], m["runs"], _cell(m.get("gain"), "g"),
                     _options_text(m.get("options", {})), _cell(m["success_rate"], ".0%"),
                     *(_cell(m[key].get(g), ".0%") for g in groups), failures]
            out.append("| " + " | ".join(cells) + " |")
        n_common = s.get("n_common_successes")
        out.append("")
        out.append(f"Paths: each cell over the method's own successful trials / over the {n_common} trials every method "
                   "above solved (the same trials for all):\n")
        head = ["method", "median t_conv [s]", "max depth exc. [mm]", "max feature exc. [px]", "max path dev. [mm]",
                "median path ratio"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for name, m in s["methods"].items():
            own = _path_cells(m)
            common = _path_cells(m["common_successes"]) if "common_successes" in m else ["—"] * len(own)
            out.append("| " + " | ".join([f"**{name}**" if name == highlight else name,
                                          *(f"{a} / {b}" for a, b in zip(own, common))]) + " |")
        out.append("")
    out.append("Success: final true pose within the trial set's tolerance of the goal (stereo6d.trials.SUCCESS_TOLERANCE). "
               "Gain: controller.gain, lambda [1/s] of the velocity laws (alpha for 6d-smc, the fraction per step for pbvs). "
               "Failure classes: stereo6d.diagnosis (`invalid_command`: a non-finite command or an entry beyond "
               "stereo6d.runner.MAX_COMMAND, a bug rather than a control failure; `error`: the method raised or broke "
               "the controller contract, and the run fails naming the cases). Paths: feature excursion from the "
               "principal point, depth excursion beyond the larger of the start and goal distances, path deviation of the "
               "marker centroid from the straight line, path length over the straight line's. `runs`: batched (the "
               "trials of a chunk stepped together, stereo6d.batch; the same rows as the single-trial runner) or per "
               "trial (the single-trial runner: a method without a batched law, e.g. any external one).")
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
            with method_failures(entry["method"], trial["id"]):
                rows.update(task(_e2_config(config, {name: entry}), trial, rng)["methods"])
        except Stereo6dError as exc:  # the user's code failed on this trial (named by method_failures)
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


def _rendered(config: Mapping, out: ResultsDir, rng: np.random.Generator, progress: Progress,
              all_rows: dict[str, list[dict]]) -> dict:
    """The rendered subset's metrics; its rows go into ``all_rows`` as ``"rendered/<method>"``."""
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
        all_rows[f"rendered/{name}"] = rows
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
    """Checks across sections before anything runs: a built-in method is given only options it takes
    (:func:`stereo6d.trials.check_options`), every suite file loads, and every method builds its
    controller on the first case of every suite (a factory that refuses a suite's setup, or raises,
    is reported here by name instead of as a table of errors)."""
    for section, table in (("methods", config["methods"]), ("rendered.methods", config["rendered"]["methods"])):
        for mname, entry in table.items():
            check_options(entry["method"], {k: f"{section}.{mname}.options.{k}" for k in entry.get("options", {})})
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


def identities(config: Mapping) -> dict:
    """``[methods]`` key -> :func:`stereo6d.plugins.method_identity` of its method, for every method
    of ``[methods]`` and of the rendered subset. Kept as ``benchmark.identity`` in the config, it is
    part of the key of every finished case (:func:`stereo6d.sweep.trial_key`), with the gains and
    options: a rerun into the same folder reuses a case only when nothing that produced it changed."""
    methods = {**config["methods"], **(rendered_methods(config) if config["rendered"]["enabled"] else {})}
    return {name: plugins.method_identity(entry["method"], METHODS) for name, entry in methods.items()}


def rerun_reasons(folder: str | Path, config: Mapping) -> list[str]:
    """Why the finished cases in ``folder`` (a benchmark results folder, per its
    ``config.resolved.json``) will not be reused by ``config``: one line per method whose identity,
    gain or options changed, or one for any other change of the config; ``[]`` when they will be
    (or when ``folder`` holds no earlier run)."""
    import json

    path = Path(folder) / "config.resolved.json"
    if not path.exists():
        return []
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return ["the earlier run's config.resolved.json is unreadable"]
    before, after = old.get("methods", {}), config["methods"]
    identity_before = old.get("benchmark", {}).get("identity", {})
    reasons = []
    for name, entry in after.items():
        if name not in before:
            continue
        was, now = identity_before.get(name, {}), config["benchmark"]["identity"].get(name, {})
        changes = [f"{key} {was.get(key)} -> {now.get(key)}" for key in ("kind", "factory", "source_sha256", "distribution")
                   if was.get(key) != now.get(key)]
        modules_was, modules_now = was.get("modules", {}), now.get("modules", {})
        edited = [f"{what} {', '.join(names)}" for what, names in (
            ("edited", [m for m in modules_now if m in modules_was and modules_was[m] != modules_now[m]]),
            ("now imported", [m for m in modules_now if m not in modules_was]),
            ("no longer imported", [m for m in modules_was if m not in modules_now])) if names]
        if edited and "modules" in was:
            changes.append(f"modules {'; '.join(edited)}")
        if was != now and not changes:
            changes.append("its identity was recorded in another form (by an earlier version of stereo6d)")
        changes += [f"{key} {before[name].get(key)} -> {entry.get(key)}" for key in ("gain", "options")
                    if before[name].get(key) != entry.get(key)]
        if changes:
            reasons.append(f"method {name!r}: {', '.join(changes)}")
    from stereo6d.experiment import config_hash

    without = ("methods", "benchmark.identity", "sweep.workers", "sweep.backend", "sweep.address", "sweep.batch_size")
    if not reasons and config_hash(old, without) != config_hash(config, without):
        reasons.append("the methods compared, the suites or the settings changed")
    return reasons


def forget_finished(folder: str | Path) -> int:
    """Delete the finished-case records of a benchmark results folder (``trials/*.json``,
    ``rendered/*.json``) so that the next run reruns every case; returns how many were deleted."""
    n = 0
    for sub in ("trials", "rendered"):
        for path in (Path(folder) / sub).glob("*.json"):
            path.unlink()
            n += 1
    return n


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """The benchmark study (module docstring); returns the metrics and the headline."""
    if not config["benchmark"]["identity"]:  # a config run as a study (stereo6d run): keyed here
        config = {**config, "benchmark": {**config["benchmark"], "identity": identities(config)}}
    selected = {name: selected_cases(load_suite(s["file"]), int(s["cases_per_group"])) for name, s in config["suites"].items()}
    trials = [{"id": f"{name}.{c['id']}", "suite": name, "case": c["id"]} for name, cases in selected.items() for c in cases]
    records = {r["id"]: r for r in run_sweep(config, out, trials=trials, progress=progress)}
    metrics: dict[str, Any] = {"quick": bool(config["experiment"]["quick"]), "suites": {}}
    all_rows: dict[str, list[dict]] = {}
    for name, cases in selected.items():
        suite = load_suite(config["suites"][name]["file"])
        groups = [c["group"] for c in cases]
        methods = {}
        for mname, entry in config["methods"].items():
            rows = [{**c["tags"], "group": c["group"], **records[f"{name}.{c['id']}"]["result"]["methods"][mname]} for c in cases]
            all_rows[f"{name}/{mname}"] = rows
            out.write_csv(trials_csv_name(name, mname), [_significant(r) for r in rows],
                          CSV_COLUMNS + EXTRA_COLUMNS + ["depth_excursion_m", "failure", *PATH_COLUMNS, "group", *cases[0]["tags"]])
            methods[mname] = {"factory": entry["method"], "kind": method_kind(entry["method"]), "runs": runs(cases[0], entry),
                              "gain": float(entry["gain"]), "options": dict(entry.get("options", {})),
                              **method_metrics(rows, groups, suite["group_key"], suite["groups"])}
        common_ids, common = common_successes({m: all_rows[f"{name}/{m}"] for m in config["methods"]})
        for mname, m in methods.items():
            m["common_successes"] = common[mname]
        metrics["suites"][name] = {"version": suite["version"], "file": config["suites"][name]["file"],
                                   "description": suite["description"], "group_key": suite["group_key"],
                                   "n_cases": len(cases), "cases_per_group": int(config["suites"][name]["cases_per_group"]),
                                   "n_common_successes": len(common_ids), "methods": methods}
    if config["rendered"]["enabled"] and int(config["rendered"]["n_trials"]) > 0:
        metrics["rendered"] = _rendered(config, out, rng, progress, all_rows)
    out.metrics.update(metrics)
    rows, columns = table_rows(metrics)
    out.write_csv("benchmark.csv", rows, columns)
    mine = config["benchmark"]["method"]
    out.write_text("benchmark.md", markdown_table(metrics, mine) + (rendered_table(metrics["rendered"], mine) if "rendered" in metrics else ""))
    # the table shows the failed cases; the run itself fails, naming them
    error = failed_cases_error(all_rows)
    if error is not None:
        raise error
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


def case_trial_set(suite: str, case_id: str, method: str, *, gain: float | None = None,
                   options: Mapping[str, Any] | None = None):
    """One suite case's trial set as the benchmark runs it for ``method`` (``stereo6d trials run
    --suite SUITE --case ID``): a key of the built-in table (``[methods]`` of :data:`CONFIG`) with
    its gain and options (PBVS's fraction per step among them), any other method with the case's
    own gain; ``gain`` and ``options`` override them.

    Parameters
    ----------
    suite : str
        A ``[suites]`` key (``e2``), a shipped suite file's stem (``e2_v1``) or a ``.json`` suite file.
    case_id : str
        The case's ``id``.
    method : str
        A method name (:mod:`stereo6d.plugins`).
    gain : float, optional
    options : mapping, optional

    Returns
    -------
    (TrialSet, str)
        The trial set and the method name to run it with (the table entry's ``method``).

    Raises
    ------
    ConfigError
        An unknown suite or case id (with the nearest names), named by the command line's flags
        ``--suite`` and ``--case``.
    """
    from stereo6d.experiment import load_config

    config = load_config(CONFIG)
    stems = sorted(p.stem for p in SUITES_DIR.glob("*_v*.json"))
    if suite in config["suites"]:
        file = config["suites"][suite]["file"]
    elif suite.endswith(".json"):
        file = str(Path(suite).resolve())
    elif suite in stems:
        file = f"{suite}.json"
    else:
        raise ConfigError(f"--suite: expected a benchmark suite {sorted(config['suites'])}, a shipped suite {stems} or a .json "
                          f"suite file, found {suite!r}{plugins.did_you_mean(suite, [*config['suites'], *stems])}")
    cases = {c["id"]: c for c in load_suite(file)["cases"]}
    if case_id not in cases:
        ids = list(cases)
        raise ConfigError(f"--case: expected a case id of {Path(file).name} ({len(ids)} cases, {ids[0]} ... {ids[-1]}), "
                          f"found {case_id!r}{plugins.did_you_mean(case_id, ids)}")
    case = cases[case_id]
    table = config["methods"]
    entry = dict(table[method]) if method in table else {"method": method, "gain": case["trial_set"]["controller"]["gain"]}
    entry["options"] = {**entry.get("options", {}), **(options or {})}
    if gain is not None:
        entry["gain"] = gain
    return method_trial_set(case, entry), entry["method"]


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
        raise ConfigError(f"--baselines: expected keys of the built-in table {sorted(table)}, found {unknown}")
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
                raise ConfigError(f"--suites: expected keys of [suites] {sorted(config['suites'])} or .json suite files, found {name!r}")
        config["suites"] = chosen
    config["benchmark"]["identity"] = identities(config)
    return config
