"""``stereo6d teach`` and ``stereo6d servo`` end to end against franky-sim (MuJoCo FR3 behind
libfranka's network protocol, driven through the real ``franky`` client), with the rig's views
rendered in PyBullet from the arm's measured joints (sim.hil_cameras; the scene:
sim.franka_scene): a goal taught from rendered images 5.2 cm and 20 deg from the arm's pose is
reached; SIGINT mid-run leaves the arm at rest (read back through franky); a stalled camera makes
the watchdog hold, then stop; refused inputs and an unreachable arm write nothing. Joint 7 is
locked (franky-sim's wrist limit cycle: sim.franka_scene).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from franky_server import franky_sim_server

from sim import hil_cameras
from sim.franka_scene import CAM, RIG, SPEC, build_scene, pose_error, servo_args, teach_goal
from stereo6d.cli import main
from stereo6d.robots import connect
from stereo6d.robots.driver import REST_SPEED_RAD_S

pytestmark = pytest.mark.sim

# what the end-to-end run must reach, against the ground truth (franky's joints through the arm
# model); measured 0.66-1.61 mm and 0.62-0.99 deg over six runs at a load average of 7-8
POSITION_TOLERANCE_M = 0.003
ROTATION_TOLERANCE_DEG = 1.5


@pytest.fixture
def franky():
    with franky_sim_server() as server:
        yield server


@pytest.fixture
def franky_address(franky):
    return franky.address


@pytest.fixture
def scene(tmp_path, franky_address):
    scene = build_scene(franky_address, tmp_path)
    return scene, teach_goal(scene, scene.q_goal, tmp_path)


def _read_back(address):
    driver = connect(f"franka:{address}")
    try:
        return driver.joint_state()
    finally:
        driver.close()


def test_servo_converges_to_a_taught_goal_through_franky(tmp_path, franky_address, scene, capsys):
    scene, goal = scene
    start_error = pose_error(scene.arm, scene.q0, scene.T_b_goal)
    assert start_error[0] == pytest.approx(0.052, abs=0.001) and start_error[1] == pytest.approx(20.0, abs=0.01)
    out = tmp_path / "session"
    assert main(servo_args(scene, goal, franky_address, out, "--duration", "60")) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "converged"
    state = _read_back(franky_address)
    position_m, rotation_deg = pose_error(scene.arm, state.q, scene.T_b_goal)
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


def _servo_then(args, action, wait_s=0.7):
    """``stereo6d servo ARGS`` in a subprocess; ``action()`` ``wait_s`` after it starts servoing (on
    the way: the scene converges in 9-16 s); its exit code and standard error."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "stereo6d.cli", *args], stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = [proc.stderr.readline()]
        while lines[-1] and "servoing with 6d" not in lines[-1]:  # pybullet's import prints a line first
            lines.append(proc.stderr.readline())
        assert lines[-1], "".join(lines)
        time.sleep(wait_s)
        action(proc)
        return proc.wait(20), proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_sigint_mid_run_leaves_the_arm_at_rest(tmp_path, franky_address, scene):
    scene, goal = scene
    out = tmp_path / "session"
    code, err = _servo_then(servo_args(scene, goal, franky_address, out), lambda proc: proc.send_signal(signal.SIGINT))
    rest = _read_back(franky_address)
    time.sleep(0.2)
    later = _read_back(franky_address)
    with open(out / "steps.csv") as f:
        rows = list(csv.DictReader(f))
    moving = max(abs(float(rows[-1][f"dq_{j}"])) for j in range(1, 8))  # the last step before the signal
    assert moving > 0.05
    assert code == 130, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["rest_speed_rad_s"] < REST_SPEED_RAD_S
    assert np.max(np.abs(rest.dq)) < REST_SPEED_RAD_S and np.max(np.abs(later.dq)) < REST_SPEED_RAD_S
    assert np.max(np.abs(later.q - rest.q)) < 2e-3  # and it stays there
    assert pose_error(scene.arm, rest.q, scene.T_b_goal)[0] > 0.015  # stopped on the way (from 5.2 cm), not at the goal


