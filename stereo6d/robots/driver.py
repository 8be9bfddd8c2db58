"""The robot-driver protocol, its errors, and how ``DRIVER:ADDRESS`` opens a driver.

A :class:`RobotDriver` is what the servo loop (:mod:`stereo6d.servo`) drives:

* ``joint_state()``: measured joint positions ``q`` (n,) [rad] and velocities ``dq`` (n,) [rad/s];
* ``command_velocity(dq, deadline_s)``: joint velocities ``dq`` (n,) [rad/s] to hold for at most
  ``deadline_s`` [s]; without a newer command the arm stops by itself after it (Franka: the motion's
  duration; xArm: ``vc_set_joint_velocity``'s ``duration``), so a loop that dies leaves no motion
  running;
* ``stop(timeout_s)``: command zero velocity and wait until the arm is at rest (every joint slower
  than :data:`REST_SPEED_RAD_S`), returning the joint state read back at rest;
* ``limits`` (:class:`JointLimits`) and ``arm`` (:class:`stereo6d.dynamics.ArmDynamics`, the arm's
  kinematic model with the marker frame at ``T_flange_marker``, for the Jacobian ``J_R(q)``).

The driver passes commands on as they are: shaping (velocity limits, joint-limit margins,
singularities, holds) is the safety envelope's, which stands in front of it
(:class:`stereo6d.safety.SafetyEnvelope`). Everything the arm or its SDK refuses, and every
connection failure, raises :class:`RobotError` with a one-line message naming the driver.

:func:`connect` opens ``DRIVER:ADDRESS`` through :data:`DRIVERS` (``"name" -> "module:function"``,
imported when chosen) and any extra drivers the caller registers (the command line adds ``sim``).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from stereo6d.dynamics import ArmDynamics
from stereo6d.errors import ConfigError, ShapeError, Stereo6dError
from stereo6d.plants import JointState

#: The library's drivers: name -> ``"module:function"`` of ``connect(address, T_flange_marker, urdf)``.
DRIVERS: dict[str, str] = {
    "franka": "stereo6d.robots.franka:connect",
    "xarm": "stereo6d.robots.xarm:connect",
}

#: A joint slower than this [rad/s] is at rest (franky-sim's measured velocities at rest are below
#: 2e-3 rad/s; a real arm's encoders differentiate to similar noise).
REST_SPEED_RAD_S = 0.01


class RobotError(Stereo6dError):
    """The arm or its SDK refused a call, the connection failed or was lost, or the arm did not come
    to rest in time. The message is one line and names the driver."""


@dataclass(frozen=True)
class JointLimits:
    """Joint position limits ``q_lower``, ``q_upper`` (n,) [rad] and speed limits ``v_max`` (n,)
    [rad/s] of an arm, in the driver's joint order."""

    q_lower: np.ndarray
    q_upper: np.ndarray
    v_max: np.ndarray


class RobotDriver(Protocol):
    """An arm commanded at joint-velocity level (module docstring)."""

    name: str
    arm: ArmDynamics
    limits: JointLimits

    def joint_state(self) -> JointState:
        """Measured ``q`` (n,) [rad] and ``dq`` (n,) [rad/s]; raises :class:`RobotError`."""

    def command_velocity(self, dq: np.ndarray, deadline_s: float) -> None:
        """Hold joint velocities ``dq`` (n,) [rad/s] for at most ``deadline_s`` [s]."""

    def stop(self, timeout_s: float = 3.0) -> JointState:
        """Zero velocity, then wait until at rest; the joint state at rest."""

    def close(self) -> None: ...


def check_command(dq, n: int, name: str) -> np.ndarray:
    """``dq`` as a float array (n,) [rad/s]; :class:`ShapeError` naming the driver otherwise."""
    dq = np.asarray(dq, float)
    if dq.shape != (n,) or not np.all(np.isfinite(dq)):
        raise ShapeError(f"{name}: expected {n} finite joint velocities [rad/s], got {dq!r}")
    return dq


def wait_until_at_rest(joint_state: Callable[[], JointState], timeout_s: float, name: str,
                       poll_s: float = 0.01) -> JointState:
    """Poll ``joint_state()`` until every joint is slower than :data:`REST_SPEED_RAD_S`; the state at
    rest. Raises :class:`RobotError` when the arm is still moving after ``timeout_s`` [s]."""
    t_end = time.monotonic() + timeout_s
    while True:
        state = joint_state()
        if float(np.max(np.abs(state.dq))) < REST_SPEED_RAD_S:
            return state
        if time.monotonic() > t_end:
            raise RobotError(f"{name}: still moving {timeout_s:g} s after the stop "
                             f"(fastest joint {float(np.max(np.abs(state.dq))):.3g} rad/s)")
        time.sleep(poll_s)


def parse_robot_spec(spec: str, drivers: Mapping[str, str]) -> tuple[str, str]:
    """``"DRIVER:ADDRESS"`` -> ``(driver, address)``; :class:`ConfigError` for a malformed spec or a
    driver name not in ``drivers``."""
    name, sep, address = str(spec).partition(":")
    if not sep or not name or not address:
        raise ConfigError(f"--robot: expected DRIVER:ADDRESS with DRIVER one of {sorted(drivers)}, e.g. franka:172.16.0.2, "
                          f"found {spec!r}")
    if name not in drivers:
        raise ConfigError(f"--robot {spec}: unknown driver {name!r}, expected one of {sorted(drivers)}")
    return name, address


def connect(spec: str, T_flange_marker: np.ndarray | None = None, urdf: str | None = None,
            extra_drivers: Mapping[str, str] | None = None) -> RobotDriver:
    """Open the driver of ``spec`` = ``"DRIVER:ADDRESS"`` and connect to the arm.

    Parameters
    ----------
    spec : str
        e.g. ``"franka:172.16.0.2"``, ``"xarm:192.168.1.200"``.
    T_flange_marker : (4, 4), optional
        The marker frame in the flange frame (the arm model's marker frame); identity by default.
    urdf : str, optional
        The arm's URDF file, when not the driver's default.
    extra_drivers : mapping, optional
        More ``name -> "module:function"`` entries (the command line's ``sim``).

    Raises
    ------
    ConfigError
        A malformed spec, an unknown driver, a driver whose SDK is not installed (the extra to
        install named).
    RobotError
        The arm cannot be reached or refuses the connection.
    """
    drivers = {**DRIVERS, **(extra_drivers or {})}
    name, address = parse_robot_spec(spec, drivers)
    module_name, _, function = drivers[name].partition(":")
    factory = getattr(importlib.import_module(module_name), function)
    return factory(address, np.eye(4) if T_flange_marker is None else np.asarray(T_flange_marker, float), urdf)


def sdk_missing(driver: str, package: str, extra: str) -> ConfigError:
    """The error of a driver whose SDK is not installed."""
    return ConfigError(f"robot driver {driver!r} needs the {package} package: pip install -e \".[{extra}]\"")
