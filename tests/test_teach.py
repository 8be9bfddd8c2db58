"""``stereo6d teach`` on synthetic recorded stereo images: the goal's corners and W_s against the
exact projections, the spread over frames, a goal refused when the marker moved while teaching, a
marker seen in too few frames, and goal files that are not goal files; nothing written on an error."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from fiducial_images import render_marker

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.cli import main
from stereo6d.errors import ConfigError
from stereo6d.fiducial import FiducialSpec
from stereo6d.stereo import StereoRig
from stereo6d.teach import GOAL_FORMAT, load_goal
from stereo6d.visual_space import VisualSpace

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)
RIG = StereoRig.rectified(CAM, 0.12)
SPEC = FiducialSpec("DICT_4X4_50", 7, 0.08)
T_CL_M = se3.make_T(se3.exp_so3([0.2, 0.3, 0.1]) @ np.diag([1.0, -1.0, -1.0]), [0.03, -0.02, 0.7])


def _folders(tmp_path, poses, hide=()):
    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir(parents=True), right.mkdir()
    for k, T in enumerate(poses):
        images = [render_marker(RIG.left, T, SPEC), render_marker(RIG.right, RIG.T_cr_cl @ T, SPEC)]
        if k in hide:
            images[0][:] = 255
        for folder, image in zip((left, right), images):
            cv2.imwrite(str(folder / f"{k:03d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": np.eye(4).tolist(),
                               "T_cl_cr": RIG.T_cl_cr.tolist()}))
    return ["--rig", str(rig), "--left", str(left), "--right", str(right), "--marker", str(SPEC)]


def _jittered(n, sigma_m, seed=0):
    rng = np.random.default_rng(seed)
    return [se3.make_T(T_CL_M[:3, :3], T_CL_M[:3, 3] + rng.normal(0.0, sigma_m, 3)) for _ in range(n)]


def test_the_goal_averages_the_corners_and_reports_their_spread(tmp_path):
    poses = _jittered(8, 2e-4)
    out = tmp_path / "goal.json"
    assert main(["teach", *_folders(tmp_path, poses), "--frames", "8", "--out", str(out)]) == 0
    goal = load_goal(out)
    assert goal.frames == 8 and goal.marker == str(SPEC) and goal.image_size == (640, 480)
    # the mean of the exact corners (cv2.projectPoints through the rig's model) within the detector's ~0.2 px
    uv_exact = np.mean([RIG.project(se3.transform_points(T, SPEC.P_marker)) for T in poses], axis=0)
    assert np.max(np.abs(goal.uv_left - uv_exact[0])) < 0.5 and np.max(np.abs(goal.uv_right - uv_exact[1])) < 0.5
    np.testing.assert_allclose(goal.W_s, VisualSpace(RIG).pose(goal.uv_left, goal.uv_right))
    # 0.2 mm of jitter at 0.7 m is ~0.23 px of image motion: the spread says so
    assert 0.05 < goal.uv_std_px.max() < 0.6
    assert goal.W_s_std.shape == (6,) and goal.W_s_std[2] > 0
    assert json.loads(out.read_text())["format"] == GOAL_FORMAT


def test_a_goal_with_too_large_a_spread_is_refused_and_nothing_written(tmp_path, capsys):
    poses = _jittered(6, 2e-3)  # the marker moved ~2 mm while teaching: ~2 px
    out = tmp_path / "goal.json"
    assert main(["teach", *_folders(tmp_path, poses), "--frames", "6", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "goal refused: a corner's spread over 6 frames is" in err and "--max-spread-px 1" in err
    assert not out.exists()
    assert main(["teach", *_folders(tmp_path / "again", poses), "--frames", "6", "--max-spread-px", "5",
                 "--out", str(out)]) == 0


def test_too_few_frames_with_the_marker_are_refused(tmp_path, capsys):
    out = tmp_path / "goal.json"
    assert main(["teach", *_folders(tmp_path, [T_CL_M] * 4, hide=(1, 2)), "--frames", "3", "--out", str(out)]) == 2
    assert "the marker was whole in both images in 2 of 4 frame pairs, expected 3" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("W_s"), "W_s"),
    (lambda d: d.update(uv_left=[[1.0, 2.0]] * 3), "uv_left"),
    (lambda d: d.update(format="something-else"), "format"),
    (lambda d: d.update(W_s=[0.0, 0.0, float("nan"), 0.0, 0.0, 0.0]), "W_s"),
    (lambda d: d.update(extra=1), "extra"),
])
def test_a_malformed_goal_file_is_refused_naming_the_key(tmp_path, edit, message):
    out = tmp_path / "goal.json"
    assert main(["teach", *_folders(tmp_path, [T_CL_M] * 2), "--frames", "2", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    edit(d)
    out.write_text(json.dumps(d))  # NaN as JSON's NaN extension
    with pytest.raises(ConfigError, match=message) as info:
        load_goal(out)
    assert str(out) in str(info.value)
