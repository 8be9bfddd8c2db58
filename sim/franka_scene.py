"""The FR3-in-the-loop scene: franky-sim in a subprocess, a stereo rig looking at a fiducial on the
FR3's flange, and a goal taught from rendered images, for the end-to-end tests of ``stereo6d
servo`` (tests/test_servo.py) and its timing record (:mod:`sim.servo_timing`).

* :func:`franky_sim_server`: ``franky-sim -s mujoco`` in a process group of its own, on the first
  free loopback address (the server picks it and prints it); stopped (SIGINT, then SIGKILL of the
  group) however the block ends.
* :func:`build_scene`: moves the arm to :data:`Q_START` (franky's home pose; franky-sim's own
  initial pose has joints 1 and 3 in line, a singularity of the six joints the servo moves), mounts
  the marker 6 cm in front of the hand facing the rig, places the rig (480 x 360 px, f = 600 px,
  baseline 0.2 m) 0.6 m away with the marker midway between its optical axes, and solves the goal
  ``GOAL_SHIFT_B`` (5.2 cm) and ``GOAL_ROTATION`` (20 deg) away for joints 1-6 (joint 7 kept: see
  below).
* :func:`teach_goal`: renders the rig's views of the arm at a joint configuration
  (:class:`sim.hil_cameras.ArmCameras`), writes them as image folders and teaches the goal from them
  with ``stereo6d teach``.

franky-sim's wrist (joint 7) falls into a limit cycle under joint-velocity control (commanded 0.3
rad/s it alternates between 0.21 and 0.36 rad/s and keeps +-0.07 rad/s after the command ends;
joints 1-6 track to 1 %): the servo runs lock it (``--lock-joint 7``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.dynamics import ArmDynamics
from stereo6d.fiducial import FiducialSpec
from stereo6d.rig_file import load_rig
from stereo6d.robots import connect
from stereo6d.stereo import StereoRig

SPEC = FiducialSpec("DICT_4X4_50", 7, 0.1)
CAM = PinholeCamera(600.0, 600.0, 239.5, 179.5, 480, 360)
RIG = StereoRig.rectified(CAM, 0.2)
Q_START = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
#: The goal's offset from the start: 5.2 cm, and 20 deg about a tilted axis of the marker frame.
GOAL_SHIFT_B = np.array([0.03, -0.03, 0.03])
GOAL_ROTATION = np.radians(20.0) * np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])

#: How long the server may take to print its address (MuJoCo's import and model load: ~3-6 s here).
START_TIMEOUT_S = 60.0


class FrankySimUnavailable(RuntimeError):
    """franky, franky-sim or MuJoCo is missing, or the server did not start (the message says which)."""


@dataclass(frozen=True)
class FrankySim:
    """A running franky-sim: the address to connect to and its process (the leader of its group)."""

    address: str
    process: subprocess.Popen

    def kill(self) -> None:
        """SIGKILL the server's process group (the robot's side of the connection dies at once)."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(5.0)


