"""Precomputed masks: the .npz layout round-trips, ground truth converts, bad files are clear errors."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from edge_omen.continual.masks import PrecomputedMasks, find_masks, ground_truth_masks, masks_directory, write_masks
from edge_omen.errors import BadInput, InputMissing
from edge_omen.sequence.reader import SequenceReader
from edge_omen.store.store import file_sha256

from continual_geometry import H, W, rect_mask


class _Kf:
    def __init__(self, t: int) -> None:
        self.timestamp_ns, self.index = t, 0


def test_round_trip_and_overlap(tmp_path):
    a, b = rect_mask("car", 10, 10, 30, 30, 0.9), rect_mask("pedestrian", 20, 20, 40, 40, 0.5)
    path = tmp_path / "m.npz"
    write_masks(path, "seq", ["car", "pedestrian"], ["CAM_FRONT", "CAM_BACK"],
                [(100, {"CAM_FRONT": [b, a]}), (200, {"CAM_BACK": [a]})], (H, W))
    pm = PrecomputedMasks(path)
    first = pm(_Kf(100))
    assert [m.label for m in first["CAM_FRONT"]] == ["car", "pedestrian"] and first["CAM_BACK"] == []
    assert np.array_equal(first["CAM_FRONT"][0].mask, a.mask)  # the better one keeps the overlap
    assert first["CAM_FRONT"][1].mask.sum() == b.mask.sum() - (a.mask & b.mask).sum()
    assert first["CAM_FRONT"][0].score == pytest.approx(0.9) and first["CAM_FRONT"][0].origin == (10, 10)
    assert np.array_equal(pm(_Kf(200))["CAM_BACK"][0].mask, a.mask)
    with pytest.raises(BadInput, match="no masks for keyframe"):
        pm(_Kf(300))
    with pytest.raises(BadInput, match="not among"):
        write_masks(tmp_path / "x.npz", "seq", ["car"], ["CAM_FRONT"], [(1, {"CAM_FRONT": [b]})], (H, W))


def test_ground_truth_masks_hold_every_object_of_the_classes(new_sequences, tmp_path):
    seq = new_sequences[0]
    out = ground_truth_masks(seq, ["car", "pedestrian"], tmp_path / "gt.npz")
    pm = PrecomputedMasks(out)
    kf = next(SequenceReader(seq).keyframes(with_images=False))
    got = pm(kf)
    labels = {b.track_id: b.label for b in kf.gt_boxes}
    for cam in kf.cameras:
        ids = kf.mask(cam)
        want = sorted(labels[int(t)] for t in np.unique(ids) if t and labels.get(int(t)) in ("car", "pedestrian"))
        assert sorted(m.label for m in got[cam]) == want
        assert sum(m.area for m in got[cam]) == sum(int((ids == t).sum()) for t in np.unique(ids)
                                                     if t and labels.get(int(t)) in ("car", "pedestrian"))


def test_lookup_by_id_or_sha256(new_sequences, tmp_path):
    seq = new_sequences[0]
    sid = SequenceReader(seq).meta.sequence_id
    folder = tmp_path / "masks"
    folder.mkdir()
    ground_truth_masks(seq, ["car"], folder / f"{file_sha256(seq)}.npz")
    found = find_masks(masks_directory(folder), seq, sid, file_sha256)
    assert found.sequence_id == sid and found.classes == ("car",)
    with pytest.raises(BadInput, match="no precomputed masks"):
        find_masks({}, seq, sid, file_sha256)
    with pytest.raises(BadInput, match="holds the masks of"):
        find_masks({"other": found.path}, seq, "other", file_sha256)
    with pytest.raises(InputMissing):
        masks_directory(tmp_path / "nowhere")


def _npz(path: Path, **arrays: np.ndarray) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())
    return path


def test_bad_files_are_one_line_errors(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"\x00" * 40)
    with pytest.raises(BadInput, match="not a readable masks file"):
        PrecomputedMasks(tmp_path / "junk.npz")
    with pytest.raises(BadInput, match="lacks"):
        PrecomputedMasks(_npz(tmp_path / "a.npz", format=np.array("edge_omen.masks")))
    base = dict(format=np.array("edge_omen.masks"), version=np.array(1), sequence_id=np.array("s"),
                classes=np.array(["car"]), cameras=np.array(["CAM_FRONT"]), timestamps_ns=np.array([1]),
                ids=np.zeros((1, 1, 4, 4), np.uint16), instance_class=np.zeros((1, 1, 1), np.int16),
                instance_score=np.zeros((1, 1, 1), np.float32))
    assert PrecomputedMasks(_npz(tmp_path / "ok.npz", **base)).cameras == ("CAM_FRONT",)
    with pytest.raises(BadInput, match="version 2"):
        PrecomputedMasks(_npz(tmp_path / "v.npz", **{**base, "version": np.array(2)}))
    with pytest.raises(BadInput, match="do not fit together"):
        PrecomputedMasks(_npz(tmp_path / "c.npz", **{**base, "instance_class": np.full((1, 1, 1), 5, np.int16)}))
    objects = {**base, "classes": np.array([{"car": 1}], dtype=object)}
    with pytest.raises(BadInput, match="not a readable masks file"):  # pickled objects are refused
        PrecomputedMasks(_npz(tmp_path / "o.npz", **objects))
