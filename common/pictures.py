"""Drawing for the goal-space pictures: tile grids, labels, a 2-D scatter map, PNG files.

Plumbing only: the scripts decide what to draw (which frames, which goals, which numbers);
these helpers turn HxWx3 uint8 RGB arrays and 2-D points into pictures with OpenCV.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

WHITE, BLACK, YELLOW = (255, 255, 255), (0, 0, 0), (255, 215, 0)


def palette(n: int) -> np.ndarray:
    """n distinct RGB colours (evenly spaced hues)."""
    hues = np.linspace(0, 180, n, endpoint=False).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 200, np.uint8), np.full(n, 230, np.uint8)], axis=1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def label_below(tile: np.ndarray, lines: list[str], outline=None) -> np.ndarray:
    """The tile with text lines on a black strip under it, and an optional coloured outline."""
    tile = np.ascontiguousarray(tile, dtype=np.uint8).copy()
    if outline is not None:
        cv2.rectangle(tile, (0, 0), (tile.shape[1] - 1, tile.shape[0] - 1), outline, 3)
    strip = np.zeros((14 * len(lines) + 4, tile.shape[1], 3), np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(strip, line, (3, 13 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, WHITE, 1, cv2.LINE_AA)
    return np.concatenate([tile, strip], axis=0)


def label_above(image: np.ndarray, text: str) -> np.ndarray:
    """The image with one line of text on a black strip above it."""
    strip = np.zeros((18, image.shape[1], 3), np.uint8)
    cv2.putText(strip, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, WHITE, 1, cv2.LINE_AA)
    return np.concatenate([strip, np.ascontiguousarray(image, dtype=np.uint8)], axis=0)


def grid(tiles: list[np.ndarray], columns: int, gap: int = 2) -> np.ndarray:
    """Equal-sized HxWx3 tiles in rows of `columns`, separated by `gap` grey pixels."""
    height, width = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    canvas = np.full((rows * (height + gap) - gap, columns * (width + gap) - gap, 3), 64, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        canvas[r * (height + gap) : r * (height + gap) + height, c * (width + gap) : c * (width + gap) + width] = tile
    return canvas


def scatter_map(points: np.ndarray, labels: np.ndarray, centres: np.ndarray, highlight: int, size: int = 360,
                title: str = "") -> np.ndarray:
    """A size x size RGB map of 2-D points coloured by label, the centres as numbered rings and
    centre `highlight` (the task goal) drawn as a large yellow ring."""
    everything = np.concatenate([points, centres])
    low, high = everything.min(0), everything.max(0)
    margin = 24

    def to_pixels(xy):
        unit = (xy - low) / np.maximum(high - low, 1e-9)
        return (margin + unit * (size - 2 * margin)).astype(int)

    canvas = np.full((size, size, 3), 250, np.uint8)
    colours = palette(len(centres))
    for (x, y), label in zip(to_pixels(points), labels):
        cv2.circle(canvas, (int(x), size - int(y)), 2, tuple(int(v) for v in colours[label]), -1)
    for j, (x, y) in enumerate(to_pixels(centres)):
        centre = (int(x), size - int(y))
        if j == highlight:
            cv2.circle(canvas, centre, 13, YELLOW, 3)
        cv2.circle(canvas, centre, 7, tuple(int(v) for v in colours[j]), -1)
        cv2.circle(canvas, centre, 7, BLACK, 1)
        cv2.putText(canvas, str(j), (centre[0] + 8, centre[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, BLACK, 1,
                    cv2.LINE_AA)
    return label_above(canvas, title) if title else canvas


def save_png(path: str, image: np.ndarray) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2BGR))
    return path
