"""Sweeps: independent trials fanned out over local processes or a Ray cluster, resumable.

A trial is a JSON-able dict with a unique ``"id"``; a *task* ``task(config, trial, rng) -> dict`` runs
one trial and returns a JSON-able result. The task must be a pure function of ``(config, trial,
seed)``: its generator is ``default_rng(trial_seed_sequence(seed, index))``, so any backend and any
number of workers give identical results. Each finished trial is written atomically as
``<out>/trials/<id>.json`` with a key (hash of the config and the trial) and a digest of its content;
a rerun skips trials whose file carries the current key and an intact digest, so an interrupted
sweep, even one killed hard (SIGKILL), resumes where it stopped, and a truncated, corrupted or
edited trial file is run again (:func:`read_record`).

Config (a ``[sweep]`` table next to ``[experiment]``)::

    [experiment]
    name = "my_sweep"
    entry = "stereo6d.sweep:run"          # the generic sweep study (or a study calling run_sweep)
    seed = 0

    [sweep]
    trials = "module:function"            # (config, rng) -> list of trial dicts; or instead:
    # trial_file = "trials.json"          # a JSON list of trials (or {"trials": [...]}), relative
    #                                     # to the config file
    task = "module:function"              # (config, trial, rng) -> dict
    batch_task = "module:function"        # optional: (config, trials, rngs) -> list of dicts, one per
                                          # trial, equal to task's (one task then runs a batch)
    batch_size = 100                      # trials per batch task at most (with batch_task; fewer when
                                          # that would leave workers idle)
    aggregate = "module:function"         # optional: (config, results) -> metrics dict
    workers = 1                           # processes (or Ray tasks in flight)
    backend = "process"                   # "process" | "ray"
    address = ""                          # Ray cluster address; "" starts a local instance
    finished_only = false                 # run no trial: report those finished (a sweep stopped early)

``stereo6d sweep CONFIG --workers N [--backend ray [--address ADDR]] [--finished-only] [--batch-size N]``
overrides the last four and ``batch_size``.

With ``batch_task``, the unfinished trials are cut into chunks of ``batch_size`` (in trial order) and
one worker process or Ray task runs a chunk: a cluster runs a 100,000-trial Monte Carlo as 1,000
tasks of 100 trials stepped together (:mod:`stereo6d.batch`). Each trial still gets its own
generator and its own record, so the results and the resumption are those of ``task``.

Local workers (:func:`worker_start_method`) are forked from the sweep's process on Linux when it
runs a single thread: they start with every module it has imported (the task's module is imported
before any work), so a task whose module imports what it needs at its top makes workers that import
nothing again. Elsewhere, or beside another thread, each worker is a fresh interpreter (``spawn``)
that imports what its tasks need. Either way a worker runs one BLAS thread and the same results.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from stereo6d import results, schema
from stereo6d.errors import ConfigError
from stereo6d.experiment import Progress, ResultsDir, config_hash, interrupts_as_keyboard_interrupt, require, resolve

#: Keys of ``[sweep]`` that say how to run, not what: they do not invalidate finished trials (a
#: ``batch_task`` gives the results of ``task``).
EXECUTION_KEYS = ("sweep.workers", "sweep.backend", "sweep.address", "sweep.finished_only", "sweep.batch_task",
                  "sweep.batch_size")

#: Environment of every worker: one BLAS/OpenMP/OpenCV thread each, or N workers oversubscribe N cores.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1"}

_ID = re.compile(r"^[A-Za-z0-9_.+-]+$")


@dataclass(frozen=True)
class SweepSettings:
    """How to run a sweep.

    Attributes
    ----------
    workers : int
        Worker processes (local) or tasks in flight (Ray); >= 1.
    backend : {"process", "ray"}
    address : str or None
        Ray cluster address; None starts a local Ray instance with ``num_cpus=workers``.
    finished_only : bool
        Run no trial; return the finished ones (those on disk with the current key), e.g. to report
        a sweep stopped early.
    batch_size : int
        Trials per task when the sweep has a ``batch_task``; >= 1.
    """

    workers: int = 1
    backend: str = "process"
    address: str | None = None
    finished_only: bool = False
    batch_size: int = 100

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f"sweep.workers: expected a positive integer, got {self.workers!r}")
        if self.backend not in ("process", "ray"):
            raise ConfigError(f"sweep.backend: expected 'process' or 'ray', got {self.backend!r}")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ConfigError(f"sweep.batch_size: expected a positive integer, got {self.batch_size!r}")

    @classmethod
    def from_config(cls, config: Mapping) -> SweepSettings:
        s = config.get("sweep", {})
        if not isinstance(s, Mapping):
            raise ConfigError(f"sweep: expected a table, got {type(s).__name__}")
        workers = schema.validate(s.get("workers", 1), schema.integer(ge=1), "sweep.workers")
        backend = schema.validate(s.get("backend", "process"), schema.string(choices=("process", "ray")), "sweep.backend")
        address = schema.validate(s.get("address") or "", schema.string(), "sweep.address")
        finished_only = schema.validate(s.get("finished_only", False), schema.boolean(), "sweep.finished_only")
        batch_size = schema.validate(s.get("batch_size", 100), schema.integer(ge=1), "sweep.batch_size")
        return cls(workers, backend, address or None, finished_only, batch_size)


def machine_cpus() -> int:
    """The CPUs this process may run on (its affinity where the platform has one, else the
    machine's count; at least 1): ``stereo6d benchmark``'s default number of workers."""
    affinity = getattr(os, "sched_getaffinity", None)
    return max(1, len(affinity(0)) if affinity is not None else (os.cpu_count() or 1))


def trial_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    """Seed of trial ``index`` of a sweep seeded ``seed``: ``SeedSequence(seed).spawn(n)[index]``,
    computed directly so it needs neither n nor the other trials."""
    return np.random.SeedSequence(entropy=int(seed), spawn_key=(int(index),))


def trial_key(config_key: str, trial: Mapping) -> str:
    """Key stored with a finished trial: the config hash and the trial's canonical JSON."""
    return f"{config_key}:{json.dumps(trial, sort_keys=True)}"


def check_trials(trials: Any, where: str) -> list[dict]:
    """Trials as a list of dicts with unique ids that are safe file names.

    Raises
    ------
    ConfigError
        Not a list of dicts, a missing, malformed or duplicate ``id``.
    """
    if isinstance(trials, Mapping) and "trials" in trials:
        trials = trials["trials"]
    if not isinstance(trials, list) or not all(isinstance(t, Mapping) for t in trials):
        raise ConfigError(f"{where}: expected a list of trial tables, got {type(trials).__name__}")
    seen: set[str] = set()
    for i, t in enumerate(trials):
        tid = t.get("id")
        if not isinstance(tid, str) or not _ID.match(tid):
            raise ConfigError(f"{where}[{i}].id: expected a string of letters, digits, '_.+-', got {tid!r}")
        if tid in seen:
            raise ConfigError(f"{where}[{i}].id: duplicate id {tid!r}")
        seen.add(tid)
    return [dict(t) for t in trials]


def load_trials(config: Mapping, rng: np.random.Generator) -> list[dict]:
    """The trials of a ``[sweep]`` table: from its ``trials`` generator or its ``trial_file``."""
    s = require(config, "sweep", Mapping)
    if ("trials" in s) == ("trial_file" in s):
        raise ConfigError("sweep: expected exactly one of 'trials' (module:function) and 'trial_file'")
    if "trials" in s:
        return check_trials(resolve(require(config, "sweep.trials", str), "sweep.trials")(config, rng), "sweep.trials")
    path = Path(require(config, "sweep.trial_file", str))
    if not path.is_absolute():
        path = Path(config["experiment"]["config_path"]).parent / path
    try:
        data = schema.load_file(path)
    except ConfigError as exc:
        raise ConfigError(f"sweep.trial_file: {exc}") from None
    return check_trials(data, "sweep.trial_file")


def validate_config(config: Mapping) -> None:
    """The checks of the generic sweep study before its results folder is made: the ``[sweep]``
    settings, the task and trial generator importable, and the trials of a ``trial_file``."""
    SweepSettings.from_config(config)
    resolve(require(config, "sweep.task", str), "sweep.task")
    if "trials" in require(config, "sweep", Mapping):
        resolve(require(config, "sweep.trials", str), "sweep.trials")
    else:
        load_trials(config, np.random.default_rng(0))  # exactly one of the two; the file read and checked


def execute_trial(task: str, config: Mapping, trial: Mapping, seed: int, index: int) -> dict:
    """Run one trial in whatever process this is: ``task(config, trial, rng)`` with the trial's own
    generator. Returns ``{"result": ..., "wall_time_s": ...}``."""
    fn = resolve(task, "sweep.task")
    t0 = time.perf_counter()
    result = fn(config, trial, np.random.default_rng(trial_seed_sequence(seed, index)))
    if not isinstance(result, Mapping):
        raise ConfigError(f"sweep.task {task}: expected a dict result, got {type(result).__name__}")
    return {"result": dict(result), "wall_time_s": time.perf_counter() - t0}


def execute_batch(batch_task: str, config: Mapping, trials: list[Mapping], seed: int, indices: list[int]) -> list[dict]:
    """Run a chunk of trials in whatever process this is: ``batch_task(config, trials, rngs)`` with
    each trial's own generator (as :func:`execute_trial`'s). Returns one ``{"result": ...,
    "wall_time_s": ...}`` per trial (the chunk's time shared equally)."""
    fn = resolve(batch_task, "sweep.batch_task")
    t0 = time.perf_counter()
    results = fn(config, list(trials), [np.random.default_rng(trial_seed_sequence(seed, i)) for i in indices])
    if not isinstance(results, list) or len(results) != len(trials) or not all(isinstance(r, Mapping) for r in results):
        raise ConfigError(f"sweep.batch_task {batch_task}: expected a list of {len(trials)} dict results")
    share = (time.perf_counter() - t0) / len(trials)
    return [{"result": dict(r), "wall_time_s": share} for r in results]


def _execute(job: tuple) -> Any:
    # a job is (function, *arguments): one trial (execute_trial) or a chunk (execute_batch)
    return job[0](*job[1:])


#: A finished trial's file (``sha256`` is the digest of the rest, :func:`sealed`).
RECORD = schema.obj(
    {
        "id": schema.string(),
        "index": schema.integer(ge=0),
        "trial": schema.obj({}, extra=True),
        "result": schema.obj({}, extra=True),
        "wall_time_s": schema.number(ge=0),
        "key": schema.string(),
        "sha256": schema.string(default=None, nullable=True),  # None: written before digests
    }
)


def _digest(record: Mapping) -> str:
    body = {k: v for k, v in record.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def sealed(record: dict) -> dict:
    """``record`` with its ``sha256``: the digest of its canonical JSON (non-finite floats as null,
    as the file holds them), so a file altered after it was written is told from a finished trial."""
    record = results._jsonable(record)
    return {**record, "sha256": _digest(record)}


def read_record(path: Path, key: str, index: int) -> dict | None:
    """The finished trial stored at ``path`` if it is one of this sweep: a readable :data:`RECORD`
    with this ``key`` and ``index`` and an intact digest (a file written before digests existed is
    kept on its key). Anything else (no file, truncated or corrupted bytes, another config's or
    trial's key, a file edited by hand) is None: the trial is run again, never a crash."""
    if not path.exists():
        return None
    try:
        record = schema.load_file(path)
        schema.validate(record, RECORD, str(path))
    except ConfigError:
        return None
    if record["key"] != key or record["index"] != index:
        return None
    # a file from before digests is kept on its key, as it was then: a resumed sweep reruns nothing
    if "sha256" in record and record["sha256"] != _digest(record):
        return None
    return record


def _remove_partial_writes(folder: Path) -> None:
    # the temporary files of atomic writes a hard kill interrupted (stereo6d.results)
    for tmp in folder.glob(".*.json.*.tmp") if folder.is_dir() else ():
        tmp.unlink(missing_ok=True)


def worker_start_method() -> str:
    """How :func:`run_sweep` starts its local workers: ``"fork"`` on Linux while this process runs
    a single Python thread (a worker then starts with every module this process has imported, in
    milliseconds), else ``"spawn"`` (a fresh interpreter per worker: forking beside another thread
    can copy a lock that thread holds, and macOS's system libraries do not survive a fork)."""
    return "fork" if sys.platform.startswith("linux") and threading.active_count() == 1 else "spawn"


def start_worker() -> None:
    """Initialiser of every local worker process (:func:`run_sweep`): it ignores SIGINT (the
    parent handles Ctrl-C and stops its workers), ends on SIGTERM and runs one BLAS thread."""
    import signal

    # Ctrl-C reaches the whole process group: the parent handles it and stops the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # a forked worker inherits the parent's handler, which turns SIGTERM into KeyboardInterrupt: the
    # pool would report it as the task's error and keep the worker alive, where terminate() must end it
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # a forked worker's BLAS was loaded by the parent, before WORKER_ENV could say one thread
    threadpool_limits(1)


@contextmanager
def _worker_environment() -> Iterator[None]:
    # children inherit the environment when they start: a spawned one before it imports numpy (a
    # forked one has the parent's BLAS already, which start_worker limits), and both hand it on
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    # one OpenCV thread while the workers start: OpenCV's own pool has no fork handlers, so a
    # forked worker must not inherit the records of pool threads that do not exist in it (setting
    # one thread joins them), and each worker then runs one
    opencv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(opencv_threads)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_local(jobs: list[tuple], workers: int, on_done: Callable[[int, dict], None]) -> None:
    if workers == 1:
        for job in jobs:
            on_done(job[-1], _execute(job))
        return
    # spawned children start at the submits that need them (forked ones all at the first), so the
    # environment must hold for the pool's whole life
    with _worker_environment():
        pool = ProcessPoolExecutor(workers, mp_context=get_context(worker_start_method()), initializer=start_worker)
        try:
            pending = {pool.submit(_execute, job): job[-1] for job in jobs}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    on_done(pending.pop(fut), fut.result())
        except BaseException:
            # the running trials are lost anyway; do not wait for them (these are our own children).
            # Taken before shutdown, which forgets them: else the interpreter's exit waits for their tasks
            workers_running = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in workers_running:
                proc.terminate()
            raise
        pool.shutdown(wait=True)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def strip_ansi(text: str) -> str:
    """``text`` without terminal colour codes (Ray colours its task names)."""
    return _ANSI.sub("", text)


def connect_ray(settings: SweepSettings) -> dict:
    """Connect this process to Ray as ``settings`` say, once (a later call reuses the connection):
    ``address`` None starts a local instance of ``workers`` CPUs, or joins the head already running
    on this machine (as ``--address auto`` would); an address joins that cluster (``HOST:PORT`` on
    one of its nodes, ``auto``, or ``ray://HOST:10001`` through the Ray Client, ``pip install
    "ray[client]"``). Workers get one BLAS thread each and, on this machine, the driver's Python path.

    Returns
    -------
    dict
        ``started`` (this call connected: the caller shuts Ray down), ``existing`` (it joined a
        running cluster rather than starting an instance), ``where`` (what it joined) and ``cpus``
        (the cluster's CPUs).

    Raises
    ------
    ConfigError
        Ray is not installed, or the connection failed (the message says what to do).
    """
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("sweep.backend = 'ray' needs the optional extra: pip install 'stereo6d[ray]'") from exc
    if ray.is_initialized():
        return {"started": False, "existing": True, "where": "the connected Ray cluster",
                "cpus": int(ray.cluster_resources().get("CPU", 0))}
    env = dict(WORKER_ENV)
    where, existing = settings.address, True
    try:
        if settings.address is None:
            # on this machine: workers resolve "module:function" on the driver's path
            env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
            try:
                ray.init(num_cpus=settings.workers, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
                where, existing = f"a local Ray instance of {settings.workers} CPUs", False
            except ValueError as exc:
                if "existing cluster" not in str(exc):
                    raise
                ray.init(address="auto", log_to_driver=False, runtime_env={"env_vars": env})
                where = "the Ray head already running on this machine (--address auto)"
        else:
            _require_listening(settings.address)
            ray.init(address=settings.address, runtime_env={"env_vars": env}, log_to_driver=False)
    except ConfigError:
        raise
    except Exception as exc:  # Ray's own errors: ConnectionError, RuntimeError, ValueError, ...
        text = strip_ansi(str(exc)).strip().splitlines()
        why = text[0] if text else type(exc).__name__
        if "ray[client]" in why or "ray[client]" in str(exc):
            how = (f"a ray:// address needs the Ray Client: pip install 'ray[client]=={ray.__version__}', or run on a node of "
                   "the cluster with --address HEAD_IP:6379 (or auto)")
        else:
            how = ("start the head with 'ray start --head --port 6379' and pass its address: HEAD_IP:6379 from a node of the "
                   "cluster, auto for the head on this machine, ray://HEAD_IP:10001 with ray[client]")
        raise ConfigError(f"sweep.address {settings.address or ''!r}: cannot connect to Ray ({why}); {how}") from None
    return {"started": True, "existing": existing, "where": where, "cpus": int(ray.cluster_resources().get("CPU", 0))}


def _require_listening(address: str, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` address nothing listens at within ``timeout_s`` (Ray itself retries
    for minutes before it gives up); ``auto`` and ``ray://`` addresses are left to Ray."""
    import socket

    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"sweep.address {address!r}: nothing answers there ({exc}); start the head with "
                          f"'ray start --head --port {port}' and pass the head's IP address") from None


def _run_ray(jobs: list[tuple], settings: SweepSettings, on_done: Callable[[int, dict], None]) -> None:
    import ray

    started = connect_ray(settings)["started"]
    remote = ray.remote(num_cpus=1)(_execute)
    try:
        queue = list(jobs)
        pending: dict[Any, int] = {}
        while queue or pending:
            while queue and len(pending) < settings.workers:
                job = queue.pop(0)
                pending[remote.remote(job)] = job[-1]
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                index = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:  # the task's own exception, as the process backend raises it
                    cause = getattr(exc, "cause", None)
                    raise (cause if isinstance(cause, BaseException) else RuntimeError(strip_ansi(str(exc)))) from None
                on_done(index, outcome)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


def run_sweep(
    config: Mapping,
    out: ResultsDir,
    *,
    trials: list[dict] | None = None,
    task: str | None = None,
    settings: SweepSettings | None = None,
    progress: Progress | None = None,
    subdir: str = "trials",
    batch_task: str | None = None,
) -> list[dict]:
    """Run every trial not yet finished (none with ``settings.finished_only``), then return all
    results sorted by trial id.

    Parameters
    ----------
    config : mapping
        Resolved config; its ``[sweep]`` table supplies the defaults of ``trials``, ``task`` and
        ``settings``; ``experiment.seed`` seeds the trials.
    out : ResultsDir
        Finished trials go to ``<out>/<subdir>/<id>.json``.
    trials : list of dict, optional
        Trials (each with an ``id``); default :func:`load_trials`.
    task : str, optional
        ``"module:function"`` of the task; default ``sweep.task``.
    settings : SweepSettings, optional
        Default :meth:`SweepSettings.from_config`.
    progress : Progress, optional
    subdir : str
        Folder of the trial files (a study running several sweeps gives each its own).
    batch_task : str, optional
        ``"module:function"`` running a chunk of ``settings.batch_size`` trials in one task
        (module docstring); default ``sweep.batch_task`` when ``task`` is not given, else none.

    Returns
    -------
    list of dict
        ``{"id", "index", "trial", "result", "wall_time_s", "key"}`` per trial, sorted by id.

    Raises
    ------
    KeyboardInterrupt
        Interrupted; the trials finished so far are on disk and a rerun skips them.
    """
    seed = int(config["experiment"]["seed"])
    settings = settings or SweepSettings.from_config(config)
    progress = progress or Progress(False)
    if trials is None:
        trials = load_trials(config, np.random.default_rng(seed))
    trials = check_trials(trials, "trials")
    if task is None:
        task = require(config, "sweep.task", str)
        batch_task = batch_task or config["sweep"].get("batch_task")
    resolve(task, "sweep.task")  # fail before any work when the task is not importable
    if batch_task:
        resolve(batch_task, "sweep.batch_task")
    ckey = config_hash(config, EXECUTION_KEYS)
    _remove_partial_writes(out.path(subdir))
    done: dict[str, dict] = {}
    jobs = []
    for index, trial in enumerate(trials):
        record = read_record(out.path(f"{subdir}/{trial['id']}.json"), trial_key(ckey, trial), index)
        if record is not None:
            done[trial["id"]] = record
            continue
        jobs.append((execute_trial, task, config, trial, seed, index))
    if batch_task:
        # chunks of batch_size, smaller when that would leave workers idle (the results are the same)
        n = max(1, min(settings.batch_size, -(-len(jobs) // settings.workers)))
        jobs = [(execute_batch, batch_task, config, [job[3] for job in chunk], seed, [job[-1] for job in chunk])
                for chunk in (jobs[i:i + n] for i in range(0, len(jobs), n))]
    if settings.finished_only:
        return [done[k] for k in sorted(done)]

    bar = progress.bar(len(trials), f"{config['experiment']['name']} trials", initial=len(done))

    def on_done(index: int | list[int], outcome: dict | list[dict]) -> None:
        if received:
            # a signal during an in-process trial: the runner may have swallowed it and returned an
            # INTERRUPTED run, which must not be stored as finished
            raise KeyboardInterrupt("sweep interrupted")
        if isinstance(index, list):  # a chunk
            for i, o in zip(index, outcome):
                on_done(i, o)
            return
        trial = trials[index]
        record = {"id": trial["id"], "index": index, "trial": trial, **outcome, "key": trial_key(ckey, trial)}
        out.write_json(f"{subdir}/{trial['id']}.json", sealed(record))
        done[trial["id"]] = record
        bar.update(1)

    with interrupts_as_keyboard_interrupt() as received:
        try:
            if settings.backend == "ray":
                _run_ray(jobs, settings, on_done)
            else:
                _run_local(jobs, settings.workers, on_done)
        finally:
            bar.close()
    return [done[k] for k in sorted(done)]


def success_rates(records: list[dict], success: tuple[str, ...] = ("converged",)) -> dict[str, float]:
    """Fraction of trials whose result ``methods[m]["status"]`` is in ``success``, per method ``m``
    (the default aggregate of a sweep whose task reports ``{"methods": {m: {"status": ...}}}``)."""
    counts: dict[str, list[int]] = {}
    for r in records:
        for method, outcome in r["result"].get("methods", {}).items():
            c = counts.setdefault(method, [0, 0])
            c[0] += outcome.get("status") in success
            c[1] += 1
    return {m: ok / n for m, (ok, n) in sorted(counts.items())}


def run(config: dict, out: ResultsDir, rng: np.random.Generator, progress: Progress) -> dict:
    """The generic sweep study (``entry = "stereo6d.sweep:run"``): run the ``[sweep]`` trials, write
    ``results.json`` (every trial's result, sorted by id) and return the metrics of
    ``sweep.aggregate`` (default: ``n_trials`` and :func:`success_rates`)."""
    records = run_sweep(config, out, trials=load_trials(config, rng), progress=progress)
    out.write_json("results.json", [{"id": r["id"], "trial": r["trial"], "result": r["result"]} for r in records])
    agg = config["sweep"].get("aggregate")
    if agg:
        metrics = dict(resolve(agg, "sweep.aggregate")(config, records))
    else:
        metrics = {"n_trials": len(records), "success_rate": success_rates(records)}
    return {"metrics": metrics, "trial_wall_time_s": float(sum(r["wall_time_s"] for r in records))}
