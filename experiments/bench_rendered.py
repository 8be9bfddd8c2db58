"""The rendered studies' throughput: the ``stereo6d bench`` keys of the rendered arm and a record of
them beside another state of the code, as a results folder.

Every figure is timed in a fresh interpreter (the start-up, the imports and the plants are part of
what a study pays), running the code of a source tree (``PYTHONPATH``; default this one):

* ``rendered_trial_realtime_factor``: simulated seconds per wall second of one whole trial of E2's
  rendered subset (every method of ``[rendered.methods]``, each run as long as the trial's plan and
  settling, at least ``rendered.duration_s``, the time its results count; the first trial of
  :func:`experiments.monte_carlo.rendered_trials` at the study seed), fixed costs included:
  the wall time of an interpreter that imports the stack, runs the trial and exits, one worker.
* ``rendered_runs_per_hour_2_workers``: E8's quick runs (``--quick``) through the sweep engine with
  two local workers, per wall hour of the sweep;
* ``sweep_speedup_2_workers``: the wall time of the same sweep with one worker over that with two;
* ``rendered_trial_realtime_factor_point_regions``, ``rendered_runs_per_hour_2_workers_point_regions``:
  the first two with only the spheres' boxes of each region rendered (``point_regions`` set; the
  studies' configs set it too, so these equal the first two);
* ``rendered_trial_realtime_factor_whole_regions``, ``rendered_runs_per_hour_2_workers_whole_regions``:
  the first two with whole regions rendered (``point_regions`` off, :data:`VARIANTS`);
* ``sweep_speedup_2_workers_e8_map``: ``sweep_speedup_2_workers`` on the first :data:`MAP_RUNS` runs
  of E8's full map;
* ``rendered_worker_imports_s``, ``e8_worker_imports_s``: what importing every module a worker of
  E2's rendered trials, or of E8's runs, loads costs a fresh interpreter (:func:`worker_imports`);
* ``rendered_sweep_worker_imports_s``, ``e8_sweep_worker_imports_s``: what such a worker imports
  itself as the sweep engine starts it here (forked from the study's process on Linux, it inherits
  the study's modules: :func:`sweep_worker_imports`);
* ``cpu_speedup_2_processes``: the machine's own bound on a 2-worker speed-up
  (:func:`cpu_speedup_2_processes`).

The record (``docs/results/full/bench_rendered``)::

    python -m experiments.bench_rendered --baseline-src /tmp/main_before --baseline-label <commit> \
        --out docs/results/full/bench_rendered

times the figures of the code in ``--baseline-src`` (another state of this repository, e.g. ``git
archive <commit> | tar -x -C /tmp/main_before``) and of this tree alternately, ``--rounds`` times,
so that all see the same machine load: this tree as the studies configure it (``new``: only the
spheres' boxes of each region rendered; records before the studies set ``point_regions`` called
that ``new_point_regions``) and rendering whole regions (``new_whole_regions``:
``rendered.point_regions`` and ``scene.point_regions`` off, :data:`VARIANTS`). Then it measures in this tree the resident
memory of one worker over ``--memory-runs`` consecutive rendered runs (E2's rendered trials
shortened to ``--memory-duration`` s a run at least, in one process), both ways. Writes ``summary.json``
(``metrics``: ``rounds``, per code ``median`` of each figure and of the trial's parts, ``ratio``
of each variant over the baseline, ``same_results`` (``new`` against the baseline),
``results_against_baseline`` (:func:`result_differences`), ``memory`` (as the studies configure it;
``memory_point_regions`` the same measurement, the name of earlier records), ``memory_whole_regions``,
``e8_map`` (``sweep_speedup_2_workers_e8_map`` on ``--map-runs`` runs of this tree, once a round:
medians and ``rounds``)) and ``provenance.json``. Each code's figures include
``rendered_worker_imports_s`` and ``e8_worker_imports_s``, their parts by package
(``rendered_worker_imports_<package>_s`` and ``e8_worker_imports_<package>_s``, ``<package>`` each of
:data:`IMPORT_PACKAGES` or ``other``; :func:`worker_imports`), ``worker_imports_skipped`` and
``dont_write_bytecode``, ``e8_run_slowdown_2_workers`` (the runs' summed time with two workers over
with one) and ``sweep_overhead_2_workers_s`` (the 2-worker sweep's wall time less half its runs'
summed time); this tree's (``new``) also the same imports from a :func:`compiled_copy`
(``*_compiled_s``, this repository's part ``*_own_compiled_s`` against ``*_own_s``), what its sweep
workers import themselves (``rendered_sweep_worker_imports_s``, ``e8_sweep_worker_imports_s``, their
parts, ``sweep_start_method``) and ``cpu_speedup_2_processes``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from stereo6d.results import provenance, write_json

#: This source tree.
SOURCE = Path(__file__).resolve().parents[1]

#: The codes the record times: this tree as the studies configure it (only the spheres' boxes of each
#: region rendered, :class:`sim.plant.VisionSettings` ``point_regions``), and this tree rendering whole
#: regions: name -> (E2 overrides, E8 overrides).
VARIANTS = {"new": ((), ()), "new_whole_regions": (("rendered.point_regions=false",), ("scene.point_regions=false",))}
#: ``point_regions`` set in E2's and E8's configs (the ``*_point_regions`` keys).
POINT_REGIONS = (("rendered.point_regions=true",), ("scene.point_regions=true",))

# Both scripts below count the simulated time of every run through E2's run loop (``simulated``).
_COUNT_SIMULATED = """
simulated = []
def counted_run(plant, controller, settings, **kw):
    result = run_loop(plant, controller, settings, **kw)
    simulated.append(result.steps * settings.control_period)
    return result
