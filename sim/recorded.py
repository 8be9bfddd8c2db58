"""Recorded stereo sequences from the simulator, as a real rig would leave them: both cameras' full
frames as PNG folders or MP4 videos, and the rig's calibration file, for ``stereo6d measure``.

Videos are MPEG-4 Part 2 (``mp4v``) through OpenCV's FFmpeg backend, lossy: corners move by a few
hundredths of a pixel (tests/test_sim_recorded.py measures W_s from them).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from stereo6d.errors import ConfigError

#: FourCC of the videos :func:`write_video` writes.
VIDEO_FOURCC = "mp4v"


def stereo_frames(plant, supersampling: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Both cameras' full frames (H, W, 3) uint8 RGB of ``plant`` (a :class:`sim.plant.PyBulletPlant`)
    now, rendered with ``supersampling`` (default the plant's)."""
    left, right = plant.render_stereo(full=True, supersampling=supersampling)
    return left[0][1], right[0][1]


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float = 30.0) -> int:
    """Write RGB frames (H, W, 3) uint8, all of one size, as an MP4 video; returns the frame count.

    Raises
    ------
    ConfigError
        OpenCV cannot open an MP4 writer here (no FFmpeg backend), or the frames differ in size.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer, n, size = None, 0, None
    try:
        for frame in frames:
            if writer is None:
                size = (frame.shape[1], frame.shape[0])
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), float(fps), size)
                if not writer.isOpened():
                    raise ConfigError(f"{path}: OpenCV could not open an MP4 ({VIDEO_FOURCC}) writer")
            if (frame.shape[1], frame.shape[0]) != size:
                raise ConfigError(f"{path}: expected frames of {size[0]}x{size[1]} px, got {frame.shape[1]}x{frame.shape[0]}")
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n


def write_frames(folder: str | Path, frames: Iterable[np.ndarray]) -> int:
    """Write RGB frames (H, W, 3) uint8 as ``frame_000000.png``, ... into ``folder``; returns the count."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    for n, frame in enumerate(frames, 1):
        cv2.imwrite(str(folder / f"frame_{n - 1:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    return n
