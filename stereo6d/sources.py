"""Camera sources: one protocol for image folders, video files and live ``cv2.VideoCapture`` devices,
so that the same code measures recorded and live stereo frames.

A :class:`FrameSource` yields RGB frames (``(H, W, 3)`` uint8, row 0 at the top) in order and says
how many it holds when it knows (``None`` for a live camera). :func:`open_source` picks the kind from
its argument: an existing folder (its image files in natural file-name order: ``frame_2`` before
``frame_10``, :func:`natural_key`), an existing file (a
video, read with ``cv2.VideoCapture``), or ``device:<index>`` / ``device:<path>`` (a camera, e.g.
``device:0`` or ``device:/dev/video2``). :class:`StereoSource` pairs a left and a right source by
index.

Live cameras. Two USB cameras are two devices (``device:0``, ``device:2`` on Linux, where each
camera usually also registers a metadata node; ``v4l2-ctl --list-devices`` lists them). A device
source asks for the rig file's frame size and refuses a camera that delivers another, and turns auto exposure, auto focus and auto white balance off where the
driver allows (changing intrinsics or timing mid-run would void the calibration); it keeps one frame
in the driver's buffer so that a read returns the newest frame. The two cameras are not triggered
together: :class:`StereoSource` grabs both before decoding either (``grab`` then ``retrieve``), which
keeps their capture times within a frame period; hardware-triggered cameras do better.

Errors: an unreadable or undecodable image, a folder without images, a video that cannot be opened,
a device that gives no frame raise :class:`~stereo6d.errors.ConfigError` naming the file or device.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from stereo6d.errors import ConfigError

#: File suffixes read as images in a folder source.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class FrameSource(Protocol):
    """A stream of RGB frames.

    Attributes
    ----------
    name : str
        What it reads (folder, file or device), for messages.
    frame_count : int or None
        Frames it holds, or None when unknown in advance (a live camera).
    """

    name: str
    frame_count: int | None

    def grab(self) -> bool:
        """Capture the next frame without decoding it; False at the end of the stream."""

    def retrieve(self) -> np.ndarray:
        """The frame of the last successful :meth:`grab`: (H, W, 3) uint8 RGB."""

    def close(self) -> None: ...


def _rgb(bgr: np.ndarray | None, name: str) -> np.ndarray:
    if bgr is None:
        raise ConfigError(f"{name}: could not decode the image")
    if bgr.ndim == 2:
        return cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
    if bgr.ndim != 3 or bgr.shape[2] not in (3, 4):
        raise ConfigError(f"{name}: expected a grey, colour or colour+alpha image, got shape {bgr.shape}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB if bgr.shape[2] == 3 else cv2.COLOR_BGRA2RGB)


def natural_key(name: str) -> tuple:
    """Sort key of a file name that orders its runs of digits by value (``frame_2`` before
    ``frame_10``), then by the name itself (``frame_02`` before ``frame_2``)."""
    # re.split with a group alternates text and digits, so the parts of two keys compare like with like
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if k % 2 else p for k, p in enumerate(parts)), name


class FolderSource:
    """The image files of a folder (suffixes :data:`IMAGE_SUFFIXES`), in natural file-name order
    (:func:`natural_key`).

    Raises
    ------
    ConfigError
        Not a folder, or no image file in it; later, when read, an image that cannot be decoded.
    """

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        if not folder.is_dir():
            raise ConfigError(f"{folder}: expected a folder of images")
        self.files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                            key=lambda p: natural_key(p.name))
        if not self.files:
            raise ConfigError(f"{folder}: expected image files ({', '.join(IMAGE_SUFFIXES)}), found none")
        self.name = str(folder)
        self.frame_count = len(self.files)
        self._next = 0

    def grab(self) -> bool:
        if self._next >= len(self.files):
            return False
        self._next += 1
        return True

    def retrieve(self) -> np.ndarray:
        path = self.files[self._next - 1]
        return _rgb(cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.stat().st_size else None, str(path))

    def close(self) -> None:
        self._next = len(self.files)


class CaptureSource:
    """Frames of a ``cv2.VideoCapture``: a video file or a live device.

    Parameters
    ----------
    target : str or int
        File path, device index or device path.
    live : bool
        A device (frame count unknown; fixed settings, one buffered frame: module docstring).
    width, height : int, optional, px
        Frame size to ask a device for.

    Raises
    ------
    ConfigError
        The capture cannot be opened; a device that reports another frame size than the one asked
        for (both named).
    """

    def __init__(self, target: str | int, live: bool = False, width: int | None = None, height: int | None = None):
        self.name = f"device:{target}" if live else str(target)
        self._cap = cv2.VideoCapture(target) if live else cv2.VideoCapture(str(target), cv2.CAP_FFMPEG)
        if not self._cap.isOpened():
            raise ConfigError(f"{self.name}: could not open the {'camera' if live else 'video'}")
        if live:
            for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, width), (cv2.CAP_PROP_FRAME_HEIGHT, height)):
                if value is not None:
                    self._cap.set(prop, value)
            if width is not None and height is not None:
                got = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
                if got != (width, height):
                    self._cap.release()
                    raise ConfigError(f"{self.name}: asked the camera for {width}x{height} px (the rig file's image size), "
                                      f"it delivers {got[0]}x{got[1]} px; calibrate at a size the camera gives")
            # drivers ignore what they do not support; a calibrated camera keeps its settings
            for prop, value in ((cv2.CAP_PROP_BUFFERSIZE, 1), (cv2.CAP_PROP_AUTOFOCUS, 0),
                                (cv2.CAP_PROP_AUTO_EXPOSURE, 1), (cv2.CAP_PROP_AUTO_WB, 0)):
                self._cap.set(prop, value)
            self.frame_count = None
        else:
            n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.frame_count = n if n > 0 else None

    def grab(self) -> bool:
        return bool(self._cap.grab())

    def retrieve(self) -> np.ndarray:
        ok, bgr = self._cap.retrieve()
        return _rgb(bgr if ok else None, self.name)

    def close(self) -> None:
        self._cap.release()


def open_source(spec: str | Path, size: tuple[int, int] | None = None) -> FrameSource:
    """A source from a folder path, a video file path, or ``device:<index or path>`` (module
    docstring); ``size`` (width, height) [px] is the frame size a device is asked for (the rig
    file's; recorded frames are checked when measured).

    Raises
    ------
    ConfigError
        Nothing of that name, it cannot be opened, or a device cannot deliver ``size``.
    """
    text = str(spec)
    if text.startswith("device:"):
        target = text[len("device:"):]
        width, height = size if size is not None else (None, None)
        return CaptureSource(int(target) if target.isdigit() else target, live=True, width=width, height=height)
    path = Path(text)
    if path.is_dir():
        return FolderSource(path)
    if path.is_file():
        return CaptureSource(path)
    raise ConfigError(f"{text}: expected an image folder, a video file or device:<index>, found nothing of that name")


class StereoSource:
    """A left and a right source paired by index.

    Raises
    ------
    ConfigError
        Both sources know their frame counts and these differ (when made), or one ends before the
        other (when read).
    """

    def __init__(self, left: FrameSource, right: FrameSource):
        self.left, self.right = left, right
        nl, nr = left.frame_count, right.frame_count
        if nl is not None and nr is not None and nl != nr:
            raise ConfigError(f"frame counts differ: {nl} frames in {left.name}, {nr} in {right.name}")
        self.frame_count = nl if nl is not None else nr
        self.index = 0

    def read(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The next pair (left, right) of RGB frames (H, W, 3) uint8, or None when both ended."""
        ok_l, ok_r = self.left.grab(), self.right.grab()
        if ok_l != ok_r:
            ended, other = (self.left, self.right) if not ok_l else (self.right, self.left)
            raise ConfigError(f"frame counts differ: {ended.name} ended after {self.index} frames, {other.name} did not")
        if not ok_l:
            return None
        self.index += 1
        return self.left.retrieve(), self.right.retrieve()

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        while (pair := self.read()) is not None:
            yield pair

    def close(self) -> None:
        self.left.close()
        self.right.close()
