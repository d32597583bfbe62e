"""The simulated splits: deterministic for a seed, each step labelled for its classes only, disjoint steps."""

import json
from dataclasses import replace

import pytest

from edge_omen.errors import BadInput, UsageError
from edge_omen.experiments.sizes import size
from edge_omen.experiments.splits import BASE_TRAINING_SEED, make_split, write_split
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sim.fingerprint import world_fingerprint
from edge_omen.sim.generate import MANIFEST
from edge_omen.store.store import file_sha256

SMALL = replace(size("tiny"), sequences=2, keyframes=3, validation=1, steps=2)


def _labels(path):
    """(annotated classes, labelled classes seen, every class present in the ground truth, first image bytes)."""
    r = SequenceReader(path)
    labelled, present, first = set(), set(), None
    for kf in r.keyframes():
        labelled |= {b.label for b in kf.boxes or ()}
        present |= {b.label for b in kf.gt_boxes or ()}
        first = first or kf.images[r.meta.cameras[0]]
    return r.meta.annotated_classes, labelled, present, first


@pytest.fixture(scope="module")
def per_class(tmp_path_factory):
    root = tmp_path_factory.mktemp("split")
    return write_split(make_split("per-class", 3, SMALL), root / "a"), write_split(make_split("per-class", 3, SMALL), root / "b")


def test_the_paper_order_and_seeds():
    s = make_split("per-class", 3, replace(SMALL, steps=6))
    assert [st.classes for st in s.steps] == [("car",), ("pedestrian",), ("truck",), ("trailer",), ("motorcycle",),
                                              ("bicycle",), ("bus",)]
    assert s.steps[0].seed == BASE_TRAINING_SEED  # step 0 is the base model's own data
    assert [st.seed for st in s.steps[1:]] == [13_001, 13_002, 13_003, 13_004, 13_005, 13_006]
    assert s.validation.seed == 13_900 and s.validation.classes == tuple(c for st in s.steps for c in st.classes)
    assert s.learned(2) == ["car", "pedestrian", "truck"]
    g = make_split("group", 0, SMALL)
    assert [(st.name, st.classes) for st in g.steps] == [("vehicle", ("car", "truck", "bus", "trailer")),
                                                        ("pedestrian", ("pedestrian",)),
                                                        ("two-wheeler", ("bicycle", "motorcycle"))]
    assert g.steps[0].seed == 10_000  # the group base is trained by the harness, from its own worlds


def test_the_same_seed_writes_the_same_files(per_class):
    a, b = per_class
    assert [[file_sha256(p) for p in s] for s in a.steps] == [[file_sha256(p) for p in s] for s in b.steps]
    assert [file_sha256(p) for p in a.validation] == [file_sha256(p) for p in b.validation]
    ids = [[SequenceReader(p).meta.sequence_id for p in s] for s in a.steps]
    assert ids == [["sim-1-00000", "sim-1-00001"], ["sim-13001-00000", "sim-13001-00001"],
                   ["sim-13002-00000", "sim-13002-00001"]]


def test_each_step_labels_only_its_class_and_other_classes_drive_by(per_class):
    a, _ = per_class
    seen_unlabelled = set()
    for step, files in zip(("car", "pedestrian", "truck"), a.steps):
        for p in files:
            annotated, labelled, present, _ = _labels(p)
            assert annotated == (step,) and labelled <= {step}
            seen_unlabelled |= present - {step}
    assert {"car", "pedestrian"} <= seen_unlabelled  # visible in other steps' scenes, never labelled there
    for p in a.validation:
        annotated, labelled, present, _ = _labels(p)
        assert annotated == ("car", "pedestrian", "truck") and labelled == present & set(annotated)


def test_the_joint_view_is_the_same_scene_with_every_class_labelled(per_class):
    a, _ = per_class
    for step_files, joint_files in zip(a.steps, a.joint):
        for p, q in zip(step_files, joint_files):
            assert SequenceReader(p).meta.sequence_id == SequenceReader(q).meta.sequence_id
            (_, lab_p, present_p, img_p), (ann_q, lab_q, present_q, img_q) = _labels(p), _labels(q)
            assert img_p == img_q and present_p == present_q
            assert ann_q == ("car", "pedestrian", "truck") and lab_q == present_q & set(ann_q) and lab_p <= lab_q


def test_group_steps_hold_disjoint_sequences(tmp_path):
    g = write_split(make_split("group", 1, replace(SMALL, steps=2)), tmp_path, joint=False)
    ids = [{SequenceReader(p).meta.sequence_id for p in s} for s in g.steps]
    assert all(len(s) == 2 for s in ids) and not (ids[0] & ids[1] or ids[0] & ids[2] or ids[1] & ids[2])
    assert [SequenceReader(s[0]).meta.annotated_classes for s in g.steps] == [
        ("car", "truck", "bus", "trailer"), ("pedestrian",), ("bicycle", "motorcycle")]
    assert g.joint is None


def test_bad_settings_and_another_splits_folder_are_refused(per_class, tmp_path):
    with pytest.raises(UsageError, match="unknown setting 'per-step'"):
        make_split("per-step", 0, SMALL)
    assert len(make_split("group", 0, replace(SMALL, steps=6)).steps) == 3 and \
        len(make_split("per-class", 0, replace(SMALL, steps=9)).steps) == 7
    with pytest.raises(UsageError, match="at least one"):
        make_split("group", 0, replace(SMALL, steps=0))
    with pytest.raises(UsageError, match="non-negative"):
        make_split("group", -1, SMALL)
    write_split(make_split("per-class", 0, replace(SMALL, steps=1, sequences=1)), tmp_path)
    with pytest.raises(BadInput, match="holds the data of another split"):
        write_split(make_split("per-class", 1, replace(SMALL, steps=1, sequences=1)), tmp_path)


def test_a_folder_from_another_world_is_made_again_not_reused(tmp_path):
    split = make_split("per-class", 0, replace(SMALL, steps=1, sequences=1))
    first = write_split(split, tmp_path, joint=False)
    stale = tmp_path / first.validation[0].parent.name / MANIFEST
    kept = first.steps[0][0].parent / MANIFEST
    doc = json.loads(stale.read_text())
    stale.write_text(json.dumps({**doc, "world_fingerprint": "0123456789abcdef"}))
    before = kept.stat().st_mtime_ns
    again = write_split(split, tmp_path, joint=False)
    assert again.validation == first.validation
    assert json.loads(stale.read_text())["world_fingerprint"] == world_fingerprint()  # regenerated
    assert kept.stat().st_mtime_ns == before  # today's folder reused as it was
