"""Learning without Forgetting, as the paper adapts it: distillation on Hungarian-matched positives.

The old model (the teacher, frozen) sees the same frames as the student, with its own instance bank.
Its detections above theta are the pseudo-labels; they join the student's targets with weight 0, so
the student predictions they claim in the matching get no regular loss (the model is not told they are
background), and are not added to the ground truth. For those matched pairs (last decoder layer,
**ours**), the student is pulled towards the teacher:
    classification: BCE of the student's old-class logits against the teacher's probabilities (x 2)
    box: L1 between the boxes, the box loss's dimension weights (x 0.25)
    motion (stage 2): L1 between all K trajectories mode by mode, and KL of the mode distributions (x 0.2 each)
each averaged over the batch's matched pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..model.losses import BOX_DIMS, W_BOX, W_CLS, W_MOTION_CLS, W_MOTION_REG, Targets
from ..model.matching import match_batch
from ..model.sparse_drive import FrameOutput


@dataclass(frozen=True)
class PseudoRows:
    """Which teacher detections were appended to one batch element's targets, and from which row on."""

    first: int  # targets rows >= first are pseudo-labels
    teacher_index: torch.Tensor  # (P,) index into the teacher's N instances


def with_teacher_labels(targets: list[Targets], teacher: FrameOutput, theta: float) -> tuple[list[Targets], list[PseudoRows]]:
    """Append the teacher's detections above theta to every element's targets, with weight 0."""
    out, rows = [], []
    steps = targets[0].future.shape[1] if targets else 0
    for b, t in enumerate(targets):
        idx = torch.nonzero(teacher.score[b] > theta).flatten()  # (P,)
        boxes = teacher.boxes[-1][b, idx].detach()  # (P, 11)
        labels = teacher.cls[-1][b, idx].argmax(dim=-1)  # (P,) old classes only: the teacher knows no others
        p, dev = len(idx), t.boxes.device
        annotated = t.from_annotation if t.from_annotation is not None else \
            torch.ones(len(t.labels), dtype=torch.bool, device=dev)
        out.append(Targets(
            boxes=torch.cat([t.boxes, boxes.to(t.boxes.dtype)]),
            labels=torch.cat([t.labels, labels]),
            weights=torch.cat([t.weights, torch.zeros(p, device=dev)]),
            future=torch.cat([t.future, torch.zeros(p, steps, 2, device=dev)]),
            future_valid=torch.cat([t.future_valid, torch.zeros(p, steps, dtype=torch.bool, device=dev)]),
            track_id=torch.cat([t.track_id, torch.full((p,), -1, dtype=torch.long, device=dev)]),
            from_annotation=torch.cat([annotated, torch.zeros(p, dtype=torch.bool, device=dev)]),  # never denoised
        ))
        rows.append(PseudoRows(len(t.labels), idx))
    return out, rows


def distill_loss(out: FrameOutput, teacher: FrameOutput, targets: list[Targets], rows: list[PseudoRows],
                 batch_rows: list[int], with_motion: bool, pairs_in_batch: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Distillation over the student predictions matched to pseudo-labels.

    targets/rows: of this micro-batch's elements; batch_rows: their rows in the teacher's (full) batch;
    pairs_in_batch: the whole batch's pseudo-label count, so micro-batches add up to the full batch."""
    matches = match_batch(out.cls[-1], out.boxes[-1], [t.labels for t in targets], [t.boxes for t in targets])
    dev = out.boxes[-1].device
    sb, sp, tb, ti = [], [], [], []
    for b, ((pred, gt), r) in enumerate(zip(matches, rows)):
        keep = gt >= r.first
        sb.append(torch.full((int(keep.sum()),), b, dtype=torch.long, device=dev))
        sp.append(pred[keep])
        tb.append(torch.full((int(keep.sum()),), batch_rows[b], dtype=torch.long, device=dev))
        ti.append(r.teacher_index[gt[keep] - r.first])
    zero = out.boxes[-1].new_zeros(())
    parts = {"lwf_cls": zero, "lwf_box": zero}
    s_b, s_p, t_b, t_i = (torch.cat(x) if x else torch.zeros(0, dtype=torch.long, device=dev) for x in (sb, sp, tb, ti))
    denom = max(pairs_in_batch, 1.0)
    if len(s_b):
        c_old = teacher.cls[-1].shape[-1]
        t_prob = teacher.cls[-1][t_b, t_i].detach().sigmoid()  # (P, C_old)
        s_logit = out.cls[-1][s_b, s_p, :c_old]  # (P, C_old)
        parts["lwf_cls"] = W_CLS * F.binary_cross_entropy_with_logits(s_logit, t_prob, reduction="none").sum() / denom
        dims = out.boxes[-1].new_tensor(BOX_DIMS)
        diff = (out.boxes[-1][s_b, s_p] - teacher.boxes[-1][t_b, t_i].detach()).abs() * dims  # (P, 11)
        parts["lwf_box"] = W_BOX * diff.sum() / denom
    if with_motion:
        parts["lwf_motion_reg"] = parts["lwf_motion_cls"] = zero
        if len(s_b) and out.trajectories is not None and teacher.trajectories is not None:
            assert out.mode_logits is not None and teacher.mode_logits is not None
            s_traj, t_traj = out.trajectories[s_b, s_p], teacher.trajectories[t_b, t_i].detach()  # (P, K, T, 2)
            reg = (s_traj - t_traj).abs().sum(-1).mean(dim=(-2, -1))  # (P,)
            parts["lwf_motion_reg"] = W_MOTION_REG * reg.sum() / denom
            kl = F.kl_div(out.mode_logits[s_b, s_p].log_softmax(-1), teacher.mode_logits[t_b, t_i].detach().log_softmax(-1),
                          log_target=True, reduction="none").sum(-1)  # (P,)
            parts["lwf_motion_cls"] = W_MOTION_CLS * kl.sum() / denom
    loss = sum(parts.values(), zero)
    return loss, {k: float(v.detach()) for k, v in parts.items()}
