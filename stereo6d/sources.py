"""Camera sources: one protocol for image folders, video files and live ``cv2.VideoCapture`` devices,
so that the same code measures recorded and live stereo frames.

A :class:`FrameSource` yields RGB frames (``(H, W, 3)`` uint8, row 0 at the top) in order and says
how many it holds when it knows (``None`` for a live camera). :func:`open_source` picks the kind from
its argument: an existing folder (its image files in sorted file-name order), an existing file (a
video, read with ``cv2.VideoCapture``), or ``device:<index>`` / ``device:<path>`` (a camera, e.g.
``device:0`` or ``device:/dev/video2``). :class:`StereoSource` pairs a left and a right source by
index.

Live cameras. Two USB cameras are two devices (``device:0``, ``device:2`` on Linux, where each
camera usually also registers a metadata node; ``v4l2-ctl --list-devices`` lists them). A device
source fixes the frame size and turns auto exposure, auto focus and auto white balance off where the
driver allows (changing intrinsics or timing mid-run would void the calibration); it keeps one frame
in the driver's buffer so that a read returns the newest frame. The two cameras are not triggered
together: :class:`StereoSource` grabs both before decoding either (``grab`` then ``retrieve``), which
keeps their capture times within a frame period; hardware-triggered cameras do better.

Errors: an unreadable or undecodable image, a folder without images, a video that cannot be opened,
a device that gives no frame raise :class:`~stereo6d.errors.ConfigError` naming the file or device.
"""

from __future__ import annotations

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


class FolderSource:
    """The image files of a folder (suffixes :data:`IMAGE_SUFFIXES`), in sorted file-name order.

    Raises
    ------
    ConfigError
        Not a folder, or no image file in it; later, when read, an image that cannot be decoded.
    """

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        if not folder.is_dir():
            raise ConfigError(f"{folder}: expected a folder of images")
        self.files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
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
        The capture cannot be opened.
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


def open_source(spec: str | Path) -> FrameSource:
    """A source from a folder path, a video file path, or ``device:<index or path>`` (module
    docstring).

    Raises
    ------
    ConfigError
        Nothing of that name, or it cannot be opened.
    """
    text = str(spec)
    if text.startswith("device:"):
        target = text[len("device:"):]
        return CaptureSource(int(target) if target.isdigit() else target, live=True)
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
