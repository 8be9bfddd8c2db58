"""Recordings to look at: a rerun (``rerun-sdk``, the optional extra ``[viz]``) file ``.rrd`` of a
study's closed loops (``stereo6d run --record``) or of measured stereo frames (``stereo6d measure
--record``). rerun is imported only when a recording is made.

What a closed-loop run holds, on the timeline ``sim_time`` (the simulation clock, s), under
``runs/<name>/`` (``run_0``, ``run_1``, ... in the order the study runs them):

======================================  =============================================================
``world/rig/left``, ``world/rig/right``  the true cameras' poses in the base frame (Transform3D, every
                                         frame) and intrinsics (Pinhole, static)
``world/rig/<cam>/image``                the rendered image of every vision frame, the initial one
                                         included (JPEG; plants that render: the PyBullet plant)
``world/rig/<cam>/image/detected``       the detected end-effector marker points [px]
``world/rig/<cam>/image/target``         the target marker's detected points (when the plant has one)
``world/rig/<cam>/image/desired``        the desired points: the goal's features when given, else where
                                         the believed rig would see the marker at ``W_sd``
                                         (:func:`stereo6d.visual_space.visual_pose_pixels`)
``world/ee``, ``world/target``           the true marker and target frames (Transform3D, every frame)
``W_s``, ``W_sd``                        the measured 6D visual pose and its desired trajectory
                                         (Scalars (6,), px and rad, every control step)
``errors/position_m``, ``errors/rotation_deg``   ground-truth pose errors against ``T_desired``
``errors/W_true``                        ``W_true - W_sd`` (the exact features' visual pose error, when the
                                         plant logs ``W_true``; angles wrapped)
``joints/tau``                           the joint torques [N m] (torque-level laws, every control step)
======================================  =============================================================

A measured sequence (:meth:`Recording.measured_frame`), on the timeline ``frame``: the same
``world/rig/...`` entities (the left camera at the origin, or at ``T_b_cl`` when the rig file gives
it), ``world/marker`` (the marker frame implied by ``W_s`` under the nominal rig,
:func:`stereo6d.visual_space.pose_of_visual_pose`) and ``W_s``.

The file is written to a temporary name and renamed when the recording is closed without error, so
a failed command leaves nothing behind.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.errors import ConfigError
from stereo6d.plants import CommandKind, Observation
from stereo6d.visual_space import VisualSpace, pose_of_visual_pose, visual_pose_pixels

#: The 6D visual pose's components, in order (the series names of ``W_s`` and ``W_sd``).
W_NAMES = ("x_s", "y_s", "z_s", "alpha_s", "beta_s", "gamma_s")

#: Point colours (RGB) of the detected, target and desired points.
COLOURS = {"detected": (255, 60, 60), "target": (60, 160, 255), "desired": (60, 220, 60)}

JPEG_QUALITY = 85


def _rerun():
    try:
        import rerun
    except ImportError:
        raise ConfigError("--record: needs rerun-sdk (pip install 'stereo6d[viz]')") from None
    return rerun


class Recording:
    """A rerun recording written to ``path`` (``.rrd``); a :class:`stereo6d.runner.RunObserver` that
    records every closed-loop run made under :func:`stereo6d.runner.observed` (module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file (written when :meth:`close` is called after no error).
    name : str
        The recording's application id.

    Raises
    ------
    ConfigError
        rerun-sdk is not installed, or ``path`` does not end in ``.rrd``.
    """

    def __init__(self, path: str | Path, name: str = "stereo6d"):
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise ConfigError(f"--record: expected a file name ending in .rrd, got {str(path)!r}")
        rr = _rerun()
        self._rr = rr
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp's 0600 would outlive the rename
        self._rec = rr.RecordingStream(name, recording_id=self.path.stem)
        self._rec.save(self._tmp)
        self.runs = 0
        self._prefix = ""
        self._run: dict[str, Any] = {}
        self._static_cameras: set[str] = set()

    # ----------------------------------------------------------------- the file
    def close(self, keep: bool = True) -> None:
        """Finish the file: renamed to :attr:`path` when ``keep``, else deleted."""
        if self._rec is None:
            return
        self._rec.flush()
        self._rec.disconnect()
        self._rec = None
        if keep:
            os.replace(self._tmp, self.path)
        else:
            Path(self._tmp).unlink(missing_ok=True)

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(keep=exc_type is None)

    # ----------------------------------------------------------------- shared pieces
    def _log(self, entity: str, archetype, static: bool = False) -> None:
        self._rec.log(f"{self._prefix}{entity}", archetype, static=static)

    def _cameras(self, cameras: tuple[PinholeCamera, ...], T_b_cams: list[np.ndarray]) -> None:
        rr = self._rr
        for side, cam, T in zip(("left", "right"), cameras, T_b_cams):
            entity = f"world/rig/{side}"
            if self._prefix + entity not in self._static_cameras:
                self._log(entity, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                             camera_xyz=rr.ViewCoordinates.RDF), static=True)
                self._static_cameras.add(self._prefix + entity)
            self._frame(entity, T)

    def _frame(self, entity: str, T: np.ndarray) -> None:
        self._log(entity, self._rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))

    def _points(self, side: str, kind: str, uv: np.ndarray) -> None:
        uv = np.asarray(uv, float).reshape(-1, 2)
        uv = uv[np.isfinite(uv).all(axis=1)]
        self._log(f"world/rig/{side}/image/{kind}", self._rr.Points2D(uv, colors=COLOURS[kind], radii=3.0))

    def _image(self, side: str, image: np.ndarray) -> None:
        self._log(f"world/rig/{side}/image", self._rr.Image(image).compress(jpeg_quality=JPEG_QUALITY))

    def _series(self, entity: str, values) -> None:
        self._log(entity, self._rr.Scalars(np.asarray(values, float).ravel()))

    def _series_names(self, entity: str, names) -> None:
        self._log(entity, self._rr.SeriesLines(names=list(names)), static=True)

    # ----------------------------------------------------------------- closed loops
    def begin(self, plant, controller, desired: Observation | None, T_desired: np.ndarray | None) -> None:
        """A run starts (:class:`stereo6d.runner.RunObserver`)."""
        self._prefix = f"runs/run_{self.runs}/"
        self.runs += 1
        space = getattr(controller, "space", None)
        # a fixed goal that the law does not log (SixDController.W_sd)
        W_sd = getattr(controller, "W_sd", None)
        self._run = {"plant": plant, "desired": desired, "T_desired": T_desired,
                     "W_sd": np.asarray(W_sd, float) if isinstance(W_sd, np.ndarray) and W_sd.shape == (6,) else None,
                     "space": space if isinstance(space, VisualSpace) else None,
                     "P_ee": getattr(plant, "P_ee", None), "torque": controller.command_kind is CommandKind.JOINT_TORQUE}
        for entity in ("W_s", "W_sd"):
            self._series_names(entity, W_NAMES)

    def step(self, t: float, fresh: bool, obs: Observation, out, logged) -> None:
        """One control step (:class:`stereo6d.runner.RunObserver`): the scalars every step, the
        images, points and frames on fresh frames."""
        run = self._run
        self._rec.set_time("sim_time", duration=t)
        log = out.log
        if "W_s" in log:
            self._series("W_s", log["W_s"])
        W_sd = log.get("W_sd", run["W_sd"])
        if W_sd is not None:
            self._series("W_sd", W_sd)
        if run["torque"]:
            self._series("joints/tau", log.get("tau", out.command))
        plant = run["plant"]
        T_b_ee = plant.true_pose() if hasattr(plant, "true_pose") else None
        if run["T_desired"] is not None and T_b_ee is not None:
            dp, dr = se3.pose_error(T_b_ee, run["T_desired"])
            self._series("errors/position_m", dp)
            self._series("errors/rotation_deg", math.degrees(dr))
        if logged and "W_true" in logged and W_sd is not None:
            dW = np.asarray(logged["W_true"], float) - np.asarray(W_sd, float)
            dW[3:] = np.pi - np.remainder(np.pi - dW[3:], 2.0 * np.pi)
            self._series("errors/W_true", dW)
        if fresh:
            self._closed_loop_frame(obs, W_sd, T_b_ee)

    def _closed_loop_frame(self, obs: Observation, W_sd, T_b_ee) -> None:
        run, plant = self._run, self._run["plant"]
        rig = getattr(plant, "rig", None)
        T_b_cl = getattr(plant, "T_b_cl", None)
        if rig is not None and T_b_cl is not None and len(obs.views) == 2:
            self._cameras((rig.left, rig.right), [T_b_cl, T_b_cl @ rig.T_cl_cr])
        render = getattr(plant, "render_stereo", None)
        sides = ("left", "right")[:len(obs.views)]
        if render is not None:
            for side, regions in zip(sides, render(full=True, supersampling=1)):
                self._image(side, regions[0][1])
        desired = self._desired_points(W_sd)
        for k, side in enumerate(sides):
            self._points(side, "detected", obs.views[k].uv)
            if obs.target_views is not None:
                self._points(side, "target", obs.target_views[k].uv)
            if desired is not None:
                self._points(side, "desired", desired[k])
        if T_b_ee is not None:
            self._frame("world/ee", T_b_ee)
        target = getattr(plant, "true_target_pose", None)
        if target is not None:
            self._frame("world/target", target())

    def _desired_points(self, W_sd) -> tuple[np.ndarray, ...] | None:
        run = self._run
        if run["desired"] is not None:
            return tuple(v.uv for v in run["desired"].views)
        if W_sd is None or run["space"] is None or run["P_ee"] is None:
            return None
        try:
            return visual_pose_pixels(run["space"], W_sd, run["P_ee"])
        except ValueError:
            return None  # a goal behind a believed camera has no pixels to show

    def end(self, status) -> None:
        """A run ends (:class:`stereo6d.runner.RunObserver`)."""
        self._run = {}
        self._prefix = ""

    # ----------------------------------------------------------------- measured frames
    def measured_frame(self, frame, space: VisualSpace, T_b_cl: np.ndarray | None = None) -> None:
        """One :class:`stereo6d.measure.FrameMeasurement`: both images, the detected corners, ``W_s``
        and the rig and marker frames, at ``frame`` on the timeline ``frame``."""
        self._rec.set_time("frame", sequence=int(frame.frame))
        if frame.frame == 0:
            self._series_names("W_s", W_NAMES)
        rig = space.rig
        T_b_cl = np.eye(4) if T_b_cl is None else T_b_cl
        self._cameras((rig.left, rig.right), [T_b_cl, T_b_cl @ rig.T_cl_cr])
        for side, image, view in zip(("left", "right"), frame.images, frame.views):
            self._image(side, image)
            self._points(side, "detected", view.uv)
        m = frame.measurement
        self._series("W_s", np.full(6, np.nan) if m is None else m.W_s)
        if m is not None:
            self._frame("world/marker", T_b_cl @ pose_of_visual_pose(space, m.W_s))
