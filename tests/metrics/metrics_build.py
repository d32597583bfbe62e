"""Small builders of av2-layout GT and predictions for hand-computed tests."""

from __future__ import annotations

import numpy as np

T0 = 1_000_000_000_000


def ts(i: int) -> int:
    return T0 + i * 500_000_000


def gt_frame(i: int, boxes: list[tuple[int, str, tuple[float, float]]], ego=(0.0, 0.0)) -> dict:
    """boxes: (track_id, class, (x, y))."""
    n = len(boxes)
    return {"timestamp_ns": ts(i), "track_id": [b[0] for b in boxes], "name": [b[1] for b in boxes],
            "translation_m": [[b[2][0], b[2][1], 0.0] for b in boxes],
            "ego_translation_m": [[ego[0], ego[1], 0.0]] * n if n else [ego[0], ego[1], 0.0]}


def agent(xy, name="car", score=0.9, modes=None, track_id=None, steps=12, k=6) -> dict:
    """A predicted agent; by default every mode stays at xy."""
    if modes is None:
        modes = np.tile(np.asarray(xy, float), (k, steps, 1))
    a = {"current_translation_m": list(map(float, xy)), "prediction_m": np.asarray(modes, float).tolist(),
         "score": np.linspace(0.5, 0.1, len(modes)).tolist(), "detection_score": score, "name": name}
    if track_id is not None:
        a["track_id"] = track_id
    return a


def line(x0: float, y0: float, vx: float, vy: float, steps: int) -> np.ndarray:
    """(steps, 2) positions after x0, y0 moving at (vx, vy) m/s, 0.5 s apart."""
    t = 0.5 * np.arange(1, steps + 1)[:, None]
    return np.array([x0, y0]) + t * np.array([vx, vy])
