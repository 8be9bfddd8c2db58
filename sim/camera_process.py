"""One camera's vision: render its regions of interest and detect the markers in them, in this
process (:func:`detect_in_regions`) or in a process of its own holding its own copy of the scene
(:class:`CameraProcess`), so that the two cameras of a rig render at once on two cores.

A camera process is a fresh interpreter (``python -m sim.camera_process FD``) talking over a socket
pair with :mod:`multiprocessing.connection`: started that way it never re-imports the parent's main
module (as multiprocessing's ``spawn`` would, which breaks scripts without a ``__main__`` guard)
and shares no state with the parent (``fork`` would copy a PyBullet client and OpenCV's threads).
Its scene is :class:`sim.world.World` built from the parent's :class:`~sim.world.WorldSettings`;
per frame it is sent the arm's joint positions, the marker, target and camera poses, the regions
and the occluder boxes added since the last frame, and it sends back the detections only. The arm's
links are placed at the parent's joint positions (:meth:`sim.world.World.place_arm`, as the parent
places its own scene's arm), which reproduces the parent's rendering pixel for pixel (tested). It
ignores SIGINT (the parent handles it) and ends when
told to or when the parent's end of the socket closes (the parent exited).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection

import cv2
import numpy as np

from stereo6d.camera import PinholeCamera
from stereo6d.detection import DetectorSettings, MarkerDetector
from stereo6d.fiducial import FiducialDetector
from stereo6d.plants import View

from sim.render import Lighting, Roi, render_parts, render_view, view_from_T_w_c
from sim.world import FiducialDesign, World, WorldSettings

#: Seconds a camera process gets to stop by itself before it is killed.
STOP_TIMEOUT_S = 5.0


def marker_colours(settings: WorldSettings) -> dict[str, np.ndarray]:
    """The detector's markers of a scene: name -> colours (4, 3) in point order."""
    return {"ee": settings.ee_marker.colours_rgb, "target": settings.target_marker.colours_rgb}


def make_detector(settings: WorldSettings, detector: DetectorSettings) -> MarkerDetector | FiducialDetector:
    """The detector of a scene's markers ``ee`` and ``target``: colour spheres
    (:class:`~stereo6d.detection.MarkerDetector` with ``detector``) or fiducials
    (:class:`~stereo6d.fiducial.FiducialDetector`, by id)."""
    ee, target = settings.ee_marker, settings.target_marker
    if isinstance(ee, FiducialDesign):
        return FiducialDetector(ee.dictionary, {"ee": ee.marker_id, "target": target.marker_id}, refinement=ee.refinement,
                                layout=ee.layout)
    return MarkerDetector(marker_colours(settings), detector)


Spans = list[tuple[float, float]]


def detect_in_regions(client, detector: MarkerDetector, camera: PinholeCamera, T_b_c: np.ndarray | None,
                      rois: list[tuple[Roi, list[str]]], lighting: Lighting,
                      view: list[float] | None = None, memo: dict | None = None,
                      supersampling: int = 1,
                      before_render: Callable[[Roi, list[str]], None] | None = None,
                      parts: list[list[Roi] | None] | None = None) -> tuple[dict[str, View], Spans, float]:
    """Render the regions of one camera and detect the markers of each.

    Parameters
    ----------
    client : BulletClient
        The scene, posed for this frame.
    detector : MarkerDetector
    camera : PinholeCamera
        The full camera [px].
    T_b_c : (4, 4) or None
        Camera pose in the base (world) frame (None with ``view``).
    rois : list of (Roi, list of marker names)
        Regions of the full image and the markers to look for in each (a marker in no region is not
        visible).
    lighting : Lighting
    view : list of 16 floats, optional
        The view matrix of ``T_b_c`` (:func:`sim.render.view_from_T_w_c`), when already made.
    memo : dict, optional
        This camera's regions, images and detections of the previous call with the same detector,
        replaced by this call's: a region rendered byte for byte as before (a static target seen
        from a static rig) keeps its detections, which detecting it again would reproduce exactly.
        The detections' arrays are read-only (shared by the observations).
    supersampling : int
        Samples per pixel side (:func:`sim.render.render_view`).
    before_render : callable, optional
        ``before_render(roi, names)`` sets the scene up for each region (or part of one) before it is
        rendered.
    parts : list of (list of Roi or None), optional
        Per region, the parts of it to render (:func:`sim.render.render_parts`; the rest is
        background), or None for all of it (the default for every region).

    Returns
    -------
    found : dict name -> View
        In full-image pixels [px].
    intervals : list of (start, end), s
        ``time.perf_counter()`` spans of the rendering proper (:func:`sim.render.render_view`; one
        clock for all processes).
    detect_s : float, s
        Time spent detecting.
    """
    if view is None:
        view = view_from_T_w_c(T_b_c, check=False)
    found, intervals, detect_s, seen = {}, [], 0.0, {}
    for k, (roi, names) in enumerate(rois):
        if parts is not None and parts[k] is not None:
            setup = None if before_render is None else (lambda part, names=names: before_render(part, names))
            image = render_parts(client, camera, view, roi, parts[k], lighting, intervals, supersampling, setup)
        else:
            if before_render is not None:
                before_render(roi, names)
            image = render_view(client, camera, view, roi, lighting, intervals, supersampling)
        t1 = time.perf_counter()
        key = (roi, tuple(names))
        previous = memo.get(key) if memo is not None else None
        # the bytes (a memcmp): a third of np.array_equal's cost
        if previous is not None and previous[0].shape == image.shape and previous[0].tobytes() == image.tobytes():
            detected = previous[1]
        else:
            detected = detector.detect(image, (roi.u0, roi.v0), names)
            for v in detected.values():
                v.uv.flags.writeable = v.visible.flags.writeable = False
        seen[key] = (image, detected)
        found.update(detected)
        detect_s += time.perf_counter() - t1
    if memo is not None:
        memo.clear()
        memo.update(seen)
    for name, n in zip(detector.names, detector.sizes):
        if name not in found:  # in no region
            found[name] = View(np.full((n, 2), np.nan), np.zeros(n, bool))
    return found, intervals, detect_s