run_loop, monte_carlo.run_loop = monte_carlo.run_loop, counted_run
"""

# Run by a fresh interpreter on the code of PYTHONPATH: the first E2 rendered trial at the study seed,
# ``repeats`` times (the first with every fixed cost, the later ones what a worker pays per trial once
# warm); drawing the trial (the study's work, not the worker's) is timed apart. The simulated time is
# counted from the runs' results (a run lasts the plan plus its settling time, at least
# ``rendered.duration_s``, unless it is stopped).
_TRIAL = """
import json, resource, sys, time
t0 = time.perf_counter()
import numpy as np
from experiments import config_path
import experiments.monte_carlo as monte_carlo
from experiments.monte_carlo import rendered_trial, rendered_trials
from stereo6d.experiment import load_config, parse_assignment
""" + _COUNT_SIMULATED + """repeats, overrides = json.loads(sys.stdin.read())
config = load_config(config_path("e2_monte_carlo"), overrides=[parse_assignment(o) for o in overrides])
t1 = time.perf_counter()
trial = rendered_trials(config, np.random.default_rng(config["experiment"]["seed"]))[0]
t_draw = time.perf_counter() - t1
parent_modules = list(sys.modules)  # what E2's process has loaded when it starts its rendered sweep
trials_s = []
for _ in range(repeats):
    ta = time.perf_counter()
    rows = rendered_trial(config, trial, np.random.default_rng(0))["methods"]
    trials_s.append(time.perf_counter() - ta)
r = config["rendered"]
usage = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"imports_s": t1 - t0, "draw_s": t_draw, "trials_s": trials_s, "cpu_s": usage.ru_utime + usage.ru_stime,
                  "sim_s": sum(simulated) / repeats,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "rows": rows, "modules": list(sys.modules), "parent_modules": parent_modules}))
"""

# Defines ``replay(modules, own)``: import ``modules``, each timed, the other packages' first and this
# repository's (``OWN_PACKAGES``) last, each group in the order a worker first imported them (parents
# first). A module's time holds the modules it loads that nothing before it in that order had loaded
# (the first loader pays: scipy's figure includes the numpy submodules it loads), so this
# repository's figure is its own modules' unless one of the others failed to import on its own
# (``skipped``) and was loaded by one of them.
_REPLAY = """
import importlib, json, sys, time
def replay(modules, own):
    seconds, skipped = {}, []
    t0 = time.perf_counter()
    for name in sorted(modules, key=lambda m: m.split(".")[0] in own):  # stable: the order kept in each group
        if name in sys.modules or name == "__main__":
            continue
        t = time.perf_counter()
        try:
            importlib.import_module(name)
        except Exception:
            skipped.append(name)
        top = name.split(".")[0]
        seconds[top] = seconds.get(top, 0.0) + time.perf_counter() - t
    return {"total_s": time.perf_counter() - t0, "seconds": seconds, "skipped": skipped,
            "dont_write_bytecode": bool(sys.flags.dont_write_bytecode)}
"""

# Run by a fresh interpreter on the code of PYTHONPATH: ``replay`` a worker's modules.
_IMPORTS = _REPLAY + """
modules, own = json.loads(sys.stdin.read())
print(json.dumps(replay(modules, own)))
"""

# Run by a fresh interpreter on the code of PYTHONPATH: import the modules a study process has loaded
# when it starts its sweep's workers (``parent``), start one worker as the sweep engine does, and
# ``replay`` in it the modules a worker loads: what that worker imports itself (nothing it inherits).
_STARTED_IMPORTS = _REPLAY + """
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
parent, modules, own = json.loads(sys.stdin.read())
replay(parent, own)
import stereo6d.sweep as sweep
method = sweep.worker_start_method()  # decided after the study's imports, as the engine does
if method == "fork":
    with sweep._worker_environment(), ProcessPoolExecutor(1, mp_context=get_context(method), initializer=sweep.start_worker) as pool:
        print(json.dumps({**pool.submit(replay, modules, own).result(), "start_method": method}))
