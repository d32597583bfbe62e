"""The paper's class-incremental splits: sizes, order, disjointness, determinism; step folders on disk."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from edge_omen.cli import main
from edge_omen.datasets.nuscenes.classes import IMPORTABLE_CLASSES, PAPER_CLASSES
from edge_omen.datasets.nuscenes.images import ImageFit
from edge_omen.datasets.nuscenes.importer import Importer, ImportSpec
from edge_omen.datasets.nuscenes.official import official_splits, scenes_of
from edge_omen.datasets.nuscenes.splits import SceneInfo, group_split, make_split, per_class_split
from edge_omen.errors import UsageError
from edge_omen.sequence.reader import SequenceReader, read_keyframes
from nuscenes_helpers import VERSION

# How many of the 700 training scenes hold each class (made up, with a rare one under 300).
HOLDING = {"car": 700, "pedestrian": 640, "truck": 560, "trailer": 180, "motorcycle": 320, "bicycle": 350, "bus": 290}


def _trainval() -> list[SceneInfo]:
    train, val = scenes_of("train"), scenes_of("val")
    out = []
    for i, name in enumerate(train):
        boxes = {c: 5 for c, n in HOLDING.items() if i < n}
        out.append(SceneInfo(name, Path(f"{name}.mcap"), boxes, ("train",), "v1.0-trainval", PAPER_CLASSES))
    out += [SceneInfo(n, Path(f"{n}.mcap"), {"car": 1}, ("val",), "v1.0-trainval", PAPER_CLASSES) for n in val]
    return out


def test_official_splits_copy() -> None:
    s = official_splits()
    assert {k: len(v) for k, v in s.items()} == {"train": 700, "val": 150, "test": 150, "mini_train": 8,
                                                 "mini_val": 2, "train_detect": 350, "train_track": 350}
    assert not set(s["train"]) & set(s["val"]) and "scene-0061" in s["mini_train"]


def test_per_class_split() -> None:
    split = make_split(_trainval(), "per-class", seed=0)
    assert split.source_split == "train" and len(split.validation) == 150
    assert [st.classes for st in split.steps] == [(c,) for c in PAPER_CLASSES]  # car first, bus last
    sizes = {st.name: len(st.scenes) for st in split.steps}
    assert sizes == {"car": 300, "pedestrian": 300, "truck": 300, "trailer": 180, "motorcycle": 300, "bicycle": 300,
                     "bus": 290}
    holding = {s.name: s.boxes for s in _trainval()}
    for st in split.steps:
        assert all(holding[n].get(st.name) for n in st.scenes)  # only scenes that contain the class
        assert not set(st.scenes) & set(split.validation)
    again = make_split(_trainval(), "per-class", seed=0)
    other = make_split(_trainval(), "per-class", seed=1)
    assert again == split and other.steps[0].scenes != split.steps[0].scenes
    # a step's sample does not depend on the other steps: drop bus from every scene, car is unchanged
    no_bus = [SceneInfo(s.name, s.path, {c: n for c, n in s.boxes.items() if c != "bus"}, s.splits, s.version,
                        s.annotated_classes) for s in _trainval()]
    assert make_split(no_bus, "per-class", 0).steps[0] == split.steps[0]
    assert len(make_split(no_bus, "per-class", 0).steps[-1].scenes) == 0


def test_group_split() -> None:
    split = make_split(_trainval(), "group", seed=3)
    assert [(st.name, st.classes, len(st.scenes)) for st in split.steps] == [
        ("vehicle", ("car", "truck", "bus", "trailer"), 234), ("pedestrian", ("pedestrian",), 233),
        ("two-wheeler", ("bicycle", "motorcycle"), 233)]
    union = [n for st in split.steps for n in st.scenes]
    assert len(set(union)) == 700 and set(union) == set(scenes_of("train"))
    assert make_split(_trainval(), "group", seed=3) == split
    mini = [SceneInfo(n, Path(n), {}, ("mini_train",), "v1.0-mini", PAPER_CLASSES) for n in scenes_of("mini_train")]
    assert [len(st.scenes) for st in group_split(mini, 0)] == [3, 3, 2]  # the same proportions
    assert [len(st.scenes) for st in per_class_split(mini, 0)] == [0] * 7


def test_split_refuses_what_it_cannot_place() -> None:
    sim = [SceneInfo("sim-1", Path("a"), {"car": 3}, (), None, PAPER_CLASSES)]
    with pytest.raises(UsageError, match="--from-split"):
        make_split(sim, "per-class", 0)
    assert make_split(sim, "per-class", 0, from_split="all").steps[0].scenes == ("sim-1",)
    with pytest.raises(UsageError, match="none of the 1 sequences is in the val split"):
        make_split(sim, "group", 0, from_split="val")
    with pytest.raises(UsageError, match="given twice"):
        make_split(sim + sim, "group", 0, from_split="all")
    with pytest.raises(UsageError, match="no training sequence labels pedestrian, truck, trailer, motorcycle, bicycle "):
        make_split([SceneInfo("s", Path("s"), {"car": 3}, (), None, ("car", "bus"))], "per-class", 0, from_split="all")


def test_step_folders_hold_only_their_classes(exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                              ) -> None:
    seqs = tmp_path / "seqs"
    list(Importer(ImportSpec(exported, VERSION, seqs, classes=IMPORTABLE_CLASSES, image_fit=ImageFit.parse("native"))).run())
    out = tmp_path / "split"
    argv = ["splits", "nuscenes", "--sequences", str(seqs), "--setting", "per-class", "--from-split", "all",
            "--out", str(out), "--json"]
    assert main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    manifest = json.loads((out / "splits.json").read_text())
    assert [s["classes"] for s in manifest["steps"]] == [[c] for c in PAPER_CLASSES]
    assert r["written"] == sum(len(s["scenes"]) for s in manifest["steps"]) > 0
    car = manifest["steps"][0]
    assert car["dir"] == "step-0-car" and len(car["scenes"]) == 3
    for f in sorted((out / "step-0-car").glob("*.mcap")):
        meta = SequenceReader(f).meta
        assert meta.annotated_classes == ("car",) and meta.extra["relabelled_from"] == f.name
        src = read_keyframes(seqs / f.name, with_gt=False)
        for a, b in zip(read_keyframes(f, with_gt=False), src):
            assert a.images == b.images and a.ego_pose == b.ego_pose
            assert list(a.boxes) == [x for x in b.boxes if x.label == "car"]
    assert main(argv) == 0  # again: every step sequence is there already
    assert json.loads(capsys.readouterr().out)["written"] == 0
