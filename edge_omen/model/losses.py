"""Training losses, with per-label weights and masked future steps.

Detection, on every decoder layer (each matched on its own):
    2 x focal classification (alpha 0.25, gamma 2) + 0.25 x L1 box (dims [2,2,2, 1 x 7], vz 0)
    + centerness BCE against exp(-centre error) + yawness focal against cos(yaw error) > 0.
Motion, on the last layer's matches: best mode = min ADE over the valid future steps; 0.2 x L1 of the best
mode's positions + 0.2 x focal mode classification.

Per-label weights: a label's weight scales every loss term of the prediction matched to it. A weight-0
label (an unconfirmed pseudo-label) still claims its prediction in the matching, so that prediction gets
*no* loss at all, neither "object" nor "background". Normalisers are sums of label weights (or of weighted
valid steps); they can be passed in from outside (`LossNorm`) so that micro-batches or data-parallel ranks
normalise by the whole batch and their gradients add up to the full batch's exactly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from .box import COS_YAW, SIN_YAW, X, Z
from .decoder import CNS, YNS
from .matching import FOCAL_ALPHA, FOCAL_GAMMA, forced_pairs, match_batch, track_keys
from .sparse_drive import FrameOutput

if TYPE_CHECKING:
    from .denoising import Denoising

W_CLS = 2.0
W_BOX = 0.25
BOX_DIMS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0)  # vz never weighted
W_CNS = 1.0
W_YNS = 1.0
W_MOTION_REG = 0.2
W_MOTION_CLS = 0.2
MAX_DN_LABELS = 32  # denoising uses at most this many labels per frame


@dataclass
class Targets:
    """Labels of one frame of one batch element (M labels)."""

    boxes: torch.Tensor  # (M, 11) encoded, ego frame
    labels: torch.Tensor  # (M,) int64 index into the model's class list
    weights: torch.Tensor  # (M,) float32 per-label loss weight (0: matched, no loss)
    future: torch.Tensor  # (M, T, 2) future xy relative to the box centre, in this frame's ego frame
    future_valid: torch.Tensor  # (M, T) bool
    track_id: torch.Tensor  # (M,) int64
    from_annotation: torch.Tensor | None = None  # (M,) bool: annotated (not a label set); None = all are

    def to(self, device: torch.device) -> Targets:
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).to(device, non_blocking=True)
                                            for f in dataclasses.fields(self) if getattr(self, f.name) is not None})

    @classmethod
    def empty(cls, steps: int) -> Targets:
        return cls(torch.zeros(0, 11), torch.zeros(0, dtype=torch.long), torch.zeros(0),
                   torch.zeros(0, steps, 2), torch.zeros(0, steps, dtype=torch.bool), torch.zeros(0, dtype=torch.long))


@dataclass(frozen=True)
class LossNorm:
    """Normalisers of a whole (global) batch: sums that micro-batches or ranks share."""

    detection: float  # sum of label weights
    motion_steps: float  # sum over labels of weight x number of valid future steps
    motion_agents: float  # sum of weights of labels with at least one valid future step
    denoising: float = 0.0  # sum of weights of the positive denoising queries (groups x usable labels)

    @classmethod
    def of(cls, targets: list[Targets], dn_groups: int = 0, dn_max_labels: int = MAX_DN_LABELS) -> LossNorm:
        from .denoising import usable_labels

        det = sum(float(t.weights.sum()) for t in targets)
        steps = sum(float((t.weights * t.future_valid.sum(1)).sum()) for t in targets)
        agents = sum(float((t.weights * t.future_valid.any(1)).sum()) for t in targets)
        dn = dn_groups * sum(float(t.weights[usable_labels(t, dn_max_labels)].sum()) for t in targets)
        return cls(det, steps, agents, dn)


def sigmoid_focal(logits: torch.Tensor, target: torch.Tensor, alpha: float = FOCAL_ALPHA,
                  gamma: float = FOCAL_GAMMA) -> torch.Tensor:
    """Elementwise focal loss on logits against {0, 1} targets."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return a_t * (1 - p_t).pow(gamma) * ce