else:  # a spawned worker is a fresh interpreter: worker_imports is its figure
    print(json.dumps({"start_method": method}))
"""


# E8's quick runs (or the full map's) through the sweep engine with ``workers`` local workers, into a
# temporary folder.
_SWEEP = """
import json, resource, sys, tempfile, time
import numpy as np
from experiments import config_path
from experiments.e8_robustness import trials
from stereo6d.experiment import ResultsDir, load_config, parse_assignment
from stereo6d.sweep import SweepSettings, run_sweep
workers, n_runs, overrides, quick = json.loads(sys.stdin.read())
config = load_config(config_path("e8_robustness"), quick=quick, overrides=[parse_assignment(o) for o in overrides])
planned = trials(config, np.random.default_rng(config["experiment"]["seed"]))
planned = planned if n_runs is None else planned[:n_runs]
parent_modules = list(sys.modules)
with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    records = run_sweep(config, ResultsDir(tmp), trials=planned, settings=SweepSettings(workers=workers))
    wall = time.perf_counter() - t0
usage = resource.getrusage(resource.RUSAGE_SELF if workers == 1 else resource.RUSAGE_CHILDREN)
print(json.dumps({"runs": len(records), "wall_s": wall, "sim_s": sum(r["result"]["t_end_s"] for r in records),
                  "worker_peak_rss_mb": usage.ru_maxrss / 1024.0, "cpu_s": usage.ru_utime + usage.ru_stime,
                  "results": {r["id"]: r["result"] for r in records}, "modules": list(sys.modules),
                  "parent_modules": parent_modules, "trials_wall_s": sum(r["wall_time_s"] for r in records)}))
"""


def _child(code: str, stdin: object, src: Path) -> tuple[dict, float]:
    """Run ``code`` in a fresh interpreter on the source tree ``src``, ``stdin`` as JSON: its JSON
    reply (the last line of its output) and the wall time [s] from start to exit."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], input=json.dumps(stdin), capture_output=True, text=True,
                          env=env, cwd=tempfile.gettempdir(), timeout=3600)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise SystemExit(f"bench_rendered: the child on {src} failed: {last}")
    return json.loads(done.stdout.strip().splitlines()[-1]), wall


def rendered_trial_timing(src: Path = SOURCE, repeats: int = 1, overrides: tuple[str, ...] = ()) -> dict:
    """The first trial of E2's rendered subset (:func:`experiments.monte_carlo.rendered_trials` at the
    study seed) in a fresh interpreter on ``src`` (E2's config with ``overrides``, ``KEY=VALUE``),
    ``repeats`` times in a row: ``wall_s`` the
    interpreter's whole wall time [s], ``imports_s``, ``draw_s``, ``trials_s`` (each trial's),
    ``sim_s`` the simulated time of one trial, ``realtime_factor`` ``sim_s`` over the wall time of the
    first trial with every fixed cost (``wall_s`` less the draw and the later trials),
    ``warm_realtime_factor`` (the later trials'), ``cpu_s`` (the interpreter's, less disturbed by other
    jobs than the wall time), ``peak_rss_mb``, ``rows`` (the trial's results) and ``modules`` (every
    module the interpreter had loaded at the end, in the order it loaded them)."""
    reply, wall = _child(_TRIAL, [int(repeats), list(overrides)], src)
    first = wall - reply["draw_s"] - sum(reply["trials_s"][1:])
    out = {**reply, "wall_s": wall, "realtime_factor": reply["sim_s"] / first}
    if repeats > 1:
        out["warm_realtime_factor"] = reply["sim_s"] / statistics.median(reply["trials_s"][1:])
    return out


#: This repository's packages, imported last by :func:`worker_imports`.
OWN_PACKAGES = ("stereo6d", "sim", "experiments")
#: The packages :func:`worker_imports` names apart; the others are summed as ``other``.
IMPORT_PACKAGES = ("numpy", "pinocchio", "coal", "cv2", "pybullet", "scipy", "filterpy", *OWN_PACKAGES)


def worker_imports(modules: list[str], src: Path = SOURCE) -> dict:
    """What importing ``modules`` (every module a worker had loaded after its work, in the order it
    loaded them: ``rendered_trial_timing()["modules"]``) costs a fresh interpreter on ``src``:
    ``total_s`` [s] (the interpreter's own start-up and the replay's own ``json`` excluded),
    ``by_package`` [s] (each of :data:`IMPORT_PACKAGES`, the rest as ``other``; the first loader
    pays, the other packages imported before :data:`OWN_PACKAGES`), ``modules`` (how many),
    ``skipped`` (names that would not import on their own) and ``dont_write_bytecode`` (whether the
    environment keeps Python from writing compiled sources: then every interpreter compiles this
    repository's modules, unless their ``.pyc`` files exist, see :func:`compiled_copy`)."""
    reply, _ = _child(_IMPORTS, [list(modules), list(OWN_PACKAGES)], src)
    return _replayed(reply, modules)


