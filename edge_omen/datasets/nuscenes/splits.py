"""The paper's class-incremental splits of nuScenes (Sec. IV-A), deterministic for a seed.

- per-class: seven steps, car -> pedestrian -> truck -> trailer -> motorcycle -> bicycle -> bus; step i
  holds up to 300 training scenes that contain class i (all of them if fewer), sampled at random, with
  the labels of every other class removed. Steps sample independently, so a scene can be in several
  steps, each time labelled for that step's class only.
- group: the training scenes cut into disjoint sets of 234 / 233 / 233 (the paper's sizes for 700
  scenes; other counts are cut in the same proportions), labelled for vehicle (car, truck, bus,
  trailer), pedestrian, and two-wheeler (bicycle, motorcycle) in turn.

Training scenes are the official `train` split (`mini_train` for v1.0-mini); the official `val` split is
the evaluation set, with every class. Sampling uses Python's `random.Random` seeded with a string
("<seed>/<class>", "<seed>/group"; seeding from a string is stable across Python versions), one
generator per step, over scene names sorted, so a step's choice does not depend on the other steps.
Which scenes contain a class comes from each sequence's metadata (`x.nuscenes.boxes`, written by the
import), so making a split reads no images; sequences without it (simulated ones) are counted.
"""

from __future__ import annotations

import json
import random
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

from ...errors import BadInput, UsageError
from ...sequence import format as fmt
from ...sequence.reader import SequenceReader
from .classes import PAPER_CLASSES
from .official import TRAIN_SPLIT, VAL_SPLIT

Setting = Literal["per-class", "group"]
SCENES_PER_CLASS = 300
GROUP_SIZES: tuple[int, ...] = (234, 233, 233)
GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("vehicle", ("car", "truck", "bus", "trailer")),
    ("pedestrian", ("pedestrian",)),
    ("two-wheeler", ("bicycle", "motorcycle")),
)
ALL = "all"  # --from-split: every scene given is a training scene


@dataclass(frozen=True)
class SceneInfo:
    """What a split needs of one imported scene."""

    name: str
    path: Path
    boxes: dict[str, int]  # class -> annotated boxes
    splits: tuple[str, ...]  # official splits it is in
    version: str | None
    annotated_classes: tuple[str, ...]


@dataclass(frozen=True)
class Step:
    index: int
    name: str
    classes: tuple[str, ...]
    scenes: tuple[str, ...]


@dataclass(frozen=True)
class IncrementalSplit:
    setting: str
    seed: int
    source_split: str
    steps: tuple[Step, ...]
    validation: tuple[str, ...]  # scenes to evaluate on, every class labelled

    def to_dict(self) -> dict[str, Any]:
        return {"setting": self.setting, "seed": self.seed, "source_split": self.source_split,
                "steps": [dict(asdict(s), dir=step_dir(s)) for s in self.steps], "validation": list(self.validation)}


def step_dir(step: Step) -> str:
    return f"step-{step.index}-{step.name}"


def read_scene_info(path: Path) -> SceneInfo:
    reader = SequenceReader(path)
    meta = reader.meta
    if "nuscenes.boxes" in meta.extra:
        try:
            boxes = {str(k): int(v) for k, v in json.loads(meta.extra["nuscenes.boxes"]).items()}
        except (ValueError, TypeError, AttributeError):
            raise BadInput(f"{path}: malformed x.nuscenes.boxes metadata") from None
    else:
        boxes = {}
        for m in reader.messages({"/annotations"}):
            for b in fmt.decode_boxes(m.data)[1]:
                boxes[b.label] = boxes.get(b.label, 0) + 1
    splits = tuple(s for s in meta.extra.get("nuscenes.splits", "").split(",") if s)
    return SceneInfo(meta.extra.get("nuscenes.scene_name", meta.sequence_id), path, boxes, splits,
                     meta.extra.get("nuscenes.version"), tuple(meta.annotated_classes))


def training_scenes(scenes: Sequence[SceneInfo], from_split: str | None) -> tuple[str, list[SceneInfo], list[SceneInfo]]:
    """-> (split used, training scenes, validation scenes). None: the version's official train split."""
    versions = {s.version for s in scenes}
    version = next(iter(versions)) if len(versions) == 1 else None
    if from_split is None:
        if version not in TRAIN_SPLIT:
            raise UsageError("the sequences are not all from one nuScenes v1.0-trainval or v1.0-mini import",
                             f"name the training scenes' split with --from-split (e.g. train, or {ALL})")
        from_split = TRAIN_SPLIT[version]
    val = VAL_SPLIT.get(version) if version else None
    names = [s.name for s in scenes]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise UsageError(f"scene {dup[0]} is given twice", "give each imported scene once")
    train = [s for s in scenes if from_split == ALL or from_split in s.splits]
    if not train:
        raise UsageError(f"none of the {len(scenes)} sequences is in the {from_split} split",
                         "import that split's scenes, or choose another --from-split")
    validation = [s for s in scenes if val and val in s.splits]
    return from_split, train, validation


def per_class_split(scenes: Sequence[SceneInfo], seed: int, per_class: int = SCENES_PER_CLASS,
                    order: Sequence[str] = PAPER_CLASSES) -> list[Step]:
    steps = []
    for i, c in enumerate(order):
        candidates = sorted(s.name for s in scenes if s.boxes.get(c, 0) > 0 and c in s.annotated_classes)
        chosen = random.Random(f"{seed}/{c}").sample(candidates, min(per_class, len(candidates)))
        steps.append(Step(i, c, (c,), tuple(sorted(chosen))))
    return steps


def _proportional(sizes: Sequence[int], total: int) -> list[int]:
    """`sizes` rescaled to sum to `total` (largest remainders get the rest), unchanged when they already do."""
    want = [s * total / sum(sizes) for s in sizes]
    out = [int(w) for w in want]
    for i in sorted(range(len(sizes)), key=lambda i: (out[i] - want[i], i))[: total - sum(out)]:
        out[i] += 1
    return out


def group_split(scenes: Sequence[SceneInfo], seed: int, sizes: Sequence[int] = GROUP_SIZES,
                groups: Sequence[tuple[str, tuple[str, ...]]] = GROUPS) -> list[Step]:
    if len(sizes) != len(groups):
        raise UsageError(f"{len(sizes)} group sizes for {len(groups)} groups")
    names = sorted(s.name for s in scenes)
    random.Random(f"{seed}/group").shuffle(names)
    counts = _proportional(sizes, len(names))
    steps, start = [], 0
    for i, ((name, classes), n) in enumerate(zip(groups, counts)):
        steps.append(Step(i, name, classes, tuple(sorted(names[start:start + n]))))
        start += n
    return steps


def make_split(scenes: Sequence[SceneInfo], setting: Setting, seed: int, from_split: str | None = None,
               per_class: int = SCENES_PER_CLASS, sizes: Sequence[int] = GROUP_SIZES) -> IncrementalSplit:
    used, train, validation = training_scenes(scenes, from_split)
    if setting == "per-class":
        steps = per_class_split(train, seed, per_class)
    elif setting == "group":
        steps = group_split(train, seed, sizes)
    else:
        raise UsageError(f"unknown setting {setting!r}", "per-class or group")
    labelled = {c for s in train for c in s.annotated_classes}
    missing = [c for st in steps for c in st.classes if c not in labelled]
    if missing:  # an empty step because of a rare class is fine; one because of the import is not
        raise UsageError(f"no training sequence labels {', '.join(missing)}",
                         "import with the paper's seven classes (the default --classes)")
    return IncrementalSplit(setting, seed, used, tuple(steps), tuple(sorted(s.name for s in validation)))
