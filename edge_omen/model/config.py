"""The model's hyper-parameters: one frozen dataclass, stored verbatim in every checkpoint.

Sizes are the compact ones of spec/model.md (SparseDrive-S in brackets). The class list is *not* part of
the config: it lives in the checkpoint beside it and grows with `expand_classes`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from ..errors import BadInput


@dataclass(frozen=True)
class ModelConfig:
    # --- input -------------------------------------------------------------------------------------
    image_height: int = 96  # every camera is resized to this before the encoder (the sim default: 96 x 256)
    image_width: int = 256
    # --- image encoder + FPN ---------------------------------------------------------------------
    encoder_channels: tuple[int, ...] = (16, 32, 64, 96, 128)  # stages at strides 2, 4, 8, 16, 32
    fpn_levels: tuple[int, ...] = (1, 2, 3)  # indices into the stages: strides 4, 8, 16
    fpn_channels: int = 64  # 128 doubles the encoder's cost (the stride-4 level dominates)
    norm_groups: int = 8  # GroupNorm, not BatchNorm: gradient accumulation and DDP stay exact
    # --- instances ---------------------------------------------------------------------------------
    embed_dim: int = 128  # D [256]
    num_heads: int = 4  # [8]
    num_anchors: int = 128  # N [900]
    num_temporal: int = 64  # instances carried to the next frame [600]
    num_decoder_layers: int = 3  # the first is single-frame, the rest also attend to carried ones [6]
    ffn_ratio: int = 2
    dropout: float = 0.0
    # --- keypoints + deformable aggregation ------------------------------------------------------------
    num_learnable_points: int = 6  # + 7 fixed = 13 keypoints per instance
    fixed_point_scale: float = 0.45
    num_groups: int = 4  # channel groups, each with its own softmax weights over cams x levels x points
    # --- temporal instance bank ----------------------------------------------------------------------
    confidence_decay: float = 0.6  # carried score = max(decay * previous, current)
    max_time_gap_s: float = 2.0  # a larger gap between frames resets the bank
    default_time_interval_s: float = 0.5  # dt used on the first frame (keyframes are at 2 Hz)
    track_threshold: float = 0.05  # a slot scoring at least this gets a track id (if it has none)
    history_length: int = 3  # previous frames each carried agent remembers for the motion head
    # --- motion head ---------------------------------------------------------------------------------
    num_modes: int = 6  # K
    future_steps: int = 12  # T, at 2 Hz: 6 s
    motion_layers: int = 2  # blocks of (history attention, agent-agent attention, FFN)
    motion_interaction_agents: int = 32  # every agent attends to the top-M agents by score
    mode_context_points: int = 0  # image features sampled at this many points of each mode's path (0: off)
    map_context_points: int = 0  # the recorded map read at this many points of each mode's path (0: off)
    # --- training-only ---------------------------------------------------------------------------------
    dense_aux: bool = True  # the dense heatmap + depth head on the image features (auxiliary.py)
    # --- inference ---------------------------------------------------------------------------------
    nms_radius_m: float = 0.0  # decode-time bird's-eye circle NMS (0: off, as Sparse4D); see inference.py
    # --- misc --------------------------------------------------------------------------------------------
    max_range_m: float = 60.0  # scale of positions in the anchor embedding; anchors are clamped to it

    @property
    def num_fixed_points(self) -> int:
        return 7

    @property
    def num_points(self) -> int:
        return self.num_fixed_points + self.num_learnable_points

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Any) -> ModelConfig:
        """From JSON (a checkpoint's, or --model-config's), each value checked against its field's type."""
        if not isinstance(d, dict):
            raise BadInput(f"a model config is a JSON object of fields, not {type(d).__name__}")
        defaults = cls()
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise BadInput(f"model config has unknown keys {unknown}", "written by a newer edge-omen?")
        kw = {}
        for k, v in d.items():
            want = type(getattr(defaults, k))
            if want is tuple:
                ok = isinstance(v, (list, tuple)) and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
                v = tuple(v) if ok else v
            elif want is float:
                ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            else:
                ok = isinstance(v, want) and (want is bool or not isinstance(v, bool))
            if not ok:
                kind = {tuple: "a list of integers", float: "a finite number", int: "an integer", bool: "true or false"}
                raise BadInput(f"model config field {k} is {v!r}: it must be {kind[want]}")
            kw[k] = v
        return cls(**kw)

    def validate(self) -> None:
        at_least = {"image_height": 1, "image_width": 1, "fpn_channels": 1, "norm_groups": 1, "embed_dim": 1,
                    "num_heads": 1, "num_anchors": 1, "ffn_ratio": 1, "num_learnable_points": 0, "num_groups": 1,
                    "history_length": 1, "num_modes": 1, "future_steps": 1, "motion_layers": 1,
                    "motion_interaction_agents": 1}
        for name, least in at_least.items():
            if getattr(self, name) < least:
                raise BadInput(f"model config {name} must be at least {least}, got {getattr(self, name)}")
        if not self.encoder_channels or min(self.encoder_channels) < 1 or not self.fpn_levels or min(self.fpn_levels) < 0:
            raise BadInput(f"encoder_channels {self.encoder_channels} and fpn_levels {self.fpn_levels} must be "
                           "non-empty, channels positive, levels indices from 0")
        for name, lo, hi in (("dropout", 0.0, 0.999), ("confidence_decay", 0.0, 1.0), ("track_threshold", 0.0, 1.0)):
            if not lo <= getattr(self, name) <= hi:
                raise BadInput(f"model config {name} must be in [{lo:g}, {hi:g}], got {getattr(self, name)}")
        for name in ("fixed_point_scale", "max_time_gap_s", "default_time_interval_s", "max_range_m"):
            if not getattr(self, name) > 0:
                raise BadInput(f"model config {name} must be greater than 0, got {getattr(self, name)}")
        if self.embed_dim % self.num_heads:
            raise BadInput(f"embed_dim {self.embed_dim} must be divisible by num_heads {self.num_heads}")
        if self.fpn_channels % self.num_groups:
            raise BadInput(f"fpn_channels {self.fpn_channels} must be divisible by num_groups {self.num_groups}")
        if not 0 < self.num_temporal < self.num_anchors:
            raise BadInput(f"num_temporal {self.num_temporal} must be in (0, num_anchors={self.num_anchors})")
        if self.num_decoder_layers < 2:
            raise BadInput("num_decoder_layers must be at least 2 (one single-frame + one temporal)")
        if not self.nms_radius_m >= 0:
            raise BadInput(f"nms_radius_m must be at least 0, got {self.nms_radius_m}")
        for name in ("mode_context_points", "map_context_points"):
            if not 0 <= getattr(self, name) <= self.future_steps:
                raise BadInput(f"{name} must be in [0, future_steps={self.future_steps}], got {getattr(self, name)}")
        if max(self.fpn_levels) >= len(self.encoder_channels):
            raise BadInput(f"fpn_levels {self.fpn_levels} refer to missing encoder stages")


PRESETS: dict[str, ModelConfig] = {
    "default": ModelConfig(),
    # milliseconds per frame: for tests and smoke runs, not for results
    "tiny": ModelConfig(image_height=32, image_width=64, encoder_channels=(8, 8, 16, 16, 16), fpn_channels=16,
                        embed_dim=32, num_heads=2, num_anchors=16, num_temporal=8, num_decoder_layers=2,
                        num_learnable_points=2, num_groups=2, motion_layers=1, motion_interaction_agents=4,
                        num_modes=3, future_steps=4, history_length=2),
}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise BadInput(f"unknown model preset {name!r}", "one of " + ", ".join(PRESETS))
    return PRESETS[name]