def _replayed(reply: dict, modules: list[str]) -> dict:
    # a replay's reply (_REPLAY) as worker_imports returns it
    by_package = {p: reply["seconds"].get(p, 0.0) for p in IMPORT_PACKAGES}
    by_package["other"] = sum(v for k, v in reply["seconds"].items() if k not in IMPORT_PACKAGES)
    return {"total_s": reply["total_s"], "by_package": by_package, "modules": len(modules),
            "skipped": reply["skipped"], "dont_write_bytecode": reply["dont_write_bytecode"]}


def sweep_worker_imports(parent_modules: list[str], modules: list[str], src: Path = SOURCE) -> dict:
    """What a worker the sweep engine starts imports itself (:func:`stereo6d.sweep.worker_start_method`):
    a fresh interpreter on ``src`` imports ``parent_modules`` (what a study process has loaded when it
    starts its sweep), starts one worker as the engine does and replays ``modules`` in it (every
    module a worker had loaded after its work). Returns what :func:`worker_imports` does, of that
    worker's own imports (a forked worker inherits the rest), and ``start_method``; a spawned worker
    is a fresh interpreter, its figure :func:`worker_imports`'s."""
    reply, _ = _child(_STARTED_IMPORTS, [list(parent_modules), list(modules), list(OWN_PACKAGES)], src)
    if reply["start_method"] != "fork":
        return {**worker_imports(modules, src), "start_method": reply["start_method"]}
    return {**_replayed(reply, modules), "start_method": reply["start_method"]}


def compiled_copy(src: Path, dest: Path) -> Path:
    """A copy of the source tree ``src``'s :data:`OWN_PACKAGES` in the folder ``dest``, every module
    compiled to ``.pyc`` (what an interpreter reads instead of compiling the sources, even where the
    environment keeps it from writing them). Returns ``dest``."""
    import compileall
    import shutil

    for package in OWN_PACKAGES:
        shutil.copytree(src / package, dest / package, ignore=shutil.ignore_patterns("__pycache__"))
    if not compileall.compile_dir(str(dest), quiet=1):
        raise SystemExit(f"bench_rendered: compiling the copy of {src} failed")
    return dest


def e8_sweep(workers: int, src: Path = SOURCE, n_runs: int | None = None, overrides: tuple[str, ...] = (),
                   quick: bool = True) -> dict:
    """E8's quick runs (the first ``n_runs``, default all; with ``quick`` False the full map's)
    through the sweep engine with ``workers`` local workers, in a fresh interpreter on ``src`` (E8's
    config with ``overrides``, ``KEY=VALUE``): ``runs``, ``wall_s`` of the sweep, ``sim_s``,
    ``worker_peak_rss_mb`` (the largest worker's), ``cpu_s`` (the workers'), ``results`` by run id,
    ``runs_per_hour`` and ``modules`` (the modules the interpreter had loaded at the end, in the
    order it loaded them: with one worker, which runs in that interpreter, every module the runs
    need and the sweep engine's)."""
    reply, _ = _child(_SWEEP, [int(workers), n_runs, list(overrides), bool(quick)], src)
    return {**reply, "runs_per_hour": 3600.0 * reply["runs"] / reply["wall_s"]}


def rendered_worker_imports_s() -> float:
    """What a rendered worker's imports cost [s]: every module one whole E2 rendered trial (every
    method) leaves loaded, imported by a fresh interpreter (:func:`worker_imports`); the trial is run
    to learn those modules. Key ``rendered_worker_imports_s``."""
    return worker_imports(rendered_trial_timing()["modules"])["total_s"]


def e8_worker_imports_s() -> float:
    """What an E8 worker's imports cost [s]: every module E8's quick runs through a one-worker sweep
    (in one interpreter) leave loaded, imported by a fresh interpreter (:func:`worker_imports`). Key
    ``e8_worker_imports_s``."""
    return worker_imports(_e8_quick_sweep(1)["modules"])["total_s"]


def rendered_sweep_worker_imports_s() -> float:
    """What a sweep worker of E2's rendered trials imports itself [s] (:func:`sweep_worker_imports`):
    E2's process has imported the study, the trial leaves the rest. Key ``rendered_sweep_worker_imports_s``."""
    trial = rendered_trial_timing()
    return sweep_worker_imports(trial["parent_modules"], trial["modules"])["total_s"]


