"""The gate a new model must pass before it may drive: held-out validation, old and new classes.

On the validation sets delivered with packs (never trained on): the old classes' mAP_f may drop by at
most `gate_max_fpp` points against the active model (the paper's forgetting, FPP, measured on the
vehicle), every new class must reach `gate_min_new_map_f`, and the weights must be finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..config import DaemonConfig
from ..model.checkpoint import load_checkpoint
from ..sequence.reader import SequenceReader


@dataclass
class GateResult:
    passed: bool
    reasons: list[str] = field(default_factory=list)  # why it failed (empty when it passed)
    old: dict[str, dict[str, float]] = field(default_factory=dict)  # class -> {"before", "after"} mAP_f
    new: dict[str, float] = field(default_factory=dict)  # class -> mAP_f
    fpp: float = 0.0  # mean drop of the old classes, in points

    def to_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "reasons": self.reasons, "old": self.old, "new": self.new, "fpp": self.fpp}


def validation_sets(paths: list[Path], classes: tuple[str, ...]) -> dict[str, list[Path]]:
    """class -> the validation sequences annotated for it."""
    out: dict[str, list[Path]] = {c: [] for c in classes}
    for p in paths:
        for c in SequenceReader(p).meta.annotated_classes:
            if c in out:
                out[c].append(p)
    return out


def _map_f(model: Any, paths: list[Path], cls: str) -> float:
    from ..train.evaluation import evaluate_model

    if not paths:
        return math.nan
    return float(evaluate_model(model, paths, classes=[cls]).summary()[cls]["mAP_f"])


def gate(active: Path, staged: Path, validation: list[Path], cfg: DaemonConfig) -> GateResult:
    old_model, old_meta, _ = load_checkpoint(active)
    new_model, new_meta, _ = load_checkpoint(staged)
    old_classes = tuple(old_meta.classes)
    new_classes = tuple(c for c in new_meta.classes if c not in old_classes)
    res = GateResult(passed=True)
    if tuple(new_meta.classes[: len(old_classes)]) != old_classes:
        res.passed = False
        res.reasons.append(f"the new model's classes {new_meta.classes} do not extend {list(old_classes)}")
        return res
    if not all(torch.isfinite(p).all() for p in new_model.state_dict().values() if p.is_floating_point()):
        res.passed = False
        res.reasons.append("the new model has non-finite weights")
        return res
    sets = validation_sets(validation, tuple(new_meta.classes))
    drops = []
    for c in old_classes:
        if not sets[c]:
            res.reasons.append(f"no validation sequences for old class {c}: forgetting not measured")
            res.passed = False
            continue
        before, after = _map_f(old_model, sets[c], c), _map_f(new_model, sets[c], c)
        res.old[c] = {"before": before, "after": after}
        drops.append((before - after) * 100.0)
    res.fpp = sum(drops) / len(drops) if drops else 0.0
    if drops and res.fpp > cfg.gate_max_fpp:
        res.passed = False
        res.reasons.append(f"old classes lost {res.fpp:.1f} points of mAP_f (allowed {cfg.gate_max_fpp:g})")
    for c in new_classes:
        if not sets[c]:
            res.reasons.append(f"no validation sequences for new class {c}")
            res.passed = False
            continue
        res.new[c] = _map_f(new_model, sets[c], c)
        if not res.new[c] >= cfg.gate_min_new_map_f:  # NaN fails too
            res.passed = False
            res.reasons.append(f"new class {c} reaches mAP_f {res.new[c]:.3f} (needs {cfg.gate_min_new_map_f:g})")
    return res