@contextmanager
def franky_sim_server() -> Iterator[FrankySim]:
    """Start franky-sim, yield it (:class:`FrankySim`), then stop it (module docstring).

    Raises
    ------
    FrankySimUnavailable
        A package is missing or the server did not print its address in :data:`START_TIMEOUT_S`.
    """
    for module in ("franky", "franky_sim", "mujoco"):
        if importlib.util.find_spec(module) is None:
            raise FrankySimUnavailable(f"{module} is not installed (pip install -e \".[franka]\")")
    proc = subprocess.Popen([sys.executable, "-u", "-m", "franky_sim.run_server", "-s", "mujoco"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "Connect to the server using" in line:
                found.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        t_end = time.monotonic() + START_TIMEOUT_S
        while not found.wait(0.1):
            if proc.poll() is not None or time.monotonic() > t_end:
                tail = " | ".join(x.strip() for x in lines[-5:])
                raise FrankySimUnavailable(f"franky-sim did not start (exit {proc.poll()}): {tail}")
        yield FrankySim(re.search(r"using '([^']+)'", "".join(lines)).group(1), proc)
    finally:
        for sig in (signal.SIGINT, signal.SIGKILL):
            if proc.poll() is not None:
                break
            try:
                os.killpg(proc.pid, sig)
                proc.wait(5.0)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
        reader.join(1.0)


@dataclass(frozen=True)
class FrankaScene:
    """What :func:`build_scene` made.

    Attributes
    ----------
    rig : Path
        The JSON rig file (with ``T_b_cl``).
    T_flange_marker : (4, 4)
        OpenCV's marker frame in the flange frame.
    flange_marker : str
        The same as ``--flange-marker`` text (position [m], rotation vector [rad]).
    arm : ArmDynamics
        The robot's model (franky's URDF) with the marker frame.
    q0, q_goal : (7,) rad
        The start (measured) and the goal (joint 7 as at the start).
    T_b_goal : (4, 4)
        The goal marker pose.
    """

    rig: Path
    T_flange_marker: np.ndarray
    flange_marker: str
    arm: ArmDynamics
    q0: np.ndarray
    q_goal: np.ndarray
    T_b_goal: np.ndarray


def build_scene(address: str, folder: Path) -> FrankaScene:
    """Move the arm at ``address`` to :data:`Q_START` and build the scene there (module docstring);
    the rig file is written into ``folder``."""
    import franky

    driver = connect(f"franka:{address}")
    try:
        driver.robot.move(franky.JointMotion(Q_START))
        q0 = driver.joint_state().q
        T_b_flange = driver.arm.marker_pose(q0)
    finally:
        driver.close()
    p_marker = T_b_flange[:3, 3] + np.array([0.06, 0.0, -0.06])  # in front of the hand, facing +x
    eye = [p_marker[0] + 0.6, 0.06, p_marker[2] + 0.1]
    x_cl = se3.look_at(eye, p_marker)[:3, 0]
    T_b_cl = se3.look_at(eye, p_marker - 0.5 * RIG.baseline * x_cl)  # the marker midway between the optical axes
    # its face towards the camera, upside down in the image: W_s's gamma near 0, not near pi
    T_b_marker0 = se3.make_T(T_b_cl[:3, :3] @ np.diag([-1.0, 1.0, -1.0]), p_marker)
    T_flange_marker = se3.inv(T_b_flange) @ T_b_marker0
    arm = driver.arm.with_marker_frame(T_flange_marker)
    T_b_goal = se3.make_T(T_b_marker0[:3, :3] @ se3.exp_so3(GOAL_ROTATION), p_marker + GOAL_SHIFT_B)
    free = np.r_[np.ones(6), 0.0]
    q_goal = q0.copy()
    for _ in range(100):  # Gauss-Newton on joints 1-6
        T = arm.marker_pose(q_goal)
        e = np.r_[T_b_goal[:3, 3] - T[:3, 3], se3.log_so3(T_b_goal[:3, :3] @ T[:3, :3].T)]
        q_goal = q_goal + np.linalg.lstsq(arm.marker_jacobian(q_goal) * free, e, rcond=None)[0]
    if not np.linalg.norm(e) < 1e-8:
        raise RuntimeError(f"build_scene: no joint positions for the goal (error {np.linalg.norm(e):.3g})")
    rig = Path(folder) / "rig.json"
    rig.write_text(json.dumps({"left": CAM.to_dict(), "right": CAM.to_dict(), "T_b_cl": T_b_cl.tolist(),
                               "T_cl_cr": RIG.T_cl_cr.tolist()}))
    x = np.r_[T_flange_marker[:3, 3], se3.log_so3(T_flange_marker[:3, :3])]
    return FrankaScene(rig, T_flange_marker, ",".join(f"{v:.17g}" for v in x), arm, q0, q_goal, T_b_goal)


def teach_goal(scene: FrankaScene, q: np.ndarray, folder: Path, name: str = "goal", frames: int = 3) -> Path:
    """Render the rig's views of the arm at ``q`` (7,) [rad] into image folders under ``folder`` and
    teach the goal from them (``stereo6d teach``); the goal file.

    Raises
    ------
    RuntimeError
        ``stereo6d teach`` refused the images.
    """
    from stereo6d.cli import main

    from sim.hil_cameras import ArmCameras

    cameras = ArmCameras(load_rig(scene.rig), SPEC, scene.T_flange_marker)
    try:
        images = cameras.render(q)
    finally:
        cameras.close()
    folders = [Path(folder) / f"{name}_{side}" for side in ("left", "right")]
    for sub, image in zip(folders, images):
        sub.mkdir()
        for k in range(frames):  # identical frames: a rendered arm at rest
            cv2.imwrite(str(sub / f"{k:03d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    goal = Path(folder) / f"{name}.json"
    if main(["teach", "--rig", str(scene.rig), "--left", str(folders[0]), "--right", str(folders[1]),
             "--marker", str(SPEC), "--frames", str(frames), "--out", str(goal)]) != 0:
        raise RuntimeError("teach_goal: stereo6d teach refused the rendered goal")
    return goal


def servo_args(scene: FrankaScene, goal: Path, address: str, out: Path, *extra: str) -> list[str]:
    """``stereo6d servo``'s arguments for the scene: the 6D method at gain 1.5 /s, joint 7 locked,
    converged within 3 px and 1 deg (the rendered fiducial's W_s angles jitter by ~0.3-1 deg), a
    vision timeout of 0.5 s (rendered frames are 160-270 ms old when used on an idle-ish machine,
    past 0.25 s at a load average of 10 on 2 cores)."""
    return ["servo", "--rig", str(scene.rig), "--left", "hil", "--right", "hil", "--marker", str(SPEC), "--goal", str(goal),
            "--robot", f"franka:{address}", "--method", "6d", "--gain", "1.5", "--flange-marker", scene.flange_marker,
            "--lock-joint", "7", "--tolerance-deg", "1.0", "--vision-timeout", "0.5", "--out", str(out), *extra]


def pose_error(arm: ArmDynamics, q: np.ndarray, T_goal: np.ndarray) -> tuple[float, float]:
    """Position [m] and rotation [deg] of the marker at ``q`` from ``T_goal`` (4, 4)."""
    T = arm.marker_pose(q)
    angle = np.linalg.norm(se3.log_so3(T[:3, :3] @ T_goal[:3, :3].T))
    return float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3])), float(np.degrees(angle))
