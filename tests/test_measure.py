"""Calibration files, camera sources and ``stereo6d measure`` on synthetic recorded stereo images:
W_s per frame against the exact projections, distortion removed, and bad input refused with
nothing written."""

import csv
import json
import math

import cv2
import numpy as np
import pytest
from fiducial_images import render_marker, random_marker_pose

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.cli import main
from stereo6d.errors import ConfigError
from stereo6d.fiducial import FiducialSpec
from stereo6d.measure import COLUMNS
from stereo6d.rig_file import OPENCV_KEYS, load_rig, write_opencv_rig
from stereo6d.sources import FolderSource, StereoSource, open_source
from stereo6d.stereo import StereoRig
from stereo6d.visual_space import VisualSpace

CAM = PinholeCamera(800.0, 800.0, 319.5, 239.5, 640, 480)
# a general (not rectified) rig: the right camera 0.12 m to the right, turned 4 deg towards the left
T_CL_CR = se3.make_T(se3.exp_so3([0.0, -np.radians(4.0), 0.0]), [0.12, 0.0, 0.0])
RIG = StereoRig(CAM, PinholeCamera(790.0, 792.0, 322.0, 236.0, 640, 480), T_CL_CR)
SPEC = FiducialSpec("DICT_4X4_50", 7, 0.08)
D_LEFT = np.array([-0.3, 0.12, 0.001, -0.0005, 0.0])


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return [random_marker_pose(rng, (0.6, 0.8), lateral=0.08) for _ in range(n)]