class CameraProcess:
    """One camera's renderer and detector in a process of its own (see the module docstring).

    Parameters
    ----------
    settings : WorldSettings
        Of the parent's scene.
    camera : PinholeCamera
    detector : DetectorSettings
    lighting : Lighting
    supersampling : int
        Samples per pixel side (:func:`sim.render.render_view`).

    Attributes
    ----------
    occluders_sent : int
        How many of the parent's occluder boxes the process has.
    cpu_s : float, s
        The process's CPU time at its last reply.
    """

    def __init__(self, settings: WorldSettings, camera: PinholeCamera, detector: DetectorSettings, lighting: Lighting,
                 supersampling: int = 1):
        self.conn, self.process = spawn("sim.camera_process")
        self.conn.send((settings, camera, detector, lighting, supersampling))
        self.occluders_sent = 0
        self.cpu_s = 0.0

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    def wait_ready(self) -> None:
        """Block until the process has built its scene."""
        self.cpu_s = self._receive()

    def request(self, frame: tuple) -> None:
        """Send ``(q, T_b_ee, T_b_target, T_b_c, rois, parts, new_occluders)``: joint positions (n,)
        [rad], the marker, target and camera poses (4, 4) in the base frame, the regions with their
        markers and the parts of them to render or None (see :func:`detect_in_regions`), and the
        occluder boxes ``(T_b_box, half extents, rgba)`` added since the last frame (see
        :meth:`sim.world.World.add_box`)."""
        self.conn.send(frame)

    def reply(self) -> tuple[dict[str, View], Spans, float, float]:
        """The :func:`detect_in_regions` result of the last request and the process's CPU time [s].

        Raises
        ------
        RuntimeError
            The process failed on the request (with its traceback) or has ended.
        """
        return self._receive()

    def _receive(self):
        try:
            message = self.conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"camera process {self.process.pid} ended (exit code {self.process.poll()})") from None
        if isinstance(message, str):
            raise RuntimeError(f"camera process {self.process.pid} failed:\n{message}")
        return message

    def close(self) -> None:
        """Stop the process (idempotent)."""
        stop(self.conn, self.process, STOP_TIMEOUT_S)


def spawn(module: str) -> tuple[Connection, subprocess.Popen]:
    """``python -m MODULE FD`` over a socket pair: the parent's end of the connection and the
    process (which finds this package whatever the working folder)."""
    ours, theirs = socket.socketpair()
    for end in (ours, theirs):  # blocking whatever socket.setdefaulttimeout says (Connection reads the raw fd)
        end.setblocking(True)
    conn = Connection(ours.detach())
    fd = theirs.detach()
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")])))
    try:
        process = subprocess.Popen([sys.executable, "-m", module, str(fd)], pass_fds=(fd,), env=env)
    finally:
        os.close(fd)
    return conn, process


def stop(conn: Connection, process: subprocess.Popen, timeout_s: float) -> None:
    """Ask a :func:`spawn`-ed process to end (None), kill it after ``timeout_s`` [s], close the
    connection (idempotent)."""
    if process.poll() is None:
        try:
            conn.send(None)
            process.wait(timeout_s)
        except (OSError, subprocess.TimeoutExpired):
            process.kill()
            process.wait()
    conn.close()


def main(fd: int) -> None:
    """The camera process: serve frames on the connection ``fd`` until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)  # one core per camera
    conn = Connection(fd)
    settings, camera, detector_settings, lighting, supersampling = conn.recv()
    world = World(settings)
    detector = make_detector(settings, detector_settings)
    memo: dict = {}
    conn.send(time.process_time())

    def frame(request):
        q, T_b_ee, T_b_target, T_b_c, rois, parts, new_occluders = request
        world.place_arm(q)
        world.place_markers(T_b_ee, T_b_target)
        for box in new_occluders:
            world.add_box(*box)
        found = detect_in_regions(world.client, detector, camera, T_b_c, rois, lighting, memo=memo,
                                  supersampling=supersampling, parts=parts)
        return (*found, time.process_time())

    serve(conn, frame, world.close)


def serve(conn: Connection, handle, close) -> None:
    """A child process's loop: answer every request on ``conn`` with ``handle(request)`` (its
    traceback as text when it raises) until the parent sends None or goes away, then ``close()``."""
    try:
        while (request := conn.recv()) is not None:
            try:
                reply = handle(request)
            except Exception:
                reply = traceback.format_exc()
            conn.send(reply)
    except (EOFError, OSError):
        pass  # the parent went away
    finally:
        close()


if __name__ == "__main__":
    main(int(sys.argv[1]))
