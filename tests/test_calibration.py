"""``stereo6d calibrate`` on ChArUco views rendered with a known rig: the board image drawn by
OpenCV, warped by the exact plane-to-image homography of each camera's ``K`` and the board's pose
(supersampled 3 x 3 and area-averaged, then blurred and given sensor noise). The recovered rig
against the rig that rendered the views, and bad sets refused with nothing written."""

import math
import shutil

import cv2
import numpy as np
import pytest

from stereo6d import se3
from stereo6d.calibration import MIN_VIEWS, CharucoBoardSpec
from stereo6d.camera import PinholeCamera
from stereo6d.cli import main
from stereo6d.errors import ConfigError
from stereo6d.rig_file import load_rig

BOARD = CharucoBoardSpec("DICT_5X5_100", 9, 6, 0.03, 0.022)
LEFT = PinholeCamera(900.0, 900.0, 640.0, 360.0, 1280, 720)
RIGHT = PinholeCamera(905.0, 903.0, 630.0, 365.0, 1280, 720)
# the right camera 0.12 m to the right, turned 4 deg towards the left
T_CL_CR = se3.make_T(se3.exp_so3([0.0, -math.radians(4.0), 0.0]), [0.12, 0.0, 0.0])
PX_PER_M = 8000.0  # of the board image: finer than a supersampled camera pixel at 0.45 m
N_VIEWS = 14


def _board_image():
    return BOARD.board().generateImage((round(9 * 0.03 * PX_PER_M), round(6 * 0.03 * PX_PER_M)), marginSize=0)


def _render(image, camera, T_c_b, rng, s=3):
    """Grey image (H, W) uint8 of the board at ``T_c_b`` (board frame: origin at its top-left outer
    corner, x across, y down, z into it) on a grey background."""
    board_px_to_m = np.linalg.inv(np.array([[PX_PER_M, 0.0, -0.5], [0.0, PX_PER_M, -0.5], [0.0, 0.0, 1.0]]))
    to_big = np.array([[s, 0.0, (s - 1) / 2], [0.0, s, (s - 1) / 2], [0.0, 0.0, 1.0]])  # pixel centres at integers
    H = to_big @ camera.K @ np.column_stack([T_c_b[:3, 0], T_c_b[:3, 1], T_c_b[:3, 3]]) @ board_px_to_m
    big = cv2.warpPerspective(image, H, (camera.width * s, camera.height * s), flags=cv2.INTER_LINEAR, borderValue=150)
    grey = cv2.resize(big, (camera.width, camera.height), interpolation=cv2.INTER_AREA).astype(float)
    grey = cv2.GaussianBlur(grey, (0, 0), 0.7) + rng.normal(0.0, 2.0, grey.shape)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def _poses(rng, n, tilt_deg):
    """``n`` board poses ``T_cl_b`` 0.45-0.8 m in front of the left camera, tilted by ``tilt_deg``
    (low, high) about random axes, the whole board inside both images."""
    centre = np.array([9 * 0.03 / 2, 6 * 0.03 / 2, 0.0])
    outline = np.array([[0.0, 0.0, 0.0], [0.27, 0.0, 0.0], [0.27, 0.18, 0.0], [0.0, 0.18, 0.0]])
    poses = []
    while len(poses) < n:
        axis = rng.normal(size=2)
        tilt = math.radians(rng.uniform(*tilt_deg))
        R = se3.exp_so3(tilt * np.r_[axis / np.linalg.norm(axis), 0.0]) @ se3.exp_so3([0.0, 0.0, rng.uniform(-0.3, 0.3)])
        z = rng.uniform(0.45, 0.8)
        T = se3.make_T(R, np.r_[rng.uniform(-0.12, 0.12) * z + 0.06, rng.uniform(-0.1, 0.1) * z, z] - R @ centre)
        inside = True
        for camera, T_c_b in ((LEFT, T), (RIGHT, se3.inv(T_CL_CR) @ T)):
            uv = camera.project(se3.transform_points(T_c_b, outline))
            inside &= bool(np.all(uv >= 5) and np.all(uv < [camera.width - 5, camera.height - 5]))
        if inside:
            poses.append(T)
    return poses


