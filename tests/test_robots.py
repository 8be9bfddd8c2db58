"""The robot-driver protocol: ``DRIVER:ADDRESS`` parsing and refusals, and the ``franka`` driver
against franky-sim (MuJoCo FR3 behind libfranka's network protocol, through the real ``franky``
client): joint state, a joint-velocity command that moves the arm, its deadline stopping the arm
by itself, a stop that waits for rest, the arm model against franky's own kinematics."""

from __future__ import annotations

import time

import numpy as np
import pytest
from franky_server import franky_sim_server

from stereo6d.errors import ConfigError, ShapeError
from stereo6d.robots import DRIVERS, RobotError, connect, parse_robot_spec
from stereo6d.robots.driver import REST_SPEED_RAD_S


@pytest.mark.parametrize("spec, message", [
    ("franka", "expected DRIVER:ADDRESS"),
    (":127.0.0.1", "expected DRIVER:ADDRESS"),
    ("franka:", "expected DRIVER:ADDRESS"),
    ("ur5:10.0.0.2", "unknown driver 'ur5'"),
])
def test_a_malformed_spec_or_an_unknown_driver_is_refused(spec, message):
    with pytest.raises(ConfigError, match=message):
        connect(spec)


def test_the_spec_splits_at_the_first_colon():
    assert parse_robot_spec("xarm:192.168.1.200", DRIVERS) == ("xarm", "192.168.1.200")
    assert parse_robot_spec("sim:gui:1", {"sim": "x:y"}) == ("sim", "gui:1")


@pytest.fixture(scope="module")
def franky_address():
    with franky_sim_server() as server:
        yield server.address


def test_a_refused_connection_is_a_robot_error():
    pytest.importorskip("franky", reason="franky is not installed (pip install -e \".[franka]\")")
    # nothing listens on this loopback address: libfranka's connection is refused at once
    with pytest.raises(RobotError, match=r"^franka:127\.254\.254\.254: could not connect: NetworkException"):
        connect("franka:127.254.254.254")


@pytest.mark.sim
def test_franka_driver_moves_stops_by_its_deadline_and_stops_on_demand(franky_address):
    driver = connect(f"franka:{franky_address}")
    try:
        assert driver.arm.n_joints == 7 and driver.limits.v_max.shape == (7,)
        assert np.all(driver.limits.q_lower < driver.limits.q_upper)
        s0 = driver.joint_state()
        assert s0.q.shape == (7,) and np.max(np.abs(s0.dq)) < REST_SPEED_RAD_S
        with pytest.raises(ShapeError, match="expected 7 finite joint velocities"):
            driver.command_velocity(np.full(7, np.nan), 0.1)
        # joint 4 (franky-sim's wrist joint 7 falls into a limit cycle in velocity control: test_servo)
        dq = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
        for _ in range(15):  # 0.5 s at 30 Hz
            driver.command_velocity(dq, 0.1)
            time.sleep(1 / 30)
        moving = driver.joint_state()
        assert moving.dq[3] == pytest.approx(0.3, abs=0.02)  # measured 0.296
        assert np.max(np.abs(np.delete(moving.dq, 3))) < 0.02
        time.sleep(0.5)  # no command: the last one's deadline ends the motion
        coasted = driver.joint_state()
        assert np.max(np.abs(coasted.dq)) < REST_SPEED_RAD_S
        # it went the commanded way (how far depends on how fast franky-sim's clock runs: ~0.5x wall time
        # on a loaded machine)
        assert coasted.q[3] - s0.q[3] > 0.03
        for _ in range(10):
            driver.command_velocity(-dq, 1.0)
            time.sleep(1 / 30)
        at_rest = driver.stop(2.0)
        assert np.max(np.abs(at_rest.dq)) < REST_SPEED_RAD_S
        assert np.max(np.abs(driver.joint_state().dq)) < REST_SPEED_RAD_S  # read back after the stop
    finally:
        driver.close()


@pytest.mark.sim
def test_franka_arm_model_agrees_with_frankys_forward_kinematics(franky_address):
    import franky

    driver = connect(f"franka:{franky_address}")
    try:
        q = driver.joint_state().q
        T_b_flange = driver.arm.marker_pose(q)  # marker frame = flange (identity)
        robot = driver.robot
        # franky's end-effector pose is the flange's times F_T_EE (the hand's TCP)
        T_b_ee = np.asarray(robot.state.O_T_EE.matrix)
        F_T_EE = np.asarray(robot.state.F_T_EE.matrix)
        np.testing.assert_allclose(T_b_flange @ F_T_EE, T_b_ee, atol=2e-4)
        assert isinstance(robot, franky.Robot)
    finally:
        driver.close()
