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


def test_the_gate_scores_each_class_as_eval_does_from_one_pass_per_model(tmp_path):
    """Both old-class scores come from one prediction pass per model; they must be what `evaluate_model`
    gives for that class alone, and a model against itself loses nothing."""
    from edge_omen.config import load_config
    from edge_omen.daemon.gate import gate
    from edge_omen.model import shipped
    from edge_omen.model.checkpoint import load_checkpoint
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset
    from edge_omen.train.evaluation import evaluate_model

    paths = [s.path for s in generate_dataset(DatasetSpec(tmp_path / "val", 2, 51, preset("surround"),
                                                          classes=("car",), keyframes=6))]
    model = shipped.base_model_path()
    fractions = []
    g = gate(model, model, paths, load_config(env={}, overrides=[]).daemon, fractions.append)
    expected = evaluate_model(load_checkpoint(model)[0], paths, classes=["car"]).summary()["car"]["mAP_f"]
    assert expected > 0.1  # a score that could differ, not two zeros
    assert g.passed and g.old == {"car": {"before": expected, "after": expected}} and g.fpp == 0.0
    assert g.keyframes == 2 * 12 and len(fractions) == 24  # 2 models x 2 sequences x 6 keyframes
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


def test_the_trial_times_both_models_alike_when_the_machine_slows_down_halfway(tmp_path, monkeypatch):
    """Two equally fast models and a machine that turns three times slower halfway through the trial
    (another process starts): run one after the other, the second would look three times slower;
    ridden along in turn, keyframe by keyframe, they compare as equal."""
    import time

    from edge_omen.daemon import trial as trial_mod
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    paths = [s.path for s in generate_dataset(DatasetSpec(tmp_path / "recent", 2, 53, preset("tiny"), keyframes=6))]
    calls = []

    class SlowingDown:
        def __init__(self, model, cameras):
            self.model = model

        def step(self, kf, where=""):
            calls.append(self.model)
            time.sleep(0.004 if len(calls) <= 12 else 0.012)
            return [P(0, 0)], None

    monkeypatch.setattr(trial_mod, "Tracker", SlowingDown)
    ticks = []
    active, new, active_ms, new_ms = trial_mod._ride_along("active", "new", paths, lambda: ticks.append(1))
    assert len(active) == len(new) == len(ticks) == 12 and calls[:4] == ["active", "new", "new", "active"]
    assert 0.75 < new_ms / active_ms < 1.33, (active_ms, new_ms)
    assert active_ms > 4.0  # each sequence's first keyframe (a tracker's start) is left out, the rest timed
