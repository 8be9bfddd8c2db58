"""A Franka arm (FR3, Panda) through ``franky`` (``pip install -e ".[franka]"``), over libfranka's
network protocol; ``franky-sim -s mujoco`` serves the same protocol on a loopback address.

* Connection: ``franky.Robot(address, realtime_config=...)``: ``Enforce`` on a real-time kernel
  (``/sys/kernel/realtime`` exists), ``Ignore`` otherwise (libfranka refuses a non-real-time
  kernel unless told to ignore it; the 1 kHz loop then runs at ordinary priority). libfranka raises
  the thread that connects to ``SCHED_FIFO`` 99 whenever it is allowed to (as root), under
  ``Ignore`` too, and every thread and process that thread starts later inherits it (franky's
  control thread, the frame reader, a camera renderer): under ``Ignore`` the connecting thread's
  scheduling is put back as it was: a busy renderer or test process at that priority starves every
  ordinary process of its core (measured: with two servo runs on 2 cores, franky-sim's state stamp
  stood still for over :data:`STATE_TIMEOUT_S` in 9 of 11 runs).
* Command: an asynchronous ``franky.JointVelocityMotion(dq, Duration(deadline))``, which takes over
  the running one; franky holds ``dq`` for ``deadline`` after reaching it, then ends the motion and
  the arm stops, so a loop that stops commanding stops the arm (measured against franky-sim: a 0.2
  rad/s joint at rest ~0.15 s after the last 0.1 s command).
* Stop: zero joint velocity commanded for the whole wait (franky ramps down jerk-limited), and the
  joint state polled until at rest. A robot in a reflex error has already braked: the stop then
  only waits.
* State: ``Robot.state`` (``q``, ``dq`` and the robot's time stamp: libfranka's count of the
  robot's 1 kHz state messages, which advances at rest too); a stamp that stops advancing for
  :data:`STATE_TIMEOUT_S` raises (a lost connection is not reported at once). The time is taken
  before the state is read, so a reader that was itself held up after the read (descheduled,
  waiting for the interpreter lock) does not count its own delay as the robot's.
* Model: the URDF the robot reports (``Robot.model_urdf``), flange ``link8``; the joint position
  limits from it, the speed limits from ``Robot.joint_velocity_limit``.

Every ``franky`` exception (and the ``RuntimeError`` it raises for a lost connection) becomes a
:class:`~stereo6d.robots.driver.RobotError`.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo6d.dynamics import load_arm
from stereo6d.plants import JointState
from stereo6d.robots.driver import JointLimits, RobotError, check_command, sdk_missing, wait_until_at_rest

#: The flange link of franky's URDF.
FLANGE = "link8"

#: A robot state whose time stamp has not advanced for this long [s] is stale: franky keeps
#: reporting the last state for about 1.5 s after the robot's side of the connection dies (measured
#: against a killed franky-sim), and would keep taking commands meanwhile.
STATE_TIMEOUT_S = 0.5


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class FrankaDriver:
    """A connected Franka (module docstring); build it with :func:`connect`.

    Parameters
    ----------
    robot : franky.Robot
    franky : module
        The ``franky`` module (imported by :func:`connect` only).
    address : str
    T_flange_marker : (4, 4)
    urdf : str, optional
        A URDF file to use instead of the one the robot reports.
    clock : callable
        Seconds [s] of a monotonic clock, for the stale-state rule.
    """

    def __init__(self, robot, franky, address: str, T_flange_marker: np.ndarray, urdf: str | None = None,
                 clock=time.monotonic):
        self.robot, self._franky, self._clock = robot, franky, clock
        self.name = f"franka:{address}"
        text = Path(urdf).read_text() if urdf else self._call("reading the robot model", lambda: robot.model_urdf)
        # pinocchio reads a file: the robot's URDF goes through a temporary one
        fd, path = tempfile.mkstemp(suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            self.arm = load_arm(path, T_flange_marker, flange_frame=FLANGE)
        finally:
            os.unlink(path)
        v_max = np.asarray(self._call("reading the velocity limits", lambda: robot.joint_velocity_limit.get()), float)
        self.limits = JointLimits(self.arm.q_lower, self.arm.q_upper, v_max)
        self.n_joints = self.arm.n_joints
        self._robot_ms, self._fresh_at = None, clock()

    def _call(self, what: str, fn):
        try:
            return fn()
        except (self._franky.Exception, RuntimeError) as exc:  # franky raises RuntimeError("Net Exception") too
            raise RobotError(f"{self.name}: {what} failed: {_one_line(exc)}") from None

    def joint_state(self) -> JointState:
        now = self._clock()
        s = self._call("reading the robot state", lambda: self.robot.state)
        robot_ms = s.time.to_msec()
        if robot_ms != self._robot_ms:
            self._robot_ms, self._fresh_at = robot_ms, now
        elif now - self._fresh_at > STATE_TIMEOUT_S:
            raise RobotError(f"{self.name}: the robot's state has not changed for {now - self._fresh_at:.2f} s "
                             "(connection lost?)")
        return JointState(np.array(s.q, float), np.array(s.dq, float))

    def command_velocity(self, dq: np.ndarray, deadline_s: float) -> None:
        dq = check_command(dq, self.n_joints, self.name)
        f = self._franky
        motion = f.JointVelocityMotion(dq, f.Duration(max(1, round(1000.0 * deadline_s))))
        self._call("the joint-velocity command", lambda: self.robot.move(motion, asynchronous=True))

    def stop(self, timeout_s: float = 3.0) -> JointState:
        f = self._franky
        try:
            self.robot.move(f.JointVelocityMotion(np.zeros(self.n_joints), f.Duration(round(1000.0 * timeout_s))),
                            asynchronous=True)
        except (f.Exception, RuntimeError):
            pass  # a motion ended in an error (the robot's reflex has braked it) or the connection is lost: the wait says
        return wait_until_at_rest(self.joint_state, timeout_s, self.name)

    def close(self) -> None:
        self.robot = None


def connect(address: str, T_flange_marker: np.ndarray, urdf: str | None = None) -> FrankaDriver:
    """Connect to the Franka at ``address`` (module docstring).

    Raises
    ------
    ConfigError
        ``franky`` is not installed.
    RobotError
        The connection is refused or fails.
    """
    try:
        import franky
    except ImportError:
        raise sdk_missing("franka", "franky-control", "franka") from None
    enforce = Path("/sys/kernel/realtime").exists()
    realtime = franky.RealtimeConfig.Enforce if enforce else franky.RealtimeConfig.Ignore
    scheduling = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        robot = franky.Robot(address, realtime_config=realtime)
    except franky.Exception as exc:
        raise RobotError(f"franka:{address}: could not connect: {_one_line(exc)}") from None
    finally:
        if not enforce:  # module docstring: libfranka raised this thread whether told to or not
            os.sched_setscheduler(0, *scheduling)
    return FrankaDriver(robot, franky, address, T_flange_marker, urdf)
