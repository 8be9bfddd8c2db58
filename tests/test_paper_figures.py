"""Tests of paper_figures: panels, the generic dispatch, the README section (from synthetic results)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from paper_figures import make_figures
from paper_figures.common import (
    plot_condition_histograms,
    plot_image_trajectories,
    plot_rig_pose,
    plot_success_rates,
    pyplot,
    save,
    trace_figure,
    write_animation,
)
from paper_figures.readme import BEGIN, END, flatten, results_section, update_readme
from stereo6d import se3
from stereo6d.errors import ConfigError
from stereo6d.experiment import ResultsDir
from stereo6d.runner import RunResult, Status

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _fake_run(T: int = 50) -> RunResult:
    t = np.arange(T) * 0.02
    uv = np.stack([np.stack([[100 + 5 * k, 100 + 2 * k] for k in range(T)])] * 4, axis=1)[:, None] + np.arange(4)[None, None, :, None] * 20
    uv = np.concatenate([uv, uv - 50], axis=1)  # (T, 2 views, 4, 2)
    T_b_cl = np.stack([se3.make_T(se3.exp_so3([0, 0, 0.01 * k]), [0.001 * k, 0, 0]) for k in range(T)])
    trace = {
        "t": t, "uv": uv, "feature_error_px": np.linspace(100, 1, T), "position_error_m": np.geomspace(0.1, 1e-4, T),
        "rotation_error_deg": np.geomspace(30, 0.01, T), "dW": np.outer(np.exp(-t), np.ones(6)), "tau": np.outer(np.ones(T), np.arange(6.0)),
        "T_b_cl": T_b_cl, "cond": np.full(T, 3.0),
    }
    return RunResult(Status.CONVERGED, T, trace, [], "")


def _results_folder(tmp_path, name="synthetic"):
    rd = ResultsDir(tmp_path / name)
    rd.save_run("run_a", _fake_run(), extra={"uv_desired": np.zeros((2, 4, 2)), "image_size": np.array([[640, 480], [640, 480]]),
                                             "rig_transient_s": np.array([0.2, 0.6])})
    rd.write_json("trials/t0.json", {"id": "t0", "result": {"methods": {"a": {"cond_max": 10.0}, "b": {"cond_max": 1e4}}}})
    rd.write_json("trials/t1.json", {"id": "t1", "result": {"methods": {"a": {"cond_max": 20.0}, "b": {"cond_max": 1e5}}}})
    rd.write_json("summary.json", {"name": name, "status": "completed", "quick": True, "seed": 1, "wall_time_s": 2.5,
                                   "metrics": {"n_trials": 2, "success_rate": {"a": 0.5, "b": 1.0}, "nested": {"x": 1.23456, "v": [1, 2]}},
                                   "headline": ["success_rate.a", "n_trials"]})
    return rd.root


def test_save_writes_png_and_pdf(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    png, pdf = save(fig, tmp_path / "sub" / "line")
    assert png.read_bytes()[:8] == PNG_MAGIC and pdf.read_bytes()[:5] == b"%PDF-"


def test_image_trajectories_show_the_whole_border_and_every_point(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots()
    uv = np.stack([np.array([[10.0, 20.0], [700.0, 30.0], [50.0, 400.0], [60.0, 70.0]])] * 3)
    plot_image_trajectories(ax, uv, uv_desired=uv[0], image_size=(640, 480))
    x0, x1 = ax.get_xlim()
    y_top, y_bottom = ax.get_ylim()
    assert x0 < -0.5 and x1 > 700.0  # a point outside the image is still shown
    assert y_top > 479.5 and y_bottom < -0.5  # rows grow downwards
    assert len(ax.patches) == 1  # the border
    plt.close(fig)


def test_success_bars_have_the_rates_as_heights():
    plt = pyplot()
    fig, ax = plt.subplots()
    plot_success_rates(ax, {"ibvs": 0.25, "6d": 1.0}, 8)
    assert [p.get_height() for p in ax.patches] == [25.0, 100.0]
    plt.close(fig)


def test_condition_histograms_count_every_finite_sample():
    plt = pyplot()
    fig, ax = plt.subplots()
    counts = plot_condition_histograms(ax, {"a": np.array([1.0, 10.0, 100.0, np.inf]), "b": np.array([2.0, 3.0, 0.5])}, bins=4)
    assert counts["a"].tolist() == [1, 0, 1, 1] and counts["b"].sum() == 2  # inf and < 1 dropped
    assert ax.get_xscale() == "log"
    plt.close(fig)


def test_rig_pose_is_relative_to_the_start():
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2)
    T = np.stack([se3.make_T(se3.exp_so3([0.0, 0.0, np.radians(k)]), [0.01 * k, 0.0, 0.0]) for k in range(5)])
    plot_rig_pose(a, b, np.arange(5.0), T, transient=(1.0, 3.0))
    assert np.allclose(b.lines[0].get_ydata(), np.arange(5.0))  # degrees about z
    assert np.allclose(a.lines[0].get_ydata(), 10.0 * np.arange(5.0))  # mm along x
    plt.close(fig)


def test_trace_figure_skips_missing_columns(tmp_path):
    run = _fake_run()
    assert trace_figure({"t": run.trace["t"]}, tmp_path / "empty") == []
    assert not (tmp_path / "empty.png").exists()


def test_generic_dispatch_draws_traces_bars_and_histograms(tmp_path):
    root = _results_folder(tmp_path)
    files = make_figures(root)
    names = sorted({f.stem for f in files})
    assert names == ["condition_numbers", "run_a", "success_rates"]
    assert all(f.exists() and f.parent == root / "figures" for f in files)


def test_animation_has_one_frame_per_image(tmp_path):
    import imageio.v2 as imageio

    frames = np.zeros((3, 8, 10, 3), np.uint8)
    frames[1] = 255
    path = write_animation(frames, frames, tmp_path / "views.gif", fps=5)
    read = imageio.mimread(path)
    assert len(read) == 3 and read[0].shape[:2] == (8, 20)


def test_readme_section_is_regenerated_between_the_markers_only(tmp_path):
    root = _results_folder(tmp_path)
    (root / "figures").mkdir()
    (root / "figures" / "success_rates.png").write_bytes(PNG_MAGIC)
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nintro\n\n{BEGIN}\nold numbers\n{END}\n\nfooter\n")
    section = results_section(tmp_path, ["synthetic", "missing"], tmp_path)
    update_readme(readme, section)
    text = readme.read_text()
    assert text.startswith("# title\n\nintro\n\n" + BEGIN) and text.endswith(END + "\n\nfooter\n")
    assert "old numbers" not in text
    assert "| `success_rate.a` | 0.5 |" in text and "| `n_trials` | 2 |" in text
    assert "success_rate.b" not in text  # only the headline keys
    assert "](synthetic/figures/success_rates.png)" in text
    assert "### missing\n\nno results yet" in text
    update_readme(readme, section)
    assert readme.read_text() == text  # idempotent


def test_readme_without_markers_is_left_alone(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# nothing to replace\n")
    with pytest.raises(ConfigError, match="results:begin"):
        update_readme(readme, "x")
    assert readme.read_text() == "# nothing to replace\n"


def test_flatten_keeps_scalars_only():
    assert flatten({"a": {"b": 1, "c": [1]}, "d": None, "e": "s"}) == {"a.b": 1, "d": None, "e": "s"}
    assert json.dumps(flatten({"x": {"y": {"z": 2.0}}})) == '{"x.y.z": 2.0}'



def test_every_safety_status_has_a_colour_in_the_fault_figure():
    from paper_figures.e7 import STATUS_COLORS
    from stereo6d.safety import SafetyStatus

    assert set(STATUS_COLORS) == set(SafetyStatus)


def test_benchmark_figures_are_readable(monkeypatch, tmp_path):
    """A suite of six groups and nine methods (the method under test among them): figures at most a
    screen wide, legends beside the axes, the method under test in a colour of its own, whole
    trial counts on the failure axis."""
    from paper_figures import benchmark as figures
    from stereo6d.benchmark import FAILURES

    groups = ["0-30", "30-60", "60-90", "90-120", "120-150", "150-180"]
    names = ["mine", "6d", "6d-smc", "ibvs", "ibvs-est", "ibvs-mean", "ibvs-partitioned", "2.5d", "pbvs"]
    methods = {n: {"success_rate": 1.0 - 0.1 * i, "success_rate_by_rotation_deg": dict.fromkeys(groups, 1.0),
                   "failures": {f: (i + j) % 3 for j, f in enumerate(FAILURES)}} for i, n in enumerate(names)}
    (tmp_path / "summary.json").write_text(json.dumps({"metrics": {"suites": {"e2": {
        "version": 1, "group_key": "rotation_deg", "n_cases": 5, "methods": methods}}}}))
    (tmp_path / "config.resolved.json").write_text(json.dumps({"benchmark": {"method": "mine"}}))
    figs = {}
    monkeypatch.setattr(figures, "save", lambda fig, stem: figs.setdefault(stem.name, fig) and [])
    figures.make_figures(tmp_path, tmp_path / "figures")
    for name, fig in figs.items():
        fig.canvas.draw()
        assert fig.get_size_inches()[0] <= figures.MAX_WIDTH_IN, name
        ax = fig.axes[0]
        legend = ax.get_legend()
        if legend is not None:  # beside the axes, never over the bars
            assert legend.get_window_extent().x0 >= ax.get_window_extent().x1, name
    bars = figs["e2_success_by_group"].axes[0].containers
    colours = [tuple(c.patches[0].get_facecolor()) for c in bars]
    assert colours.count(colours[0]) == 1  # the method under test's colour is no other's
    ticks = figs["e2_failures"].axes[0].get_yticks()
    assert np.allclose(ticks, np.round(ticks)), ticks