def e8_sweep_worker_imports_s() -> float:
    """What a sweep worker of E8's runs imports itself [s] (:func:`sweep_worker_imports`): E8's process
    has imported the study, a one-worker sweep of its quick runs leaves the rest. Key
    ``e8_sweep_worker_imports_s``."""
    one = _e8_quick_sweep(1)
    return sweep_worker_imports(one["parent_modules"], one["modules"])["total_s"]


def rendered_trial_realtime_factor() -> float:
    """Simulated seconds per wall second of one whole E2 rendered trial, fixed costs included, one
    worker (:func:`rendered_trial_timing`). Key ``rendered_trial_realtime_factor``."""
    return rendered_trial_timing()["realtime_factor"]


@functools.lru_cache(maxsize=4)
def _e8_quick_sweep(workers: int, overrides: tuple[str, ...] = ()) -> dict:
    return e8_sweep(workers, overrides=overrides)


def rendered_runs_per_hour_2_workers() -> float:
    """E8's quick runs per wall hour through the sweep engine with 2 local workers
    (:func:`e8_sweep`). Key ``rendered_runs_per_hour_2_workers``."""
    return _e8_quick_sweep(2)["runs_per_hour"]


def sweep_speedup_2_workers() -> float:
    """Wall-time speed-up of E8's quick runs through the sweep engine from 1 to 2 local workers
    (:func:`e8_sweep`): rendered tasks. Key ``sweep_speedup_2_workers``."""
    return _e8_quick_sweep(1)["wall_s"] / _e8_quick_sweep(2)["wall_s"]


# Run by a fresh interpreter: ``units`` of pure-Python arithmetic (about 0.5 s each); prints when it
# started and ended them on the system's monotonic clock (one clock for every process).
_CPU = """
import json, sys, time
units = json.loads(sys.stdin.read())
t0 = time.monotonic()
x = 0
for i in range(units * 5_000_000):
    x += i * i
print(json.dumps([t0, time.monotonic()]))
"""


def cpu_speedup_2_processes(repeats: int = 3) -> float:
    """The machine's own bound on a 2-worker speed-up: the wall time of one interpreter doing two
    units of pure-Python arithmetic over that of two interpreters doing one unit each at once (no
    memory traffic, nothing shared), the medians of ``repeats`` alternations (the speed of this
    machine's cores drifts within seconds). 2 on two free, equal cores; less where the cores are
    shared with other work or run at unequal speeds. Key ``cpu_speedup_2_processes``."""
    from concurrent.futures import ThreadPoolExecutor

    alone, pair = [], []
    with ThreadPoolExecutor(2) as pool:
        for _ in range(repeats):
            (start, end), _ = _child(_CPU, 2, SOURCE)
            alone.append(end - start)
            # the arithmetic only, not the interpreters' start: from the first start to the last end
            stamps = [reply for reply, _ in pool.map(lambda _: _child(_CPU, 1, SOURCE), range(2))]
            pair.append(max(e for _, e in stamps) - min(s for s, _ in stamps))
    return statistics.median(alone) / statistics.median(pair)


#: Runs of E8's full map timed by ``sweep_speedup_2_workers_e8_map``: enough that a worker's start
#: (interpreter, imports, plant: about 1.5 s) and the split of unequal runs weigh little.
MAP_RUNS = 24


def e8_map_speedup(n_runs: int = MAP_RUNS) -> dict:
    """The first ``n_runs`` runs of E8's full map through the sweep engine with 1 and then 2 local
    workers (:func:`e8_sweep` with ``quick`` False): ``runs``, ``wall_s_1_worker``,
    ``wall_s_2_workers`` [s], ``sweep_speedup_2_workers_e8_map`` (their ratio),
    ``runs_per_hour_2_workers`` and ``results_equal_across_workers``."""
    one, two = (e8_sweep(w, n_runs=n_runs, quick=False) for w in (1, 2))
    return {"runs": two["runs"], "wall_s_1_worker": one["wall_s"], "wall_s_2_workers": two["wall_s"],
            "sweep_speedup_2_workers_e8_map": one["wall_s"] / two["wall_s"], "runs_per_hour_2_workers": two["runs_per_hour"],
            "results_equal_across_workers": one["results"] == two["results"]}


def sweep_speedup_2_workers_e8_map() -> float:
    """Wall-time speed-up of the first :data:`MAP_RUNS` runs of E8's full map from 1 to 2 local
    workers (:func:`e8_map_speedup`). E8's 6 quick runs last 2.5-3.7 s each with point regions, so
    there a worker's start and the 3-3 split bound the speed-up of ``sweep_speedup_2_workers``. Key
    ``sweep_speedup_2_workers_e8_map``."""
    return e8_map_speedup()["sweep_speedup_2_workers_e8_map"]


