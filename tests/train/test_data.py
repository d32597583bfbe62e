"""The training dataset: targets, futures, label merging, class subsets, bounded memory; the sampler."""

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from edge_omen.errors import BadInput
from edge_omen.sequence.records import Box3D
from edge_omen.train.data import ClipDataset, ExtraLabels, clip_starts, collate
from edge_omen.train.sampler import ClipSampler

HW = (32, 64)


def test_targets_and_futures_in_the_current_ego_frame(sample_dir):
    ds = ClipDataset(sample_dir, ["car", "pedestrian"], HW, clip_length=4, future_steps=12)
    t = ds.targets(0, 0)
    assert t.labels.tolist() == [0, 0, 1] and t.weights.tolist() == [1, 1, 1]
    # car 1 drives 6 m/s, the ego 2 m/s, both along x: relative to the car's centre, the future is +3 m per step
    assert np.allclose(t.future[0].numpy(), np.stack([np.arange(1, 13) * 3.0, np.zeros(12)], 1), atol=1e-4)
    assert t.future_valid[0].all()
    # the pedestrian walks 1.2 m/s along y: 0.6 m per step
    assert np.allclose(t.future[2, :, 1].numpy(), np.arange(1, 13) * 0.6, atol=1e-4)
    # near the end of the sequence the steps beyond it are masked
    late = ds.targets(0, 15)
    assert late.future_valid[0].tolist() == [True] * 4 + [False] * 8
    assert ds.sim_version is None and ds.cameras == ("CAM_FRONT", "CAM_BACK")


def test_class_subset_keeps_only_those_labels(sample_dir):
    ds = ClipDataset(sample_dir, ["pedestrian"], HW, clip_length=4)
    assert ds.targets(0, 0).labels.tolist() == [0]
    assert ds.statistics()["pedestrian"]["centres"].shape[1] == 3


@dataclass(frozen=True)
class _Label:  # what a label set's record looks like to the dataset
    box: Box3D
    future: tuple | None = None
    future_valid: tuple | None = None


def test_label_set_merge_weights_replace_and_explicit_futures(sample_dir):
    t0 = 1_700_000_000_000_000_000  # the sample's first keyframe

    def source(path, meta):
        if path.name != "seq0.mcap":
            return None
        pseudo = Box3D(7, "pedestrian", (5.0, 5.0, 0.9), (0.6, 0.6, 1.8), 0.0, weight=0.0)
        forecast = _Label(Box3D(8, "pedestrian", (6.0, -2.0, 0.9), (0.6, 0.6, 1.8), 0.0),
                          future=((6.5, -2.0), (7.0, -2.0)), future_valid=(True, False))
        return ExtraLabels({t0: [pseudo, forecast]}, replace_classes=("pedestrian",))

    ds = ClipDataset(sample_dir, ["car", "pedestrian"], HW, clip_length=4, future_steps=3, label_source=source)
    t = ds.targets(0, 0)
    assert t.labels.tolist() == [0, 0, 1, 1]  # 2 annotated cars; the annotated pedestrian was replaced
    assert t.weights.tolist() == [1.0, 1.0, 0.0, 1.0]
    assert np.allclose(t.future[3].numpy(), [[0.5, 0.0], [1.0, 0.0], [0.0, 0.0]])
    assert t.future_valid[3].tolist() == [True, False, False]
    assert not t.future_valid[2].any()  # the pseudo-label's track appears in no later keyframe
    assert ds.targets(1, 0).labels.tolist() == [0, 0, 1]  # other sequences untouched


def test_labels_with_non_finite_numbers_are_dropped_and_named(sample_dir, caplog):
    t0 = 1_700_000_000_000_000_000
    nan = Box3D(9, "car", (float("nan"), 1.0, 0.8), (4.0, 1.8, 1.5), 0.0)

    def source(path, meta):
        return ExtraLabels({t0: [nan]}) if path.name == "seq0.mcap" else None

    ds = ClipDataset(sample_dir, ["car", "pedestrian"], HW, clip_length=4, future_steps=3, label_source=source)
    assert ds.targets(0, 0).labels.tolist() == [0, 0, 1]  # the annotations only: the NaN box is not trained on
    assert "event=invalid_labels_dropped" in caplog.text and "seq0.mcap count=1" in caplog.text
    assert "track 9" in caplog.text and "non-finite" in caplog.text


