"""The ``sim`` driver (the PyBullet xArm6 in real time) behind the driver protocol: a command moves
the joints, its deadline stops them, the stop waits for rest; and ``stereo6d servo --robot sim:xarm6``
with the hardware-in-the-loop cameras converges (slow)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.cli import main
from stereo6d.errors import ConfigError
from stereo6d.fiducial import FiducialSpec
from stereo6d.robots import connect
from stereo6d.robots.driver import REST_SPEED_RAD_S
from stereo6d.stereo import StereoRig

pytestmark = pytest.mark.sim

SIM = {"sim": "sim.robot_driver:connect"}


def test_sim_driver_moves_stops_by_its_deadline_and_on_demand():
    driver = connect("sim:xarm6", extra_drivers=SIM)
    try:
        s0 = driver.joint_state()
        assert s0.q.shape == (6,) and np.max(np.abs(s0.dq)) < REST_SPEED_RAD_S
        dq = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
        for _ in range(15):
            driver.command_velocity(dq, 0.1)
            time.sleep(1 / 30)
        moving = driver.joint_state()
        assert moving.dq[0] == pytest.approx(0.3, abs=0.01) and np.max(np.abs(moving.dq[1:])) < 0.02
        time.sleep(0.3)
        coasted = driver.joint_state()
        assert np.max(np.abs(coasted.dq)) < REST_SPEED_RAD_S
        assert coasted.q[0] - s0.q[0] == pytest.approx(0.3 * 0.6, rel=0.3)
        driver.command_velocity(-dq, 5.0)
        time.sleep(0.2)
        assert np.max(np.abs(driver.stop(1.0).dq)) < REST_SPEED_RAD_S
    finally:
        driver.close()
    with pytest.raises(ConfigError, match="expected one of \\['sim:xarm6'\\]"):
        connect("sim:ur5", extra_drivers=SIM)


@pytest.mark.slow
def test_servo_converges_on_the_simulated_xarm6(tmp_path):
    from sim.hil_cameras import ArmCameras
    from stereo6d.rig_file import load_rig

    cam = PinholeCamera(600.0, 600.0, 239.5, 179.5, 480, 360)
    rig = StereoRig.rectified(cam, 0.2)
    spec = FiducialSpec("DICT_4X4_50", 7, 0.1)
    driver = connect("sim:xarm6", extra_drivers=SIM)
    try:
        q0 = driver.joint_state().q
        T_b_flange = driver.arm.marker_pose(q0)
    finally:
        driver.close()
    # the marker 5 cm out along the flange's z, its face along it (the home pose faces +x)
    T_flange_marker = se3.make_T(np.eye(3), [0.0, 0.0, 0.05])
    T_b_m0 = T_b_flange @ T_flange_marker
    T_b_cl = T_b_m0 @ se3.make_T(np.diag([1.0, -1.0, -1.0]), [-0.1, 0.0, 0.6])  # the marker midway between the axes
    (tmp_path / "rig.json").write_text(json.dumps({"left": cam.to_dict(), "right": cam.to_dict(), "T_b_cl": T_b_cl.tolist(),
                                                   "T_cl_cr": rig.T_cl_cr.tolist()}))
    from sim.robot_driver import SimDriver

    arm = SimDriver(T_flange_marker)
    try:
        T_goal = se3.make_T(T_b_m0[:3, :3] @ se3.exp_so3(np.radians(10.0) * np.array([0.0, 0.6, 0.8])),
                            T_b_m0[:3, 3] + np.array([0.0, 0.02, 0.02]))
        q_goal = arm.arm.inverse_kinematics(T_goal, q0)
    finally:
        arm.close()
    import cv2

    cameras = ArmCameras(load_rig(tmp_path / "rig.json"), spec, T_flange_marker, urdf=arm.render_urdf, flange_link="link6")
    images = cameras.render(q_goal)
    cameras.close()
    for side, image in zip(("left", "right"), images):
        (tmp_path / side).mkdir()
        for k in range(2):
            cv2.imwrite(str(tmp_path / side / f"{k}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    common = ["--rig", str(tmp_path / "rig.json"), "--marker", str(spec)]
    assert main(["teach", *common, "--left", str(tmp_path / "left"), "--right", str(tmp_path / "right"), "--frames", "2",
                 "--out", str(tmp_path / "goal.json")]) == 0
    assert main(["servo", *common, "--left", "hil", "--right", "hil", "--goal", str(tmp_path / "goal.json"), "--robot", "sim:xarm6",
                 "--flange-marker", "0,0,0.05,0,0,0", "--gain", "1.5", "--tolerance-deg", "1", "--duration", "30",
                 "--out", str(tmp_path / "session")]) == 0
    summary = json.loads((tmp_path / "session" / "summary.json").read_text())
    assert summary["status"] == "converged"