def rendered_trial_realtime_factor_point_regions() -> float:
    """:func:`rendered_trial_realtime_factor` with only the spheres' boxes of each region rendered
    (``rendered.point_regions``, :data:`VARIANTS`). Key ``rendered_trial_realtime_factor_point_regions``."""
    return rendered_trial_timing(overrides=POINT_REGIONS[0])["realtime_factor"]


def rendered_runs_per_hour_2_workers_point_regions() -> float:
    """:func:`rendered_runs_per_hour_2_workers` with only the spheres' boxes of each region rendered
    (``scene.point_regions``, :data:`VARIANTS`). Key ``rendered_runs_per_hour_2_workers_point_regions``."""
    return _e8_quick_sweep(2, POINT_REGIONS[1])["runs_per_hour"]


def rendered_trial_realtime_factor_whole_regions() -> float:
    """:func:`rendered_trial_realtime_factor` with whole regions rendered (``rendered.point_regions``
    off, :data:`VARIANTS`). Key ``rendered_trial_realtime_factor_whole_regions``."""
    return rendered_trial_timing(overrides=VARIANTS["new_whole_regions"][0])["realtime_factor"]


def rendered_runs_per_hour_2_workers_whole_regions() -> float:
    """:func:`rendered_runs_per_hour_2_workers` with whole regions rendered (``scene.point_regions``
    off, :data:`VARIANTS`). Key ``rendered_runs_per_hour_2_workers_whole_regions``."""
    return _e8_quick_sweep(2, VARIANTS["new_whole_regions"][1])["runs_per_hour"]


# One interpreter, ``n_runs`` consecutive rendered runs on its reused plant: E2's rendered trials
# shortened to ``duration_s`` each at least, every method a run, trial after trial; the resident set and the
# simulated time after each.
_MEMORY = """
import json, os, sys
import numpy as np
from experiments import config_path
import experiments.monte_carlo as monte_carlo
from experiments.monte_carlo import rendered_trial, rendered_trials
""" + _COUNT_SIMULATED + """from stereo6d.experiment import load_config, parse_assignment
n_runs, duration_s, extra = json.loads(sys.stdin.read())
overrides = [f"rendered.duration_s={duration_s}", f"rendered.n_trials={max(1, -(-n_runs // 4))}", *extra]
config = load_config(config_path("e2_monte_carlo"), overrides=[parse_assignment(o) for o in overrides])
page_mb = os.sysconf("SC_PAGE_SIZE") / 2**20
rss = []
for trial in rendered_trials(config, np.random.default_rng(config["experiment"]["seed"])):
    for name, m in config["rendered"]["methods"].items():
        if len(rss) < n_runs:
            rendered_trial({**config, "rendered": {**config["rendered"], "methods": {name: m}}}, trial, np.random.default_rng(0))
            with open("/proc/self/statm") as f:
                rss.append(int(f.read().split()[1]) * page_mb)
print(json.dumps([rss, simulated, list(sys.modules)]))
"""


