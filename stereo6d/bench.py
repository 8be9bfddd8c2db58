"""``stereo6d bench``: performance figures as one JSON object.

Each figure is a function in the module that owns the code it measures, named here by its import
path, so this file only lists them. Keys are a stable contract: add, never rename.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable

import numpy as np

BENCHMARKS: dict[str, str] = {
    "ibvs_step_us": "stereo6d.control.ibvs:bench_step_us",
    "pbvs_step_us": "stereo6d.control.pbvs:bench_step_us",
    "visual_pose_us": "stereo6d.control.sixd:bench_visual_pose_us",
    "sixd_step_us": "stereo6d.control.sixd:bench_sixd_step_us",
    "ideal_loop_realtime_factor": "stereo6d.control.sixd:bench_ideal_loop_realtime_factor",
    "smc_step_us": "stereo6d.control.sliding_mode:smc_step_benchmark",
    "render_stereo_ms": "sim.plant:bench_render_stereo_ms",
    "render_stereo_full_ms": "sim.plant:bench_render_stereo_full_ms",
    "detect_ms": "sim.plant:bench_detect_ms",
    "rendered_loop_realtime_factor": "sim.plant:bench_rendered_loop_realtime_factor",
    "rendered_loop_realtime_factor_camera_processes": "sim.plant:bench_rendered_loop_realtime_factor_camera_processes",
    "sweep_speedup_2_workers": "experiments.e1_pi_rotation:bench_sweep_speedup",
}


def median_us(fn: Callable[[], object], n: int = 1000, warmup: int = 20) -> float:
    """Median wall time of ``fn()`` over ``n`` calls [us], after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    samples = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return float(np.median(samples) * 1e6)


def run_benchmarks(keys: list[str] | None = None) -> dict[str, float]:
    """Run the named benchmarks (all by default) and return ``{key: value}``."""
    out: dict[str, float] = {}
    for key in keys or list(BENCHMARKS):
        module, func = BENCHMARKS[key].split(":")
        out[key] = float(getattr(importlib.import_module(module), func)())
    return out
