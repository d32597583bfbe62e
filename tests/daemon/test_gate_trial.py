from edge_omen.daemon.trial import agreement
from edge_omen.prediction import Prediction
import numpy as np


def P(x, y, label="car", score=0.9):
    return Prediction(1, label, score, (x, y, 0.8), (4, 2, 1.5), 0.0, (0, 0), np.zeros((6, 12, 2)), np.ones(6) / 6)


def test_agreement_counts_one_to_one_matches_within_two_metres_of_the_same_class():
    active = [[P(0, 0), P(10, 0), P(20, 0), P(5, 5, "pedestrian"), P(30, 0, score=0.1)]]
    new = [[P(0.5, 0), P(0.6, 0.2), P(13, 0), P(5, 5, "car")]]
    share, n = agreement(active, new, ("car", "pedestrian"))
    # confident old-class detections: 3 cars + 1 pedestrian; matched: only the car at 0 (one-to-one)
    assert (share, n) == (0.25, 4)
    assert agreement([[]], [[P(0, 0)]], ("car",)) == (1.0, 0)
