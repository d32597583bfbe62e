"""Forgetting: the accuracy matrix (mAP_f of every class after every incremental step) and FPP.

FPP (forgetting percentage points) = mAP_f(C^0) after the base step - mAP_f(C^0) after the last step, in
percentage points, where mAP_f(C^0) is the mean over the base classes C^0. Lower is better; negative
means the first classes improved. Cells of classes not learned yet at a step are nan ("not learned").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import BadInput
from .forecast import nanmean


@dataclass
class AccuracyMatrix:
    classes: list[str]  # rows, in the order they were learned
    steps: list[str]  # columns
    values: np.ndarray  # (classes, steps) mAP_f in [0, 1]; nan = not learned yet / no GT

    @classmethod
    def from_steps(cls, per_step: Sequence[Mapping[str, float]], step_names: Sequence[str] | None = None,
                   learned: Sequence[Iterable[str]] | None = None) -> AccuracyMatrix:
        """per_step[i]: {class: mAP_f} after step i. learned[i]: the classes learned by step i (cells of
        other classes become nan). Class order: first appearance."""
        if not per_step:
            raise BadInput("an accuracy matrix needs at least one step")
        names = list(step_names) if step_names is not None else [f"step {i}" for i in range(len(per_step))]
        if len(names) != len(per_step):
            raise BadInput(f"{len(names)} step names for {len(per_step)} steps")
        classes: list[str] = []
        for i, step in enumerate(per_step):
            allowed = None if learned is None else set(learned[i])
            for c in step:
                if c not in classes and (allowed is None or c in allowed):
                    classes.append(c)
        values = np.full((len(classes), len(per_step)), np.nan)
        for j, step in enumerate(per_step):
            allowed = None if learned is None else set(learned[j])
            for i, c in enumerate(classes):
                v = step.get(c)
                if v is not None and (allowed is None or c in allowed):
                    values[i, j] = float(v)
        return cls(classes, names, values)

    def fpp(self, base_classes: Iterable[str]) -> float:
        """Forgetting in percentage points on the base classes (first minus last step)."""
        base = list(base_classes)
        missing = [c for c in base if c not in self.classes]
        if missing:
            raise BadInput(f"base class {missing[0]!r} is not in the accuracy matrix ({', '.join(self.classes)})")
        rows = [self.classes.index(c) for c in base]
        first = nanmean(self.values[rows, 0])
        last = nanmean(self.values[rows, -1])
        return 100.0 * (first - last)

    def to_dict(self) -> dict[str, Any]:
        return {"classes": self.classes, "steps": self.steps,
                "mAP_f": [[None if math.isnan(v) else float(v) for v in row] for row in self.values]}
