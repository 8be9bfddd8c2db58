"""The rendered throughput record's command line and its memory figure (the record itself is a
measurement: docs/results/full/bench_rendered)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from experiments import bench_rendered


@pytest.mark.parametrize("args", [["--rounds", "0"], ["--memory-runs", "1"], ["--memory-duration", "0"], ["--e8-runs", "0"], ["--map-runs", "-1"],
                                  ["--baseline-src", "/nonexistent"]])
def test_bad_arguments_are_refused_and_nothing_is_written(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as exc:
        bench_rendered.main(["--out", str(tmp_path / "out"), *args])
    assert exc.value.code == 2 and args[0] in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_failing_child_is_a_clear_error(tmp_path):
    # a tree without the package: the child cannot import the stack, and the record says so
    with pytest.raises(SystemExit, match="bench_rendered: the child on .* failed: .*Error"):
        bench_rendered._child("import experiments.nonexistent_module", None, Path(tmp_path))


@pytest.fixture(scope="module")
def five_runs():
    """Five consecutive rendered runs of one fresh interpreter: E2's first rendered trial, cut short."""
    return bench_rendered.memory_over_runs(5, 0.02)


@pytest.mark.sim
def test_memory_is_sampled_after_every_run_of_one_process(five_runs):
    m = five_runs
    assert m["runs"] == len(m["rss_mb"]) == 5 and all(x > 50 for x in m["rss_mb"])
    assert m["rss_first_mb"] == m["rss_mb"][0] and m["rss_last_mb"] == m["rss_mb"][-1]


@pytest.mark.sim
def test_rendered_runs_without_a_target_filter_leave_filterpy_and_scipy_stats_unloaded(five_runs):
    # filterpy's kalman module imports scipy.stats (0.5-0.9 s a process): only a filter may pay it
    # the five runs are E2's first rendered methods, 6d-smc (the torque law on the arm) first
    assert "sim.plant" in five_runs["modules"]
    assert not [m for m in five_runs["modules"] if m.split(".")[0] == "filterpy" or m.startswith("scipy.stats")]


def test_a_compiled_copy_is_imported_from_its_compiled_modules(tmp_path):
    copy = bench_rendered.compiled_copy(bench_rendered.SOURCE, tmp_path / "tree")
    assert sorted(p.name for p in copy.iterdir()) == sorted(bench_rendered.OWN_PACKAGES)
    assert list((copy / "stereo6d" / "__pycache__").glob("se3.*.pyc"))
    got = bench_rendered.worker_imports(["stereo6d", "stereo6d.se3"], copy)
    assert got["skipped"] == [] and got["by_package"]["stereo6d"] > 0


def test_worker_imports_times_each_package_and_names_what_does_not_import():
    got = bench_rendered.worker_imports(["json", "numpy", "numpy.linalg", "stereo6d.no_such_module"])
    assert got["modules"] == 4 and got["skipped"] == ["stereo6d.no_such_module"]
    assert got["by_package"]["numpy"] > 0 and got["by_package"]["cv2"] == 0.0
    assert got["total_s"] >= sum(got["by_package"].values()) - 1e-9
    assert isinstance(got["dont_write_bytecode"], bool)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="sweep workers fork on Linux only")
def test_a_forked_sweep_worker_imports_only_what_its_parent_had_not():
    got = bench_rendered.sweep_worker_imports(["numpy", "numpy.linalg"], ["numpy", "numpy.linalg", "json", "pybullet"])
    assert got["start_method"] == "fork" and got["skipped"] == []
    assert got["by_package"]["numpy"] == 0.0 and got["by_package"]["pybullet"] > 0  # inherited, imported
    fresh = bench_rendered.worker_imports(["numpy", "numpy.linalg", "json", "pybullet"])
    assert fresh["by_package"]["numpy"] > 0


def test_the_machines_2_process_bound_times_the_arithmetic_only(monkeypatch):
    # one interpreter doing 2 units in 4 s; two doing 1 unit each, one from t=10 to 13, the other
    # from t=11 to 14: 4 s over 4 s, whatever the interpreters' start costs (99 s wall time each here)
    pair = iter([[10.0, 13.0], [11.0, 14.0]])

    def child(code, units, src):
        assert code == bench_rendered._CPU
        return ([0.0, 4.0] if units == 2 else next(pair)), 99.0

    monkeypatch.setattr(bench_rendered, "_child", child)
    assert bench_rendered.cpu_speedup_2_processes(repeats=1) == 1.0
    monkeypatch.undo()
    assert 0.0 < bench_rendered.cpu_speedup_2_processes(repeats=1) < float("inf")  # the real children run


def test_every_bench_key_names_a_function():
    """``stereo6d bench KEY`` resolves every key, the rendered ones included, to a function."""
    from stereo6d.bench import BENCHMARKS
    from stereo6d.experiment import resolve

    for key, entry in BENCHMARKS.items():
        assert callable(resolve(entry, key)), key
    assert {"sweep_speedup_2_workers_e8_map", "rendered_trial_realtime_factor_whole_regions",
            "rendered_runs_per_hour_2_workers_whole_regions", "rendered_worker_imports_s", "e8_worker_imports_s",
            "rendered_sweep_worker_imports_s", "e8_sweep_worker_imports_s", "cpu_speedup_2_processes"} <= set(BENCHMARKS)
