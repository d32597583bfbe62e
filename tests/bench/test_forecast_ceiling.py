"""bench/forecast_ceiling.py: the same detections with other forecasts; labelled futures score highest."""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_omen.metrics.evaluate import evaluate_sequences, read_sequence
from edge_omen.prediction import Prediction

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("bench_forecast_ceiling", ROOT / "bench" / "forecast_ceiling.py")
ceiling = importlib.util.module_from_spec(spec)
sys.modules["bench_forecast_ceiling"] = ceiling
spec.loader.exec_module(ceiling)


@pytest.fixture(scope="module")
def sim_sequence(tmp_path_factory):
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    d = tmp_path_factory.mktemp("data")
    list(generate_dataset(DatasetSpec(d, 1, 3, preset("tiny"), keyframes=40)))
    (path,) = sorted(d.glob("*.mcap"))
    return path


def _labels_as_detections(seq, shift=(0.0, 0.0)):
    """Every labelled car as a detection (score 1, moved by `shift`), with forecasts standing still."""
    frames = {}
    for t, boxes in zip(seq.timestamps_ns, seq.boxes):
        frames[t] = []
        for b in boxes or ():
            if b.label != "car":
                continue
            c = (b.center[0] + shift[0], b.center[1] + shift[1], b.center[2])
            frames[t].append(Prediction(track_id=b.track_id, label="car", score=1.0, center=c, size=b.size, yaw=b.yaw,
                                        velocity=b.velocity, modes=np.tile(np.float32(c[:2]), (6, 12, 1)),
                                        mode_scores=np.full(6, 1 / 6, np.float32)))
    return frames


def test_labelled_futures_turn_perfect_detections_into_perfect_forecasts(sim_sequence):
    path = sim_sequence
    seq = read_sequence(path)
    frames = _labels_as_detections(seq, shift=(0.3, -0.2))  # inside every threshold, off the labelled centre

    def score(variant):
        return evaluate_sequences([path], {seq.sequence_id: variant}, classes=["car"]).summary()["car"]

    still = score(frames)
    oracle = score(ceiling.labelled_futures(seq, frames, 2.0))
    velocity = score({t: [ceiling.constant_velocity(p) for p in ps] for t, ps in frames.items()})
    assert still["AP"] > 0.9 and oracle["AP"] == still["AP"]  # the detections are the same
    assert oracle["AP_f_linear"] > 0.95  # a labelled future passes wherever the profiles agree
    assert oracle["mAP_f"] > velocity["mAP_f"] + 0.1 > still["mAP_f"] + 0.2  # near a sequence's end they need not
    assert still["AP_f_linear"] < 0.1 < 0.8 < velocity["AP_f_linear"]  # moving cars need a forecast; velocity gives one
    slow = {t: [dataclasses.replace(p, velocity=(0.0, 0.0)) for p in ps] for t, ps in frames.items()}
    assert score(ceiling.labelled_velocities(seq, slow, 2.0))["AP_f_linear"] == velocity["AP_f_linear"]  # labels' own
    moved = ceiling.labelled_futures(seq, _labels_as_detections(seq, shift=(0.0, 300.0)), 2.0)
    assert all(np.allclose(p.modes, p.center[:2]) for ps in moved.values() for p in ps)  # none within 2 m: unchanged


def test_hiding_the_history_changes_the_forecasts_only_and_only_inside(sim_sequence, tmp_path):
    from edge_omen.model.checkpoint import load_checkpoint
    from edge_omen.model.inference import predict_sequence
    from tiny_models import confident_car_checkpoint

    model = load_checkpoint(confident_car_checkpoint(tmp_path / "m.pt"))[0]

    def run():
        return [p for _, ps in predict_sequence(model, sim_sequence) for p in ps][:400]

    before = run()
    with ceiling.history_hidden(model) as shares:
        hidden = run()
    assert len(shares) == 40 and shares[0] == 0.0 and max(shares) > 0.5  # the first keyframe has no history
    after = run()
    assert [p.center for p in hidden] == [p.center for p in before]  # the detections are the same
    assert max(float(np.abs(h.modes - b.modes).max()) for h, b in zip(hidden, before)) > 1e-4
    assert all(np.array_equal(a.modes, b.modes) for a, b in zip(after, before))  # restored on the way out


def test_a_folder_without_sequences_is_one_line_and_the_bad_input_exit(tmp_path):
    import subprocess

    from edge_omen.errors import EXIT_BAD_INPUT

    (tmp_path / "empty").mkdir()
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "forecast_ceiling.py"), "--data", str(tmp_path / "empty"),
                        "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert p.returncode == EXIT_BAD_INPUT and p.stdout == ""
    assert p.stderr.strip().splitlines() == [f"forecast_ceiling: error: no sequence files (*.mcap) in {tmp_path / 'empty'}"]