def memory_over_runs(n_runs: int, duration_s: float, src: Path = SOURCE, overrides: tuple[str, ...] = ()) -> dict:
    """Resident memory of one fresh interpreter on ``src`` over ``n_runs`` consecutive rendered runs
    on its reused plant: E2's rendered trials (every method a run; E2's config with ``overrides``)
    shortened to ``duration_s`` [s] each at least (a run lasts its trial's plan and settling), trial
    after trial. Returns ``runs``, ``duration_s``, ``sim_s_per_run`` (the mean simulated time of a run
    [s]), ``rss_mb`` after each run [MB] (``/proc/self/statm``), its first and last values,
    ``growth_mb_per_100_runs`` (least-squares slope over the second half) and ``modules`` (those
    loaded at the end)."""
    import numpy as np

    (rss, simulated, modules), _ = _child(_MEMORY, [int(n_runs), float(duration_s), list(overrides)], src)
    half = np.arange(len(rss) // 2, len(rss))
    slope = float(np.polyfit(half, np.array(rss)[half], 1)[0]) if len(half) > 1 else 0.0
    return {"runs": len(rss), "duration_s": duration_s, "sim_s_per_run": float(np.mean(simulated)), "rss_mb": rss, "rss_first_mb": rss[0], "rss_last_mb": rss[-1],
            "growth_mb_per_100_runs": 100.0 * slope, "modules": modules}


def result_differences(rows: dict, baseline_rows: dict, e8: dict, baseline_e8: dict) -> dict:
    """How the results of one code differ from the baseline's: the E2 trial's rows (``rows``, by
    method) and E8's quick runs (``e8``, by run id): whether they are equal, the runs whose success
    flag differs, and the largest differences of their final (E2) and peak and final (E8) errors."""
    def largest(a: dict, b: dict, keys: tuple[str, ...]) -> dict:
        return {k: max((abs(float(a[i][k]) - float(b[i][k])) for i in a), default=0.0) for k in keys}

    return {"rendered_trial_equal": rows == baseline_rows, "e8_quick_equal": e8 == baseline_e8,
            "rendered_trial_success_differs": sorted(m for m in rows if rows[m]["success"] != baseline_rows[m]["success"]),
            "e8_quick_success_differs": sorted(i for i in e8 if e8[i]["success"] != baseline_e8[i]["success"]),
            "rendered_trial_largest": largest(rows, baseline_rows, ("final_position_error_m", "final_rotation_error_deg")),
            "e8_quick_largest": largest(e8, baseline_e8, ("peak_error_mm", "peak_error_deg", "final_error_mm", "final_error_deg"))}


def _round_figures(src: Path, e2_overrides: tuple[str, ...], e8_overrides: tuple[str, ...], n_runs: int | None,
                   compiled: Path | None) -> dict:
    """One round's figures of one code (:func:`record`); with ``compiled`` (a :func:`compiled_copy`
    of ``src``, this tree) also its workers' imports from compiled modules, alternately with the
    sources, what its sweep workers import themselves and the machine's bound beside its sweeps."""
    trial = rendered_trial_timing(src, repeats=2, overrides=e2_overrides)
    one, two = e8_sweep(1, src, n_runs, e8_overrides), e8_sweep(2, src, n_runs, e8_overrides)
    ceiling = cpu_speedup_2_processes() if compiled is not None else None
    imports, e8_imports = worker_imports(trial["modules"], src), worker_imports(one["modules"], src)
    figures = {
        "rendered_worker_imports_s": imports["total_s"],
        **{f"rendered_worker_imports_{p}_s": v for p, v in imports["by_package"].items()},
        "e8_worker_imports_s": e8_imports["total_s"],
        **{f"e8_worker_imports_{p}_s": v for p, v in e8_imports["by_package"].items()},
        "worker_imports_skipped": sorted({*imports["skipped"], *e8_imports["skipped"]}),
        "dont_write_bytecode": imports["dont_write_bytecode"],
        "rendered_trial_realtime_factor": trial["realtime_factor"],
        "rendered_trial_sim_s": trial["sim_s"],
        "rendered_trial_warm_realtime_factor": trial["warm_realtime_factor"],
        "rendered_trial_wall_s": trial["wall_s"] - sum(trial["trials_s"][1:]),
        "rendered_trial_imports_s": trial["imports_s"],
        "rendered_trial_peak_rss_mb": trial["peak_rss_mb"],
        "rendered_trial_cpu_s": trial["cpu_s"],
        "e8_quick_cpu_s_1_worker": one["cpu_s"],
        "rendered_runs_per_hour_2_workers": two["runs_per_hour"],
        "rendered_runs_per_hour_1_worker": one["runs_per_hour"],
        "sweep_speedup_2_workers": one["wall_s"] / two["wall_s"],
        # each run's own time with two at once over with one, and the sweep's time beyond an even
        # split of its runs' summed time (the workers' start and an uneven split): the machine's
        # part of a speed-up below 2 and the engine's
        "e8_run_slowdown_2_workers": two["trials_wall_s"] / one["trials_wall_s"],
        "sweep_overhead_2_workers_s": two["wall_s"] - two["trials_wall_s"] / 2,
        "e8_quick_runs": two["runs"], "e8_quick_sim_s": two["sim_s"],
        "e8_worker_peak_rss_mb": two["worker_peak_rss_mb"],
        "rendered_trial_rows": trial["rows"],
        "e8_results_equal_across_workers": one["results"] == two["results"],
        "e8_results": two["results"],
    }
    if compiled is not None:
        figures["cpu_speedup_2_processes"] = ceiling
        for key, runs in (("rendered", trial), ("e8", one)):
            got = sweep_worker_imports(runs["parent_modules"], runs["modules"], src)
            figures[f"{key}_sweep_worker_imports_s"] = got["total_s"]
            figures.update({f"{key}_sweep_worker_imports_{p}_s": v for p, v in got["by_package"].items()})
            figures["sweep_start_method"] = got["start_method"]
        for key, modules in (("rendered_worker_imports", trial["modules"]), ("e8_worker_imports", one["modules"])):
            got = worker_imports(modules, compiled)
            figures[f"{key}_compiled_s"] = got["total_s"]
            figures[f"{key}_own_compiled_s"] = sum(got["by_package"][p] for p in OWN_PACKAGES)
            figures[f"{key}_own_s"] = sum(figures[f"{key}_{p}_s"] for p in OWN_PACKAGES)
    return figures


def record(baseline: Path | None, rounds: int, memory_runs: int, memory_duration_s: float, n_runs: int | None,
           map_runs: int = MAP_RUNS) -> dict:
    """The metrics of ``summary.json`` (module docstring)."""
    codes = {name: (SOURCE, *o) for name, o in VARIANTS.items()}
    if baseline is not None:
        codes = {"baseline": (baseline, (), ()), **codes}
    per_round, maps = [], []
    with tempfile.TemporaryDirectory() as tmp:
        compiled = compiled_copy(SOURCE, Path(tmp))
        for _ in range(rounds):
            figures = {}
            for name, (src, e2_overrides, e8_overrides) in codes.items():
                figures[name] = _round_figures(src, e2_overrides, e8_overrides, n_runs, compiled if name == "new" else None)
            per_round.append(figures)
            if map_runs:
                maps.append(e8_map_speedup(map_runs))

    def numeric(name: str) -> list[str]:
        return [k for k, v in per_round[0][name].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]

    keys = numeric("baseline" if baseline is not None else "new")
    median = {name: {k: statistics.median(r[name][k] for r in per_round) for k in numeric(name)} for name in codes}
    metrics: dict = {"rounds": [{name: {k: v for k, v in r[name].items() if k != "e8_results"} for name in codes}
                                for r in per_round], "median": median}
    if baseline is not None:
        metrics["ratio"] = {name: {k: median[name][k] / median["baseline"][k] for k in keys if median["baseline"][k]}
                            for name in VARIANTS}
        last = per_round[-1]
        metrics["same_results"] = {"rendered_trial": last["new"]["rendered_trial_rows"] == last["baseline"]["rendered_trial_rows"],
                                   "e8_quick": last["new"]["e8_results"] == last["baseline"]["e8_results"]}
        metrics["results_against_baseline"] = {
            name: result_differences(last[name]["rendered_trial_rows"], last["baseline"]["rendered_trial_rows"],
                                     last[name]["e8_results"], last["baseline"]["e8_results"]) for name in VARIANTS}

    def memory(overrides: tuple[str, ...] = ()) -> dict:
        return {k: v for k, v in memory_over_runs(memory_runs, memory_duration_s, overrides=overrides).items() if k != "modules"}

    metrics["memory"] = memory()
    metrics["memory_point_regions"] = metrics["memory"]  # the studies render point regions
    metrics["memory_whole_regions"] = memory(VARIANTS["new_whole_regions"][0])
    if maps:
        metrics["e8_map"] = {**{k: statistics.median(m[k] for m in maps) for k in maps[0] if not isinstance(maps[0][k], bool)},
                             "results_equal_across_workers": all(m["results_equal_across_workers"] for m in maps), "rounds": maps}
    return metrics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_rendered", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="results folder (summary.json, provenance.json)")
    p.add_argument("--baseline-src", type=Path, help="another source tree of this repository to time beside this one")
    p.add_argument("--baseline-label", help="what the baseline tree is (e.g. its commit), kept in provenance.json")
    p.add_argument("--rounds", type=int, default=2, help="alternations of the two codes (default 2)")
    p.add_argument("--e8-runs", type=int, help="the first N of E8's quick runs (default all)")
    p.add_argument("--map-runs", type=int, default=MAP_RUNS,
                   help=f"runs of E8's full map for sweep_speedup_2_workers_e8_map, this tree, each round (default {MAP_RUNS}; 0: none)")
    p.add_argument("--memory-runs", type=int, default=200, help="consecutive runs of the memory figure (default 200)")
    p.add_argument("--memory-duration", type=float, default=0.5,
                   help="rendered.duration_s of each of them (default 0.5; a run lasts its plan and settling at least)")
    args = p.parse_args(argv)
    if (args.rounds < 1 or args.memory_runs < 2 or not args.memory_duration > 0 or args.map_runs < 0
            or (args.e8_runs is not None and args.e8_runs < 1)):
        p.error("--rounds must be >= 1, --memory-runs >= 2, --memory-duration > 0, --map-runs >= 0 and --e8-runs >= 1")
    if args.baseline_src is not None and not (args.baseline_src / "experiments" / "monte_carlo.py").is_file():
        p.error(f"--baseline-src: expected a source tree of this repository, got {args.baseline_src}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    metrics = record(args.baseline_src, args.rounds, args.memory_runs, args.memory_duration, args.e8_runs, args.map_runs)
    info = provenance()
    info["baseline_src"] = None if args.baseline_src is None else str(args.baseline_src)
    info["baseline_label"] = args.baseline_label
    info["load_1min_at_end"] = os.getloadavg()[0]
    write_json(out / "provenance.json", info)
    write_json(out / "summary.json", {"name": "bench_rendered", "status": "completed", "metrics": metrics,
                                      "wall_time_s": time.perf_counter() - t0})
    print(json.dumps({k: v for k, v in metrics.items() if k != "rounds"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
