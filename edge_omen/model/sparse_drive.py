"""The compact SparseDrive: images of one keyframe (+ the bank state of the previous one) -> detections,
track ids, keypoints, motion queries and K trajectories per detection.

    images ─▶ ImageEncoder+FPN ─▶ feature maps (3 levels)
    InstanceBank.get ─▶ N anchors + N_t carried instances (moved into this frame)
    DecoderLayer 0 (single-frame) ─▶ InstanceBank.update (carried first, best fresh after)
    DecoderLayer 1..L-1 (temporal + self attention) ─▶ boxes, class logits, quality per layer
    MotionHead (history + agent-agent attention) ─▶ motion queries, mode logits, trajectories
    InstanceBank.cache ─▶ state for the next keyframe, track ids

Training streams consecutive keyframes of a sequence through `forward`, one frame per optimiser step,
with the returned (detached) state handed to the next frame, as SparseDrive does.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn as nn

from .aggregation import camera_strips
from .anchors import AnchorEncoder, default_motion_anchors, ring_anchors
from .auxiliary import DenseHead
from .config import ModelConfig
from .decoder import CNS, PRIOR_LOGIT, DecoderLayer
from .encoder import ImageEncoder
from .instance_bank import BankState, InstanceBank
from .map_context import MapContext
from .mode_context import ModeContext
from .motion import MotionHead

if TYPE_CHECKING:
    from .denoising import Denoising


@dataclass
class FrameInput:
    """One keyframe for a batch of B sequences."""

    images: torch.Tensor  # (B, N_cam, 3, H, W) uint8, BGR, already at the model's input size
    lidar2img: torch.Tensor  # (B, N_cam, 4, 4) float32: ego point -> (u*d, v*d, d, 1) in input pixels
    timestamp: torch.Tensor  # (B,) float64 seconds
    ego_pose: torch.Tensor  # (B, 4, 4) float64: base_link in map
    map_points: torch.Tensor | None = None  # (B, Q, 5) float32 ego frame (sequence/map_points.py); None: no map
    map_valid: torch.Tensor | None = None  # (B, Q) bool

    def to(self, device: torch.device) -> FrameInput:
        """On the model's device (the training loop's batches are built on the CPU)."""
        return FrameInput(*(None if t is None else t.to(device, non_blocking=True) for t in (
            self.images, self.lidar2img, self.timestamp, self.ego_pose, self.map_points, self.map_valid)))  # type: ignore[arg-type]

    def select(self, rows: torch.Tensor | list[int]) -> FrameInput:
        """Some batch elements only (a micro-batch)."""
        has_map = self.map_points is not None and self.map_valid is not None
        return FrameInput(self.images[rows], self.lidar2img[rows], self.timestamp[rows], self.ego_pose[rows],
                          self.map_points[rows] if has_map else None, self.map_valid[rows] if has_map else None)


@dataclass
class FrameOutput:
    boxes: list[torch.Tensor]  # per decoder layer (B, N, 11)
    cls: list[torch.Tensor]  # per decoder layer (B, N, C) logits
    quality: list[torch.Tensor]  # per decoder layer (B, N, 2) logits: centerness, yawness
    feature: torch.Tensor  # (B, N, D) final instance features
    score: torch.Tensor  # (B, N) max class probability x centerness probability (detached)
    track_id: torch.Tensor  # (B, N) int64, -1: none
    keypoints: torch.Tensor  # (B, N, P, 3) the last layer's keypoints of the final boxes
    mode_logits: torch.Tensor | None = None  # (B, N, K)
    trajectories: torch.Tensor | None = None  # (B, N, K, T, 2) relative to the box centre, ego frame
    motion_query: torch.Tensor | None = None  # (B, N, D)
    dn_boxes: list[torch.Tensor] = field(default_factory=list)  # per layer (B, Q, 11): denoising queries, if any
    dn_cls: list[torch.Tensor] = field(default_factory=list)  # per layer (B, Q, C)
    dense: list[torch.Tensor] = field(default_factory=list)  # auxiliary maps per level (B*N_cam, 2, H_l, W_l)
    lidar2img: torch.Tensor | None = None  # (B, N_cam, 4, 4) the projections the dense maps were made with
    image_hw: tuple[int, int] = (0, 0)
    carried: torch.Tensor | None = None  # (B,) bool: slots 0..N_t-1 hold carried instances (None: first frame)
    matches: list[tuple[torch.Tensor, torch.Tensor]] | None = None  # set by losses.total_loss: last layer's pairs


class SparseDrive(nn.Module):
    def __init__(self, cfg: ModelConfig, classes: list[str] | tuple[str, ...],
                 anchors: np.ndarray | torch.Tensor | None = None,
                 motion_anchors: np.ndarray | torch.Tensor | None = None) -> None:
        super().__init__()
        cfg.validate()
        if not classes or len(set(classes)) != len(classes):
            raise ValueError(f"classes must be a non-empty list of distinct names, got {classes}")
        self.cfg = cfg
        self.classes = list(classes)
        c = len(self.classes)
        if anchors is None:
            anchors = ring_anchors(cfg.num_anchors, cfg.max_range_m * 0.8)
        if motion_anchors is None:
            motion_anchors = np.stack([default_motion_anchors(cfg.num_modes, cfg.future_steps)] * c)
        self.encoder = ImageEncoder(cfg)
        self.bank = InstanceBank(cfg, torch.as_tensor(anchors))
        self.anchor_encoder = AnchorEncoder(cfg)
        self.layers = nn.ModuleList(DecoderLayer(cfg, c, temporal=i > 0) for i in range(cfg.num_decoder_layers))
        self.motion = MotionHead(cfg, torch.as_tensor(motion_anchors))
        self.dense = DenseHead(cfg) if cfg.dense_aux else None  # training only

    @property
    def device(self) -> torch.device:
        """Where its weights are (the caller places the model; inputs follow it)."""
        return self.bank.anchor.device

    @property
    def image_hw(self) -> tuple[int, int]:
        return self.cfg.image_height, self.cfg.image_width

    @property
    def map_range_m(self) -> float | None:
        """How far around the ego this model reads the map (None: it reads none)."""
        return self.cfg.max_range_m if self.cfg.map_context_points else None

    def forward(self, frame: FrameInput, state: BankState | None = None, with_motion: bool = True,
                denoising: Denoising | None = None, dense: bool = False) -> tuple[FrameOutput, BankState]:
        """One keyframe. Training extras (stage 1): `denoising` appends noisy label queries after the N normal
        ones, their outputs come back in dn_boxes / dn_cls and take no part in anything else; `dense` runs
        the auxiliary dense head on the image features."""
        b = frame.images.shape[0]
        n = self.cfg.num_anchors
        maps = self.encoder(frame.images)  # [(B*N_cam, F, H_l, W_l)] x levels
        lidar2img = frame.lidar2img.float()
        strips = camera_strips(maps, frame.images.shape[1])  # [(B, F, H_l, N_cam*(W_l+1))], shared by the layers
        feature, anchor, carried, dt = self.bank.get(b, state, frame.timestamp, frame.ego_pose)
        attn_mask = None
        if denoising is not None:
            anchor = torch.cat([anchor, denoising.anchors], dim=1)  # (B, N + Q, 11)
            feature = torch.cat([feature, feature.new_zeros(b, denoising.num_queries, feature.shape[-1])], dim=1)
            attn_mask = denoising.attention_mask(n)
        temp_feature = temp_embed = temp_valid = None
        if carried is not None:
            temp_feature, temp_embed, temp_valid = carried.feature, self.anchor_encoder(carried.anchor), carried.valid
        anchor_embed = self.anchor_encoder(anchor)
        boxes, clss, quals, dn_boxes, dn_cls = [], [], [], [], []
        for i, layer in enumerate(self.layers):
            feature, box, cls, quality = layer(feature, anchor, anchor_embed, temp_feature, temp_embed, temp_valid,
                                               strips, lidar2img, self.image_hw, dt, attn_mask if i else None)
            boxes.append(box[:, :n])
            clss.append(cls[:, :n])
            quals.append(quality[:, :n])
            if denoising is not None:
                dn_boxes.append(box[:, n:])
                dn_cls.append(cls[:, n:])
            if i == 0:  # carried instances in front of the best fresh ones (normal queries only)
                kept_feature, kept_box = self.bank.update(feature[:, :n], box[:, :n], cls[:, :n], carried)
                feature = torch.cat([kept_feature, feature[:, n:]], dim=1)
                box = torch.cat([kept_box, box[:, n:]], dim=1)
            anchor = box.detach()  # the next layer refines from here; gradients flow through the features
            anchor_embed = self.anchor_encoder(anchor)
        feature, anchor_embed = feature[:, :n], anchor_embed[:, :n]

        final_box = boxes[-1]
        score = (clss[-1].detach().sigmoid().max(dim=-1).values * quals[-1][..., CNS].detach().sigmoid())  # (B, N)
        keypoints = self.layers[-1].aggregation.keypoints(final_box.detach(), feature)  # (B, N, P, 3)
        history = self.bank.history(state, carried, b)
        out = FrameOutput(boxes=boxes, cls=clss, quality=quals, feature=feature, score=score,
                          track_id=torch.empty(0), keypoints=keypoints, dn_boxes=dn_boxes, dn_cls=dn_cls)
        out.carried = None if carried is None else carried.valid
        if dense and self.dense is not None:
            out.dense, out.lidar2img, out.image_hw = self.dense(maps), lidar2img, self.image_hw
        if with_motion:
            hist_feature, hist_anchor, hist_valid = history
            hist_embed = self.anchor_encoder(hist_anchor)  # (B, N, H, D)
            out.mode_logits, out.trajectories, out.motion_query = self.motion(
                feature, anchor_embed, final_box, score, clss[-1], hist_feature, hist_embed, hist_valid,
                strips, lidar2img, self.image_hw, frame.map_points, frame.map_valid)
        new_state, out.track_id = self.bank.cache(feature, final_box, score, state, carried, history,
                                                  frame.timestamp, frame.ego_pose)
        return out, new_state

    def set_motion_context(self, *, mode_points: int | None = None, map_points: int | None = None) -> None:
        """Give the motion head image features (mode_context.py) or the recorded map (map_context.py) at this
        many points of each mode's path (0: take it away; None: leave it). A new part's output starts at 0,
        so the model forecasts exactly as before until it is trained."""
        cfg = replace(self.cfg, mode_context_points=self.cfg.mode_context_points if mode_points is None else mode_points,
                      map_context_points=self.cfg.map_context_points if map_points is None else map_points)
        cfg.validate()
        if cfg.mode_context_points != self.cfg.mode_context_points:
            self.motion.context = ModeContext(cfg) if cfg.mode_context_points else None
        if cfg.map_context_points != self.cfg.map_context_points:
            self.motion.map_context = MapContext(cfg) if cfg.map_context_points else None
        self.cfg = self.motion.cfg = cfg

    # --- class-incremental surgery -----------------------------------------------------------------

    @torch.no_grad()
    def expand_classes(self, new_names: list[str] | tuple[str, ...],
                       motion_anchors: np.ndarray | torch.Tensor | dict[str, np.ndarray] | None = None) -> None:
        """Append classes: one more classifier row per decoder layer (weights 0, bias -4.595 = logit of 0.01)
        and one more (K, T, 2) motion-anchor table each. Every old row is left untouched, so old-class
        outputs stay exactly the same right after expansion.

        motion_anchors: (len(new), K, T, 2), or {name: (K, T, 2)}, or None for the generic anchors
        (for a new class, pass k-means over its ground-truth trajectories: anchors.kmeans_motion_anchors).
        """
        new_names = list(new_names)
        clash = [n for n in new_names if n in self.classes]
        if clash or len(set(new_names)) != len(new_names) or not new_names:
            raise ValueError(f"new classes must be new and distinct: {new_names} (have {self.classes})")
        k, t = self.cfg.num_modes, self.cfg.future_steps
        if motion_anchors is None:
            table = np.stack([default_motion_anchors(k, t)] * len(new_names))
        elif isinstance(motion_anchors, dict):
            table = np.stack([np.asarray(motion_anchors[n]) if n in motion_anchors else default_motion_anchors(k, t)
                              for n in new_names])
        else:
            table = np.asarray(motion_anchors)
        if table.shape != (len(new_names), k, t, 2):
            raise ValueError(f"motion anchors for {new_names} must be ({len(new_names)}, {k}, {t}, 2), got {table.shape}")
        for layer in self.layers:
            old = layer.refine.cls[-1]
            new = nn.Linear(old.in_features, old.out_features + len(new_names), device=old.weight.device)
            new.weight.zero_()
            new.weight[:old.out_features] = old.weight
            new.bias.fill_(PRIOR_LOGIT)
            new.bias[:old.out_features] = old.bias
            layer.refine.cls[-1] = new
        self.motion.anchors = torch.cat([self.motion.anchors, torch.as_tensor(table, dtype=torch.float32,
                                                                              device=self.motion.anchors.device)])
        self.classes += new_names
