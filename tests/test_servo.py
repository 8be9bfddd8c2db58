"""``stereo6d teach`` and ``stereo6d servo`` end to end against franky-sim (MuJoCo FR3 behind
libfranka's network protocol, driven through the real ``franky`` client), with the rig's views
rendered in PyBullet from the arm's measured joints (sim.hil_cameras): a goal taught from rendered
images ~5 cm and 20 deg from the arm's pose is reached; SIGINT mid-run leaves the arm at rest
(read back through franky); a stalled camera makes the watchdog hold, then stop; refused inputs and
an unreachable arm write nothing.

franky-sim's wrist (joint 7) falls into a limit cycle under joint-velocity control (commanded
0.3 rad/s it alternates between 0.21 and 0.36 rad/s, and keeps +-0.07 rad/s after the command
ends; joints 1-6 track to 1 %), so the servo runs lock it (``--lock-joint 7``): the other six
joints carry the 6D task.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from franky_server import franky_sim_server

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.cli import main
from stereo6d.fiducial import FiducialSpec
from stereo6d.rig_file import load_rig
from stereo6d.robots import connect
from stereo6d.robots.driver import REST_SPEED_RAD_S
from stereo6d.stereo import StereoRig

pytestmark = pytest.mark.sim

SPEC = FiducialSpec("DICT_4X4_50", 7, 0.1)
CAM = PinholeCamera(600.0, 600.0, 239.5, 179.5, 480, 360)
RIG = StereoRig.rectified(CAM, 0.2)
#: The start: franky's usual home pose (franky-sim's initial pose has joints 1 and 3 in line, a
#: singularity of the six joints the servo moves).
Q_START = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
#: The goal's offset from the start: 5.2 cm, and 20 deg about a tilted axis of the marker frame.
GOAL_SHIFT_B = np.array([0.03, -0.03, 0.03])
GOAL_ROTATION = np.radians(20.0) * np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
# what the end-to-end run must reach, against the ground truth (franky's joints through the arm model)
POSITION_TOLERANCE_M = 0.003
ROTATION_TOLERANCE_DEG = 1.5


@pytest.fixture
def franky_address():
    with franky_sim_server() as address:
        yield address


def _scene(tmp_path, address):
    """The rig file (the left camera looking at the marker from 0.7 m), the marker's mount on the
    flange, the start and goal marker poses and joint positions of the arm at ``address``."""
    import franky

    driver = connect(f"franka:{address}")
    try:
        driver.robot.move(franky.JointMotion(Q_START))
        q0 = driver.joint_state().q
        T_b_flange = driver.arm.marker_pose(q0)
        p_marker = T_b_flange[:3, 3] + np.array([0.06, 0.0, -0.06])  # in front of the hand, facing +x
        eye = [p_marker[0] + 0.6, 0.06, p_marker[2] + 0.1]
        x_cl = se3.look_at(eye, p_marker)[:3, 0]
        T_b_cl = se3.look_at(eye, p_marker - 0.5 * RIG.baseline * x_cl)  # the marker midway between the optical axes
        # its face towards the camera, upside down in the image: W_s's gamma near 0, not near pi
        T_b_marker0 = se3.make_T(T_b_cl[:3, :3] @ np.diag([-1.0, 1.0, -1.0]), p_marker)
        T_flange_marker = se3.inv(T_b_flange) @ T_b_marker0
        arm = driver.arm.with_marker_frame(T_flange_marker)
        T_b_goal = se3.make_T(T_b_marker0[:3, :3] @ se3.exp_so3(GOAL_ROTATION), p_marker + GOAL_SHIFT_B)
        lock7 = np.r_[np.ones(6), 0.0]
        q_goal = arm.inverse_kinematics(T_b_goal, q0)
        q_goal[6] = q0[6]  # joint 7 stays: solve again on the six others
        for _ in range(100):
            T = arm.marker_pose(q_goal)
            e = np.r_[T_b_goal[:3, 3] - T[:3, 3], se3.log_so3(T_b_goal[:3, :3] @ T[:3, :3].T)]
            J = arm.marker_jacobian(q_goal) * lock7
            q_goal = q_goal + np.linalg.lstsq(J, e, rcond=None)[0]
        assert np.linalg.norm(e) < 1e-8
    finally:
        driver.close()
    rig_file = tmp_path / "rig.json"
    rig_file.write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": T_b_cl.tolist(),
                                    "T_cl_cr": RIG.T_cl_cr.tolist()}))
    x = np.r_[T_flange_marker[:3, 3], se3.log_so3(T_flange_marker[:3, :3])]
    return {"rig": rig_file, "T_flange_marker": T_flange_marker, "flange_marker": ",".join(f"{v:.17g}" for v in x),
            "arm": arm, "q0": q0, "q_goal": q_goal, "T_b_goal": T_b_goal, "T_b_marker0": T_b_marker0}


def _teach(tmp_path, scene, q, name="goal"):
    """Render the rig's views of the arm at ``q`` into image folders and teach the goal from them."""
    from sim.hil_cameras import ArmCameras

    cameras = ArmCameras(load_rig(scene["rig"]), SPEC, scene["T_flange_marker"])
    try:
        images = cameras.render(q)
    finally:
        cameras.close()
    folders = [tmp_path / f"{name}_{side}" for side in ("left", "right")]
    for folder, image in zip(folders, images):
        folder.mkdir()
        for k in range(3):
            cv2.imwrite(str(folder / f"{k:03d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    goal = tmp_path / f"{name}.json"
    assert main(["teach", "--rig", str(scene["rig"]), "--left", str(folders[0]), "--right", str(folders[1]),
                 "--marker", str(SPEC), "--frames", "3", "--out", str(goal)]) == 0
    return goal


def _servo_args(scene, goal, address, out, *extra):
    return ["servo", "--rig", str(scene["rig"]), "--left", "hil", "--right", "hil", "--marker", str(SPEC), "--goal", str(goal),
            "--robot", f"franka:{address}", "--method", "6d", "--gain", "1.5", "--flange-marker", scene["flange_marker"],
            "--lock-joint", "7", "--tolerance-deg", "1.0", "--out", str(out), *extra]


def _pose_error(arm, q, T_goal):
    T = arm.marker_pose(q)
    return float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3])), float(np.degrees(np.linalg.norm(se3.log_so3(T[:3, :3] @ T_goal[:3, :3].T))))


