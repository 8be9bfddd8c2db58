"""Hardware-in-the-loop cameras: the rig's two views rendered in PyBullet from a robot's measured
joint state, so that ``stereo6d servo`` runs unchanged against an arm simulator that serves no
images (franky-sim): the images, the detection and the robot protocol are real, the photons are not.

Each frame pair: the driver's ``joint_state()`` is read, the arm of ``urdf`` (by default the FR3 of
franky-sim's assets: :func:`light_fr3`) is posed at ``q``, the fiducial is placed on the flange at
``T_flange_marker`` (a textured square, :func:`sim.world.create_fiducial_body`), and both cameras of
the rig file are rendered (TinyRenderer) at ``T_b_cl`` and ``T_b_cl T_cl_cr``. The arm occludes the
marker as it would; the frame is as old as the joint state it was rendered from. The marker's pose
comes from PyBullet's own forward kinematics of its URDF, not from the driver's arm model.

:class:`ArmCameras` is the renderer; :func:`arm_cameras` gives the pair of frame sources
(:class:`stereo6d.sources.StereoSource`) the servo command reads (``--left hil --right hil``), with
the renderer in a process of its own (:class:`RenderProcess`, started as :mod:`sim.camera_process`
starts its processes): PyBullet's renderer holds the interpreter lock for the whole frame (~90 ms
for the FR3 at 480 x 360), which in the servo's process stalled its control loop (measured: period
jitter p50 17 ms, 285 of 900 ticks skipped at 30 Hz).

The renderer is the simulated camera, but it runs on the machine's shared cores at ordinary
priority: every frame's CPU time is frame age when the cores are busy. franky-sim's visual meshes
of links 0-7 cost most of it (TinyRenderer scans every triangle), so :func:`light_fr3` draws those
links with their collision meshes and keeps the visual ones of the hand and fingers next to the
marker (measured, one 480 x 360 pair: 134 ms CPU with all visual meshes, 40 ms so; the servo
scene's final error over 3 runs each at a load average of 7: 0.7-1.5 mm, 0.7-1.0 deg so, 1.1-1.3
deg with the hand's and fingers' collision meshes too).
"""

from __future__ import annotations

import re
import signal
import sys
import tempfile
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

from stereo6d.dynamics import package_file
from stereo6d.errors import ConfigError
from stereo6d.fiducial import FiducialSpec
from stereo6d.rig_file import CalibratedRig
from stereo6d.sources import StereoSource

from sim.camera_process import serve, spawn, stop
from sim.render import Lighting, render_rgb
from sim.world import FiducialDesign, _quiet_stdout, create_fiducial_body, set_body_pose

#: The FR3's flange link in franky-sim's ``fr3.urdf``.
FR3_FLANGE = "fr3_link8"


def fr3_urdf() -> str:
    """Path of ``assets/fr3.urdf`` (with meshes) in the installed ``franky_sim`` package (found
    without importing it).

    Raises
    ------
    ConfigError
        franky-sim is not installed.
    """
    return package_file("franky_sim", "assets/fr3.urdf", "hil cameras", 'the franky-sim package (pip install -e ".[franka]")')


def light_fr3(path: str) -> str:
    """The text of franky-sim's FR3 URDF at ``path`` with links 0-7 drawn with their collision
    meshes, the hand and fingers with their visual ones (module docstring), every mesh path made
    absolute (the text is loaded from another folder)."""
    text = re.sub(r'filename="meshes/(link[0-7])_vis\.dae"', r'filename="meshes/\1_coll.stl"', Path(path).read_text())
    return text.replace('filename="meshes/', f'filename="{Path(path).parent / "meshes"}/')


