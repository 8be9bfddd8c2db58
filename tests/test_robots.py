"""The robot-driver protocol: ``DRIVER:ADDRESS`` parsing and refusals, and the ``franka`` driver
against franky-sim (MuJoCo FR3 behind libfranka's network protocol, through the real ``franky``
client): joint state, a joint-velocity command that moves the arm, its deadline stopping the arm
by itself, a stop that waits for rest, the arm model against franky's own kinematics; against a
scripted ``franky`` (no server, an injected clock): the stale-state rule and the caller's scheduling
left as it was by the connection."""

from __future__ import annotations

import os
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from franky_server import franky_sim_server

from stereo6d.errors import ConfigError, ShapeError
from stereo6d.robots import DRIVERS, RobotError, connect, parse_robot_spec
from stereo6d.robots.driver import REST_SPEED_RAD_S
from stereo6d.robots.franka import STATE_TIMEOUT_S, FrankaDriver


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


# ------------------------------------------------------------- the franka driver against a script
#: A one-joint arm whose last link has franky's flange name.
_ONE_JOINT_URDF = """<robot name="one_joint">
  <link name="link0"/>
  <link name="link8"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="joint1" type="revolute"><parent link="link0"/><child link="link8"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" velocity="1" effort="10"/></joint>
</robot>"""


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class _ScriptedRobot:
    """``franky.Robot`` serving ``(stamp [ms], seconds the reader loses inside the read)`` pairs."""

    joint_velocity_limit = SimpleNamespace(get=lambda: [1.0])
    model_urdf = _ONE_JOINT_URDF

    def __init__(self, clock, script=()):
        self.clock, self.script = clock, iter(script)

    @property
    def state(self):
        stamp_ms, lost_s = next(self.script)
        self.clock.t += lost_s
        return SimpleNamespace(time=SimpleNamespace(to_msec=lambda: stamp_ms), q=[0.25], dq=[0.0])


_FRANKY = SimpleNamespace(Exception=type("FrankyException", (Exception,), {}))


def _scripted_driver(script):
    clock = _Clock()
    return FrankaDriver(_ScriptedRobot(clock, script), _FRANKY, "scripted", np.eye(4), clock=clock), clock


def test_a_robot_at_rest_is_fresh_while_its_stamp_advances():
    driver, clock = _scripted_driver((1 + 100 * k, 0.0) for k in range(30))
    for _ in range(30):  # 3 s of the same joint values
        state = driver.joint_state()
        clock.t += 0.1
    assert state.q.tolist() == [0.25] and state.dq.tolist() == [0.0]


def test_a_stamp_that_stops_advancing_is_a_robot_error():
    driver, clock = _scripted_driver([(7, 0.0)] * 10)
    for _ in range(round(STATE_TIMEOUT_S / 0.1)):  # 0.0 ... 0.4 s unchanged: not yet
        driver.joint_state()
        clock.t += 0.1
    driver.joint_state()  # 0.5 s: the limit itself
    clock.t += 0.1
    with pytest.raises(RobotError, match=r"^franka:scripted: the robot's state has not changed for 0\.60 s"):
        driver.joint_state()


def test_the_readers_own_delay_after_the_read_is_not_the_robots():
    # the state read at 0.1 s still shows the stamp of 0 s (1 ms steps: possible), then the reader is
    # held up for 0.6 s before it looks at the clock: the robot's stamp was current at 0.1 s
    driver, clock = _scripted_driver([(1, 0.0), (1, 0.6), (712, 0.0)])
    driver.joint_state()
    clock.t += 0.1
    driver.joint_state()
    clock.t += 0.01
    assert driver.joint_state().q.tolist() == [0.25]


def test_connecting_leaves_the_callers_scheduling_as_it_was(monkeypatch):
    # libfranka raises the connecting thread to SCHED_FIFO 99 where allowed; SCHED_BATCH stands in
    # for it here (any process may choose it, and leave it)
    class Robot(_ScriptedRobot):
        def __init__(self, address, realtime_config):
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
            super().__init__(_Clock(), [(1, 0.0)])

    fake = SimpleNamespace(Robot=Robot, Exception=_FRANKY.Exception, RealtimeConfig=SimpleNamespace(Enforce="enforce", Ignore="ignore"))
    monkeypatch.setitem(sys.modules, "franky", fake)
    if os.path.exists("/sys/kernel/realtime"):
        pytest.skip("a real-time kernel: libfranka's priority is kept (Enforce)")
    seen = {}

    def connecting():  # in a thread of its own: the test's thread keeps its scheduling whatever happens
        seen["before"] = os.sched_getscheduler(0)
        driver = connect("franka:scripted")
        seen["after"], seen["q"] = os.sched_getscheduler(0), driver.joint_state().q.tolist()

    thread = threading.Thread(target=connecting)
    thread.start()
    thread.join(10.0)
    assert seen == {"before": os.SCHED_OTHER, "after": os.SCHED_OTHER, "q": [0.25]}
