"""Tests of stereo6d.sweep: determinism across workers and backends, resume, interruption."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stereo6d.errors import ConfigError
from stereo6d.experiment import ResultsDir, load_config, run_experiment
from stereo6d.sweep import SweepSettings, check_trials, load_trials, run_sweep, success_rates, trial_seed_sequence
from test_experiment import cli_env, signal_cli  # the signalled-subprocess helper



# ------------------------------------------------------------- trial generator and task of the configs
def make_trials(config, rng):
    n = config["sweep"]["n_trials"]
    return [{"id": f"t{i:02d}", "x": float(v)} for i, v in enumerate(rng.uniform(-1, 1, n))]


def square_task(config, trial, rng):
    """A CPU-light trial; logs each execution to ``sweep.log`` (when set) and sleeps ``sweep.sleep_s``."""
    log = config["sweep"].get("log")
    if log:
        with open(log, "a") as f:
            f.write(trial["id"] + "\n")
    if trial["id"] == config["sweep"].get("fail_on"):
        raise RuntimeError(f"trial {trial['id']} failed")
    try:
        time.sleep(config["sweep"].get("sleep_s", 0.0))
    except KeyboardInterrupt:
        # like the closed-loop runner: an interrupted trial returns (a partial result) instead of raising
        return {"swallowed_interrupt": True}
    draws = rng.normal(size=3)
    status = "converged" if trial["x"] + draws[0] > 0 else "diverged"
    return {"y": trial["x"] ** 2, "draws": draws.tolist(), "methods": {"a": {"status": status}, "b": {"status": "converged"}}}


def _write_config(tmp_path: Path, n: int = 6, **sweep) -> Path:
    lines = [
        '[experiment]\nname = "sq"\nentry = "stereo6d.sweep:run"\nseed = 3\n',
        '[sweep]\ntrials = "test_sweep:make_trials"\ntask = "test_sweep:square_task"',
        f"n_trials = {n}",
    ]
    lines += [f"{k} = {json.dumps(v)}" for k, v in sweep.items()]
    path = tmp_path / "sq.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _results(records):
    return [(r["id"], r["result"]) for r in records]


def test_trial_seed_sequence_matches_spawn():
    children = np.random.SeedSequence(11).spawn(5)
    for i, child in enumerate(children):
        assert np.array_equal(trial_seed_sequence(11, i).generate_state(4), child.generate_state(4))


@pytest.mark.parametrize(
    ("trials", "match"),
    [
        ([{"id": "a"}, {"id": "a"}], r"\[1\]\.id: duplicate"),
        ([{"id": "a/b"}], r"\[0\]\.id: expected"),
        ([{"x": 1}], r"\[0\]\.id: expected"),
        ({"not": "a list"}, "expected a list"),
    ],
)
def test_check_trials_names_the_bad_entry(trials, match):
    with pytest.raises(ConfigError, match=match):
        check_trials(trials, "trials")


def test_settings_are_validated():
    with pytest.raises(ConfigError, match="sweep.workers"):
        SweepSettings(workers=0)
    with pytest.raises(ConfigError, match="sweep.backend"):
        SweepSettings(backend="slurm")


def test_trial_file_is_read_relative_to_the_config(tmp_path):
    (tmp_path / "trials.json").write_text(json.dumps({"trials": [{"id": "b", "x": 0.5}, {"id": "a", "x": -0.5}]}))
    path = tmp_path / "f.toml"
    path.write_text('[experiment]\nname = "f"\nentry = "stereo6d.sweep:run"\n[sweep]\ntrial_file = "trials.json"\ntask = "test_sweep:square_task"\n')
    config = load_config(path)
    assert [t["id"] for t in load_trials(config, np.random.default_rng(0))] == ["b", "a"]
    records = run_sweep(config, ResultsDir(tmp_path / "out"))
    assert [r["id"] for r in records] == ["a", "b"]  # merged sorted by id
    assert records[0]["result"]["y"] == 0.25


def test_two_processes_give_the_results_of_one(tmp_path):
    config = load_config(_write_config(tmp_path, n=6))
    serial = run_sweep(config, ResultsDir(tmp_path / "w1"), settings=SweepSettings(workers=1))
    parallel = run_sweep(config, ResultsDir(tmp_path / "w2"), settings=SweepSettings(workers=2))
    assert _results(serial) == _results(parallel)
    assert len({tuple(r["result"]["draws"]) for r in serial}) == 6  # every trial has its own stream


#: Set by a test in its own process: a forked worker sees it, a spawned one imports this module afresh.
INHERITED: dict[str, str] = {}


def origin_task(config, trial, rng):
    """What the worker running it inherited: :data:`INHERITED`, and its BLAS threads."""
    from threadpoolctl import threadpool_info

    return {**square_task(config, trial, rng), "inherited": INHERITED.get("mark"),
            "blas_threads": sorted({p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"})}


def start_methods(folder: str) -> dict:
    """A 2-worker sweep of :func:`origin_task` forked from this process (its BLAS at two threads, which
    the workers must lower) and one beside a running thread; run in a fresh interpreter, where no
    other test's thread can be left."""
    import threading

    from threadpoolctl import threadpool_limits

    from stereo6d.sweep import worker_start_method

    config = load_config(_write_config(Path(folder), n=4))
    INHERITED["mark"] = "set in the parent"
    methods, records = [], []
    with threadpool_limits(2):
        methods.append(worker_start_method())
        records.append(run_sweep(config, ResultsDir(Path(folder) / "fork"), task="test_sweep:origin_task",
                                 settings=SweepSettings(workers=2)))
    stop = threading.Event()
    beside = threading.Thread(target=stop.wait)
    beside.start()
    try:
        methods.append(worker_start_method())
        records.append(run_sweep(config, ResultsDir(Path(folder) / "spawn"), task="test_sweep:origin_task",
                                 settings=SweepSettings(workers=2)))
    finally:
        stop.set()
        beside.join()
    return {"methods": methods, "results": [[(r["id"], r["result"]) for r in rs] for rs in records]}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers fork on Linux only")
