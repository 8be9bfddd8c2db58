"""The ``sim`` robot driver: the PyBullet xArm6 behind the library's driver protocol
(:class:`stereo6d.robots.RobotDriver`), so that ``stereo6d servo --robot sim:xarm6`` runs the real
loop, envelope and stop against a simulated arm (the command line registers it; the library never
imports this module).

The arm (:class:`sim.robot.Arm`, gravity, 1 ms physics steps) is stepped in real time by a thread of
its own; a command sets the joints' velocity servo targets (PyBullet's velocity motors, bounded by
the URDF's torques) until its deadline, after which the thread sets them to zero, as the xArm's own
controller does with ``vc_set_joint_velocity``'s duration. The arm starts at :data:`sim.plant.Q_HOME`.
For the hardware-in-the-loop cameras (:mod:`sim.hil_cameras`) it names the URDF to render
(``render_urdf``, its visual shapes) and the flange link.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

from stereo6d.dynamics import load_arm
from stereo6d.errors import ConfigError
from stereo6d.plants import JointState
from stereo6d.robots.driver import JointLimits, check_command, wait_until_at_rest

from sim.plant import Q_HOME
from sim.robot import Arm
from sim.world import _quiet_stdout

#: The arms the driver simulates (``sim:<name>``).
ARMS = ("xarm6",)


class SimDriver:
    """The simulated xArm6 (module docstring).

    Parameters
    ----------
    T_flange_marker : (4, 4)
    physics_dt : float, s
    q0 : (6,) rad
    """

    def __init__(self, T_flange_marker: np.ndarray, physics_dt: float = 1e-3, q0: np.ndarray = Q_HOME):
        self.name = "sim:xarm6"
        with _quiet_stdout():
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
        self.client.setGravity(0.0, 0.0, -9.81)
        self.client.setTimeStep(physics_dt)
        self.sim_arm = Arm(self.client, shapes=False)
        self.sim_arm.reset(q0)
        self.sim_arm.set_velocity(np.zeros(self.sim_arm.n_joints))
        self.render_urdf, self.render_flange = self.sim_arm.urdf_path, self.sim_arm.flange_link
        self.arm = load_arm(self.sim_arm.urdf_path, T_flange_marker, flange_frame=self.sim_arm.flange_link)
        self.n_joints = self.arm.n_joints
        self.limits = JointLimits(self.sim_arm.q_lower, self.sim_arm.q_upper, self.sim_arm.v_max)
        self.physics_dt = physics_dt
        self._lock = threading.Lock()
        self._until = 0.0
        self._running = True
        self._thread = threading.Thread(target=self._run, name="stereo6d-sim-arm", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t_next = time.monotonic()
        while self._running:
            with self._lock:
                if self._until and time.monotonic() > self._until:
                    self.sim_arm.set_velocity(np.zeros(self.n_joints))
                    self._until = 0.0
                self.client.stepSimulation()
            t_next += self.physics_dt
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()  # behind: the simulated arm runs slower than real time

    def joint_state(self) -> JointState:
        with self._lock:
            q, dq = self.sim_arm.joint_state()
        return JointState(q, dq)

    def command_velocity(self, dq: np.ndarray, deadline_s: float) -> None:
        dq = check_command(dq, self.n_joints, self.name)
        with self._lock:
            self.sim_arm.set_velocity(dq)
            self._until = time.monotonic() + deadline_s

    def stop(self, timeout_s: float = 3.0) -> JointState:
        with self._lock:
            self.sim_arm.set_velocity(np.zeros(self.n_joints))
            self._until = 0.0
        return wait_until_at_rest(self.joint_state, timeout_s, self.name)

    def close(self) -> None:
        if self._running:
            self._running = False
            self._thread.join(2.0)
            self.client.disconnect()


def connect(address: str, T_flange_marker: np.ndarray, urdf: str | None = None) -> SimDriver:
    """``sim:<arm>`` with ``arm`` one of :data:`ARMS`.

    Raises
    ------
    ConfigError
        Another arm name, or a URDF given (the simulated arm is the xArm6 of ``pybullet_data``).
    """
    if address not in ARMS:
        raise ConfigError(f"--robot sim:{address}: expected one of {[f'sim:{a}' for a in ARMS]}")
    if urdf is not None:
        raise ConfigError("--arm-urdf: the sim driver simulates pybullet_data's xArm6 only")
    return SimDriver(T_flange_marker)
