"""The methods a step can run (method.md §5): OMEN and every baseline, as one declarative table.

| method     | old-class labels on the new data                  | filter | replay in stage 2 (buffer)   | other |
|------------|---------------------------------------------------|--------|------------------------------|-------|
| joint      | the data's own annotations of every class         | -      | all data in both stages      | a fresh model, base learning rates |
| forgetting | none                                              | -      | -                            | |
| lwf        | none (the teacher's detections: weight 0, distilled) | -   | -                            | distillation |
| pl         | proposals, futures = the old model's forecasts    | -      | -                            | |
| pl-future  | proposals, futures = future detections            | -      | -                            | |
| cldetr     | proposals, futures = future detections            | -      | label-distribution           | |
| omen       | proposals, futures = future detections            | yes    | variance (SS)                | |

Ablations change one cell: the filter on or off, the replay strategy, the buffer size, theta.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import UsageError
from .replay import STRATEGIES

PseudoLabels = Literal["none", "forecasts", "detections"]


@dataclass(frozen=True)
class Method:
    name: str
    pseudo_labels: PseudoLabels
    filter: bool
    replay: str | None  # buffer selection strategy (replay used in stage 2); None: no replay
    distill: bool = False
    fresh: bool = False  # a new model trained on everything (joint training)
    about: str = ""


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("joint", "none", False, None, fresh=True, about="all sequences with all their labels at once (upper bound)"),
    Method("forgetting", "none", False, None, about="plain fine-tuning on the new data"),
    Method("lwf", "none", False, None, distill=True, about="distillation on matched positives, no pseudo-labels"),
    Method("pl", "forecasts", False, None, about="pseudo-labels with the old model's forecasts"),
    Method("pl-future", "detections", False, None, about="pseudo-labels with future detections (PL-dagger)"),
    Method("cldetr", "detections", False, "label-distribution", about="PL-dagger + label-distribution replay"),
    Method("omen", "detections", True, "variance", about="PL-dagger + segmenter filter + variance replay"),
)}


def resolve(name: str, filter: bool | None = None, replay: str | None = None) -> Method:
    """The method by name, with the ablation toggles applied (None: the method's own setting)."""
    if name not in METHODS:
        raise UsageError(f"unknown method {name!r}", "one of " + ", ".join(METHODS))
    m = METHODS[name]
    if filter is not None and filter != m.filter:
        if m.pseudo_labels == "none":
            raise UsageError(f"method {name} has no pseudo-labels to filter")
        m = Method(m.name, m.pseudo_labels, filter, m.replay, m.distill, m.fresh, m.about)
    if replay is not None and replay != m.replay:
        if replay not in STRATEGIES:
            raise UsageError(f"unknown replay strategy {replay!r}", "one of " + ", ".join(STRATEGIES))
        if m.fresh:
            raise UsageError("joint training uses all data; it has no replay buffer")
        m = Method(m.name, m.pseudo_labels, m.filter, replay, m.distill, m.fresh, m.about)
    return m
