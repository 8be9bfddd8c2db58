"""Robot drivers behind one protocol: what the servo loop needs from a real (or simulated) arm.

* :mod:`~stereo6d.robots.driver`: the :class:`RobotDriver` protocol (joint state, a joint-velocity
  command with a deadline, a stop that waits for rest, limits, the arm model), :class:`RobotError`,
  and :func:`connect`, which opens a driver from ``DRIVER:ADDRESS``;
* :mod:`~stereo6d.robots.franka`: a Franka arm through ``franky`` (``pip install -e ".[franka]"``);
* :mod:`~stereo6d.robots.xarm`: a UFACTORY xArm through ``xarm-python-sdk`` (``".[xarm]"``);
* ``sim``: the PyBullet xArm6 (:mod:`sim.robot_driver`), registered by the command line.

A driver is a thin adapter: units, frames and limits are converted at its edge. It never shapes a
command: the safety envelope (:class:`stereo6d.safety.SafetyEnvelope`) sits in front of it. Each
driver's SDK is imported only when that driver is opened.
"""

from stereo6d.robots.driver import DRIVERS, JointLimits, RobotDriver, RobotError, connect, parse_robot_spec

__all__ = ["DRIVERS", "JointLimits", "RobotDriver", "RobotError", "connect", "parse_robot_spec"]
