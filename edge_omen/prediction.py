"""What the forecasting model says about one agent at one keyframe.

Produced by the model (edge_omen/model), consumed by metrics, pseudo-labelling, replay selection and
the pictures. Everything is in the ego frame (base_link) of the keyframe the prediction was made at.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Prediction:
    track_id: int  # stable across keyframes of one sequence (the model's instance bank)
    label: str
    score: float  # detection confidence in [0, 1]
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # length, width, height
    yaw: float
    velocity: tuple[float, float]
    modes: np.ndarray  # (K, T, 2) future xy positions, modes sorted by mode score, descending
    mode_scores: np.ndarray  # (K,) probabilities, descending
    keypoints: np.ndarray | None = None  # (N_K, 3) the 3D keypoints the detector sampled with
    motion_query: np.ndarray | None = None  # (D,) per-agent latent of the motion head (replay selection)
