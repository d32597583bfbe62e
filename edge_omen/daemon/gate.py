"""The gate a new model must pass before it may drive: held-out validation, old and new classes.

On the validation sets delivered with packs (never trained on): the old classes' mAP_f may drop by at
most `gate_max_fpp` points against the active model (the paper's forgetting, FPP, measured on the
vehicle), every new class must reach `gate_min_new_map_f`, and the weights must be finite.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from ..config import DaemonConfig
from ..model.checkpoint import load_checkpoint
from ..sequence.reader import SequenceReader
from ..train.evaluation import Predictions, predict_sequences


@dataclass
class GateResult:
    passed: bool
    reasons: list[str] = field(default_factory=list)  # why it failed (empty when it passed)
    old: dict[str, dict[str, float]] = field(default_factory=dict)  # class -> {"before", "after"} mAP_f
    new: dict[str, float] = field(default_factory=dict)  # class -> mAP_f
    fpp: float = 0.0  # mean drop of the old classes, in points
    keyframes: int = 0  # predicted, both models together
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def validation_sets(paths: list[Path], classes: tuple[str, ...]) -> dict[str, list[Path]]:
    """class -> the validation sequences annotated for it."""
    out: dict[str, list[Path]] = {c: [] for c in classes}
    for p in paths:
        for c in SequenceReader(p).meta.annotated_classes:
            if c in out:
                out[c].append(p)
    return out


def _map_f(paths: list[Path], predictions: Predictions, cls: str) -> float:
    from ..metrics.evaluate import evaluate_sequences

    if not paths:
        return math.nan
    return float(evaluate_sequences(paths, predictions, classes=[cls]).summary()[cls]["mAP_f"])


def _union(groups: list[list[Path]]) -> list[Path]:
    return list(dict.fromkeys(p for g in groups for p in g))


def gate(active: Path, staged: Path, validation: list[Path], cfg: DaemonConfig,
         progress: Callable[[float], None] | None = None, device: torch.device | None = None) -> GateResult:
    """Each model predicts each validation sequence once; every class is scored on its own set from
    those predictions. `progress(fraction)` after each keyframe (it may raise to stop: a gate is cheap
    next to the step, so a stopped one starts over)."""
    t0 = time.perf_counter()
    old_model, old_meta, _ = load_checkpoint(active)
    new_model, new_meta, _ = load_checkpoint(staged)
    old_model.to(device)
    new_model.to(device)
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
    old_paths = _union([sets[c] for c in old_classes])
    all_paths = _union([old_paths] + [sets[c] for c in new_classes])
    counts = {p: SequenceReader(p).keyframe_count() for p in all_paths}
    done, total = 0, max(1, sum(counts[p] for p in old_paths) + sum(counts.values()))

    def tick() -> None:
        nonlocal done
        done += 1
        if progress:
            progress(min(done / total, 1.0))

    before = predict_sequences(old_model, old_paths, on_keyframe=tick)
    after = predict_sequences(new_model, all_paths, on_keyframe=tick)
    drops = []
    for c in old_classes:
        if not sets[c]:
            res.reasons.append(f"no validation sequences for old class {c}: forgetting not measured")
            res.passed = False
            continue
        res.old[c] = {"before": _map_f(sets[c], before, c), "after": _map_f(sets[c], after, c)}
        drops.append((res.old[c]["before"] - res.old[c]["after"]) * 100.0)
    res.fpp = sum(drops) / len(drops) if drops else 0.0
    if drops and res.fpp > cfg.gate_max_fpp:
        res.passed = False
        res.reasons.append(f"old classes lost {res.fpp:.1f} points of mAP_f (allowed {cfg.gate_max_fpp:g})")
    for c in new_classes:
        if not sets[c]:
            res.reasons.append(f"no validation sequences for new class {c}")
            res.passed = False
            continue
        res.new[c] = _map_f(sets[c], after, c)
        if not res.new[c] >= cfg.gate_min_new_map_f:  # NaN fails too
            res.passed = False
            res.reasons.append(f"new class {c} reaches mAP_f {res.new[c]:.3f} (needs {cfg.gate_min_new_map_f:g})")
    res.keyframes, res.seconds = done, time.perf_counter() - t0
    return res
