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


def confident_car_checkpoint(path: Path) -> Path:
    """A tiny car model that calls every anchor a confident car: proposals everywhere."""
    from edge_omen.model.decoder import CNS

    torch.manual_seed(0)
    model = SparseDrive(preset("tiny"), ["car"])
    with torch.no_grad():
        for layer in model.layers:
            layer.refine.cls[-1].bias.fill_(2.0)
            layer.refine.quality[-1].bias[CNS] = 2.0
    save_checkpoint(path, model, CheckpointMeta(["car"], {}, train={"config": {"lr_stage1": 1e-3, "lr_stage2": 5e-4}}))
    return path
