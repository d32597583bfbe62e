"""Query denoising [Sparse4Dv3, after DN-DETR]: noisy copies of the labels as extra queries, stage 1 only.

Each of G groups holds, per label, one *positive* query (the label's box plus noise within +-scale per
dimension) that must reconstruct that label, and one *negative* query (noise between 1x and 2x scale) that
must be called background. The queries run through the decoder beside the N normal ones; an attention
mask keeps the normal queries from seeing them and the groups from seeing each other. They skip the
Hungarian matching (their targets are known), the instance bank and the motion head. Only annotated
labels with weight > 0 are used, never pseudo-labels (method.md section 4). This is what makes a
detector of this family learn in minutes rather than hours on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from .box import BOX_DIM
from .losses import MAX_DN_LABELS, Targets

NOISE_SCALE = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0)  # per box dimension [Sparse4Dv3]


@dataclass
class Denoising:
    anchors: torch.Tensor  # (B, Q, 11) noisy label boxes, Q = groups x 2 x M_max (positives, then negatives)
    target: torch.Tensor  # (B, Q) int64: label index a query reconstructs, -1: background (negative)
    valid: torch.Tensor  # (B, Q) bool: False for padding (elements with fewer labels)
    groups: int

    @property
    def num_queries(self) -> int:
        return self.anchors.shape[1]

    def attention_mask(self, num_normal: int) -> torch.Tensor:
        """(N + Q, N + Q) bool, True = may not attend: normal queries never see denoising ones; a denoising
        group sees the normal queries and itself only."""
        q, n = self.num_queries, num_normal
        size = q // self.groups
        group = torch.arange(q, device=self.anchors.device) // size  # (Q,)
        mask = torch.zeros(n + q, n + q, dtype=torch.bool, device=self.anchors.device)
        mask[:n, n:] = True
        mask[n:, n:] = group[:, None] != group[None, :]
        return mask


def usable_labels(t: Targets, max_labels: int = MAX_DN_LABELS) -> torch.Tensor:
    """Indices of the labels denoising may use: annotated, weight > 0, at most max_labels."""
    ok = t.weights > 0
    if t.from_annotation is not None:
        ok = ok & t.from_annotation
    return torch.nonzero(ok).flatten()[:max_labels]


def make_denoising(targets: list[Targets], groups: int, max_labels: int = MAX_DN_LABELS,
                   generator: torch.Generator | Sequence[torch.Generator] | None = None,
                   pad_to: int = 0) -> Denoising | None:
    """Denoising queries for a batch, or None when no element has a usable label.

    `generator`: one for the whole batch, or one per element (then an element's noise does not depend on
    which micro-batch or rank it lands in). `pad_to`: pad every element to at least this many labels, the
    whole batch's maximum, so a micro-batch lays out (and attends over) the same queries the batch would.
    """
    picks = [usable_labels(t, max_labels) for t in targets]
    m = max((len(p) for p in picks), default=0)
    if groups < 1 or m == 0:
        return None
    m = max(m, pad_to)
    b, dev = len(targets), targets[0].boxes.device
    scale = torch.tensor(NOISE_SCALE, device=dev)
    q = groups * 2 * m
    anchors = torch.zeros(b, q, BOX_DIM, device=dev)
    target = torch.full((b, q), -1, dtype=torch.long, device=dev)
    valid = torch.zeros(b, q, dtype=torch.bool, device=dev)
    for i, (t, idx) in enumerate(zip(targets, picks)):
        k = len(idx)
        if k == 0:
            continue
        gen = generator if generator is None or isinstance(generator, torch.Generator) else generator[i]
        gt = t.boxes[idx]  # (k, 11)
        for g in range(groups):
            base = g * 2 * m
            # drawn on the CPU generators, then moved: the same noise on every device
            u = torch.rand(k, BOX_DIM, generator=gen).to(dev) * 2 - 1  # (k, 11) in [-1, 1]
            pos = gt + u * scale
            r = torch.rand(k, BOX_DIM, generator=gen).to(dev) + 1  # [1, 2]
            sign = torch.where(torch.rand(k, BOX_DIM, generator=gen).to(dev) > 0.5, 1.0, -1.0)
            neg = gt + r * sign * scale
            anchors[i, base:base + k] = pos
            anchors[i, base + m:base + m + k] = neg
            target[i, base:base + k] = idx
            valid[i, base:base + k] = True
            valid[i, base + m:base + m + k] = True
    return Denoising(anchors, target, valid, groups)
