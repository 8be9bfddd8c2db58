"""A record of the batched Monte Carlo's speed on this machine, beside its peer, as a results folder.

The bench keys of the batched path (``stereo6d bench``) and one iteration of Corke's Machine Vision
Toolbox IBVS (:mod:`experiments.bench_mvtb_ibvs`, run by an interpreter that has the toolbox) are
timed alternately, ``--rounds`` times, so that both see the same machine load; then the full E2
(``e2_full_s``), the single-trial keys the batched path must not slow down, and a large E2 run
(``--n-trials``, rendered subset off) with its wall time and peak memory::

    python -m experiments.bench_record --mvtb-python /tmp/venv_mvtb/bin/python --out docs/results/full/bench_monte_carlo

Writes ``summary.json`` (``metrics``: ``rounds`` the figures of each round, ``median`` of each key,
``ratio_mvtb_over_6d`` and ``ratio_mvtb_over_ibvs`` of the medians, ``bounds`` (:func:`_bounds`),
``e2_full_s``, ``single_trial``,
``e2_large``: ``n_trials``, ``wall_time_s``, ``peak_memory_mb``, ``success_rate`` per method) and
``provenance.json``. Without ``--mvtb-python`` the peer is not timed (its keys are absent).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from stereo6d.bench import run_benchmarks
from stereo6d.results import provenance, write_json

#: The batched path's keys timed beside the peer, the single-trial keys it must not slow down.
MC_KEYS = ("mc_6d_trial_step_us", "mc_ibvs_trial_step_us")
SINGLE_TRIAL_KEYS = ("sixd_step_us", "smc_step_us", "rendered_loop_realtime_factor")


def _mvtb_step_us(python: str) -> float:
    script = Path(__file__).with_name("bench_mvtb_ibvs.py")
    done = subprocess.run([python, str(script)], capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise SystemExit(f"bench_record: {python} {script.name} failed: {last}")
    return float(json.loads(done.stdout.strip().splitlines()[-1])["mvtb_ibvs_step_us"])


def _bounds() -> dict:
    """What bounds the batched step: the cost of a 6D step at one trial (the calls, shared by all the
    trials of a batch), and numpy's batched SVD of 500 stacked stereo interaction matrices (16 x 6)."""
    import numpy as np

    from stereo6d.bench import mc_trial_step_us, median_us

    J = np.random.default_rng(0).normal(size=(500, 16, 6))
    return {"sixd_step_one_trial_us": mc_trial_step_us("6d", 3.0, n_trials=1),
            "svd_500_16x6_us": median_us(lambda: np.linalg.svd(J, full_matrices=False), n=50)}


def _large_e2(n_trials: int) -> dict:
    from experiments import config_path
    from stereo6d.experiment import load_config, parse_assignment, run_experiment

    overrides = ["rendered.n_trials=0", f"trials.n_trials={int(n_trials)}"]
    config = load_config(config_path("e2_monte_carlo"), overrides=[parse_assignment(o) for o in overrides])
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_experiment(config, tmp, progress=False)
    return {"n_trials": int(n_trials), "wall_time_s": summary["wall_time_s"], "peak_memory_mb": summary["peak_memory_mb"],
            "success_rate": {m: v["success_rate"] for m, v in summary["metrics"]["methods"].items()}}


def record(mvtb_python: str | None, rounds: int, n_trials: int) -> dict:
    """The metrics of ``summary.json`` (module docstring)."""
    per_round = []
    for _ in range(rounds):
        figures = run_benchmarks(list(MC_KEYS))
        if mvtb_python:
            figures["mvtb_ibvs_step_us"] = _mvtb_step_us(mvtb_python)
        per_round.append(figures)
    median = {k: statistics.median(r[k] for r in per_round) for k in per_round[0]}
    metrics: dict = {"rounds": per_round, "median": median}
    if mvtb_python:
        metrics["ratio_mvtb_over_6d"] = median["mvtb_ibvs_step_us"] / median["mc_6d_trial_step_us"]
        metrics["ratio_mvtb_over_ibvs"] = median["mvtb_ibvs_step_us"] / median["mc_ibvs_trial_step_us"]
    metrics["bounds"] = _bounds()
    metrics["e2_full_s"] = run_benchmarks(["e2_full_s"])["e2_full_s"]
    metrics["single_trial"] = run_benchmarks(list(SINGLE_TRIAL_KEYS))
    if n_trials > 0:
        metrics["e2_large"] = _large_e2(n_trials)
    return metrics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_record", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="results folder (summary.json, provenance.json)")
    p.add_argument("--mvtb-python", help="an interpreter with machinevision-toolbox-python installed")
    p.add_argument("--rounds", type=int, default=3, help="alternations of the batched keys and the peer (default 3)")
    p.add_argument("--n-trials", type=int, default=10000, help="trials of the large E2 run (0: none; default 10000)")
    args = p.parse_args(argv)
    if args.rounds < 1 or args.n_trials < 0:
        p.error("--rounds must be >= 1 and --n-trials >= 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    metrics = record(args.mvtb_python, args.rounds, args.n_trials)
    write_json(out / "provenance.json", provenance())
    write_json(out / "summary.json", {"name": "bench_record", "status": "completed", "metrics": metrics,
                                      "wall_time_s": time.perf_counter() - t0})
    print(json.dumps(metrics, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
