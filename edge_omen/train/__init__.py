"""Training the model: clips of sequences with their targets (data), batches (sampler), the loop (loop)."""

from .data import ClipDataset, collate
from .loop import TrainConfig, build_model, train
from .sampler import ClipSampler

__all__ = ["ClipDataset", "ClipSampler", "TrainConfig", "build_model", "collate", "train"]
