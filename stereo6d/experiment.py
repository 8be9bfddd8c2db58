"""Running one study from a TOML config into its own results folder.

A study is a function ``run(config, out, rng, progress) -> dict`` named by the config; this module
resolves the config, makes the results folder, records the provenance, calls the study, and writes
``summary.json`` with a ``status`` and the study's ``metrics``. Every file is written atomically.

Config format (TOML)::

    [experiment]
    name = "e1_pi_rotation"                       # results folder name: results/<name>/
    entry = "experiments.e1_pi_rotation:run"      # module:function of the study
    seed = 0                                      # the study's rng: np.random.default_rng(seed)
    description = "..."                           # optional

    [scene]                                       # any study sections
    depth_m = 1.0

    [quick]                                       # overrides applied with --quick (deep-merged;
    [quick.scene]                                 # every key must exist in the defaults)
    depth_m = 0.8

Results folder::

    config.resolved.json   the config that ran (defaults + overrides), with experiment.quick
    provenance.json        seed, git commit, package versions, platform
    summary.json           name, status ("running" while it runs, then completed / interrupted /
                           failed), metrics, files, wall time (wall_time_s: this run;
                           wall_time_total_s: with the stopped runs it resumed)
    traces/<name>.npz      per-run traces (:meth:`ResultsDir.save_run`)

A run stopped by SIGINT or SIGTERM ends with status ``interrupted``, its partial trace saved and the
metrics gathered so far (``out.metrics``) in the summary.
"""

from __future__ import annotations

import copy
import hashlib
import importlib
import json
import math
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d import results, schema
from stereo6d.errors import ConfigError
from stereo6d.runner import LoopSettings, RunResult, Status
from stereo6d.runner import run as run_loop

#: Status of a study that raised an exception (the runner's :class:`Status` covers the others).
FAILED = "failed"
RUNNING = "running"


# ----------------------------------------------------------------------------------------- config
def _deep_merge(base: dict, overrides: Mapping, where: str) -> dict:
    """``base`` updated by ``overrides`` recursively; a key missing from ``base`` is a ConfigError
    (a typo in an override would otherwise be silently ignored)."""
    out = dict(base)
    for key, value in overrides.items():
        name = f"{where}.{schema.key_text(key)}" if where else schema.key_text(key)
        if key not in base:
            raise ConfigError(f"{name}: unknown key (expected an override of one of {list(base)})")
        if isinstance(value, Mapping) and isinstance(base[key], Mapping):
            out[key] = _deep_merge(base[key], value, name)
        elif isinstance(value, Mapping) != isinstance(base[key], Mapping):
            raise ConfigError(f"{name}: expected a {type(base[key]).__name__} like the default, got {type(value).__name__}")
        else:
            out[key] = value
    return out


def _short(text: str) -> str:
    return text if len(text) <= 60 else text[:57] + "..."


