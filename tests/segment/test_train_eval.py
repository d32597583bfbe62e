"""Training data, loss, a short training run through the CLI, and the mask precision/recall evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_USAGE
from edge_omen.segment.data import Target, load_samples, make_batch
from edge_omen.segment.evaluate import evaluate
from edge_omen.segment.instance import Instance
from edge_omen.segment.loss import seg_loss
from edge_omen.segment.net import NetConfig, SegNet
from edge_omen.segment.segmenter import Segmentation
from edge_omen.segment.yolo import read_yolo_seg
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.sample import write_sample_sequence


@pytest.fixture(scope="module")
def sample_seq(tmp_path_factory):
    return write_sample_sequence(tmp_path_factory.mktemp("seq") / "s.mcap", keyframes=4)


def test_targets_follow_the_letterbox(sample_seq):
    samples = load_samples([sample_seq], ("car", "pedestrian"))
    assert len(samples) == 4 * 2 and samples[0].where == "s.mcap:0:CAM_FRONT"
    # 96 x 160 camera into 128 x 224: r = 4/3 exactly... r = min(128/96, 224/160) = 1.333, 213 x 128, left 5
    images, targets = make_batch(samples[:1], (128, 224), rng=None)
    ids = SequenceReader(sample_seq).keyframes().__next__().mask("CAM_FRONT")
    t = targets[0]
    assert images.shape == (1, 3, 128, 224) and t.masks.shape[1:] == (32, 56)
    assert sorted(t.classes.tolist()) == sorted(
        {1: 0, 2: 0, 3: 1}[int(i)] for i in np.unique(ids) if i and (ids == i).sum() * 16 / 9 >= 4)
    for box, m in zip(t.boxes, t.masks):
        assert 0 <= box[0] < box[2] <= 224 and 0 <= box[1] < box[3] <= 128
        assert 0.0 <= m.min() and m.max() <= 1.0 and m.sum() > 0
    # the first instance's box, mapped back to the camera, is its mask's box there (within a pixel)
    i = sorted(int(v) for v in np.unique(ids) if v)[0]
    rows, cols = np.flatnonzero((ids == i).any(1)), np.flatnonzero((ids == i).any(0))
    want = np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1]) * (213 / 160) + [5, 0, 5, 0]
    got = min(t.boxes, key=lambda b: np.abs(b - want).sum())
    assert np.abs(got - want).max() <= 1.5


def test_loss_falls_when_fitting_one_batch(sample_seq):
    torch.manual_seed(0)
    samples = load_samples([sample_seq], ("car", "pedestrian"))
    images, targets = make_batch(samples[:2], (64, 128), rng=None)
    model = SegNet(NetConfig(("car", "pedestrian"), (64, 128), width=4)).train()
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    x = torch.from_numpy(images)
    losses = []
    for _ in range(25):
        loss, parts = seg_loss(model.raw(x), targets, model.anchors, model.strides)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert parts.positives > 0 and np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0]
    empty = [Target(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros((0, 16, 32), np.float32))] * len(x)
    loss, parts = seg_loss(model.raw(x), empty, model.anchors, model.strides)  # background only: finite
    assert parts.positives == 0 and torch.isfinite(loss)


class _Oracle:
    """A segmenter that answers with the ground truth, minus what a test takes away."""

    vocabulary = ("car", "pedestrian")

    def __init__(self, path, drop=(), extra=False):
        self.kfs = iter(SequenceReader(path).keyframes())
        self.drop, self.extra = set(drop), extra

    def segment(self, images, class_names=None):
        kf = next(self.kfs)
        label = {b.track_id: b.label for b in kf.gt_boxes}
        out = {}
        for cam in images:
            ids = kf.mask(cam)
            insts = []
            for i in np.unique(ids):
                if i == 0 or int(i) in self.drop:
                    continue
                m = ids == i
                insts.append(Instance(label[int(i)], 0.9, (0, 0, 1, 1), ids.shape, (0, 0), m))
                if self.extra:  # the same mask moved far away: a false positive
                    insts.append(Instance(label[int(i)], 0.5, (0, 0, 1, 1), ids.shape, (0, 0), np.roll(m, 40, 1)))
            out[cam] = insts
        return Segmentation(out, self.vocabulary, (), self.vocabulary)


def test_evaluation_counts(sample_seq):
    perfect = evaluate(_Oracle(sample_seq), [sample_seq], min_pixels=1)
    assert perfect["all"]["precision"] == 1.0 and perfect["all"]["recall"] == 1.0 and perfect["keyframes"] == 4
    n_car = perfect["classes"]["car"]["instances"]
    assert n_car > 0 and perfect["classes"]["pedestrian"]["instances"] > 0
    no_ped = evaluate(_Oracle(sample_seq, drop={3}), [sample_seq], min_pixels=1)
    assert no_ped["classes"]["pedestrian"]["recall"] == 0.0 and no_ped["classes"]["car"]["recall"] == 1.0
    doubled = evaluate(_Oracle(sample_seq, extra=True), [sample_seq], min_pixels=1)
    car = doubled["classes"]["car"]
    assert car["tp"] == n_car and car["fp"] >= 1 and car["precision"] == pytest.approx(n_car / (n_car + car["fp"]))
    # instances under min_pixels are ignored: found ones are neither hits nor false positives
    big = evaluate(_Oracle(sample_seq), [sample_seq], min_pixels=10**6)
    assert big["all"]["instances"] == 0 and big["all"]["fp"] == 0 and big["all"]["small_recall"] == 1.0


def test_train_refuses_non_simulated_data(sample_seq, tmp_path, capsys):
    assert main(["segment", "train", "--data", str(sample_seq), "--out", str(tmp_path / "m.onnx"),
                 "--minutes", "0.01"]) == EXIT_USAGE
    assert "must be simulated sequences of one world version" in capsys.readouterr().err


def test_a_short_training_run_exports_a_loadable_model(tmp_path, capsys):
    from edge_omen.sim import SIM_VERSION
    from edge_omen.sim.classes import CLASS_NAMES
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    data = tmp_path / "sim"
    list(generate_dataset(DatasetSpec(data, 1, 5, preset("tiny"), keyframes=2)))
    out = tmp_path / "new" / "m.onnx"  # a directory that does not exist yet is made
    code = main(["segment", "train", "--data", str(data), "--out", str(out), "--minutes", "0.02", "--imgsz", "64,160",
                 "--threads", "1", "--width", "4", "--batch", "4", "--layout", "end2end", "--json"])
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert code == 0 and report["steps"] >= 1 and report["sim_version"] == SIM_VERSION
    assert main(["segment", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["names"] == list(CLASS_NAMES) and info["layout"] == "end2end" and info["imgsz"] == [64, 160]
    assert info["sim_version"] == SIM_VERSION and info["train_command"].startswith("edge-omen segment train")
    assert main(["segment", "eval", "--model", str(out), "--data", str(data), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["keyframes"] == 2 and set(ev["classes"]) == set(CLASS_NAMES)
    # the weights beside the export start another run, at another input size; a wrong net is refused
    weights = out.with_suffix(".pt")
    again = ["segment", "train", "--data", str(data), "--out", str(tmp_path / "m2.onnx"), "--minutes", "0.01",
             "--threads", "1", "--batch", "2", "--init", str(weights)]
    assert main(again + ["--width", "4", "--imgsz", "96,192"]) == 0
    assert read_yolo_seg(tmp_path / "m2.onnx").imgsz == (96, 192)
    capsys.readouterr()
    assert main(again + ["--width", "8"]) == EXIT_BAD_INPUT
    assert "holds a width-4 net" in capsys.readouterr().err


def test_rare_classes_are_drawn_more_often():
    from edge_omen.segment.data import Sample, sampling_weights

    samples = [Sample(b"", b"", {}, "a", (0, 0, 0)), Sample(b"", b"", {}, "b", (0,)), Sample(b"", b"", {}, "c", (1,)),
               Sample(b"", b"", {}, "d", ())]
    w = sampling_weights(samples, 2)  # class 0: 4 instances, class 1: 1 -> boost 1 and 2
    assert w.sum() == pytest.approx(1.0)
    assert w[2] == pytest.approx(2 * w[0]) and w[0] == pytest.approx(w[1]) == pytest.approx(w[3])