def _gather_matches(matches: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-element (pred idx, gt idx) -> flat batch idx, pred idx, gt idx over the batch (K,) each."""
    b = torch.cat([torch.full_like(p, i) for i, (p, _) in enumerate(matches)]) if matches else torch.zeros(0, dtype=torch.long)
    p = torch.cat([p for p, _ in matches]) if matches else torch.zeros(0, dtype=torch.long)
    g = torch.cat([g for _, g in matches]) if matches else torch.zeros(0, dtype=torch.long)
    return b, p, g


def _cat_targets(targets: list[Targets], b: torch.Tensor, g: torch.Tensor, field: str) -> torch.Tensor:
    """Field `field` of label g[i] of batch element b[i], for every i -> (K, ...)."""
    flat = torch.cat([getattr(t, field) for t in targets])  # (sum M, ...)
    counts = torch.tensor([len(t.labels) for t in targets], dtype=torch.long, device=flat.device)
    offsets = torch.cumsum(counts, 0) - counts  # (B,)
    return flat[offsets[b] + g]


def detection_loss(out: FrameOutput, targets: list[Targets], norm: LossNorm,
                   forced: list[tuple[torch.Tensor, torch.Tensor]] | None = None, assign_k: int = 1
                   ) -> tuple[dict[str, torch.Tensor], list[tuple[torch.Tensor, torch.Tensor]]]:
    """Summed over decoder layers -> ({cls, box, cns, yns}, the last layer's matches). `forced` pairs
    (carried slot, label) apply from the second layer on, where slots 0..N_t-1 are the carried ones.
    assign_k > 1: up to k predictions per label (matching.one_to_many); the matched predictions' box and
    quality terms are divided by k so a label weighs the same."""
    denom = max(norm.detection, 1.0)
    pos_denom = denom * max(assign_k, 1)
    dims = out.boxes[0].new_tensor(BOX_DIMS)
    labels = [t.labels for t in targets]
    gt_boxes = [t.boxes for t in targets]
    total = {k: out.boxes[0].new_zeros(()) for k in ("cls", "box", "cns", "yns")}
    matches: list[tuple[torch.Tensor, torch.Tensor]] = []
    for layer, (boxes, cls, quality) in enumerate(zip(out.boxes, out.cls, out.quality)):
        matches = match_batch(cls, boxes, labels, gt_boxes, forced if layer else None, assign_k)
        b, p, g = _gather_matches(matches)
        w = _cat_targets(targets, b, g, "weights")  # (K,)
        target = torch.zeros_like(cls)  # (B, N, C)
        pred_weight = cls.new_ones(cls.shape[:2])  # (B, N): unmatched predictions are background
        if len(b):
            target[b, p, _cat_targets(targets, b, g, "labels")] = 1.0
            pred_weight[b, p] = w.to(cls.dtype)
        total["cls"] = total["cls"] + (sigmoid_focal(cls, target).sum(-1) * pred_weight).sum() / denom
        if not len(b):
            continue
        pred = boxes[b, p]  # (K, 11)
        gt = _cat_targets(targets, b, g, "boxes")  # (K, 11)
        total["box"] = total["box"] + (((pred - gt).abs() * dims).sum(-1) * w).sum() / pos_denom
        cns_target = torch.exp(-(pred[:, X:Z + 1] - gt[:, X:Z + 1]).norm(dim=-1)).detach()
        q = quality[b, p]  # (K, 2)
        cns = F.binary_cross_entropy_with_logits(q[:, CNS], cns_target, reduction="none")
        total["cns"] = total["cns"] + (cns * w).sum() / pos_denom
        yaw_target = (F.cosine_similarity(pred[:, SIN_YAW:COS_YAW + 1], gt[:, SIN_YAW:COS_YAW + 1], dim=-1) > 0)
        yns = sigmoid_focal(q[:, YNS], yaw_target.to(q.dtype).detach())
        total["yns"] = total["yns"] + (yns * w).sum() / pos_denom
    return total, matches


def motion_loss(out: FrameOutput, targets: list[Targets], matches: list[tuple[torch.Tensor, torch.Tensor]],
                norm: LossNorm) -> dict[str, torch.Tensor]:
    """Min-ADE winner-takes-all regression + focal mode classification on the last layer's matches."""
    assert out.trajectories is not None and out.mode_logits is not None
    zero = out.trajectories.new_zeros(())
    b, p, g = _gather_matches(matches)
    if not len(b):
        return {"motion_reg": zero, "motion_cls": zero}
    valid = _cat_targets(targets, b, g, "future_valid")  # (K, T)
    keep = valid.any(dim=1)
    if not keep.any():
        return {"motion_reg": zero, "motion_cls": zero}
    b, p, g, valid = b[keep], p[keep], g[keep], valid[keep]
    w = _cat_targets(targets, b, g, "weights")  # (A,)
    gt = _cat_targets(targets, b, g, "future")  # (A, T, 2)
    traj = out.trajectories[b, p]  # (A, K, T, 2)
    logits = out.mode_logits[b, p]  # (A, K)
    m = valid.to(traj.dtype)  # (A, T)
    dist = (traj - gt[:, None]).norm(dim=-1)  # (A, K, T)
    ade = (dist * m[:, None]).sum(-1) / m.sum(-1, keepdim=True)  # (A, K)
    best = ade.detach().argmin(dim=1)  # (A,)
    best_traj = traj[torch.arange(len(best), device=best.device), best]  # (A, T, 2)
    reg = ((best_traj - gt).abs().sum(-1) * m).sum(-1)  # (A,)
    onehot = F.one_hot(best, logits.shape[1]).to(logits.dtype)
    cls = sigmoid_focal(logits, onehot).sum(-1)  # (A,)
    return {"motion_reg": (reg * w).sum() / max(norm.motion_steps, 1.0),
            "motion_cls": (cls * w).sum() / max(norm.motion_agents, 1.0)}


def denoising_loss(out: FrameOutput, targets: list[Targets], dn: Denoising, norm: LossNorm) -> dict[str, torch.Tensor]:
    """Every layer: focal classification of the denoising queries (positives: their label's class, negatives:
    background) and L1 box of the positives, both normalised by the positive queries' weight."""
    denom = max(norm.denoising, 1.0)
    dims = out.boxes[0].new_tensor(BOX_DIMS)
    b, q = torch.nonzero(dn.valid, as_tuple=True)  # (K,) each
    g = dn.target[b, q]
    pos = g >= 0
    g_safe = g.clamp(min=0)
    w = torch.where(pos, _cat_targets(targets, b, g_safe, "weights"), torch.ones_like(g, dtype=torch.float32))
    labels = _cat_targets(targets, b, g_safe, "labels")
    gt = _cat_targets(targets, b, g_safe, "boxes")
    total = {k: out.boxes[0].new_zeros(()) for k in ("dn_cls", "dn_box")}
    for boxes, cls in zip(out.dn_boxes, out.dn_cls):
        logits = cls[b, q]  # (K, C)
        target = torch.zeros_like(logits)
        target[torch.nonzero(pos).flatten(), labels[pos]] = 1.0
        total["dn_cls"] = total["dn_cls"] + (sigmoid_focal(logits, target).sum(-1) * w).sum() / denom
        err = ((boxes[b, q] - gt).abs() * dims).sum(-1)  # (K,)
        total["dn_box"] = total["dn_box"] + (err * w * pos).sum() / denom
    return total


def dense_terms(maps: list[torch.Tensor], targets: list[Targets], lidar2img: torch.Tensor, image_hw: tuple[int, int],
                norm: LossNorm) -> dict[str, torch.Tensor]:
    """The weighted dense auxiliary terms (auxiliary.py) of the dense head's maps: stage 1 adds them to the
    sparse losses, stage 0 trains on them alone."""
    from .auxiliary import W_DEPTH, W_HEAT, dense_loss

    dense = dense_loss(maps, [t.boxes for t in targets], [t.weights for t in targets], lidar2img, image_hw,
                       norm.detection)
    return {"dense_heat": W_HEAT * dense["dense_heat"], "dense_depth": W_DEPTH * dense["dense_depth"]}


def total_loss(out: FrameOutput, targets: list[Targets], with_motion: bool, norm: LossNorm | None = None,
               denoising: Denoising | None = None, carried_tracks: torch.Tensor | None = None, assign_k: int = 1
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted sum that is back-propagated, and every component (weighted) as floats for logging.

    carried_tracks (B, N_t): the track key each carried slot was matched to in the previous frame (from
    BankState.gt_track); with it, those slots keep their tracks (matching.py). Sets out.matches."""
    norm = norm or LossNorm.of(targets, denoising.groups if denoising else 0, MAX_DN_LABELS)
    forced = None
    if carried_tracks is not None and out.carried is not None:
        forced = forced_pairs(carried_tracks, out.carried, [track_keys(t.track_id, t.from_annotation) for t in targets])
    det, matches = detection_loss(out, targets, norm, forced, assign_k)
    out.matches = matches
    parts = {"cls": W_CLS * det["cls"], "box": W_BOX * det["box"], "cns": W_CNS * det["cns"], "yns": W_YNS * det["yns"]}
    if out.dense:
        assert out.lidar2img is not None
        parts.update(dense_terms(out.dense, targets, out.lidar2img, out.image_hw, norm))
    if denoising is not None and out.dn_boxes:
        dn = denoising_loss(out, targets, denoising, norm)
        parts["dn_cls"] = W_CLS * dn["dn_cls"]
        parts["dn_box"] = W_BOX * dn["dn_box"]
    if with_motion:
        k = max(assign_k, 1)  # k matches per label share its motion loss
        mot = motion_loss(out, targets, matches, dataclasses.replace(norm, motion_steps=norm.motion_steps * k,
                                                                      motion_agents=norm.motion_agents * k))
        parts["motion_reg"] = W_MOTION_REG * mot["motion_reg"]
        parts["motion_cls"] = W_MOTION_CLS * mot["motion_cls"]
    loss = sum(parts.values())
    return loss, {k: float(v.detach()) for k, v in parts.items()}
