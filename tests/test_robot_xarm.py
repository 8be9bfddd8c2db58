"""The ``xarm`` driver against the SDK's real ``XArmAPI`` signatures.

There is no simulator for the xArm's protocol: these tests drive the driver against a fake arm
object that records every call the driver makes, and check each recorded call against the
signature of the real ``xarm.wrapper.XArmAPI`` method of that name (``inspect.signature(...).bind``),
plus the values that carry meaning (radians, mode 4, the deadline as ``duration``). They show the
driver calls the SDK as documented; they do not show an arm moves.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

xarm_wrapper = pytest.importorskip("xarm.wrapper", reason="xarm-python-sdk is not installed (pip install -e \".[xarm]\")")

from stereo6d.errors import ShapeError  # noqa: E402
from stereo6d.robots import RobotError, connect  # noqa: E402
from stereo6d.robots.driver import REST_SPEED_RAD_S  # noqa: E402

REAL = xarm_wrapper.XArmAPI


class FakeXArm:
    """Records calls; joints follow the commanded velocities at once (until told to stop), and
    positions integrate them per state read (``dt_s`` a read). ``codes`` maps a method to the code
    it returns (0 by default)."""

    def __init__(self, port=None, is_radian=False, **kwargs):
        self.calls = [("__init__", (port,), {"is_radian": is_radian, **kwargs})]
        self.connected, self.error_code = True, 0
        self.q, self.dq, self.dt_s = np.zeros(7), np.zeros(7), 0.01
        self.codes: dict[str, int] = {}

    def _record(self, name, *args, **kwargs):
        self.calls.append((name, args, kwargs))
        return self.codes.get(name, 0)

    def motion_enable(self, *args, **kwargs):
        return self._record("motion_enable", *args, **kwargs)

    def set_mode(self, *args, **kwargs):
        return self._record("set_mode", *args, **kwargs)

    def set_state(self, *args, **kwargs):
        return self._record("set_state", *args, **kwargs)

    def vc_set_joint_velocity(self, speeds, *args, **kwargs):
        code = self._record("vc_set_joint_velocity", speeds, *args, **kwargs)
        self.dq[: len(speeds)] = speeds
        return code

    def get_joint_states(self, *args, **kwargs):
        code = self._record("get_joint_states", *args, **kwargs)
        self.q = self.q + self.dq * self.dt_s
        return code, [self.q.tolist(), self.dq.tolist(), [0.0] * 7]

    def disconnect(self, *args, **kwargs):
        self._record("disconnect", *args, **kwargs)


@pytest.fixture
def fake(monkeypatch):
    made = []

    def make(*args, **kwargs):
        made.append(FakeXArm(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(xarm_wrapper, "XArmAPI", make)
    return made


def _check_against_the_sdk(calls):
    for name, args, kwargs in calls:
        inspect.signature(getattr(REAL, name)).bind(None, *args, **kwargs)  # raises TypeError on a mismatch


def test_connect_enables_the_arm_in_joint_velocity_mode(fake):
    driver = connect("xarm:192.168.1.200")
    arm = fake[0]
    _check_against_the_sdk(arm.calls)
    names = [c[0] for c in arm.calls]
    assert names == ["__init__", "motion_enable", "set_mode", "set_state"]
    assert arm.calls[0][1] == ("192.168.1.200",) and arm.calls[0][2]["is_radian"] is True
    assert arm.calls[1][2] == {"enable": True} and arm.calls[2][1] == (4,) and arm.calls[3][2] == {"state": 0}
    assert driver.arm.n_joints == 6 and driver.limits.v_max.shape == (6,)


def test_commands_carry_radians_and_the_deadline_as_duration(fake):
    driver = connect("xarm:192.168.1.200")
    arm = fake[0]
    dq = np.array([0.1, -0.2, 0.0, 0.05, 0.0, 0.3])
    driver.command_velocity(dq, 0.1)
    name, args, kwargs = arm.calls[-1]
    assert name == "vc_set_joint_velocity" and args == (dq.tolist(),)
    assert kwargs == {"is_radian": True, "is_sync": False, "duration": 0.1}
    state = driver.joint_state()
    assert arm.calls[-1] == ("get_joint_states", (), {"is_radian": True})
    np.testing.assert_allclose(state.dq, dq)  # the SDK's 7 entries cut to the arm's 6
    assert state.q.shape == (6,)
    with pytest.raises(ShapeError, match="expected 6 finite joint velocities"):
        driver.command_velocity(np.ones(7), 0.1)
    at_rest = driver.stop(1.0)
    assert np.max(np.abs(at_rest.dq)) < REST_SPEED_RAD_S
    stop_call = [c for c in arm.calls if c[0] == "vc_set_joint_velocity"][-1]
    assert stop_call[1] == ([0.0] * 6,) and stop_call[2]["duration"] == 0.0
    driver.close()
    assert arm.calls[-1][0] == "disconnect"
    _check_against_the_sdk(arm.calls)


def test_a_refused_call_is_a_robot_error_naming_it(fake):
    driver = connect("xarm:192.168.1.200")
    fake[0].codes["vc_set_joint_velocity"], fake[0].error_code = 9, 22
    with pytest.raises(RobotError, match=r"^xarm:192\.168\.1\.200: vc_set_joint_velocity returned code 9 \(error code 22\)"):
        driver.command_velocity(np.zeros(6), 0.1)


def test_an_arm_that_refuses_mode_4_is_disconnected(monkeypatch):
    made = []

    def make(*args, **kwargs):
        made.append(FakeXArm(*args, **kwargs))
        made[-1].codes["set_mode"] = 1
        return made[-1]

    monkeypatch.setattr(xarm_wrapper, "XArmAPI", make)
    with pytest.raises(RobotError, match="set_mode returned code 1"):
        connect("xarm:192.168.1.200")
    assert made[0].calls[-1][0] == "disconnect"


def test_a_refused_connection_through_the_real_sdk():
    import socket

    # the real XArmAPI: nothing listens on this loopback address, its socket connection is refused at once
    with pytest.raises(RobotError, match=r"^xarm:127\.254\.254\.254: could not connect"):
        connect("xarm:127.254.254.254")
    # the SDK's socket.setdefaulttimeout(1) is undone: later sockets stay blocking (the render and
    # camera processes' socket pairs failed after it)
    assert socket.getdefaulttimeout() is None
    a, b = socket.socketpair()
    assert a.getblocking() and a.gettimeout() is None
    a.close(), b.close()
