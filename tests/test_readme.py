"""README stays true: its tour runs, and CI runs the test command it shows."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_tour_runs():
    block = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README tour", "exec"), namespace)
    # what the tour shows, checked independently: the pixels are OpenCV's projections of the marker,
    # and the visual points are rho times the marker points in the left camera (V = the left camera,
    # the rig believed exactly); the marker faces the rig, so beta_s = 0
    import cv2
    import numpy as np

    from stereo6d import se3

    ns = namespace
    m, obs, rig = ns["m"], ns["obs"], ns["rig"]
    P_cl = se3.transform_points(se3.inv(ns["T_b_cl"]) @ ns["plant"].true_pose(), ns["P_ee"])
    for view, cam, T_c_cl in zip(obs.views, (rig.left, rig.right), (np.eye(4), rig.T_cr_cl)):
        P_c = se3.transform_points(T_c_cl, P_cl)
        uv = cv2.projectPoints(P_c, np.zeros(3), np.zeros(3), cam.K, None)[0].reshape(-1, 2)
        np.testing.assert_allclose(view.uv, uv, atol=1e-9)
    np.testing.assert_allclose(m.X_s, ns["space"].rho * P_cl, atol=1e-9)
    np.testing.assert_allclose(m.W_s[:3], m.X_s.mean(axis=0), atol=1e-9)
    assert m.cos_beta == 1.0 and abs(m.W_s[4]) < 1e-12


def test_ci_runs_the_readme_test_command():
    script = ROOT / ".ci" / "run"
    out = subprocess.run(
        ["awk", '/<!-- test-command -->/{f=1; next} f && /^```/{n++; if (n==2) exit; next} f && n==1', str(ROOT / "README.md")],
        capture_output=True, text=True, check=True,
    ).stdout.strip()
    assert "pytest" in out and "pip install" in out
    assert "<!-- test-command -->" in script.read_text()


def test_results_section_is_what_the_saved_quick_results_regenerate():
    # `stereo6d reproduce --quick --results docs/results --readme README.md` writes the section from
    # the saved summaries: a hand edit of it, or a summary changed without regenerating it, fails here
    from experiments import STUDIES
    from paper_figures.readme import BEGIN, END, results_section

    section = README[README.index(BEGIN) + len(BEGIN): README.index(END)]
    expected = results_section(ROOT / "docs" / "results", list(STUDIES), ROOT)
    assert section.strip() == expected.strip()
    for link in re.findall(r"\]\((docs/results/[^)]+)\)", section):
        assert (ROOT / link).is_file(), link


def test_the_command_line_tables_benchmark_row_names_every_option_of_its_help():
    # the row a researcher reads first: every option `stereo6d benchmark --help` lists (those of every
    # command aside), and its default folder and workers as the help states them
    import argparse

    from stereo6d.cli import build_parser

    table = README[README.index("## Command line"):]
    row = next(line for line in table.splitlines() if line.startswith("| `stereo6d benchmark "))
    usage, what = row.split(" | ")[:2]
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["benchmark"]
    options = [o for a in sub._actions for o in a.option_strings if o.startswith("--") and o not in ("--help", "--debug", "--no-progress")]
    assert [o for o in options if o not in usage] == []
    helps = {o: a.help for a in sub._actions for o in a.option_strings}
    assert "results/benchmark_<method>" in helps["--out"] and "`results/benchmark_<NAME>`" in what
    assert "one per CPU of this machine" in helps["--workers"] and "a worker process per CPU unless `--workers N`" in what
