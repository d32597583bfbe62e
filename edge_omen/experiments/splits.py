"""The class-incremental splits of the simulated world, deterministic from a seed (the paper's Sec. IV-A).

- per-class: car -> pedestrian -> truck -> trailer -> motorcycle -> bicycle -> bus, one class per step;
  step i's sequences are annotated for class i only (the other classes drive by, unlabelled).
- group: vehicle (car, truck, bus, trailer) -> pedestrian -> two-wheeler (bicycle, motorcycle).
- a held-out validation set with every class labelled, which no step trains on.

Every step draws its own worlds (its own simulator seed), so steps hold disjoint sequence sets. Step 0
of the per-class setting stands for the base model's training: its worlds are the base data's seed
(BASE_TRAINING_SEED), used here for the first replay buffer and for joint training (the shipped model was
trained on an older world's seed 1, so for it these are unseen drives; docs/model.md). Joint training needs
every class labelled on every step's sequences, so each step also gets a *joint view*: the same seeds
with every class annotated. The simulator makes sequence i of a seed from (seed, i) alone, so the two
views hold the same scenes and images, and differ only in which annotations they carry.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Literal

from .. import durable
from ..datasets.nuscenes.classes import PAPER_CLASSES
from ..datasets.nuscenes.splits import GROUPS
from ..errors import BadInput, UsageError
from .sizes import Size

Setting = Literal["per-class", "group"]
SETTINGS: tuple[str, ...] = ("per-class", "group")
BASE_TRAINING_SEED = 1  # bench/base_model.py TRAIN_DATA (the shipped model's own folders predate the 1.0 world)
SPLIT_FILE = "split.json"
JOINT_SUFFIX = "-all"
_VALIDATION = 900  # seed offsets within a harness seed: step i -> i, validation -> 900


@dataclass(frozen=True)
class StepData:
    index: int
    name: str
    classes: tuple[str, ...]  # annotated in this step's sequences
    seed: int  # the simulator seed of its worlds
    sequences: int

    @property
    def folder(self) -> str:
        return f"step-{self.index}-{self.name}"


@dataclass(frozen=True)
class Split:
    setting: str
    seed: int
    preset: str
    keyframes: int
    steps: tuple[StepData, ...]  # step 0 (the base) first
    validation: StepData  # every class of the steps labelled

    def learned(self, step: int) -> list[str]:
        """The classes a model knows after `step`, in the order they were learned."""
        return [c for s in self.steps[:step + 1] for c in s.classes]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class SplitFiles:
    steps: list[list[Path]]  # per step, its sequences annotated for its classes only
    joint: list[list[Path]] | None  # per step, the same sequences with every class annotated
    validation: list[Path]


def _seed(seed: int, offset: int) -> int:
    return 10_000 + 1_000 * seed + offset


def make_split(setting: str, seed: int, sz: Size) -> Split:
    """The split of `setting` for harness seed `seed`, cut to `sz.steps` incremental steps (at most 6 per-class,
    2 in the group setting)."""
    if setting not in SETTINGS:
        raise UsageError(f"unknown setting {setting!r}", "one of " + ", ".join(SETTINGS))
    if seed < 0:
        raise UsageError(f"--seed must be a non-negative integer, got {seed}")
    order = [(c, (c,)) for c in PAPER_CLASSES] if setting == "per-class" else list(GROUPS)
    if sz.steps < 1:
        raise UsageError(f"size {sz.name} has {sz.steps} incremental steps; a split needs at least one")
    steps = []
    for i, (name, classes) in enumerate(order[:sz.steps + 1]):  # the group setting has two, whatever the size
        world = BASE_TRAINING_SEED if (i == 0 and setting == "per-class") else _seed(seed, i)
        steps.append(StepData(i, name, tuple(classes), world, sz.sequences))
    every = tuple(c for s in steps for c in s.classes)
    return Split(setting, seed, sz.preset, sz.keyframes, tuple(steps),
                 StepData(-1, "validation", every, _seed(seed, _VALIDATION), sz.validation))


def write_split(split: Split, root: Path, joint: bool = True, jobs: int = 1,
                progress: Callable[[str], None] | None = None) -> SplitFiles:
    """Generate (or find, when already complete) every folder of the split under `root`."""
    root = durable.make_dirs(root)
    marker = root / SPLIT_FILE
    if marker.exists():
        try:
            old = json.loads(marker.read_text())
        except ValueError as e:
            raise BadInput(f"{marker} is not valid JSON: {e}", "delete it; the data is regenerated as needed") from None
        if old != json.loads(json.dumps(split.to_dict())):
            raise BadInput(f"{root} holds the data of another split ({marker})",
                           "use another work directory, or the seed and size that made it")
    durable.atomic_write_json(marker, split.to_dict())
    every = split.validation.classes
    steps = [_dataset(root / s.folder, s, s.classes, split, jobs, progress) for s in split.steps]
    views = [_dataset(root / (s.folder + JOINT_SUFFIX), s, every, split, jobs, progress) for s in split.steps] \
        if joint else None
    validation = _dataset(root / "validation", split.validation, every, split, jobs, progress)
    return SplitFiles(steps, views, validation)


def _dataset(out: Path, step: StepData, classes: tuple[str, ...], split: Split, jobs: int,
             progress: Callable[[str], None] | None) -> list[Path]:
    from ..sim.generate import DatasetSpec, own_dataset, write_dataset
    from ..sim.rig import preset

    spec = DatasetSpec(out, step.sequences, step.seed, preset(split.preset), classes=classes, keyframes=split.keyframes)
    plan = own_dataset(spec, jobs=jobs)  # reused when finished, continued when cut off, else made again
    if progress and plan.todo:
        progress(f"simulating {out.name}: {len(plan.todo)} of {step.sequences} sequences, {split.keyframes} "
                 f"keyframes, labelled {', '.join(classes)}")
    return sorted(Path(s.path) for s in [*plan.kept, *write_dataset(plan, jobs=jobs)])
