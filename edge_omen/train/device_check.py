"""The same model on two devices, compared: gradients of a training step and predictions of a sequence.

What bench/gpu_check.py measures on a GPU, and what tests/train/test_device.py holds the fake device of
tests/fake_gpu.py to. Both models must start equal (a copy moved to the other device).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..model.inference import predict_sequence
from ..model.losses import LossNorm
from ..model.sparse_drive import SparseDrive
from .data import ClipDataset, collate
from .loop import forward_backward, row_noise


def keyframe_grads(model: SparseDrive, dataset: ClipDataset, stage: int, clips: int = 2) -> dict[str, torch.Tensor]:
    """Gradients of two consecutive keyframes of the first `clips` clips, the second with the bank
    carried (forced pairs, history), as stage `stage` (1 or 2) takes them, on the model's device."""
    device = model.device
    batch = [dataset.load_clip(*c) for c in dataset.clips[:clips]]
    states: list = [None]
    model.train()
    model.zero_grad(set_to_none=True)
    dn_groups = 2 if stage == 1 else 0
    for f in range(2):
        frame, targets = collate(batch, f, device)
        forward_backward(model, frame, targets, [list(range(len(batch)))], states, LossNorm.of(targets, dn_groups),
                         with_motion=stage >= 2, dn_groups=dn_groups, dense=stage == 1 and model.dense is not None,
                         noise=row_noise(0, (stage, f), 0, len(batch)) if dn_groups else None)
    return {n: p.grad for n, p in model.named_parameters() if p.grad is not None}


def make_detect(model: SparseDrive) -> SparseDrive:
    """An untrained model detects nothing; these logits make it detect and track, so prediction_parity
    has detections to compare."""
    with torch.no_grad():
        model.layers[-1].refine.cls[-1].bias.fill_(3.0)
    return model


def grad_parity(want: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> dict[str, Any]:
    """`got` (any device) against `want` (the CPU's): the largest difference, alone and as a fraction
    of the largest gradient."""
    diff = max((float((got[n].cpu() - want[n]).abs().max()) for n in want if n in got), default=0.0)
    largest = max((float(g.abs().max()) for g in want.values()), default=0.0)
    return {"parameters": len(got), "same_parameters": sorted(want) == sorted(got),
            "devices": sorted({str(g.device) for g in got.values()}), "max_abs_diff": diff,
            "max_abs_grad": largest, "relative": diff / largest if largest else 0.0}


def prediction_parity(want_model: SparseDrive, got_model: SparseDrive, sequence: Path) -> dict[str, Any]:
    """Every keyframe's detections of `sequence` from both models: counts, track ids, largest score and
    mode differences."""
    want = [p for _, preds in predict_sequence(want_model, sequence) for p in preds]
    got = [p for _, preds in predict_sequence(got_model, sequence) for p in preds]
    pairs = list(zip(want, got))
    return {"want": len(want), "got": len(got),
            "same_tracks": [(p.label, p.track_id) for p in want] == [(p.label, p.track_id) for p in got],
            "max_score_diff": max((abs(a.score - b.score) for a, b in pairs), default=0.0),
            "max_mode_diff": max((float(abs(a.modes - b.modes).max()) for a, b in pairs if a.modes.size), default=0.0)}