def _write_views(root, poses, rng):
    left, right = root / "left", root / "right"
    left.mkdir(parents=True), right.mkdir(parents=True)
    image = _board_image()
    for k, T in enumerate(poses):
        cv2.imwrite(str(left / f"view_{k}.png"), _render(image, LEFT, T, rng))
        cv2.imwrite(str(right / f"view_{k}.png"), _render(image, RIGHT, se3.inv(T_CL_CR) @ T, rng))
    return left, right


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """14 tilted views and two pairs without the board in one image (view_14: right, view_15: left)."""
    rng = np.random.default_rng(3)
    root = tmp_path_factory.mktemp("charuco")
    left, right = _write_views(root, _poses(rng, N_VIEWS + 2, (20.0, 50.0)), rng)
    blank = np.full((720, 1280), 150, np.uint8)
    cv2.imwrite(str(right / f"view_{N_VIEWS}.png"), blank)
    cv2.imwrite(str(left / f"view_{N_VIEWS + 1}.png"), blank)
    return left, right


def _calibrate(left, right, out, board=str(BOARD)):
    return main(["calibrate", "--left", str(left), "--right", str(right), "--board", board, "--out", str(out)])


def test_calibrate_recovers_the_rendering_rig(views, tmp_path, capsys):
    left, right = views
    out = tmp_path / "stereo.yml"
    assert _calibrate(left, right, out) == 0
    err = capsys.readouterr().err
    c = load_rig(out)  # --rig reads it as it is
    T = c.rig.T_cl_cr
    assert abs(np.linalg.norm(T[:3, 3]) - 0.12) < 1e-3
    assert np.linalg.norm(T[:3, 3] - T_CL_CR[:3, 3]) < 2e-3
    assert math.degrees(np.linalg.norm(se3.log_so3(T_CL_CR[:3, :3].T @ T[:3, :3]))) < 0.1
    for got, true in ((c.rig.left, LEFT), (c.rig.right, RIGHT)):
        assert abs(got.fx / true.fx - 1) < 0.005 and abs(got.fy / true.fy - 1) < 0.005
        assert abs(got.cx - true.cx) < 3.0 and abs(got.cy - true.cy) < 3.0
    assert (c.rig.left.width, c.rig.left.height) == (1280, 720) and c.distortion_model == "plumb_bob"
    # the report, in the file and printed
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    rms, baseline = fs.getNode("rms_px").real(), fs.getNode("baseline_m").real()
    view_rms, tilts = fs.getNode("view_rms_px").mat(), fs.getNode("view_tilt_deg").mat()
    names = [fs.getNode("view_names").at(i).string() for i in range(fs.getNode("view_names").size())]
    rejected = [fs.getNode("rejected_views").at(i).string() for i in range(fs.getNode("rejected_views").size())]
    skipped, board = int(fs.getNode("skipped_pairs").real()), fs.getNode("board").string()
    fs.release()
    assert 0.0 < rms < 0.2 and baseline == pytest.approx(np.linalg.norm(T[:3, 3]))
    assert view_rms.shape == (N_VIEWS, 2) and np.all((view_rms > 0) & (view_rms < 0.3))
    assert tilts.shape == (N_VIEWS, 2) and tilts.max() > 20.0
    assert names == [f"view_{k}.png" for k in range(N_VIEWS)] and skipped == 2 and board == str(BOARD)
    assert rejected == [f"view_{N_VIEWS}.png: board not found in the right image",
                        f"view_{N_VIEWS + 1}.png: board not found in the left image"]
    assert f"{N_VIEWS} of {N_VIEWS + 2} pairs used, 2 rejected" in err and "RMS reprojection error" in err
    assert f"baseline {baseline:.4f} m" in err and f"rejected view_{N_VIEWS}.png: board not found in the right image" in err


def _refused(tmp_path, capsys, left, right, match, board=str(BOARD)):
    out = tmp_path / "out" / "stereo.yml"
    assert _calibrate(left, right, out, board) == 2
    err = capsys.readouterr().err
    assert err.startswith("stereo6d calibrate: ") and "Traceback" not in err and err.count("\n") == 1
    assert __import__("re").search(match, err), err
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def _copy(views, tmp_path, keep):
    left, right = (tmp_path / "sel" / side for side in ("left", "right"))
    for src, dst in zip(views, (left, right)):
        dst.mkdir(parents=True)
        for k in keep:
            shutil.copy(src / f"view_{k}.png", dst / f"view_{k}.png")
    return left, right


