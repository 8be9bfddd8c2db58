"""rerun recordings of closed loops and measured frames, read back with rerun's dataframe API (a
local server over the saved file): entity paths, frame counts and values."""

import sys

import numpy as np
import pytest
from test_measure import RIG, SPEC, _poses, _write_pair

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.cli import main
from stereo6d.control.sixd import SixDController
from stereo6d.errors import ConfigError
from stereo6d.plants import FreeFlyingEndEffector
from stereo6d.rig_file import write_opencv_rig
from stereo6d.runner import LoopSettings, observed, run
from stereo6d.stereo import StereoRig
from stereo6d.visual_space import VisualSpace, visual_pose_pixels

rr = pytest.importorskip("rerun")
pytest.importorskip("datafusion")  # rerun's dataframe API (rerun-sdk[catalog], in the [viz] extra)

from stereo6d.recording import Recording  # noqa: E402


def _read(path):
    """entity path -> {index: number of rows logged on it} and the dataset's entity paths."""
    with rr.server.Server(host="127.0.0.1", datasets={"d": [str(path)]}) as server:
        dataset = server.client().get_dataset("d")
        schema = dataset.schema()
        entities = sorted({c.entity_path for c in schema.component_columns()} - {"/__properties"})
        indexes = [str(i).removeprefix("Index(timeline:").removesuffix(")") for i in schema.index_columns()]

        def frame(entity, index):
            return dataset.filter_contents(entity).reader(index=index).to_pandas()

        yield entities, indexes, frame


def test_closed_loop_recording_holds_the_run(tmp_path):
    cam = PinholeCamera(800, 800, 320, 240, 640, 480)
    rig = StereoRig.rectified(cam, 0.12)
    P_ee = 0.04 * np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]], float)
    T_b_cl = se3.look_at([0.0, -1.0, 0.6], [0.0, 0.0, 0.3])
    T_goal = T_b_cl @ se3.make_T(se3.exp_so3([np.pi, 0.0, 0.0]), [0.0, 0.0, 0.8])
    T0 = T_goal @ se3.make_T(se3.exp_so3([0.1, -0.1, 0.3]), [0.03, -0.02, 0.05])
    plant = FreeFlyingEndEffector(rig, T_b_cl, P_ee, T0)
    space = VisualSpace(rig)
    desired = FreeFlyingEndEffector(rig, T_b_cl, P_ee, T_goal).observe()
    controller = SixDController.teach_by_showing(space, T_b_cl[:3, :3], desired, gain=3.0)
    path = tmp_path / "loop.rrd"
    with Recording(path) as recording, observed(recording):
        result = run(plant, controller, LoopSettings(control_period=0.01, max_steps=40, feature_tolerance_px=None),
                     T_desired=T_goal)
    assert recording.runs == 1 and path.exists() and not list(tmp_path.glob(".*.tmp"))
    for entities, indexes, frame in _read(path):
        assert "sim_time" in indexes
        p = "/runs/run_0/"
        for e in ("W_s", "W_sd", "errors/position_m", "errors/rotation_deg", "world/ee", "world/rig/left",
                  "world/rig/right", "world/rig/left/image/detected", "world/rig/right/image/desired"):
            assert p + e in entities, e
        assert not any(e.endswith("/image") for e in entities)  # an ideal plant renders nothing
        W = frame(p + "W_s", "sim_time")
        assert len(W) == result.steps
        values = np.stack(W[p + "W_s:Scalars:scalars"].to_numpy())
        assert np.allclose(values, result.trace["W_s"][:result.steps])
        err = np.concatenate(frame(p + "errors/position_m", "sim_time")[p + "errors/position_m:Scalars:scalars"].to_numpy())
        assert np.allclose(err, result.trace["position_error_m"][:result.steps])
        assert len(frame(p + "world/rig/left/image/detected", "sim_time")) == result.steps  # a frame every step
        # the desired points are the goal's features
        desired_uv = frame(p + "world/rig/left/image/desired", "sim_time").iloc[-1].filter(like="positions").iloc[0]
        assert np.allclose(np.stack(desired_uv), desired.views[0].uv, atol=1e-3)


def test_desired_points_of_a_visual_pose_measure_it_back():
    T_cl_cr = se3.make_T(se3.exp_so3([0.0, -0.06, 0.01]), [0.12, 0.005, 0.0])
    rig = StereoRig(PinholeCamera(800, 805, 322, 238, 640, 480), PinholeCamera(790, 792, 318, 242, 640, 480), T_cl_cr)
    space = VisualSpace(rig)
    P = 0.04 * np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]], float) + [0.01, 0.02, 0.0]
    T_cl_m = se3.make_T(se3.exp_so3([2.8, 0.3, -0.4]), [0.05, -0.03, 0.8])
    W = space.pose(*rig.project(se3.transform_points(T_cl_m, P)))
    uv_l, uv_r = visual_pose_pixels(space, W, P)
    assert np.allclose(space.pose(uv_l, uv_r), W, atol=1e-9)