def test_servo_converges_to_a_taught_goal_through_franky(tmp_path, franky_address, capsys):
    scene = _scene(tmp_path, franky_address)
    start_error = _pose_error(scene["arm"], scene["q0"], scene["T_b_goal"])
    assert start_error[0] == pytest.approx(0.052, abs=0.001) and start_error[1] == pytest.approx(20.0, abs=0.01)
    goal = _teach(tmp_path, scene, scene["q_goal"])
    out = tmp_path / "session"
    assert main(_servo_args(scene, goal, franky_address, out, "--duration", "30")) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "converged"
    driver = connect(f"franka:{franky_address}")
    try:
        state = driver.joint_state()
    finally:
        driver.close()
    position_m, rotation_deg = _pose_error(scene["arm"], state.q, scene["T_b_goal"])
    with capsys.disabled():
        print(f"\nconverged in {summary['duration_s']:.2f} s: {1e3 * position_m:.2f} mm, {rotation_deg:.3f} deg from the goal; "
              f"timing {summary['timing']}")
    assert position_m < POSITION_TOLERANCE_M and rotation_deg < ROTATION_TOLERANCE_DEG
    assert np.max(np.abs(state.dq)) < REST_SPEED_RAD_S
    with open(out / "steps.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["steps"] and {"t", "frame_age_s", "safety_status", "q_7", "cmd_7"} <= set(rows[0])
    assert all(float(r["cmd_7"]) == 0.0 for r in rows)  # the locked joint
    assert "stereo6d servo: converged" in capsys.readouterr().err


def test_sigint_mid_run_leaves_the_arm_at_rest(tmp_path, franky_address):
    scene = _scene(tmp_path, franky_address)
    goal = _teach(tmp_path, scene, scene["q_goal"])
    out = tmp_path / "session"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "stereo6d.cli", *_servo_args(scene, goal, franky_address, out)],
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = [proc.stderr.readline()]
        while lines[-1] and "servoing with 6d" not in lines[-1]:  # pybullet's import prints a line first
            lines.append(proc.stderr.readline())
        assert lines[-1], "".join(lines)
        time.sleep(1.5)  # on the way: it converges in 5-11 s
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=20)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    driver = connect(f"franka:{franky_address}")
    try:
        rest = driver.joint_state()
        time.sleep(0.2)
        later = driver.joint_state()
    finally:
        driver.close()
    with open(out / "steps.csv") as f:
        rows = list(csv.DictReader(f))
    moving = max(abs(float(rows[-1][f"dq_{j}"])) for j in range(1, 8))  # the last step before the signal
    assert moving > 0.05
    assert proc.returncode == 130, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["rest_speed_rad_s"] < REST_SPEED_RAD_S
    assert np.max(np.abs(rest.dq)) < REST_SPEED_RAD_S and np.max(np.abs(later.dq)) < REST_SPEED_RAD_S
    assert np.max(np.abs(later.q - rest.q)) < 2e-3  # and it stays there
    assert _pose_error(scene["arm"], rest.q, scene["T_b_goal"])[0] > 0.01  # stopped on the way, not at the goal