def test_workers_fork_from_a_single_threaded_process_and_spawn_beside_a_thread(tmp_path):
    code = f"import json, test_sweep; print(json.dumps(test_sweep.start_methods({str(tmp_path)!r})))"
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parent, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])},
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["methods"] == ["fork", "spawn"]
    forked, spawned = got["results"]
    assert [r["inherited"] for _, r in forked] == ["set in the parent"] * 4
    assert [r["inherited"] for _, r in spawned] == [None] * 4
    assert all(r["blas_threads"] == [1] for _, r in forked + spawned)  # one BLAS thread per worker
    strip = [[(i, {k: v for k, v in r.items() if k != "inherited"}) for i, r in rs] for rs in (forked, spawned)]
    assert strip[0] == strip[1]


def _stopped_at_t03(tmp_path: Path):
    """A sweep of 5 trials whose task failed on t03: (config, results folder, execution log)."""
    log = tmp_path / "log.txt"
    config = load_config(_write_config(tmp_path, n=5, log=str(log), fail_on="t03"))
    out = ResultsDir(tmp_path / "out")
    with pytest.raises(RuntimeError, match="t03"):
        run_sweep(config, out)
    return config, out, log


def test_a_rerun_skips_finished_trials_and_redoes_changed_ones(tmp_path):
    config, out, log = _stopped_at_t03(tmp_path)
    assert sorted(p.stem for p in (tmp_path / "out" / "trials").glob("*.json")) == ["t00", "t01", "t02"]
    config["sweep"]["fail_on"] = ""  # what the task does changed: every key changes...
    log.write_text("")
    run_sweep(config, out)
    assert len(log.read_text().split()) == 5  # ...so nothing is reused
    log.write_text("")
    config["sweep"]["workers"] = 2  # how it runs does not invalidate finished trials
    records = run_sweep(config, out, settings=SweepSettings(workers=2))
    assert log.read_text() == "" and len(records) == 5