def test_calibrate_rejects_a_pair_that_does_not_fit(views, tmp_path, capsys):
    """view_5's right image is view_6's (the board moved between the exposures): its reprojection
    RMS stands out (it pulls every pair's up: measured on a set like this one, 35 px, the median
    pair's 8.6 px, against 0.07 px of each camera alone), it is rejected with it, and the rest give
    the rendering rig."""
    left, right = _copy(views, tmp_path, range(N_VIEWS))
    shutil.copy(views[1] / "view_6.png", right / "view_5.png")
    out = tmp_path / "stereo.yml"
    assert _calibrate(left, right, out) == 0
    assert "rejected view_5.png: reprojection RMS" in capsys.readouterr().err
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    rejected = [fs.getNode("rejected_views").at(i).string() for i in range(fs.getNode("rejected_views").size())]
    fs.release()
    assert len(rejected) == 1 and rejected[0].startswith("view_5.png: reprojection RMS")
    T = load_rig(out).rig.T_cl_cr
    assert abs(np.linalg.norm(T[:3, 3]) - 0.12) < 1e-3
    assert math.degrees(np.linalg.norm(se3.log_so3(T_CL_CR[:3, :3].T @ T[:3, :3]))) < 0.1


def test_calibrate_refuses_pairs_that_do_not_fit_one_rig(views, tmp_path, capsys):
    left, right = _copy(views, tmp_path, range(8))
    for k in range(4):  # half the right images from other poses
        shutil.copy(views[1] / f"view_{k + 8}.png", right / f"view_{k}.png")
    _refused(tmp_path, capsys, left, right, "the pairs do not fit one rig: .* with 2 of 8 pairs rejected already")


def test_calibrate_refuses_too_few_views(views, tmp_path, capsys):
    left, right = _copy(views, tmp_path, list(range(MIN_VIEWS - 1)) + [N_VIEWS])
    _refused(tmp_path, capsys, left, right, f"too few usable views: {MIN_VIEWS - 1} of {MIN_VIEWS} pairs show the "
             f"board in both images \\(at least {MIN_VIEWS}.*rejected view_{N_VIEWS}.png: board not found in the right image")


def test_calibrate_refuses_a_live_camera(views, tmp_path, capsys):
    _refused(tmp_path, capsys, views[0], "device:0", "calibrate: expected recorded pairs .* got a live camera")


def test_calibrate_refuses_images_of_different_sizes(views, tmp_path, capsys):
    left, right = _copy(views, tmp_path, range(8))
    cv2.imwrite(str(right / "view_3.png"), cv2.resize(cv2.imread(str(right / "view_3.png")), (640, 360)))
    _refused(tmp_path, capsys, left, right, "view_3.png: the right image is 640x360 px, the first left image 1280x720 px")


def test_calibrate_refuses_a_fronto_parallel_set(tmp_path, capsys):
    rng = np.random.default_rng(4)
    left, right = _write_views(tmp_path / "flat", _poses(rng, MIN_VIEWS + 1, (0.0, 2.0)), rng)
    _refused(tmp_path, capsys, left, right, "degenerate set of views: the board is within .* deg of fronto-parallel in "
             "every left view")


@pytest.mark.parametrize("board, match", [
    ("charuco:DICT_5X5_100:9:6:30:22", "--board: expected sides in metres"),
    ("charuco:DICT_5X5_100:9:6:0.03", "--board: expected charuco:<DICTIONARY>"),
    ("charuco:DICT_4X4_50:12:12:0.03:0.022", "--board: 12 x 12 squares hold 72 markers, DICT_4X4_50 has 50"),
    ("charuco:DICT_5X5_100:9:6:0.03:0.04", "--board: expected sides in metres, 0 < marker_m < square_m"),
    ("charuco:DICT_9X9_7:9:6:0.03:0.022", "marker dictionary: expected one of"),
])
def test_calibrate_refuses_bad_board_specs(views, tmp_path, capsys, board, match):
    _refused(tmp_path, capsys, *views, match, board=board)
    with pytest.raises(ConfigError):
        CharucoBoardSpec.parse(board)