def test_label_set_with_a_foreign_record_is_refused(sample_dir):
    with pytest.raises(BadInput):
        ClipDataset(sample_dir, ["car"], HW, clip_length=4,
                    label_source=lambda p, m: ExtraLabels({1_700_000_000_000_000_000: ["junk"]}))


def test_clips_and_batches(sample_dir):
    ds = ClipDataset(sample_dir, ["car"], HW, clip_length=6)
    assert clip_starts(20, 6) == [0, 6, 12, 14] and clip_starts(5, 6) == []
    assert len(ds.clips) == 3 * 4
    clip = ds.load_clip(1, 6)
    assert clip.images.shape == (6, 2, 3, *HW) and clip.images.dtype == np.uint8
    assert clip.lidar2img.shape == (6, 2, 4, 4) and len(clip.targets) == 6
    assert np.allclose(np.diff(clip.timestamps_s), 0.5)
    frame, targets = collate([clip, ds.load_clip(0, 0)], 2)
    assert frame.images.shape == (2, 2, 3, *HW) and frame.ego_pose.dtype == torch.float64 and len(targets) == 2


def test_image_cache_stays_bounded(sample_dir):
    one_frame = 2 * 3 * HW[0] * HW[1] + 2 * 16 * 4
    ds = ClipDataset(sample_dir, ["car"], HW, clip_length=4, cache_bytes=6 * one_frame)
    for k, s in ds.clips:
        ds.load_clip(k, s)
        assert ds._images.size <= 6 * one_frame


def test_resized_projection_matches_the_original_pixels(sample_dir):
    from edge_omen.sequence.reader import SequenceReader

    kf = next(SequenceReader(sample_dir / "seq0.mcap").keyframes())
    ds = ClipDataset(sample_dir, ["car"], (48, 80), clip_length=4)  # half the sample's 96 x 160
    l2i = ds.load_clip(0, 0).lidar2img[0, 0]
    point = np.array([12.0, 3.0, 0.8, 1.0])
    uv_orig, _ = kf.cameras["CAM_FRONT"].project(point[None, :3])
    p = l2i @ point
    # pixel centres: (u + 0.5) scales with the image
    assert np.allclose((p[:2] / p[2] + 0.5) * 2, uv_orig[0] + 0.5, atol=1e-4)


def test_sampler_is_deterministic_streams_sequences_and_shards():
    clips = [(s, k) for s in range(5) for k in (0, 4, 8)]
    a = ClipSampler(clips, batch_size=2, seed=3).batches(0)
    assert a == ClipSampler(clips, batch_size=2, seed=3).batches(0)
    assert a != ClipSampler(clips, batch_size=2, seed=3).batches(1)
    for stream in zip(*a):  # each stream walks its sequences in time order
        for (s1, k1), (s2, k2) in zip(stream, stream[1:]):
            assert s1 != s2 or k2 > k1
    r0 = ClipSampler(clips, batch_size=1, seed=3, rank=0, world_size=2).batches(0)
    r1 = ClipSampler(clips, batch_size=1, seed=3, rank=1, world_size=2).batches(0)
    assert len(r0) == len(r1) and not set(sum(r0, [])) & set(sum(r1, []))
    one = ClipSampler([(0, 0), (0, 4), (0, 8)], batch_size=2).batches(0)  # fewer sequences than slots
    assert len(one) == 1 and len(one[0]) == 2


def test_invisible_labels_are_matched_with_weight_zero(sample_dir):
    hidden = Box3D(9, "car", (-20.0, 8.0, 0.8), (4.5, 1.9, 1.6), 0.0, visibility=0.0)
    ds = ClipDataset(sample_dir, ["car"], HW, clip_length=4,
                     label_source=lambda p, m: ExtraLabels({1_700_000_000_000_000_000: [hidden]}))
    t = ds.targets(0, 0)
    assert t.weights.tolist() == [1.0, 1.0, 0.0]