def test_final_errors_split_along_and_across_the_labelled_path(sim_sequence):
    seq = read_sequence(sim_sequence)
    frames = _labels_as_detections(seq)
    truth = ceiling.labelled_futures(seq, frames, 2.0)
    exact = ceiling.final_errors(frames, truth, truth)
    assert len(exact) > 20 and np.allclose(exact, 0.0, atol=1e-4)  # the labelled future itself: no error

    def moved(by_along: float, by_across: float):
        """Every mode of every forecast: the labelled future, its end moved along / across the path's direction."""
        out = {}
        for t, ps in truth.items():
            out[t] = []
            for p in ps:
                modes = p.modes.copy()
                d = modes[0, -1] - modes[0, -2]
                d = d / max(np.hypot(*d), 1e-9)
                modes[:, -1] += by_along * d + by_across * np.array([-d[1], d[0]])
                out[t].append(dataclasses.replace(p, modes=modes))
        return out

    ahead = np.array(ceiling.final_errors(frames, truth, moved(3.0, 0.0)))
    left = np.array(ceiling.final_errors(frames, truth, moved(0.0, -1.5)))
    assert len(ahead) == len(exact) and np.allclose(ahead, (3.0, 0.0), atol=1e-3)
    assert np.allclose(left, (0.0, -1.5), atol=1e-3)
    far = _labels_as_detections(seq, shift=(0.0, 300.0))
    assert ceiling.final_errors(far, ceiling.labelled_futures(seq, far, 2.0), far) == []  # no labelled box near any detection: nothing to judge


def test_speed_changes_and_the_error_split_by_them():
    def agent(path, center=(0.0, 0.0)):
        modes = np.asarray(path, np.float32)[None].repeat(2, 0)  # (K, T, 2)
        return Prediction(1, "car", 1.0, (*center, 0.0), (4.0, 2.0, 1.5), 0.0, (0.0, 0.0), modes, np.array([0.6, 0.4]))

    t = np.arange(1, 13)
    braking = agent(np.stack([np.minimum(t, 6) * 4.0, 0 * t], 1))  # 8 m/s, stopped after 3 s: no end direction
    slowing = agent(np.stack([4.0 * t - 0.15 * t**2, 0 * t], 1))  # 8 -> 1.4 m/s over 6 s
    rising = agent(np.stack([0.1 * t**2 + 0.5 * t, 0 * t], 1))  # from 1.2 to 5.8 m/s
    steady = agent(np.stack([0 * t, 5.0 * t], 1))  # 10 m/s north
    detections = {0: [agent(np.zeros((12, 2))) for _ in range(4)]}
    truth = {0: [braking, slowing, rising, steady]}
    dv = ceiling.speed_changes(detections, truth)
    assert len(dv) == 3  # the car that stopped has no direction at its end: not judged
    first = [np.hypot(*p.modes[0, 0]) / 0.5 for p in (slowing, rising, steady)]
    last = [np.hypot(*(p.modes[0, -1] - p.modes[0, -2])) / 0.5 for p in (slowing, rising, steady)]
    assert np.allclose(dv, np.subtract(last, first))
    assert dv[0] < -2 < 2 < dv[1] and abs(dv[2]) < 1e-6
    shift = {1: (3.0, 0.0), 3: (0.0, 1.0)}  # the slowing car's forecast 3 m too far, the steady one's 1 m
    ahead = {0: [dataclasses.replace(p, modes=p.modes + np.array(shift.get(i, (0.0, 0.0)), np.float32))
                 for i, p in enumerate(truth[0])]}
    errors = np.array(ceiling.final_errors(detections, truth, ahead))
    s = ceiling.error_summary(errors, np.array(dv))
    assert s["agents"] == 3 and s["slowing"] == {"agents": 1, "along_m": 3.0, "along_bias_m": 3.0}
    assert s["speeding_up"] == {"agents": 1, "along_m": 0.0, "along_bias_m": 0.0}
    assert s["steady"]["agents"] == 1 and s["steady"]["along_m"] == 1.0  # steady heads north: +1 in y is along


def test_velocity_errors_split_along_and_across_and_by_track_age(sim_sequence):
    seq = read_sequence(sim_sequence)
    frames = _labels_as_detections(seq)  # the labels themselves: no velocity error
    exact = ceiling.velocity_errors(seq, frames, 2.0)
    assert len(exact) > 20 and np.allclose([e[:2] for e in exact], 0.0, atol=1e-6)
    slow = {t: [dataclasses.replace(p, velocity=(0.8 * p.velocity[0], 0.8 * p.velocity[1])) for p in ps]
            for t, ps in frames.items()}
    errors = ceiling.velocity_errors(seq, slow, 2.0)
    speeds = []
    for t in sorted(frames):
        boxes = [b for b in seq.boxes[seq.timestamps_ns.index(t)] or () if b.label == "car"]
        speeds += [np.hypot(*b.velocity) for b in boxes if np.hypot(*b.velocity) >= ceiling.MOVING_MPS]
    assert np.allclose([e[0] for e in errors], -0.2 * np.array(speeds), atol=1e-5)  # 20 % too slow, along
    assert np.allclose([e[1] for e in errors], 0.0, atol=1e-5)
    s = ceiling.velocity_summary(errors)
    assert s["all"]["detections"] == len(errors) == s["carried"]["detections"] + s["new"]["detections"]
    assert s["all"]["along_bias_mps"] == pytest.approx(-0.2 * np.mean(speeds), abs=1e-3)
    # a track is new in the first keyframe it is seen, carried after: every labelled car is seen again
    assert 0 < s["new"]["detections"] < s["carried"]["detections"]