def test_the_watchdog_holds_when_the_cameras_stall_then_stops(tmp_path, franky_address, monkeypatch):
    import threading

    from sim import hil_cameras

    scene = _scene(tmp_path, franky_address)
    goal = _teach(tmp_path, scene, scene["q_goal"])
    render, frames, released = hil_cameras._Pair.render, [0], threading.Event()

    def stalling(pair):
        frames[0] += 1
        if frames[0] > 15:  # the camera stops delivering (the thread blocks as a hung driver would)
            released.wait(10.0)
        render(pair)

    monkeypatch.setattr(hil_cameras._Pair, "render", stalling)
    out = tmp_path / "session"
    try:
        code = main(_servo_args(scene, goal, franky_address, out, "--duration", "30"))
    finally:
        released.set()
    assert code == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "held-too-long"
    assert summary["safety"]["steps"]["HOLD_VISION_TIMEOUT"] >= 25  # the 1 s hold timeout at 30 Hz
    with open(out / "steps.csv") as f:
        rows = list(csv.DictReader(f))
    held = [r for r in rows if int(r["safety_status"]) == 7]
    assert all(float(r[f"cmd_{j}"]) == 0.0 for r in held for j in range(1, 8))
    assert float(held[-1]["frame_age_s"]) > 1.0
    assert summary["rest_speed_rad_s"] < REST_SPEED_RAD_S


def test_an_unreachable_arm_or_unknown_driver_writes_nothing(tmp_path, capsys):
    pytest.importorskip("franky", reason="franky is not installed (pip install -e \".[franka]\")")
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": np.eye(4).tolist(),
                               "T_cl_cr": RIG.T_cl_cr.tolist()}))
    goal = tmp_path / "goal.json"
    uv = [[200.0, 150.0], [280.0, 150.0], [280.0, 230.0], [200.0, 230.0]]
    goal.write_text(json.dumps({"format": "stereo6d-goal-1", "marker": str(SPEC), "rig": "rig.json", "frames": 3, "uv_left": uv,
                                "uv_right": [[u - 90.0, v] for u, v in uv], "uv_std_px": np.zeros((2, 4, 2)).tolist(),
                                "W_s": [0.0] * 6, "W_s_std": [0.0] * 6, "image_size": [480, 360]}))
    for robot, message in (("franka:127.254.254.254", "could not connect"), ("ur5:10.0.0.1", "unknown driver 'ur5'")):
        out = tmp_path / "session"
        code = main(["servo", "--rig", str(rig), "--left", "hil", "--right", "hil", "--marker", str(SPEC), "--goal", str(goal),
                     "--robot", robot, "--out", str(out), "--record", str(tmp_path / "r.rrd")])
        err = capsys.readouterr().err.strip()
        assert code == 2 and message in err and len(err.splitlines()) == 1, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["goal.json", "rig.json"]
