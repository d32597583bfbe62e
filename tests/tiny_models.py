"""Tiny model checkpoints for tests that need a real, loadable model but not a trained one."""

from pathlib import Path

import torch

from edge_omen.model.checkpoint import CheckpointMeta, save_checkpoint
from edge_omen.model.config import preset
from edge_omen.model.sparse_drive import SparseDrive


def tiny_checkpoint(path: Path, classes=("car",), seed: int = 0) -> Path:
    torch.manual_seed(seed)
    save_checkpoint(path, SparseDrive(preset("tiny"), list(classes)), CheckpointMeta(classes=list(classes),
                                                                                      model_config={}))
    return path