class ArmCameras:
    """The rendered rig (module docstring).

    Parameters
    ----------
    calibration : CalibratedRig
        The rig (intrinsics, image sizes, ``T_cl_cr``) and ``T_b_cl`` (required); rendered
        distortion-free.
    spec : FiducialSpec
        The marker on the flange.
    T_flange_marker : (4, 4)
        OpenCV's marker frame (face along +z) in the flange frame.
    urdf : str, optional
        The arm's URDF with its meshes (default: :func:`fr3_urdf` drawn as :func:`light_fr3`).
    flange_link : str
    supersampling : int
        Samples per pixel side (:mod:`sim.render`).
    """

    def __init__(self, calibration: CalibratedRig, spec: FiducialSpec, T_flange_marker: np.ndarray, urdf: str | None = None,
                 flange_link: str = FR3_FLANGE, supersampling: int = 1, lighting: Lighting = Lighting()):
        if calibration.T_b_cl is None:
            raise ConfigError(f"hil cameras: the rig file {calibration.source} gives no T_b_cl (the left camera in the base)")
        self.calibration, self.T_flange_marker = calibration, np.asarray(T_flange_marker, float)
        self.supersampling, self.lighting = supersampling, lighting
        rig = calibration.rig
        self.T_b_cams = (calibration.T_b_cl, calibration.T_b_cl @ rig.T_cl_cr)
        with _quiet_stdout(), tempfile.TemporaryDirectory() as folder:  # PyBullet prints its command line and a warning per massless link
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
            if urdf is None:
                urdf = str(Path(folder) / "fr3_light.urdf")
                Path(urdf).write_text(light_fr3(fr3_urdf()))
            self.body = self.client.loadURDF(urdf, useFixedBase=True)
        c = self.client
        joints = [c.getJointInfo(self.body, j) for j in range(c.getNumJoints(self.body))]
        self.joints = [j[0] for j in joints if j[2] == pybullet.JOINT_REVOLUTE]
        links = {j[12].decode(): j[0] for j in joints}
        if flange_link not in links:
            raise ConfigError(f"hil cameras: expected a link named {flange_link!r} in the URDF, found {sorted(links)}")
        self.flange = links[flange_link]
        self.marker = create_fiducial_body(c, FiducialDesign(spec.dictionary, spec.marker_id, spec.side_m, frame="aruco", layout=spec.layout))

    def T_b_marker(self, q: np.ndarray) -> np.ndarray:
        """The marker's pose (4, 4) in the base at joint positions ``q`` (n,) [rad] (PyBullet's forward
        kinematics of the URDF); poses the arm there."""
        c = self.client
        for j, qj in zip(self.joints, np.asarray(q, float)):
            c.resetJointState(self.body, j, float(qj))
        state = c.getLinkState(self.body, self.flange, computeForwardKinematics=True)
        R = np.array(c.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        T_b_flange = np.eye(4)
        T_b_flange[:3, :3], T_b_flange[:3, 3] = R, state[4]
        return T_b_flange @ self.T_flange_marker

    def render(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left and right RGB images (H, W, 3) uint8 of the arm at ``q`` (n,) [rad]."""
        set_body_pose(self.client, self.marker, self.T_b_marker(q))
        rig = self.calibration.rig
        return tuple(render_rgb(self.client, cam, T, lighting=self.lighting, supersampling=self.supersampling)
                     for cam, T in zip((rig.left, rig.right), self.T_b_cams))

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None


class RenderProcess:
    """:class:`ArmCameras` in a process of its own (``python -m sim.hil_cameras FD``, over a socket
    pair): :meth:`render` sends the joint positions and waits for the images without holding the
    interpreter lock. The process ignores SIGINT (the servo handles it) and ends when closed or when
    the parent's end of the socket closes.

    Parameters
    ----------
    args : tuple
        :class:`ArmCameras`' ``(calibration, spec, T_flange_marker)``.
    kwargs : dict
        Its keyword arguments.
    """

    def __init__(self, args: tuple, kwargs: dict):
        self.conn, self.process = spawn("sim.hil_cameras")
        self.conn.send((args, kwargs))
        self._receive()  # ready (or its error)

    def _receive(self):
        try:
            message = self.conn.recv()
        except (EOFError, OSError):
            raise ConfigError(f"hil cameras: the render process ended (exit code {self.process.poll()})") from None
        if isinstance(message, str):
            raise ConfigError(f"hil cameras: the render process failed: {message.strip().splitlines()[-1]}")
        return message

    def render(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ArmCameras.render` of ``q`` (n,) [rad] in the process."""
        self.conn.send(np.asarray(q, float))
        return self._receive()

    def close(self) -> None:
        """Stop the process (idempotent)."""
        stop(self.conn, self.process, 5.0)


class _View:
    """One camera of the rendered pair as a frame source: the left one renders the pair at its
    ``grab`` (so both show the same joint state), the right one hands over its half."""

    frame_count = None

    def __init__(self, pair: _Pair, side: int):
        self.pair, self.side = pair, side
        self.name = f"hil:{('left', 'right')[side]}"

    def grab(self) -> bool:
        if self.side == 0:
            self.pair.render()
        return self.pair.images is not None

    def retrieve(self) -> np.ndarray:
        return self.pair.images[self.side]

    def close(self) -> None:
        self.pair.close()


class _Pair:
    def __init__(self, renderer: RenderProcess, joint_state, fps: float | None):
        self.renderer, self.joint_state, self.period = renderer, joint_state, None if fps is None else 1.0 / fps
        self.images, self._last = None, None

    def render(self) -> None:
        if self.period is not None and self._last is not None:
            time.sleep(max(0.0, self._last + self.period - time.monotonic()))
        self._last = time.monotonic()
        self.images = self.renderer.render(self.joint_state().q)

    def close(self) -> None:
        self.renderer.close()


def arm_cameras(driver, calibration: CalibratedRig, spec: FiducialSpec, T_flange_marker: np.ndarray, *,
                fps: float | None = 30.0, **kwargs) -> StereoSource:
    """The rendered rig of ``driver``'s arm as a live stereo source (frame count unknown), at most
    ``fps`` pairs a second (None: as fast as they render), rendered in a :class:`RenderProcess`;
    ``kwargs`` go to :class:`ArmCameras`. A driver that names its own URDF to render (``render_urdf``
    and ``render_flange``: :mod:`sim.robot_driver`) is rendered with it, any other as the FR3."""
    if hasattr(driver, "render_urdf"):
        kwargs = {"urdf": driver.render_urdf, "flange_link": driver.render_flange, **kwargs}
    pair = _Pair(RenderProcess((calibration, spec, np.asarray(T_flange_marker, float)), kwargs), driver.joint_state, fps)
    return StereoSource(_View(pair, 0), _View(pair, 1))


def main(fd: int) -> None:
    """The render process: render joint positions received on the connection ``fd`` until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    conn = Connection(fd)
    args, kwargs = conn.recv()
    try:
        cameras = ArmCameras(*args, **kwargs)
    except Exception:
        conn.send(traceback.format_exc())
        return
    conn.send(True)
    serve(conn, cameras.render, cameras.close)


if __name__ == "__main__":
    main(int(sys.argv[1]))