def parse_assignment(text: str, flag: str = "--set") -> dict:
    """``"a.b.c=VALUE"`` as the nested override ``{"a": {"b": {"c": VALUE}}}``; VALUE is read as a TOML
    value (``3``, ``0.5``, ``true``, ``[1, 2]``, ``"s"``), bare words as strings. ``flag`` is the
    command-line option the text came from, which the error messages name."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"{flag} {_short(text)!r}: expected KEY=VALUE with a dotted KEY")
    try:
        parsed = tomllib.loads(f"v = {raw.strip()}")
    except (tomllib.TOMLDecodeError, RecursionError):
        parsed = {"v": raw.strip()}
    schema.check_depth(parsed, f"{flag} {_short(key.strip())}")
    if set(parsed) != {"v"}:  # a newline in VALUE would smuggle in a second assignment
        raise ConfigError(f"{flag} {_short(key.strip())}: expected one TOML value, got {_short(raw.strip())!r}")
    value = parsed["v"]
    out: dict = {}
    node = out
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def load_config(path: str | Path, *, quick: bool = False, overrides: list[dict] | None = None) -> dict:
    """Read a study config and resolve it.

    Parameters
    ----------
    path : str or Path
        TOML file with an ``[experiment]`` table (``name``, ``entry``, optional ``seed`` (default 0)
        and ``description``), study tables, and an optional ``[quick]`` table of overrides.
    quick : bool
        Apply the ``[quick]`` overrides.
    overrides : list of dict, optional
        Further nested overrides applied last (e.g. from :func:`parse_assignment`).

    Returns
    -------
    dict
        The resolved config without the ``[quick]`` table; ``experiment.quick`` records whether it
        was applied and ``experiment.config_path`` where the file was.

    Raises
    ------
    ConfigError
        Unreadable TOML, a missing or mistyped ``experiment`` key, an override of an unknown key.
    """
    path = Path(path)
    if path.suffix != ".toml":
        raise ConfigError(f"{path}: expected a .toml config, got suffix {path.suffix!r}")
    raw = schema.load_file(path)
    quick_table = raw.pop("quick", {})
    if not isinstance(quick_table, Mapping):
        raise ConfigError(f"quick: expected a table of overrides, got {type(quick_table).__name__}")
    config = _deep_merge(raw, quick_table, "") if quick else raw
    for extra in overrides or []:
        config = _deep_merge(config, extra, "")
    exp = schema.validate(config.get("experiment"), EXPERIMENT, "experiment")
    seed = exp["seed"]
    config["experiment"] = {**exp, "seed": seed, "quick": bool(quick), "config_path": str(path.resolve())}
    return config


def _entry(value: str, name: str) -> None:
    module, sep, func = value.partition(":")
    if not (sep and module and func):
        raise ConfigError(f"{name}: expected 'module:function', got {value!r}")


def _folder_name(value: str, name: str) -> None:
    if not value or value in (".", "..") or any(c in value for c in "/\\\0"):
        raise ConfigError(f"{name}: expected a folder name (no '/', '\\', NUL, not '.' or '..'), got {value!r}")


#: The ``[experiment]`` table (``name`` names the results folder ``results/<name>/``).
EXPERIMENT = schema.obj(
    {
        "name": schema.string(checks=(_folder_name,)),
        "entry": schema.string(checks=(_entry,)),
        "seed": schema.integer(ge=0, default=0),
        "description": schema.string(default=""),
    }
)


def config_hash(config: Mapping, exclude: tuple[str, ...] = ()) -> str:
    """SHA-256 (16 hex digits) of a config's canonical JSON, without the dotted keys ``exclude`` and
    ``experiment.config_path`` (a moved file is the same config)."""
    c = copy.deepcopy(dict(config))
    for dotted in ("experiment.config_path", *exclude):
        node = c
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.get(p, {}) if isinstance(node, Mapping) else {}
        if isinstance(node, dict):
            node.pop(leaf, None)
    text = json.dumps(results._jsonable(c), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _import(module_name: str, what: str):
    try:
        return importlib.import_module(module_name)
    except (ImportError, TypeError, ValueError) as exc:  # TypeError, ValueError: a relative or malformed name
        raise ConfigError(f"{what}: expected an importable module, cannot import {module_name!r} ({exc})") from None


def resolve(entry: str, what: str = "experiment.entry") -> Callable:
    """The function named by ``"module:function"``.

    Raises
    ------
    ConfigError
        Not of that form, the module cannot be imported, or it has no such attribute.
    """
    module_name, sep, func_name = entry.partition(":")
    if not sep or not module_name or not func_name:
        raise ConfigError(f"{what}: expected 'module:function', got {entry!r}")
    module = _import(module_name, what)
    func = getattr(module, func_name, None)
    if not callable(func):
        raise ConfigError(f"{what}: expected a function, module {module_name!r} has no function {func_name!r}")
    return func


#: Top-level tables every study may have besides those of its ``CONFIG_SCHEMA``.
SHARED_SECTIONS = ("experiment", "loop", "faults", "safety", "sweep")


def validate(config: Mapping) -> None:
    """Check a resolved config before anything runs, with the study's own checks declared in its
    entry module:

    - ``CONFIG_SCHEMA``: a mapping ``section -> spec`` (specs built with :mod:`stereo6d.schema`);
      each section of the config is validated against its spec (a missing section counts as
      empty, so the spec's defaults apply). A study that declares it also has the shared sections
      ``loop``, ``faults`` and ``safety`` checked by :func:`stereo6d.schema.validate_sections`
      (formats :data:`~stereo6d.schema.LOOP`, :data:`~stereo6d.schema.FAULTS`,
      :data:`~stereo6d.schema.SAFETY` and the rule across them), except those it declares itself
      (a study whose ``[loop]`` has keys of its own); any other top-level table is an error;
    - ``validate_config(config)``: any further check.

    Both raise :class:`ConfigError` naming the dotted key, what was expected and what was found.
    """
    schema.check_depth(config, "<config>")  # an in-process config is not bounded by a file reader
    module = _import(config["experiment"]["entry"].partition(":")[0], "experiment.entry")
    sections = getattr(module, "CONFIG_SCHEMA", None)
    if sections is not None:
        known = [*sections, *SHARED_SECTIONS]
        unknown = [k for k in config if k not in known]
        if unknown:  # a misspelt section would otherwise be ignored and its defaults run
            raise ConfigError(f"{schema.key_text(unknown[0])}: unknown section (expected one of {known})")
        schema.validate_sections({k: v for k, v in config.items() if k not in sections})
        for section, spec in sections.items():
            schema.validate(config.get(section, {}), spec, section)
    check = getattr(module, "validate_config", None)
    if check is not None:
        check(config)


def named_tables(entry: dict, *, min_items: int = 1) -> dict:
    """Schema spec of a table of named sub-tables (``[methods.<name>]``, ``[cases.<name>]``), each
    matching the object spec ``entry``; at least ``min_items`` of them."""

    def check(tables: Mapping, name: str) -> None:
        if len(tables) < min_items:
            raise ConfigError(f"{name}: expected at least {min_items} [{name}.<name>] tables, got {len(tables)}")
        for key, value in tables.items():
            schema.validate(value, entry, f"{name}.{schema.key_text(key)}")

    return schema.obj({}, extra=True, checks=(check,))


#: The ``[sweep]`` section (:func:`stereo6d.sweep.run_sweep`, :func:`stereo6d.sweep.load_trials`).
SWEEP = schema.obj(
    {
        "task": schema.string(),
        "workers": schema.integer(ge=1, default=1),
        "backend": schema.string(choices=("process", "ray"), default="process"),
        "address": schema.string(default=""),
        "finished_only": schema.boolean(default=False),
        "trials": schema.string(default=None, nullable=True),
        "trial_file": schema.string(default=None, nullable=True),
        "aggregate": schema.string(default=None, nullable=True),
        "batch_task": schema.string(default=None, nullable=True),
        "batch_size": schema.integer(ge=1, default=100),
    }
)


def require(config: Mapping, dotted: str, kind: type | tuple[type, ...]) -> Any:
    """``config[a][b]...`` for ``dotted = "a.b..."``, checked to be of type ``kind``.

    Raises
    ------
    ConfigError
        The key is missing or its value has another type (the message names the dotted key).
    """
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{dotted}: missing from the config")
        node = node[part]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    # TOML integers are valid floats; booleans are not numbers here
    ok = isinstance(node, kinds) and not (isinstance(node, bool) and bool not in kinds)
    if not ok and float in kinds and isinstance(node, int) and not isinstance(node, bool):
        node, ok = float(node), True
    if not ok:
        raise ConfigError(f"{dotted}: expected {' or '.join(k.__name__ for k in kinds)}, got {node!r}")
    return node


# ---------------------------------------------------------------------------------------- results
class ResultsDir:
    """A study's results folder: atomic writers and the list of files written.

    Parameters
    ----------
    root : str or Path
        Created if missing.

    Attributes
    ----------
    files : list of str
        Paths relative to ``root`` written through this object, in order.
    metrics : dict
        Metrics the study gathered so far; an interrupted run's summary carries them.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.files: list[str] = []
        self.metrics: dict[str, Any] = {}

    def path(self, relative: str) -> Path:
        """Absolute path of ``relative`` inside the folder."""
        return self.root / relative

    def _written(self, relative: str) -> None:
        if relative not in self.files:
            self.files.append(relative)

    def write_json(self, relative: str, obj: Any) -> None:
        """``obj`` as JSON, atomically (non-finite floats become null)."""
        results.write_json(self.path(relative), obj)
        self._written(relative)

    def write_npz(self, relative: str, arrays: Mapping[str, np.ndarray]) -> None:
        """Arrays as a compressed ``.npz``, atomically."""
        results.write_npz(self.path(relative), arrays)
        self._written(relative)

    def write_csv(self, relative: str, rows, columns: list[str]) -> None:
        """Rows (mappings) as CSV with the given column order, atomically."""
        results.write_csv(self.path(relative), rows, columns)
        self._written(relative)

    def write_text(self, relative: str, text: str) -> None:
        """Text (UTF-8), atomically."""
        results.write_text(self.path(relative), text)
        self._written(relative)

    def read_json(self, relative: str) -> Any:
        return json.loads(self.path(relative).read_text())

    def save_run(self, name: str, result: RunResult, extra: Mapping[str, np.ndarray] | None = None) -> dict:
        """Write a closed-loop run as ``traces/<name>.npz`` and return its outcome.

        The archive holds every trace column, ``status`` and ``message`` (0-d strings), ``events``
        (0-d JSON string) and the ``extra`` arrays (e.g. desired features, camera sizes).

        Returns
        -------
        dict
            ``status``, ``steps``, ``message``, ``t_end_s``, ``final_feature_error_px``,
            ``final_position_error_mm``, ``final_rotation_error_deg`` (NaN when not traced).

        Raises
        ------
        KeyboardInterrupt
            After saving, when the run was interrupted, so the study stops and the framework writes
            an ``interrupted`` summary.
        """
        if "/" in name or not name:
            raise ConfigError(f"save_run: expected a plain file stem as name, got {name!r}")
        arrays = dict(result.trace)
        overlap = sorted(set(arrays) & set(extra or {}))
        if overlap:
            raise ConfigError(f"save_run({name!r}): extra arrays {overlap} clash with trace columns")
        arrays.update(extra or {})
        arrays["status"] = np.array(result.status.value)
        arrays["message"] = np.array(result.message)
        arrays["events"] = np.array(json.dumps(results._jsonable(result.events)))
        self.write_npz(f"traces/{name}.npz", arrays)
        if result.status is Status.INTERRUPTED:
            raise KeyboardInterrupt(f"run {name} interrupted")
        return {
            "status": result.status.value,
            "steps": result.steps,
            "message": result.message,
            "t_end_s": result.final("t"),
            "final_feature_error_px": result.final("feature_error_px"),
            "final_position_error_mm": 1e3 * result.final("position_error_m"),
            "final_rotation_error_deg": result.final("rotation_error_deg"),
        }


def load_trace(path: str | Path) -> dict[str, np.ndarray]:
    """A trace written by :meth:`ResultsDir.save_run` (0-d string entries come back as ``str``)."""
    with np.load(Path(path), allow_pickle=False) as z:
        return {k: (str(z[k]) if z[k].dtype.kind == "U" and z[k].ndim == 0 else z[k]) for k in z.files}


class LoggedPlant:
    """A plant whose per-step log also holds the pixels of its latest frame, for image-trajectory
    figures. Everything else is delegated to the wrapped plant.

    Log keys: ``uv`` (V, N, 2) px, the views of the latest :meth:`observe` (NaN where not measured),
    plus the wrapped plant's own ``log()`` keys.
    """

    def __init__(self, plant):
        self._plant = plant
        self._last = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    def observe(self):
        self._last = self._plant.observe()
        return self._last

    def log(self) -> dict[str, Any]:
        inner = getattr(self._plant, "log", None)
        record = dict(inner()) if inner is not None else {}
        if self._last is not None:
            record["uv"] = np.stack([v.uv for v in self._last.views])
        return record


class GroundTruthLog(LoggedPlant):
    """A :class:`LoggedPlant` that also logs the true end-effector pose ``T_b_ee`` (4, 4) and the
    target's pixels ``uv_target`` (V, N, 2) of the latest frame (when it has target views)."""

    def log(self) -> dict[str, Any]:
        record = super().log()
        record["T_b_ee"] = self.true_pose()
        if self._last is not None and self._last.target_views is not None:
            record["uv_target"] = np.stack([v.uv for v in self._last.target_views])
        return record


# --------------------------------------------------------------------------------------- progress
class Progress:
    """Progress bars for long runs (tqdm on stderr), or nothing when disabled.

    ``with progress.bar(total, "desc") as bar: ... bar.update(1)``; :meth:`runner_callback` gives an
    ``on_step`` callback for :func:`stereo6d.runner.run` that advances a bar once per control step.
    """

    def __init__(self, enabled: bool = True):
        self.enabled = bool(enabled)

    def bar(self, total: int | None, desc: str, initial: int = 0):
        """A bar over ``total`` items, ``initial`` of them already done (a resumed run)."""
        from tqdm import tqdm

        # no monitor thread (it only hurries bars that stall): a sweep forks its workers only from a
        # process that runs a single thread (stereo6d.sweep.worker_start_method)
        tqdm.monitor_interval = 0
        return tqdm(total=total, desc=desc, initial=initial, disable=not self.enabled, leave=False, dynamic_ncols=True)

    @staticmethod
    def runner_callback(bar) -> Callable[[int, Mapping[str, Any]], None]:
        return lambda step, record: bar.update(1)

    def run(self, plant, controller, settings: LoopSettings, name: str, **kwargs: Any) -> RunResult:
        """:func:`stereo6d.runner.run` with a bar named ``name`` over its steps (``kwargs``: the
        runner's ``desired``, ``T_desired``)."""
        with self.bar(settings.max_steps, name) as bar:
            return run_loop(plant, controller, settings, on_step=self.runner_callback(bar), **kwargs)


# ------------------------------------------------------------------------------------ interrupts
@contextmanager
def interrupts_as_keyboard_interrupt() -> Iterator[list[int]]:
    """Turn SIGTERM (and SIGINT) into :class:`KeyboardInterrupt` while the block runs, so a killed
    run unwinds like Ctrl-C: the runner keeps the partial trace and the summary says ``interrupted``.

    Yields the list of signal numbers received (non-empty means "interrupted", even when the study
    itself swallowed the exception). Handlers can only be set from the main thread; elsewhere the
    block runs with the process's handlers.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum, frame):
        received.append(signum)
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


# ------------------------------------------------------------------------------------------ runs
def results_root(config: Mapping, out: str | Path | None = None, base: str | Path = "results") -> Path:
    """``out`` if given, else ``<base>/<experiment.name>``."""
    return Path(out) if out is not None else Path(base) / config["experiment"]["name"]


def peak_memory_mb() -> dict[str, float] | None:
    """Peak resident memory [MB, 10^6 bytes] so far of this process (``main``) and of the largest of
    its finished child processes (``largest_worker``: the local sweep workers; 0 when none ran, and
    Ray's workers are not children), from ``getrusage``; None where the platform has no ``resource``
    module."""
    try:
        import resource
    except ImportError:
        return None
    scale = 1024.0 / 1e6 if sys.platform != "darwin" else 1.0 / 1e6  # ru_maxrss: KiB on Linux, bytes on macOS
    return {"main": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale,
            "largest_worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * scale}


def run_experiment(config: dict, out: str | Path | None = None, *, progress: bool = True) -> dict:
    """Run the study named by a resolved config (see :func:`load_config`) into its results folder.

    Parameters
    ----------
    config : dict
        Resolved config.
    out : str or Path, optional
        Results folder; default ``results/<experiment.name>``.
    progress : bool
        Show progress bars.

    Returns
    -------
    dict
        The summary written to ``summary.json``: ``name``, ``status`` (``completed``,
        ``interrupted`` or ``failed``), ``metrics``, ``files``, ``seed``, ``quick``,
        ``wall_time_s`` (this run), ``wall_time_total_s`` (with the interrupted or failed runs
        before it in the folder, which this one resumed), ``peak_memory_mb`` (:func:`peak_memory_mb`) and whatever else the study
        returned.

    Raises
    ------
    ConfigError
        Unknown entry, or the study's ``validate_config`` rejected the config (before any file is
        written). Exceptions of the study propagate after a ``failed`` summary is written.
    """
    exp = config["experiment"]
    entry = resolve(exp["entry"])
    validate(config)
    rd = ResultsDir(results_root(config, out))
    earlier = _resumed_wall_time(rd.path("summary.json"), config)
    seed = int(exp["seed"])
    rd.write_json("config.resolved.json", config)
    rd.write_json("provenance.json", results.provenance(seed))
    base = {"name": exp["name"], "entry": exp["entry"], "seed": seed, "quick": exp["quick"]}
    rd.write_json("summary.json", {**base, "status": RUNNING, "metrics": {}})
    t0 = time.perf_counter()
    summary: dict[str, Any]
    with interrupts_as_keyboard_interrupt() as received:
        try:
            returned = entry(config, rd, np.random.default_rng(seed), Progress(progress))
            if not isinstance(returned, Mapping) or not isinstance(returned.get("metrics"), Mapping):
                raise ConfigError(f"{exp['entry']}: a study must return a dict with a 'metrics' dict, got {type(returned).__name__}")
            status = Status.INTERRUPTED.value if received else Status.COMPLETED.value
            summary = {**base, **returned, "status": status}
        except KeyboardInterrupt as exc:
            summary = {**base, "status": Status.INTERRUPTED.value, "message": str(exc), "metrics": rd.metrics}
        except Exception as exc:
            summary = {**base, "status": FAILED, "message": f"{type(exc).__name__}: {exc}", "metrics": rd.metrics}
            wall = time.perf_counter() - t0
            summary.update(wall_time_s=wall, wall_time_total_s=earlier + wall, peak_memory_mb=peak_memory_mb(),
                           files=list(rd.files))
            rd.write_json("summary.json", summary)
            raise
    wall = time.perf_counter() - t0
    summary.update(wall_time_s=wall, wall_time_total_s=earlier + wall, peak_memory_mb=peak_memory_mb(), files=list(rd.files))
    rd.write_json("summary.json", summary)
    return summary


def _resumed_wall_time(path: Path, config: Mapping) -> float:
    """The wall time [s] the runs before this one spent on the same study in its folder, when the
    last of them was stopped (``interrupted`` or ``failed``: this run resumes it); 0 otherwise."""
    try:
        before = json.loads(path.read_text())
    except (OSError, ValueError):
        return 0.0
    if not isinstance(before, dict) or before.get("status") not in (Status.INTERRUPTED.value, FAILED) \
            or before.get("name") != config["experiment"]["name"]:
        return 0.0
    value = before.get("wall_time_total_s", before.get("wall_time_s"))
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else 0.0
