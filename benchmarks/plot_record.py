"""Draw the eval-return curves of a recorded tier as a small PNG (OpenCV only, no plotting library).

    python benchmarks/plot_record.py benchmarks/recorded/gsf_ppo_cartpole.full.json docs/images/cartpole_full.png
"""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np

WIDTH, HEIGHT, MARGIN = 480, 240, 44


def plot(record: dict, thesis: float | None = None) -> np.ndarray:
    canvas = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
    runs = {seed: run["evals"] for seed, run in record["runs"].items()}
    max_step = max(e["step"] for evals in runs.values() for e in evals)
    top = max([1000.0 if thesis else 0.0] + [e["episodic_return"] for evals in runs.values() for e in evals])

    def xy(step, value):
        x = MARGIN + step / max_step * (WIDTH - MARGIN - 24)
        y = HEIGHT - MARGIN + 10 - value / top * (HEIGHT - MARGIN - 10)
        return int(x), int(y)

    cv2.line(canvas, xy(0, 0), xy(max_step, 0), (0, 0, 0), 1)
    cv2.line(canvas, xy(0, 0), xy(0, top), (0, 0, 0), 1)
    for value in np.linspace(0, top, 5):
        cv2.putText(canvas, f"{value:.0f}", (2, xy(0, value)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    for step in np.linspace(0, float(f"{max_step:.1g}"), 5):  # round ticks: 0, 250k, ... 1000k
        cv2.putText(canvas, f"{step / 1e3:.0f}k", (xy(step, 0)[0] - 14, HEIGHT - MARGIN + 26),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    if thesis:
        cv2.line(canvas, xy(0, thesis), xy(max_step, thesis), (200, 120, 0), 1)
        cv2.putText(canvas, f"thesis {thesis}", (xy(0, thesis)[0] + 4, xy(0, thesis)[1] - 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (200, 120, 0), 1)
    colours = [(30, 30, 200), (30, 150, 30), (160, 60, 160), (0, 120, 200)]
    for i, (seed, evals) in enumerate(sorted(runs.items())):
        points = np.array([xy(e["step"], e["episodic_return"]) for e in evals], np.int32)
        cv2.polylines(canvas, [points], False, colours[i % len(colours)], 2, cv2.LINE_AA)
    seeds = f"seed{'s' if len(runs) > 1 else ''} {', '.join(sorted(runs))}"
    title = f"{record['script']} {record['tier']} tier: eval return, {seeds}"
    cv2.putText(canvas, title, (MARGIN, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


THESIS = {"gsf_ppo_cartpole.py": 874.84, "gsf_ppo_cheetah.py": 734.22, "gsf_ppo_hopper.py": 275.10}

if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python benchmarks/plot_record.py RECORD.json OUT.png")
    record_path, png_path = sys.argv[1], sys.argv[2]
    with open(record_path) as f:
        record = json.load(f)
    cv2.imwrite(png_path, plot(record, THESIS.get(record["script"])), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {png_path}")