def _write_pair(root, poses, D_left=None, suffix=".png", hide=(), spec=SPEC):
    """Left and right image folders of the marker ``spec`` at ``poses`` (T_cl_m); frames in ``hide``
    show no marker in the right image."""
    left, right = root / "left", root / "right"
    left.mkdir(parents=True), right.mkdir(parents=True)
    for k, T_cl_m in enumerate(poses):
        imgs = [render_marker(RIG.left, T_cl_m, spec, D=D_left), render_marker(RIG.right, RIG.T_cr_cl @ T_cl_m, spec)]
        if k in hide:
            imgs[1][:] = 255
        for folder, img in zip((left, right), imgs):
            cv2.imwrite(str(folder / f"frame_{k:04d}{suffix}"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return left, right


def _exact_W(T_cl_m, spec=SPEC):
    P_cl = se3.transform_points(T_cl_m, spec.P_marker)
    return VisualSpace(RIG).pose(*RIG.project(P_cl))


def _read_csv(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows, [{k: float(v) for k, v in r.items()} for r in rows]


def _check_W(rows, poses, hidden=()):
    for r, T in zip(rows, poses):
        if r["frame"] in hidden:
            assert r["visible"] == 0 and all(math.isnan(r[c]) for c in COLUMNS[2:])
            continue
        W = np.array([r[c] for c in COLUMNS[2:8]])
        dW = W - _exact_W(T)
        # corner errors of ~0.2 px: a few px of z_s (34 px per px of disparity at 0.7 m)
        assert r["visible"] == 1 and np.all(np.abs(dW[:2]) < 2.0) and abs(dW[2]) < 15.0, dW
        assert np.all(np.abs(dW[3:]) < np.radians(1.5)), np.degrees(dW[3:])
        assert r["cos_beta_s"] == pytest.approx(math.cos(r["beta_s"]))


def test_measure_png_sequences_with_distortion_and_an_opencv_rig_file(tmp_path):
    poses = _poses(6)
    left, right = _write_pair(tmp_path, poses, D_left=D_LEFT, hide=(2,))
    write_opencv_rig(tmp_path / "rig.yml", RIG, D_left=D_LEFT)
    out = tmp_path / "w.csv"
    assert main(["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right),
                 "--marker", str(SPEC), "--out", str(out)]) == 0
    raw, rows = _read_csv(out)
    assert list(raw[0]) == list(COLUMNS) and [r["frame"] for r in rows] == list(range(6))
    assert raw[2]["x_s"] == "nan"
    _check_W(rows, poses, hidden=(2,))
    # without the distortion model the same images measure worse: the undistortion did something
    write_opencv_rig(tmp_path / "rig_nodist.xml", RIG)
    out2 = tmp_path / "w2.csv"
    assert main(["measure", "--rig", str(tmp_path / "rig_nodist.xml"), "--left", str(left), "--right", str(right),
                 "--marker", str(SPEC), "--out", str(out2)]) == 0
    _, rows2 = _read_csv(out2)
    z_err = [[abs(r["z_s"] - _exact_W(T)[2]) for r, T in zip(rs, poses) if r["visible"]] for rs in (rows, rows2)]
    assert np.mean(z_err[1]) > 4 * np.mean(z_err[0])


@pytest.mark.parametrize("D_left", [None, D_LEFT])
def test_measure_with_the_whole_marker_fit(tmp_path, capsys, D_left):
    """``--corners ecc``: measured mean |z_s| error 0.019 px against 0.85 px with the sub-pixel
    corners, and with the left lens distorted 0.056 px against 1.16 px (fitted in the undistorted
    images; 0.93 px when it was fitted in the measured ones)."""
    poses = _poses(6, seed=2)
    left, right = _write_pair(tmp_path, poses, D_left=D_left)
    write_opencv_rig(tmp_path / "rig.yml", RIG, D_left=D_left)
    z_err = {}
    for corners in ("subpix", "ecc"):
        out = tmp_path / f"{corners}.csv"
        assert main(["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right),
                     "--marker", str(SPEC), "--out", str(out), "--corners", corners]) == 0
        rows = _read_csv(out)[1]
        _check_W(rows, poses)
        z_err[corners] = np.mean([abs(r["z_s"] - _exact_W(T)[2]) for r, T in zip(rows, poses)])
    assert z_err["ecc"] < z_err["subpix"] / 3, z_err
    assert main(["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right),
                 "--marker", str(SPEC), "--corners", "sharp"]) == 2
    assert "corner refinement: expected one of" in capsys.readouterr().err


@pytest.mark.parametrize("D_left", [None, D_LEFT])
def test_measure_a_disc_board(tmp_path, D_left):
    """``--marker discs:...``: the discs' centres, found in the undistorted images; measured mean
    |z_s| error 0.0053 px (the square marker's corners 0.85 px, fitted whole 0.019 px: above), and
    with the left lens distorted 0.058 px (0.056 px fitted whole)."""
    spec = FiducialSpec("DICT_4X4_50", 7, 0.08, "discs")
    poses = _poses(6, seed=2)
    left, right = _write_pair(tmp_path, poses, D_left=D_left, spec=spec)
    write_opencv_rig(tmp_path / "rig.yml", RIG, D_left=D_left)
    out = tmp_path / "w.csv"
    assert main(["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right),
                 "--marker", str(spec), "--out", str(out)]) == 0
    rows = _read_csv(out)[1]
    dW = np.array([[r[c] for c in COLUMNS[2:8]] - _exact_W(T, spec) for r, T in zip(rows, poses)])
    assert np.abs(dW[:, 2]).mean() < (0.02 if D_left is None else 0.15) and np.all(np.abs(dW[:, 3:]) < np.radians(0.1))


def test_measure_video_files_and_a_json_rig(tmp_path):
    poses = _poses(5, seed=1)
    left, right = _write_pair(tmp_path / "png", poses)
    for folder in (left, right):
        writer = cv2.VideoWriter(str(tmp_path / f"{folder.name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (640, 480))
        assert writer.isOpened()
        for f in sorted(folder.iterdir()):
            writer.write(cv2.imread(str(f)))
        writer.release()
    rig = {"left": RIG.left.to_dict(), "right": RIG.right.to_dict(), "T_b_cl": np.eye(4).tolist(),
           "T_cl_cr": RIG.T_cl_cr.tolist()}
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    out = tmp_path / "w.csv"
    assert main(["measure", "--rig", str(tmp_path / "rig.json"), "--left", str(tmp_path / "left.mp4"),
                 "--right", str(tmp_path / "right.mp4"), "--marker", str(SPEC), "--out", str(out)]) == 0
    _, rows = _read_csv(out)
    assert len(rows) == 5
    _check_W(rows, poses)  # MPEG-4 compression costs little at this size


def test_rig_files_round_trip_and_opencv_reads_them(tmp_path):
    for name in ("rig.yml", "rig.yaml", "rig.xml"):
        write_opencv_rig(tmp_path / name, RIG, D_left=D_LEFT)
        c = load_rig(tmp_path / name)
        assert np.allclose(c.rig.T_cl_cr, RIG.T_cl_cr, atol=1e-12) and c.rig.right == RIG.right
        assert np.array_equal(c.D_left, D_LEFT) and not np.any(c.D_right) and c.distorted
        fs = cv2.FileStorage(str(tmp_path / name), cv2.FILE_STORAGE_READ)
        R, T = fs.getNode("R").mat(), fs.getNode("T").mat()
        fs.release()
        # X_r = R X_l + T
        X_l = np.array([0.1, -0.2, 0.9])
        assert np.allclose(R @ X_l + T.ravel(), se3.transform_points(RIG.T_cr_cl, X_l[None])[0])


def test_undistort_inverts_opencvs_projection(tmp_path):
    write_opencv_rig(tmp_path / "rig.yml", RIG, D_left=D_LEFT)
    c = load_rig(tmp_path / "rig.yml")
    P = np.random.default_rng(0).uniform([-0.3, -0.2, 0.6], [0.3, 0.2, 1.0], (20, 3))
    distorted = cv2.projectPoints(P, np.zeros(3), np.zeros(3), CAM.K, D_LEFT)[0].reshape(-1, 2)
    assert np.allclose(c.undistort(distorted, 0), CAM.project(P), atol=1e-4)
    assert np.isnan(c.undistort(np.full((1, 2), np.nan), 0)).all()


def _opencv_text(drop=None, **replace):
    fields = {"K1": CAM.K, "D1": np.zeros((1, 5)), "K2": CAM.K, "D2": np.zeros((1, 5)), "R": np.eye(3),
              "T": np.array([[-0.12], [0.0], [0.0]]), "image_width": 640, "image_height": 480, **replace}
    lines = ["%YAML:1.0", "---"]
    for key, value in fields.items():
        if key == drop:
            continue
        if isinstance(value, np.ndarray):
            rows, cols = value.shape
            data = ", ".join(repr(float(x)) for x in value.ravel())
            lines.append(f"{key}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {data} ]")
        else:
            lines.append(f"{key}: {value}")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("key", OPENCV_KEYS)
def test_rig_file_missing_a_key_names_it(tmp_path, key):
    path = tmp_path / "rig.yml"
    path.write_text(_opencv_text(drop=key))
    with pytest.raises(ConfigError, match=f"rig.yml: {key}: missing"):
        load_rig(path)


@pytest.mark.parametrize("replace, match", [
    ({"K1": np.eye(3) * 0.0}, "K1: expected a camera matrix"),
    ({"D2": np.zeros((1, 3))}, "D2: expected 4 / 5 / 8 / 12 / 14"),
    ({"R": np.diag([1.0, 1.0, -1.0])}, "R: expected a rotation"),
    ({"T": np.zeros((3, 1))}, "T: expected a positive baseline"),
    ({"T": np.zeros((2, 1))}, "T: expected a matrix of 3 entries"),
    ({"image_width": "wide"}, "image_width: expected a number or an OpenCV matrix"),
    ({"image_height": -4}, "image_height: expected a positive integer"),
    ({"K2": np.zeros((1, 5))}, "K2: expected a matrix of 9 entries"),
])
def test_rig_file_bad_values_name_the_key(tmp_path, replace, match):
    path = tmp_path / "rig.yml"
    path.write_text(_opencv_text(**replace))
    with pytest.raises(ConfigError, match=match):
        load_rig(path)


def test_rig_file_mutations_raise_config_errors_only(tmp_path):
    """Seeded random edits of a good YAML and XML file: every one loads or raises ConfigError (OpenCV's
    FileNode.mat() asserted, and corrupted memory, on some of them; the reader no longer calls it)."""
    rng = np.random.default_rng(5)
    for suffix in (".yml", ".xml"):
        write_opencv_rig(tmp_path / f"good{suffix}", RIG, D_left=D_LEFT)
        good = (tmp_path / f"good{suffix}").read_text()
        for i in range(150):
            k = int(rng.integers(len(good)))
            text = good[:k] + str(rng.choice(["", "x", "]", "[", "{", ":", "-1", "nan", "\n", "9999999999"])) + good[k + int(rng.integers(1, 20)):]
            path = tmp_path / f"m{i}{suffix}"
            path.write_text(text)
            try:
                load_rig(path)
            except ConfigError as exc:
                assert str(path) in str(exc)


def test_rig_file_unreadable_or_bad_json(tmp_path):
    (tmp_path / "junk.yml").write_text("K1: [unclosed\n")
    with pytest.raises(ConfigError, match="junk.yml: expected an OpenCV FileStorage"):
        load_rig(tmp_path / "junk.yml")
    with pytest.raises(ConfigError, match="not found"):
        load_rig(tmp_path / "none.yml")
    (tmp_path / "rig.json").write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": np.eye(4).tolist()}))
    with pytest.raises(ConfigError, match="rig.json: T_cl_cr: missing"):
        load_rig(tmp_path / "rig.json")
    (tmp_path / "short.yml").write_text(_opencv_text().replace("rows: 3\n   cols: 3\n   dt: d\n   data: [ 800.0", "rows: 3\n   cols: 4\n   dt: d\n   data: [ 800.0", 1))
    with pytest.raises(ConfigError, match="short.yml: K1: expected rows x cols = 3 x 4 entries in data, got 9"):
        load_rig(tmp_path / "short.yml")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ConfigError, match="bad.json: expected valid JSON"):
        load_rig(tmp_path / "bad.json")


def test_sources_pair_by_index_and_refuse_different_lengths(tmp_path):
    left, right = _write_pair(tmp_path, _poses(3))
    pairs = list(StereoSource(open_source(left), open_source(right)))
    assert len(pairs) == 3 and pairs[0][0].shape == (480, 640, 3) and pairs[0][0].dtype == np.uint8
    (right / "frame_0002.png").unlink()
    with pytest.raises(ConfigError, match="frame counts differ: 3 frames in .*left, 2 in .*right"):
        StereoSource(FolderSource(left), FolderSource(right))
    with pytest.raises(ConfigError, match="expected an image folder, a video file or device"):
        open_source(tmp_path / "nothing")
    with pytest.raises(ConfigError, match="could not open the camera"):
        open_source("device:/dev/no_such_camera")


def test_frames_as_controller_observations(tmp_path):
    from stereo6d.control.sixd import SixDController
    from stereo6d.measure import StereoMeasurer

    poses = _poses(3)
    left, right = _write_pair(tmp_path, poses, D_left=D_LEFT, hide=(1,))
    write_opencv_rig(tmp_path / "rig.yml", RIG, D_left=D_LEFT)
    measurer = StereoMeasurer(load_rig(tmp_path / "rig.yml"), SPEC)
    source = StereoSource(open_source(left), open_source(right))
    observations = []
    while (obs := measurer.observation(source, 0.03 * len(observations))) is not None:
        observations.append(obs)
    assert [o.all_visible for o in observations] == [True, False, True] and observations[2].t == pytest.approx(0.06)
    exact = RIG.project(se3.transform_points(poses[0], SPEC.P_marker))
    for view, uv in zip(observations[0].views, exact):
        assert np.abs(view.uv - uv).max() < 0.6  # undistorted: the nominal pinhole's pixels
    # a controller steps on them as on a plant's
    controller = SixDController.teach_by_showing(measurer.space, np.eye(3), observations[2], gain=1.0)
    out = controller.step(controller.initial_state(observations[0], None), observations[0], None, 0.0, 0.03)
    assert np.all(np.isfinite(out.command)) and np.linalg.norm(out.command) > 0


def _measure_args(tmp_path, left, right, rig, marker=str(SPEC)):
    return ["measure", "--rig", str(rig), "--left", str(left), "--right", str(right), "--marker", marker,
            "--out", str(tmp_path / "out.csv")]


@pytest.mark.parametrize("case, match", [
    ("unreadable", "frame_0001.png: could not decode the image"),
    ("counts", "frame counts differ: 4 frames in .*left, 3 in .*right"),
    ("size", "frame 0 is 320x240 px, the rig file .* has image_width x image_height 640x480"),
    ("dictionary", "dictionary: expected one of .* got 'DICT_3X3_50'"),
    ("spec", "--marker: expected aruco:<DICTIONARY>:<id>:<side_m>"),
    ("rig_key", "rig.yml: D2: missing"),
    ("baseline_mm", "rig.yml: T: expected a baseline \\|T\\| of 0.01 to 5 m \\(T in metres\\), got 120 m"),
])
def test_measure_bad_input_names_it_and_writes_nothing(tmp_path, capsys, case, match):
    left, right = _write_pair(tmp_path, _poses(3))
    rig = tmp_path / "rig.yml"
    write_opencv_rig(rig, RIG)
    marker = str(SPEC)
    if case == "unreadable":
        (right / "frame_0001.png").write_bytes(b"\x89PNG not really")
    elif case == "counts":
        (left / "frame_0003.png").write_bytes((left / "frame_0000.png").read_bytes())
    elif case == "size":
        for f in list(left.iterdir()) + list(right.iterdir()):
            cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (320, 240)))
    elif case == "dictionary":
        marker = "aruco:DICT_3X3_50:7:0.08"
    elif case == "spec":
        marker = "aruco:DICT_4X4_50:0.08"
    elif case == "rig_key":
        rig.write_text(_opencv_text(drop="D2"))
    elif case == "baseline_mm":
        rig.write_text(_opencv_text(T=np.array([[-120.0], [0.0], [0.0]])))
    assert main(_measure_args(tmp_path, left, right, rig, marker)) == 2
    err = capsys.readouterr().err
    assert err.startswith("stereo6d measure: ") and "Traceback" not in err
    assert __import__("re").search(match, err), err
    assert not (tmp_path / "out.csv").exists()


def _wide_rig_file(tmp_path, D, model="plumb_bob"):
    """A 1280x720 rig, fx = 900, with lens distortion ``D`` of ``model`` on the left camera."""
    cam = PinholeCamera(900.0, 900.0, 640.0, 360.0, 1280, 720)
    write_opencv_rig(tmp_path / f"{model}.yml", StereoRig(cam, cam, T_CL_CR), D_left=D, distortion_model=model)
    return load_rig(tmp_path / f"{model}.yml"), cam


def _edge_pixels():
    u, v = np.meshgrid(np.linspace(0.0, 1279.0, 33), np.linspace(0.0, 719.0, 19))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def test_undistort_converges_at_the_image_edges(tmp_path):
    """OpenCV's default of 5 iterations leaves up to 0.09 px at the corners of this lens (0.055 px
    once re-distorted); iterated to convergence, re-distorting the undistorted pixels
    (cv2.projectPoints) gives back the measured ones."""
    D = np.array([-0.4, 0.2, 0.0, 0.0, 0.0])
    c, cam = _wide_rig_file(tmp_path, D)
    uv = _edge_pixels()
    rays = np.c_[(c.undistort(uv, 0) - [cam.cx, cam.cy]) / cam.fx, np.ones(len(uv))]
    back = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, D)[0].reshape(-1, 2)
    assert np.abs(back - uv).max() < 1e-6


def test_fisheye_rig_files_undistort_with_the_fisheye_model(tmp_path):
    D = np.array([0.05, -0.02, 0.01, -0.003])
    c, cam = _wide_rig_file(tmp_path, D, model="fisheye")
    assert c.distortion_model == "fisheye" and np.array_equal(c.D_left, D)
    uv = _edge_pixels()
    rays = np.c_[(c.undistort(uv, 0) - [cam.cx, cam.cy]) / cam.fx, np.ones(len(uv))]
    back = cv2.fisheye.projectPoints(rays[:, None, :], np.zeros(3), np.zeros(3), cam.K, D)[0].reshape(-1, 2)
    assert np.abs(back - uv).max() < 1e-6
    # the same coefficients read as plumb_bob's k1 k2 p1 p2 would move these pixels by pixels
    plumb = load_rig(tmp_path / "fisheye.yml")
    object.__setattr__(plumb, "distortion_model", "plumb_bob")
    assert np.abs(plumb.undistort(uv, 0) - c.undistort(uv, 0)).max() > 5.0


@pytest.mark.parametrize("replace, match", [
    ({"D1": np.array([[0.05, -0.02, 0.01, -0.003]])},
     "D1: 4 distortion coefficients are plumb_bob's .* expected the key distortion_model: plumb_bob or fisheye"),
    ({"distortion_model": "rational"}, "distortion_model: expected one of \\['plumb_bob', 'fisheye'\\], got 'rational'"),
    ({"distortion_model": "fisheye"}, "D1: expected 4 finite distortion coefficients \\(fisheye\\), got 5"),
    ({"T": np.array([[-120.0], [0.0], [0.0]])}, "T: expected a baseline \\|T\\| of 0.01 to 5 m \\(T in metres\\), got 120 m"),
    ({"T": np.array([[-0.004], [0.0], [0.0]])}, "T: expected a baseline \\|T\\| of 0.01 to 5 m \\(T in metres\\), got 0.004 m"),
])
def test_rig_file_distortion_model_and_baseline_refused(tmp_path, replace, match):
    path = tmp_path / "rig.yml"
    path.write_text(_opencv_text(**replace))
    with pytest.raises(ConfigError, match=match):
        load_rig(path)


def test_rig_file_baseline_check_can_be_widened(tmp_path):
    path = tmp_path / "rig.yml"
    path.write_text(_opencv_text(T=np.array([[-120.0], [0.0], [0.0]])))
    assert np.linalg.norm(load_rig(path, baseline_range_m=None).rig.T_cl_cr[:3, 3]) == pytest.approx(120.0)
    path.write_text(_opencv_text(T=np.array([[-4.0], [0.0], [0.0]])))
    assert load_rig(path).rig.T_cl_cr[0, 3] == pytest.approx(4.0)
    rig = {"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": np.eye(4).tolist(),
           "T_cl_cr": se3.make_T(np.eye(3), [120.0, 0.0, 0.0]).tolist()}
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    with pytest.raises(ConfigError, match="rig.json: T_cl_cr: expected a baseline \\|T\\| of 0.01 to 5 m"):
        load_rig(tmp_path / "rig.json")


def test_rig_file_reads_opencv5_nd_matrices(tmp_path):
    """OpenCV 5 writes a 1-D array as ``!!opencv-nd-matrix`` (sizes, dt, data), YAML and XML."""
    D = np.array([-0.3, 0.12, 0.001, -0.0005, 0.01])
    yml = _opencv_text().replace(
        "D1: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0.0, 0.0, 0.0, 0.0, 0.0 ]",
        "D1: !!opencv-nd-matrix\n   sizes: [ 5 ]\n   dt: d\n   data: [ " + ", ".join(repr(float(x)) for x in D) + " ]")
    assert "opencv-nd-matrix" in yml
    (tmp_path / "rig.yml").write_text(yml)
    assert np.array_equal(load_rig(tmp_path / "rig.yml").D_left, D)
    # as cv2.FileStorage writes a 1-D array (XML)
    fs = cv2.FileStorage(str(tmp_path / "rig.xml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("K1", CAM.K), ("D1", D), ("K2", CAM.K), ("D2", np.zeros(5)), ("R", np.eye(3)),
                       ("T", np.array([-0.12, 0.0, 0.0])), ("image_width", 640), ("image_height", 480)):
        fs.write(key, value)
    fs.release()
    c = load_rig(tmp_path / "rig.xml")
    assert np.array_equal(c.D_left, D) and c.rig.T_cl_cr[0, 3] == pytest.approx(0.12)
    bad = yml.replace("sizes: [ 5 ]", "sizes: [ 6 ]")
    (tmp_path / "bad.yml").write_text(bad)
    with pytest.raises(ConfigError, match="bad.yml: D1: expected sizes = 6 entries in data, got 5"):
        load_rig(tmp_path / "bad.yml")


def test_folder_sources_sort_frame_numbers_naturally(tmp_path):
    img = np.full((4, 6, 3), 255, np.uint8)
    names = [f"frame_{k}.png" for k in (0, 1, 2, 9, 10, 11, 100)] + ["frame_02.png"]
    for name in names:
        cv2.imwrite(str(tmp_path / name), img)
    order = [p.name for p in FolderSource(tmp_path).files]
    assert order == ["frame_0.png", "frame_1.png", "frame_02.png", "frame_2.png", "frame_9.png", "frame_10.png",
                     "frame_11.png", "frame_100.png"]


def test_frames_end_after_max_frames_or_duration(tmp_path):
    from stereo6d.measure import StereoMeasurer

    left, right = _write_pair(tmp_path, _poses(6))
    write_opencv_rig(tmp_path / "rig.yml", RIG)
    measurer = StereoMeasurer(load_rig(tmp_path / "rig.yml"), SPEC)

    def source():
        return StereoSource(open_source(left), open_source(right))

    assert [m.frame for m in measurer.frames(source(), max_frames=4)] == [0, 1, 2, 3]
    assert len(list(measurer.frames(source()))) == 6
    ticks = iter(range(100))  # a clock that advances 1 s per reading
    assert [m.frame for m in measurer.frames(source(), duration_s=2.5, clock=lambda: float(next(ticks)))] == [0, 1, 2]
    for kwargs, match in (({"max_frames": 0}, "max_frames \\(--frames\\): expected a positive integer, got 0"),
                          ({"duration_s": math.nan}, "duration_s \\(--duration\\): expected a positive number")):
        with pytest.raises(ConfigError, match=match):
            next(measurer.frames(source(), **kwargs))
    out = tmp_path / "w.csv"
    assert main(["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right),
                 "--marker", str(SPEC), "--out", str(out), "--frames", "2"]) == 0
    assert [r["frame"] for r in _read_csv(out)[1]] == [0.0, 1.0]


class _FakeCamera:
    """A stand-in for ``cv2.VideoCapture`` on a device (no camera on a test machine): it delivers
    the frame sizes in ``sizes`` (the first by default) and the rendered ``images`` of the marker
    over and over, as a camera would."""

    sizes: tuple = ()
    images: tuple = ()  # per device index: the frames (BGR)

    def __init__(self, target, *args):
        self.target, self.size, self.k = target, self.sizes[0], 0

    def isOpened(self):
        return True

    def set(self, prop, value):
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            self._width = int(value)
        elif prop == cv2.CAP_PROP_FRAME_HEIGHT and (self._width, int(value)) in self.sizes:
            self.size = (self._width, int(value))
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: self.size[0], cv2.CAP_PROP_FRAME_HEIGHT: self.size[1]}.get(prop, 0.0)

    def grab(self):
        self.k += 1
        return True

    def retrieve(self):
        frames = self.images[self.target]
        return True, cv2.resize(frames[(self.k - 1) % len(frames)], self.size)

    def release(self):
        pass


def test_device_sources_open_at_the_rig_files_size(tmp_path, monkeypatch, capsys):
    poses = _poses(3)
    images = ([cv2.cvtColor(render_marker(RIG.left, T, SPEC), cv2.COLOR_RGB2BGR) for T in poses],
              [cv2.cvtColor(render_marker(RIG.right, RIG.T_cr_cl @ T, SPEC), cv2.COLOR_RGB2BGR) for T in poses])
    monkeypatch.setattr(_FakeCamera, "images", images)
    monkeypatch.setattr(cv2, "VideoCapture", _FakeCamera)
    write_opencv_rig(tmp_path / "rig.yml", RIG)
    out = tmp_path / "w.csv"
    args = ["measure", "--rig", str(tmp_path / "rig.yml"), "--left", "device:0", "--right", "device:1",
            "--marker", str(SPEC), "--out", str(out), "--frames", "5"]
    # a camera whose default is 1280x720 but that can deliver the rig's 640x480
    monkeypatch.setattr(_FakeCamera, "sizes", ((1280, 720), (640, 480)))
    assert main(args) == 0
    _, rows = _read_csv(out)
    assert len(rows) == 5
    _check_W(rows, poses + poses[:2])
    out.unlink()
    # one that cannot: refused with both sizes named, nothing written
    monkeypatch.setattr(_FakeCamera, "sizes", ((1280, 720), (320, 240)))
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "device:0: asked the camera for 640x480 px (the rig file's image size), it delivers 1280x720 px" in err
    assert not out.exists()