def test_a_lost_connection_mid_run_is_a_robot_error_in_one_line(tmp_path, franky, scene):
    scene, goal = scene
    out = tmp_path / "session"
    code, err = _servo_then(servo_args(scene, goal, franky.address, out), lambda proc: franky.kill())
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"stereo6d servo: franka:{franky.address}: "), err
    # the server is gone: the stop cannot read the arm back, and says so
    assert "(the arm's rest could not be confirmed: check it; session" in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "robot-error" and summary["error"] in lines[0] and summary["rest_speed_rad_s"] is None
    assert sorted(p.name for p in out.iterdir()) == ["provenance.json", "steps.csv", "summary.json"]


def test_the_watchdog_holds_when_the_cameras_stall_then_stops(tmp_path, franky_address, scene, monkeypatch):
    scene, goal = scene
    render, frames, released = hil_cameras._Pair.render, [0], threading.Event()

    def stalling(pair):
        frames[0] += 1
        if frames[0] > 15:  # the camera stops delivering (the thread blocks as a hung driver would)
            released.wait(10.0)
        render(pair)

    monkeypatch.setattr(hil_cameras._Pair, "render", stalling)
    out = tmp_path / "session"
    try:
        code = main(servo_args(scene, goal, franky_address, out, "--duration", "30"))
    finally:
        released.set()
    assert code == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "held-too-long"
    assert summary["safety"]["steps"]["HOLD_VISION_TIMEOUT"] >= 25  # the 1 s hold timeout at 30 Hz
    assert summary["settings"]["vision_timeout_s"] == 0.5 and summary["settings"]["hold_timeout_s"] == 1.0
    with open(out / "steps.csv") as f:
        rows = list(csv.DictReader(f))
    held = [r for r in rows if int(r["safety_status"]) == 7]
    assert all(float(r[f"cmd_{j}"]) == 0.0 for r in held for j in range(1, 8))
    # the vision timeout, then the hold timeout (counted from the last tick not held, up to 2 ticks earlier)
    assert float(held[-1]["frame_age_s"]) > 1.5 - 2 / 30
    assert summary["rest_speed_rad_s"] < REST_SPEED_RAD_S


def test_an_unreachable_arm_unknown_driver_or_unknown_option_writes_nothing(tmp_path, capsys):
    pytest.importorskip("franky", reason="franky is not installed (pip install -e \".[franka]\")")
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": np.eye(4).tolist(),
                               "T_cl_cr": RIG.T_cl_cr.tolist()}))
    goal = tmp_path / "goal.json"
    uv = [[200.0, 150.0], [280.0, 150.0], [280.0, 230.0], [200.0, 230.0]]
    goal.write_text(json.dumps({"format": "stereo6d-goal-1", "marker": str(SPEC), "rig": "rig.json", "frames": 3, "uv_left": uv,
                                "uv_right": [[u - 90.0, v] for u, v in uv], "uv_std_px": np.zeros((2, 4, 2)).tolist(),
                                "W_s": [0.0] * 6, "W_s_std": [0.0] * 6, "image_size": [480, 360]}))
    # a misspelt speed bound of a built-in method is refused, not ignored, before the arm is reached
    for robot, option, message in (("franka:127.254.254.254", [], "could not connect"), ("ur5:10.0.0.1", [], "unknown driver 'ur5'"),
                                   ("franka:127.254.254.254", ["--option", "max_linear_sped=0.05"],
                                    ("--option max_linear_sped: method '6d' has no option 'max_linear_sped' (did you mean "
                                     "'max_linear_speed' or 'max_angular_speed'?)"))):
        out = tmp_path / "session"
        code = main(["servo", "--rig", str(rig), "--left", "hil", "--right", "hil", "--marker", str(SPEC), "--goal", str(goal),
                     "--robot", robot, "--out", str(out), "--record", str(tmp_path / "r.rrd"), *option])
        err = capsys.readouterr().err.strip()
        assert code == 2 and message in err and len(err.splitlines()) == 1, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["goal.json", "rig.json"]
