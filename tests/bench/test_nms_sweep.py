"""bench/nms_sweep.py: the decoder's NMS and cap, applied after the fact, keep what decoding with them keeps."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

from edge_omen.model.inference import DEFAULT_MAX_DETECTIONS
from edge_omen.prediction import Prediction

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("bench_nms_sweep", ROOT / "bench" / "nms_sweep.py")
sweep = importlib.util.module_from_spec(spec)
sys.modules["bench_nms_sweep"] = sweep
spec.loader.exec_module(sweep)


def _pred(track: int, label: str, score: float, x: float, y: float = 0.0) -> Prediction:
    return Prediction(track, label, score, (x, y, 0.0), (4.0, 2.0, 1.5), 0.0, (0.0, 0.0),
                      np.zeros((6, 12, 2), np.float32), np.full(6, 1 / 6, np.float32))


def test_a_radius_drops_worse_detections_of_the_same_class_near_better_ones_and_caps_the_rest():
    frame = [_pred(1, "car", 0.5, 1.5), _pred(2, "car", 0.9, 0.0), _pred(3, "pedestrian", 0.4, 0.5),
             _pred(4, "car", 0.3, 2.7), _pred(5, "car", 0.8, 10.0)]
    got = {r: [p.track_id for p in sweep.with_nms({"s": {0: frame}}, r)["s"][0]] for r in (0, 1, 2, 3)}
    assert got[0] == [2, 5, 1, 3, 4]  # best first, nothing dropped
    assert got[1] == [2, 5, 1, 3, 4]  # every car at least 1.2 m from the others: kept
    assert got[2] == [2, 5, 3, 4]  # car 1 within 2 m of the better car 2; car 4 2.7 m from it (a dropped one suppresses none)
    assert got[3] == [2, 5, 3]  # the pedestrian is another class: kept beside the car
    many = [_pred(i, "car", 1.0 - i / 1000, 5.0 * i) for i in range(DEFAULT_MAX_DETECTIONS + 20)]
    assert len(sweep.with_nms({"s": {0: many}}, 2)["s"][0]) == DEFAULT_MAX_DETECTIONS
