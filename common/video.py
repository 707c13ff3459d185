"""MP4 writing with OpenCV (no extra dependency)."""

from __future__ import annotations

import os

import cv2
import numpy as np


def write_mp4(path: str, frames: list, fps: int = 25) -> str:
    """Write HxWx3 uint8 RGB frames to an mp4 file; return the path."""
    if not frames:
        raise ValueError("write_mp4 needs at least one frame")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a video writer for {path}")
    for frame in frames:
        writer.write(cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8), cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def upscale(frame: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscale so 64x64 frames are visible in a video player."""
    return cv2.resize(frame, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
