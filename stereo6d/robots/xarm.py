"""A UFACTORY xArm (5, 6, 7, Lite 6) through ``xarm-python-sdk`` (``pip install -e ".[xarm]"``).

* Connection: ``xarm.wrapper.XArmAPI(address, is_radian=True)`` (radians and rad/s at this edge), then
  ``motion_enable(True)``, ``set_mode(4)`` (joint-velocity control) and ``set_state(0)`` (ready).
* Command: ``vc_set_joint_velocity(dq, is_radian=True, is_sync=False, duration=deadline)``: the
  controller sets the speed to zero by itself once ``duration`` has passed without a newer command
  (firmware >= 1.8.0). ``is_sync=False``: each joint follows its own command (the SDK's synchronous
  ramp would reshape the direction the envelope has kept).
* State: ``get_joint_states(is_radian=True)`` (firmware >= 1.9.0): positions and velocities.
* Stop: zero velocity without a deadline (``duration=0``), then polling until at rest.
* Model: a URDF of the arm (default: the xArm6 of ``pybullet_data``, flange ``link6``; pass the
  others' with ``urdf``); joint and speed limits from it.

Every non-zero SDK return code, and every exception of the SDK, becomes a
:class:`~stereo6d.robots.driver.RobotError` naming the call and the code. No simulator speaks the
xArm's protocol: the driver is tested against the SDK's real ``XArmAPI`` signatures with a
recording fake (tests/test_robot_xarm.py), not against an arm.
"""

from __future__ import annotations

import socket

import numpy as np

from stereo6d.dynamics import default_xarm6_urdf, load_arm
from stereo6d.plants import JointState
from stereo6d.robots.driver import JointLimits, RobotError, check_command, sdk_missing, wait_until_at_rest

#: The flange link of the xArm URDFs.
FLANGE = "link6"

#: The xArm's joint-velocity mode and ready state (``set_mode``, ``set_state``).
MODE_JOINT_VELOCITY, STATE_READY = 4, 0


class XArmDriver:
    """A connected xArm (module docstring); build it with :func:`connect`.

    Parameters
    ----------
    api : xarm.wrapper.XArmAPI
        Connected, radians by default.
    address : str
    T_flange_marker : (4, 4)
    urdf : str, optional
    """

    def __init__(self, api, address: str, T_flange_marker: np.ndarray, urdf: str | None = None):
        self.api = api
        self.name = f"xarm:{address}"
        self.arm = load_arm(urdf or default_xarm6_urdf(), T_flange_marker, flange_frame=FLANGE)
        self.n_joints = self.arm.n_joints
        self.limits = JointLimits(self.arm.q_lower, self.arm.q_upper, self.arm.v_max)
        self._check("motion_enable", api.motion_enable(enable=True))
        self._check("set_mode", api.set_mode(MODE_JOINT_VELOCITY))
        self._check("set_state", api.set_state(state=STATE_READY))

    def _check(self, call: str, code) -> None:
        if code != 0:
            raise RobotError(f"{self.name}: {call} returned code {code} (error code {getattr(self.api, 'error_code', '?')})")

    def joint_state(self) -> JointState:
        try:
            code, (q, dq, _effort) = self.api.get_joint_states(is_radian=True)
        except RobotError:
            raise
        except Exception as exc:
            raise RobotError(f"{self.name}: get_joint_states failed: {type(exc).__name__}: {exc}") from None
        self._check("get_joint_states", code)
        return JointState(np.array(q[: self.n_joints], float), np.array(dq[: self.n_joints], float))

    def command_velocity(self, dq: np.ndarray, deadline_s: float) -> None:
        dq = check_command(dq, self.n_joints, self.name)
        try:
            code = self.api.vc_set_joint_velocity(dq.tolist(), is_radian=True, is_sync=False, duration=float(deadline_s))
        except Exception as exc:
            raise RobotError(f"{self.name}: vc_set_joint_velocity failed: {type(exc).__name__}: {exc}") from None
        self._check("vc_set_joint_velocity", code)

    def stop(self, timeout_s: float = 3.0) -> JointState:
        self.command_velocity(np.zeros(self.n_joints), 0.0)  # duration 0: zero until told otherwise
        return wait_until_at_rest(self.joint_state, timeout_s, self.name)

    def close(self) -> None:
        self.api.disconnect()


def connect(address: str, T_flange_marker: np.ndarray, urdf: str | None = None) -> XArmDriver:
    """Connect to the xArm at ``address`` and put it in joint-velocity mode (module docstring).

    Raises
    ------
    ConfigError
        ``xarm-python-sdk`` is not installed.
    RobotError
        The connection fails, or the arm refuses to be enabled or put in mode 4.
    """
    try:
        from xarm.wrapper import XArmAPI
    except ImportError:
        raise sdk_missing("xarm", "xarm-python-sdk", "xarm") from None
    # the SDK sets the process's default socket timeout (socket.setdefaulttimeout(1)) while it
    # connects, which leaves every socket made afterwards non-blocking underneath: put it back
    default_timeout = socket.getdefaulttimeout()
    try:
        api = XArmAPI(address, is_radian=True)
    except Exception as exc:  # the SDK raises a bare Exception ("connect socket failed")
        raise RobotError(f"xarm:{address}: could not connect: {exc}") from None
    finally:
        socket.setdefaulttimeout(default_timeout)
    if not api.connected:
        raise RobotError(f"xarm:{address}: could not connect")
    try:
        return XArmDriver(api, address, T_flange_marker, urdf)
    except BaseException:
        api.disconnect()
        raise