@pytest.mark.sim
def test_run_record_on_a_study(tmp_path):
    path = tmp_path / "e3.rrd"
    sets = ["regulation.duration_s=0.2", "regulation.steady_window_s=0.1", "tracking.duration_s=0.2",
            "tracking.rms_from_s=0.1", "tracking.blend_s=0.1"]
    args = ["run", "experiments/configs/e3_smc.toml", "--quick", "--out", str(tmp_path / "out"), "--no-progress",
            "--record", str(path)] + [a for s in sets for a in ("--set", s)]
    assert main(args) == 0
    traces = {n: np.load(tmp_path / "out" / "traces" / f"{n}.npz") for n in ("regulation", "tracking")}
    for entities, _, frame in _read(path):
        for k, name in enumerate(("regulation", "tracking")):
            p = f"/runs/run_{k}/"
            for e in ("W_s", "W_sd", "joints/tau", "errors/W_true", "world/ee", "world/target", "world/rig/left/image",
                      "world/rig/right/image", "world/rig/left/image/detected", "world/rig/left/image/desired",
                      "world/rig/left/image/target"):
                assert p + e in entities, (name, e)
            trace = traces[name]
            assert len(frame(p + "joints/tau", "sim_time")) == len(trace["t"])
            tau = np.stack(frame(p + "joints/tau", "sim_time")[p + "joints/tau:Scalars:scalars"].to_numpy())
            assert np.allclose(tau, trace["tau"])
            # every vision frame, the initial one included
            assert len(frame(p + "world/rig/right/image", "sim_time")) == 1 + int(trace["fresh_frame"].sum())
        assert "/runs/run_0/errors/position_m" in entities and "/runs/run_1/errors/position_m" not in entities


def test_measure_record(tmp_path):
    poses = _poses(4)
    left, right = _write_pair(tmp_path, poses, hide=(1,))
    write_opencv_rig(tmp_path / "rig.yml", RIG)
    path = tmp_path / "m.rrd"
    assert main(["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right),
                 "--marker", str(SPEC), "--record", str(path), "--out", str(tmp_path / "m.csv")]) == 0
    for entities, indexes, frame in _read(path):
        assert "frame" in indexes
        for e in ("W_s", "world/marker", "world/rig/left", "world/rig/right", "world/rig/left/image",
                  "world/rig/right/image", "world/rig/left/image/detected"):
            assert "/" + e in entities
        assert len(frame("/world/rig/left/image", "frame")) == 4 and len(frame("/W_s", "frame")) == 4
        assert len(frame("/world/marker", "frame")) == 3  # not where the marker is hidden


def test_record_without_rerun_or_with_bad_input_writes_nothing(tmp_path, monkeypatch, capsys):
    left, right = _write_pair(tmp_path, _poses(2))
    write_opencv_rig(tmp_path / "rig.yml", RIG)
    args = ["measure", "--rig", str(tmp_path / "rig.yml"), "--left", str(left), "--right", str(right), "--marker", str(SPEC),
            "--out", str(tmp_path / "m.csv"), "--record", str(tmp_path / "m.rrd")]
    (right / "frame_0001.png").write_bytes(b"broken")
    assert main(args) == 2 and "could not decode" in capsys.readouterr().err
    assert not list(tmp_path.glob("*m.*")) and not list(tmp_path.glob(".m.rrd*"))
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(ConfigError, match=r"needs rerun-sdk \(pip install 'stereo6d\[viz\]'\)"):
        Recording(tmp_path / "x.rrd")
    assert main(args) == 2 and "needs rerun-sdk" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="ending in .rrd"):
        Recording(tmp_path / "x.txt")
    assert not list(tmp_path.glob("*.rrd"))


def test_measure_interrupted_keeps_every_finished_row_and_the_recording(tmp_path):
    """Ctrl-C (a real SIGINT to a real ``stereo6d measure`` process) on sources of 2000 frame pairs:
    exit code 130, every row measured before it in the CSV, the recording closed with those frames."""
    import os
    import signal
    import subprocess
    import time

    left, right = _write_pair(tmp_path, _poses(2), hide=(1,))
    for folder in (left, right):  # a long sequence: hard links to the two frames
        for k in range(2, 2000):
            os.link(folder / f"frame_{k % 2:04d}.png", folder / f"frame_{k:04d}.png")
    write_opencv_rig(tmp_path / "rig.yml", RIG)
    out, rrd = tmp_path / "w.csv", tmp_path / "w.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "stereo6d.cli", "measure", "--rig", str(tmp_path / "rig.yml"),
                             "--left", str(left), "--right", str(right), "--marker", str(SPEC), "--out", str(out),
                             "--record", str(rrd)], stderr=subprocess.PIPE, text=True,
                            # a shell's background job ignores SIGINT, and a child inherits that: restore it
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120.0
        while not (out.exists() and out.read_text().count("\n") >= 4) and proc.poll() is None:  # the header, 3 rows
            assert time.monotonic() < deadline, "no rows written"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted; the finished rows are kept" in err and "Traceback" not in err
    lines = out.read_text().splitlines()
    assert lines[0].startswith("frame,visible,") and 3 <= len(lines) - 1 < 2000
    rows = [line.split(",") for line in lines[1:]]
    assert all(len(r) == 9 for r in rows) and [int(r[0]) for r in rows] == list(range(len(rows)))
    assert [int(r[1]) for r in rows] == [1 - k % 2 for k in range(len(rows))]
    assert not list(tmp_path.glob(".w.rrd*"))
    for _, _, frame in _read(rrd):
        assert len(rows) <= len(frame("/W_s", "frame")) <= len(rows) + 1