def test_finished_only_reports_the_finished_trials_and_runs_none(tmp_path):
    config, out, log = _stopped_at_t03(tmp_path)
    log.write_text("")
    config["sweep"]["finished_only"] = True  # an execution key: the finished trials keep their keys
    records = run_sweep(config, out)
    assert log.read_text() == "" and [r["id"] for r in records] == ["t00", "t01", "t02"]
    assert _results(records) == _results(run_sweep(config, out, settings=SweepSettings(finished_only=True)))


def test_generic_sweep_study_writes_results_and_success_rates(tmp_path):
    config = load_config(_write_config(tmp_path, n=4))
    summary = run_experiment(config, tmp_path / "out", progress=False)
    merged = json.loads((tmp_path / "out" / "results.json").read_text())
    assert [r["id"] for r in merged] == ["t00", "t01", "t02", "t03"]
    assert summary["metrics"]["n_trials"] == 4
    assert summary["metrics"]["success_rate"]["b"] == 1.0
    n_ok = sum(r["result"]["methods"]["a"]["status"] == "converged" for r in merged)
    assert summary["metrics"]["success_rate"]["a"] == pytest.approx(n_ok / 4)


def test_success_rates_counts_per_method():
    recs = [{"result": {"methods": {"a": {"status": s}}}} for s in ("converged", "diverged", "converged", "max_steps")]
    assert success_rates(recs) == {"a": 0.5}
    assert success_rates(recs, ("converged", "max_steps")) == {"a": 0.75}


@pytest.mark.parametrize(("sig", "workers"), [(signal.SIGTERM, 2), (signal.SIGINT, 2), (signal.SIGTERM, 1)])
def test_a_signalled_sweep_resumes_where_it_stopped(tmp_path, sig, workers):
    log = tmp_path / "log.txt"
    path = _write_config(tmp_path, n=8, log=str(log), sleep_s=0.2)
    out = tmp_path / "out"
    args = ["sweep", str(path), "--workers", str(workers), "--out", str(out), "--no-progress"]
    code = signal_cli(args, lambda: len(list((out / "trials").glob("*.json"))) >= 2, sig)
    assert code == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    finished = {p.stem for p in (out / "trials").glob("*.json")}
    assert 2 <= len(finished) < 8
    log.write_text("")
    done = subprocess.run([sys.executable, "-m", "stereo6d.cli", *args], env=cli_env(), capture_output=True, timeout=120)
    assert done.returncode == 0, done.stderr.decode()
    rerun = set(log.read_text().split())
    assert rerun.isdisjoint(finished) and rerun | finished == {f"t{i:02d}" for i in range(8)}
    assert json.loads((out / "summary.json").read_text())["metrics"]["n_trials"] == 8
    results = [json.loads(p.read_text())["result"] for p in (out / "trials").glob("*.json")]
    assert not any(r.get("swallowed_interrupt") for r in results)  # no interrupted trial kept as finished


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signalled_sweep_stops_its_running_workers(tmp_path, sig):
    """Signalled while both workers run a long trial, the sweep stops them instead of waiting for their
    trials (they would sleep 300 s; signal_cli waits 60 s for the exit)."""
    log = tmp_path / "log.txt"
    path = _write_config(tmp_path, n=4, log=str(log), sleep_s=300.0)
    out = tmp_path / "out"
    args = ["sweep", str(path), "--workers", "2", "--out", str(out), "--no-progress"]
    code = signal_cli(args, lambda: log.exists() and len(log.read_text().split()) >= 2, sig)
    assert code == 130
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    assert not list((out / "trials").glob("*.json"))


