"""Hungarian assignment of predictions to labels, per frame and batch element [Sparse4D's SparseBox3DTarget].

cost = 2 x focal classification cost + 0.25 x weighted L1 box cost, with box weights
[2, 2, 2, .5, .5, .5, 0, 0, 0, 0, 0] over x, y, z, log w, log l, log h, sin, cos, vx, vy, vz (yaw and
velocity do not steer the assignment). The cost matrix is built with tensor ops in one go; only the
assignment itself (scipy's linear_sum_assignment) runs per batch element. Labels of weight 0 take part
like any other: they claim a prediction, which then gets no loss (losses.py).
"""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment

COST_CLS = 2.0
COST_BOX = 0.25
COST_BOX_DIMS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0


def focal_cost(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """logits (N, C), labels (M,) -> (N, M): focal loss of calling prediction n label m's class, minus not."""
    p = logits.sigmoid()[:, labels]  # (N, M)
    eps = 1e-8
    pos = FOCAL_ALPHA * (1 - p).pow(FOCAL_GAMMA) * -(p + eps).log()
    neg = (1 - FOCAL_ALPHA) * p.pow(FOCAL_GAMMA) * -(1 - p + eps).log()
    return pos - neg


def cost_matrix(logits: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor, gt_boxes: torch.Tensor
                ) -> torch.Tensor:
    """(N, C), (N, 11), (M,), (M, 11) -> (N, M) assignment cost."""
    w = boxes.new_tensor(COST_BOX_DIMS)
    box_cost = torch.cdist(boxes * w, gt_boxes * w, p=1)  # (N, M)
    cost = COST_CLS * focal_cost(logits, labels) + COST_BOX * box_cost
    return torch.nan_to_num(cost, nan=1e6, posinf=1e6, neginf=-1e6)


FORCED = -1e6  # cost of a forced pair: the assignment always takes it


@torch.no_grad()
def hungarian(logits: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor, gt_boxes: torch.Tensor,
              forced: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One batch element -> (prediction indices, label indices), both (min(N, M),) int64.

    forced: (prediction idx, label idx) pairs that must be assigned (disjoint), e.g. carried instances
    and the tracks they were matched to in the previous frame."""
    dev = logits.device
    if len(labels) == 0:
        empty = torch.empty(0, dtype=torch.long, device=dev)
        return empty, empty
    cost = cost_matrix(logits.float(), boxes.float(), labels, gt_boxes.float()).cpu()  # scipy solves on the host
    if forced is not None and len(forced[0]):
        cost[forced[0].cpu(), forced[1].cpu()] = FORCED
    return _solve(cost, dev)


def _solve(cost: torch.Tensor, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The assignment of a host cost matrix -> (rows, columns) on `device`."""
    rows, cols = linear_sum_assignment(cost.numpy())
    return torch.as_tensor(rows, dtype=torch.long, device=device), torch.as_tensor(cols, dtype=torch.long, device=device)


@torch.no_grad()
def one_to_many(logits: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor, gt_boxes: torch.Tensor, k: int,
                forced: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to k predictions per label, each prediction to at most one label: the Hungarian assignment
    against the labels repeated k times (H-DETR's one-to-many branch; DETA trains this way and keeps NMS
    at inference). Forced pairs take the first copies of their label. -> (pred idx, label idx)."""
    m = len(labels)
    if m == 0 or k <= 1:
        return hungarian(logits, boxes, labels, gt_boxes, forced)
    cost = cost_matrix(logits.float(), boxes.float(), labels, gt_boxes.float()).repeat(1, k).cpu()  # (N, k*M)
    if forced is not None and len(forced[0]):
        copy = torch.zeros(m, dtype=torch.long)
        for slot, label in zip(forced[0].tolist(), forced[1].tolist()):
            if copy[label] < k:
                cost[slot, copy[label] * m + label] = FORCED
                copy[label] += 1
    rows, cols = _solve(cost, logits.device)
    return rows, cols % m


def match_batch(logits: torch.Tensor, boxes: torch.Tensor, labels: list[torch.Tensor],
                gt_boxes: list[torch.Tensor], forced: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
                k: int = 1) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(B, N, C), (B, N, 11) and per-element labels/boxes -> per element (pred idx, gt idx); k > 1: one-to-many."""
    return [one_to_many(logits[b].detach(), boxes[b].detach(), labels[b], gt_boxes[b], k, forced[b] if forced else None)
            for b in range(len(labels))]


# --- track-consistent assignment (training) ------------------------------------------------------------
# A carried instance that was matched to a label track in the previous frame is assigned to the same track
# again when that track is still labelled [MOTR's track queries]. Without this the Hungarian assignment is
# free to hand the object to a fresh query and push its carried instance to background, and the model
# learns to re-detect every object from scratch each frame: track ids (and the motion head's history, which
# rides with the carried slots) change at every keyframe.


def track_keys(track_id: torch.Tensor, from_annotation: torch.Tensor | None) -> torch.Tensor:
    """Label track ids made unique across label sources: annotations 2k, label sets 2k + 1."""
    src = torch.zeros_like(track_id) if from_annotation is None else (~from_annotation).long()
    return track_id * 2 + src


def forced_pairs(carried_tracks: torch.Tensor, carried_valid: torch.Tensor, keys: list[torch.Tensor]
                 ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """carried_tracks (B, N_t): the previous frame's matched track key of each carried slot (-1: none);
    keys: per element (M,) track keys of this frame's labels -> per element (slot idx, label idx)."""
    out = []
    for b, k in enumerate(keys):
        tracks = carried_tracks[b] if bool(carried_valid[b]) else torch.full_like(carried_tracks[b], -1)
        hit = (tracks[:, None] == k[None, :]) & (tracks[:, None] >= 0)  # (N_t, M)
        slot, label = torch.nonzero(hit, as_tuple=True)
        out.append((slot, label))
    return out


def matched_keys(matches: list[tuple[torch.Tensor, torch.Tensor]], keys: list[torch.Tensor], n: int) -> torch.Tensor:
    """Per element, the track key each of the N slots was matched to (-1: none) -> (B, N)."""
    out = torch.full((len(matches), n), -1, dtype=torch.long, device=keys[0].device if keys else None)
    for b, (p, g) in enumerate(matches):
        out[b, p] = keys[b][g]
    return out
