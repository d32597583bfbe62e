"""The temporal instance bank: learnable anchors, and the instances carried from frame to frame [InstanceBank].

Per frame the detector starts from N learnable anchors with learnable features. With a previous frame:
  1. `get` moves the carried instances into the current frame: constant velocity for dt, then the ego
     motion (yaw and velocity rotated too). A gap above `max_time_gap_s` (or backwards in time) resets.
  2. after the first (single-frame) decoder layer, `update` keeps the top N - N_t fresh instances and puts
     the N_t carried ones in front of them: slot j < N_t of this frame *is* slot j of the carried set.
  3. `cache` keeps the top N_t instances for the next frame (carried scores decay: max(0.6 * previous,
     current)), with their track ids and a short history of their features for the motion head.
Track ids ride with the carried slots; a slot without one gets a new id (per batch element, from 1) once
its score reaches `track_threshold`. The state is an explicit value (`BankState`), not hidden module
state, so training can detach it, micro-batches can keep one each, and a resumed run can rebuild it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from .box import BOX_DIM, propagate_boxes
from .config import ModelConfig


@dataclass
class BankState:
    """What one frame hands to the next, per batch element; every tensor is detached."""

    feature: torch.Tensor  # (B, N_t, D) final-layer features of the carried instances
    anchor: torch.Tensor  # (B, N_t, 11) their boxes, in the ego frame at `timestamp`
    confidence: torch.Tensor  # (B, N_t) decayed scores
    track_id: torch.Tensor  # (B, N_t) int64, -1: none yet
    hist_feature: torch.Tensor  # (B, N_t, H, D) the same instances' features in earlier frames, newest first
    hist_anchor: torch.Tensor  # (B, N_t, H, 11) their boxes then, moved into the ego frame at `timestamp`
    hist_valid: torch.Tensor  # (B, N_t, H) bool
    timestamp: torch.Tensor  # (B,) float64 seconds
    ego_pose: torch.Tensor  # (B, 4, 4) float64, base_link in map
    next_track_id: torch.Tensor  # (B,) int64
    source_slot: torch.Tensor  # (B, N_t) int64: the slot of the caching frame each carried instance came from
    gt_track: torch.Tensor  # (B, N_t) int64: training only, the label track each one was matched to (-1: none)

    def select(self, rows: torch.Tensor) -> BankState:
        """The state of some batch elements only (e.g. one micro-batch)."""
        return BankState(**{k: v[rows] for k, v in self.__dict__.items()})


@dataclass
class Carried:
    """The carried instances moved into the current frame (from `InstanceBank.get`)."""

    feature: torch.Tensor  # (B, N_t, D)
    anchor: torch.Tensor  # (B, N_t, 11)
    valid: torch.Tensor  # (B,) bool: False where the bank was reset (gap, first frame)
    prev_to_cur: torch.Tensor  # (B, 4, 4) float64


class InstanceBank(nn.Module):
    def __init__(self, cfg: ModelConfig, anchors: torch.Tensor) -> None:
        super().__init__()
        self.cfg = cfg
        if anchors.shape != (cfg.num_anchors, BOX_DIM):
            raise ValueError(f"anchors must be ({cfg.num_anchors}, {BOX_DIM}), got {tuple(anchors.shape)}")
        self.anchor = nn.Parameter(anchors.clone().float())
        self.feature = nn.Parameter(torch.zeros(cfg.num_anchors, cfg.embed_dim))

    def get(self, batch_size: int, state: BankState | None, timestamp: torch.Tensor, ego_pose: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor, Carried | None, torch.Tensor]:
        """-> fresh features (B, N, D), anchors (B, N, 11), the carried instances or None, dt (B,) seconds."""
        feature = self.feature[None].expand(batch_size, -1, -1)
        anchor = self.anchor[None].expand(batch_size, -1, -1)
        default_dt = self.feature.new_full((batch_size,), self.cfg.default_time_interval_s)
        if state is None:
            return feature, anchor, None, default_dt
        dt = (timestamp.double() - state.timestamp).float()  # (B,)
        valid = (dt > 0) & (dt <= self.cfg.max_time_gap_s)
        prev_to_cur = torch.linalg.inv(ego_pose.double()) @ state.ego_pose  # (B, 4, 4)
        moved = propagate_boxes(state.anchor, torch.where(valid, dt, torch.zeros_like(dt)), prev_to_cur)
        dt = torch.where(valid, dt, default_dt)
        return feature, anchor, Carried(state.feature, moved, valid, prev_to_cur), dt

    def update(self, feature: torch.Tensor, anchor: torch.Tensor, cls: torch.Tensor, carried: Carried | None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """After the single-frame layer: carried instances first, then the best N - N_t fresh ones."""
        if carried is None:
            return feature, anchor
        n_fresh = self.cfg.num_anchors - self.cfg.num_temporal
        confidence = cls.detach().max(dim=-1).values  # (B, N)
        idx = confidence.topk(n_fresh, dim=1).indices  # (B, N - N_t)
        sel_feature = feature.gather(1, idx[..., None].expand(-1, -1, feature.shape[-1]))  # (B, N - N_t, D)
        sel_anchor = anchor.gather(1, idx[..., None].expand(-1, -1, anchor.shape[-1]))  # (B, N - N_t, 11)
        merged_feature = torch.cat([carried.feature, sel_feature], dim=1)  # (B, N, D)
        merged_anchor = torch.cat([carried.anchor, sel_anchor], dim=1)  # (B, N, 11)
        keep = carried.valid[:, None, None]
        return torch.where(keep, merged_feature, feature), torch.where(keep, merged_anchor, anchor)

    def history(self, state: BankState | None, carried: Carried | None, batch_size: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per slot of the current frame: earlier features (B, N, H, D), boxes (B, N, H, 11), valid (B, N, H)."""
        n, h, d = self.cfg.num_anchors, self.cfg.history_length, self.cfg.embed_dim
        feat = self.feature.new_zeros(batch_size, n, h, d)
        anchor = self.feature.new_zeros(batch_size, n, h, BOX_DIM)
        valid = torch.zeros(batch_size, n, h, dtype=torch.bool, device=feat.device)
        if state is None or carried is None:
            return feat, anchor, valid
        nt = self.cfg.num_temporal
        moved = propagate_boxes(state.hist_anchor.flatten(1, 2), feat.new_zeros(batch_size), carried.prev_to_cur)
        feat[:, :nt] = state.hist_feature
        anchor[:, :nt] = moved.reshape(batch_size, nt, h, BOX_DIM)  # (B, N_t, H, 11)
        valid[:, :nt] = state.hist_valid & carried.valid[:, None, None]
        return feat, anchor, valid

    @torch.no_grad()
    def cache(self, feature: torch.Tensor, anchor: torch.Tensor, score: torch.Tensor, state: BankState | None,
              carried: Carried | None, history: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
              timestamp: torch.Tensor, ego_pose: torch.Tensor) -> tuple[BankState, torch.Tensor]:
        """Keep the top N_t instances of this frame -> (state for the next frame, track id of every slot (B, N))."""
        b, n, _ = feature.shape
        nt = self.cfg.num_temporal
        dev = feature.device
        track_id = torch.full((b, n), -1, dtype=torch.long, device=dev)
        confidence = score.detach().clone()  # (B, N)
        next_id = torch.ones(b, dtype=torch.long, device=dev) if state is None else state.next_track_id.clone()
        if state is not None and carried is not None:
            v = carried.valid
            track_id[:, :nt] = torch.where(v[:, None], state.track_id, track_id[:, :nt])
            decayed = torch.maximum(state.confidence * self.cfg.confidence_decay, confidence[:, :nt])
            confidence[:, :nt] = torch.where(v[:, None], decayed, confidence[:, :nt])
        new = (track_id < 0) & (score >= self.cfg.track_threshold)  # (B, N)
        order = new.long().cumsum(dim=1) - 1  # (B, N) rank among this element's new slots
        track_id = torch.where(new, next_id[:, None] + order, track_id)
        next_id = next_id + new.long().sum(dim=1)

        idx = confidence.topk(nt, dim=1).indices  # (B, N_t)

        def take(x: torch.Tensor) -> torch.Tensor:
            return x.gather(1, idx.view(b, nt, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:]))

        h_feat, h_anchor, h_valid = history  # (B, N, H, ...)
        cur_valid = torch.ones(b, n, 1, dtype=torch.bool, device=dev)
        new_state = BankState(
            feature=take(feature.detach()),
            anchor=take(anchor.detach()),
            confidence=take(confidence),
            track_id=take(track_id),
            hist_feature=take(torch.cat([feature.detach()[:, :, None], h_feat], dim=2)[:, :, :-1]),
            hist_anchor=take(torch.cat([anchor.detach()[:, :, None], h_anchor], dim=2)[:, :, :-1]),
            hist_valid=take(torch.cat([cur_valid, h_valid], dim=2)[:, :, :-1]),
            timestamp=timestamp.double().clone(),
            ego_pose=ego_pose.double().clone(),
            next_track_id=next_id,
            source_slot=idx,
            gt_track=torch.full((b, nt), -1, dtype=torch.long, device=dev),
        )
        return new_state, track_id