@pytest.mark.parametrize("workers", [2, pytest.param(1, marks=pytest.mark.slow)])
def test_a_sweep_killed_hard_resumes_with_every_finished_trial_and_reruns_damaged_files(tmp_path, workers):
    log = tmp_path / "log.txt"
    path = _write_config(tmp_path, n=8, log=str(log), sleep_s=0.15)
    out, trials = tmp_path / "out", tmp_path / "out" / "trials"
    args = [sys.executable, "-m", "stereo6d.cli", "sweep", str(path), "--workers", str(workers), "--out", str(out), "--no-progress"]
    # its own process group: SIGKILL reaches the sweep and its workers at once, and no handler runs
    proc = subprocess.Popen(args, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(list(trials.glob("*.json"))) < 4:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the sweep did not start"
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    finished = {p.stem: p.read_bytes() for p in trials.glob("*.json")}
    assert 4 <= len(finished) < 8
    truncated, garbled, edited, *kept = sorted(finished)
    (trials / f"{truncated}.json").write_bytes(finished[truncated][: len(finished[truncated]) // 2])
    (trials / f"{garbled}.json").write_bytes(b"\xff\xfe" + finished[garbled][2:])
    record = json.loads(finished[edited])
    record["result"]["y"] += 1.0  # valid JSON, the current key, a wrong result: the digest tells
    (trials / f"{edited}.json").write_text(json.dumps(record))
    (trials / ".t07.json.x1y2.tmp").write_bytes(b'{"id": "t0')  # an atomic write cut short
    log.write_text("")
    done = subprocess.run(args, env=cli_env(), capture_output=True, timeout=120)
    assert done.returncode == 0, done.stderr.decode()
    rerun = set(log.read_text().split())
    assert rerun.isdisjoint(kept) and {truncated, garbled, edited} <= rerun
    assert rerun | set(kept) == {f"t{i:02d}" for i in range(8)}
    assert all((trials / f"{k}.json").read_bytes() == finished[k] for k in kept)
    assert json.loads((out / "summary.json").read_text())["metrics"]["n_trials"] == 8
    assert not list(trials.glob(".*.tmp"))
    fresh = _results(run_sweep(load_config(path), ResultsDir(tmp_path / "fresh")))
    assert [(r["id"], r["result"]) for r in json.loads((out / "results.json").read_text())] == fresh


@pytest.fixture
def ray_session():
    """One local Ray instance for a test's sweeps (each would otherwise start and stop its own)."""
    ray = pytest.importorskip("ray")
    from stereo6d.sweep import connect_ray

    session = connect_ray(SweepSettings(workers=2, backend="ray"))
    yield session
    if session["started"]:
        ray.shutdown()


def test_ray_gives_the_results_of_local_processes(tmp_path, ray_session):
    config = load_config(_write_config(tmp_path, n=4))
    local = run_sweep(config, ResultsDir(tmp_path / "local"), settings=SweepSettings(workers=2))
    on_ray = run_sweep(config, ResultsDir(tmp_path / "ray"), settings=SweepSettings(workers=2, backend="ray"))
    assert _results(on_ray) == _results(local)
    # one Ray task per chunk of trials
    config["sweep"]["batch_task"] = "test_sweep:square_batch_task"
    batches = run_sweep(config, ResultsDir(tmp_path / "ray_batches"), settings=SweepSettings(workers=2, backend="ray", batch_size=3))
    assert _results(batches) == _results(local)
    # a task that raises: its own exception, as on local processes, not Ray's coloured wrapper
    config["sweep"]["fail_on"] = "t01"
    with pytest.raises(RuntimeError) as info:
        run_sweep(config, ResultsDir(tmp_path / "ray_fails"), settings=SweepSettings(workers=2, backend="ray"))
    assert str(info.value) == "trial t01 failed" and type(info.value) is RuntimeError


def square_batch_task(config, trials, rngs):
    """The batch form of :func:`square_task`: one call for a chunk of trials."""
    return [square_task(config, trial, rng) for trial, rng in zip(trials, rngs)]


@pytest.mark.parametrize("workers", [1, 2])
def test_batch_tasks_give_the_results_of_trial_tasks(tmp_path, workers):
    config = load_config(_write_config(tmp_path, n=7))
    single = run_sweep(config, ResultsDir(tmp_path / "single"), settings=SweepSettings(workers=1))
    config["sweep"]["batch_task"] = "test_sweep:square_batch_task"
    log = tmp_path / "log.txt"
    config["sweep"]["log"] = str(log)
    batched = run_sweep(config, ResultsDir(tmp_path / "batched"), settings=SweepSettings(workers=workers, batch_size=3))
    assert _results(batched) == _results(single)
    assert sorted(log.read_text().split()) == [f"t{i:02d}" for i in range(7)]
    with pytest.raises(ConfigError, match="batch_size"):
        SweepSettings(batch_size=0)


def test_an_interrupted_sweep_says_how_to_resume_and_the_resumed_one_counts_on(tmp_path):
    import re

    log = tmp_path / "log.txt"
    path = _write_config(tmp_path, n=8, log=str(log), sleep_s=0.2)
    out = tmp_path / "out"
    args = [sys.executable, "-m", "stereo6d.cli", "sweep", str(path), "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(args, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while len(list((out / "trials").glob("*.json"))) < 3:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read().decode()
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert "interrupted; the finished trials are kept in" in err.decode() and "rerun the same command to resume" in err.decode()
    first = json.loads((out / "summary.json").read_text())
    finished = len(list((out / "trials").glob("*.json")))
    done = subprocess.run(args, env=cli_env(), capture_output=True, timeout=120)
    assert done.returncode == 0, done.stderr.decode()
    counts = [int(c) for c in re.findall(r"(\d+)/8", done.stderr.decode())]
    assert counts[0] == finished and counts[-1] == 8, counts  # the bar starts at the trials already finished
    summary = json.loads((out / "summary.json").read_text())
    assert summary["wall_time_total_s"] >= first["wall_time_s"] + summary["wall_time_s"] - 1e-9


def test_sweep_options_keep_the_configs_values_and_refuse_a_stray_address(tmp_path, capsys):
    from stereo6d.cli import _sweep_arguments, build_parser

    def applied(*argv, **sweep):
        s = {"workers": 2, "backend": "process", "address": "", "batch_size": 50, **sweep}
        _sweep_arguments(s, build_parser().parse_args(["sweep", "c.toml", *argv]))
        return s

    assert applied()["workers"] == 2 and applied("--workers", "3")["workers"] == 3  # the config's workers unless given
    assert applied()["backend"] == "process" and applied(backend="ray", finished_only=True)["backend"] == "ray"
    with pytest.raises(ConfigError, match="--address: a Ray cluster's address, for --backend ray"):
        applied("--backend", "process", "--address", "127.0.0.1:6379")
    # an address implies Ray, and nothing listening there is refused before any work
    with pytest.raises(ConfigError, match=r"sweep.address '127.0.0.1:1': nothing answers there"):
        applied("--address", "127.0.0.1:1")


def test_a_ray_client_address_without_the_client_says_what_to_install(tmp_path):
    ray = pytest.importorskip("ray")
    from stereo6d.sweep import connect_ray

    try:
        import ray.util.client  # noqa: F401
        import grpc  # noqa: F401
        pytest.skip("ray[client] is installed")
    except ImportError:
        pass
    with pytest.raises(ConfigError, match=rf"needs the Ray Client: pip install 'ray\[client\]=={ray.__version__}'"):
        connect_ray(SweepSettings(backend="ray", address="ray://127.0.0.1:10001"))


def test_a_small_batched_sweep_gives_every_worker_a_chunk(tmp_path, monkeypatch):
    from stereo6d import sweep

    config = load_config(_write_config(tmp_path, n=6))
    config["sweep"]["batch_task"] = "test_sweep:square_batch_task"
    chunks = []
    monkeypatch.setattr(sweep, "_run_local", lambda jobs, workers, on_done: chunks.extend(len(j[3]) for j in jobs))
    run_sweep(config, ResultsDir(tmp_path / "o"), settings=SweepSettings(workers=2, batch_size=50))
    assert chunks == [3, 3]
