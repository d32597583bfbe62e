"""The base car model the repository ships: what the demo provisions vehicles with and the benchmark
starts from. How it was trained, and its scores, are in docs/model.md and in base_car.json beside it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import InputMissing

WEIGHTS = Path(__file__).parent / "weights"
BASE_MODEL = WEIGHTS / "base_car.pt"


def base_model_path() -> Path:
    if not BASE_MODEL.is_file():
        raise InputMissing(BASE_MODEL, "the shipped base model",
                           "the package carries it once it is trained: see docs/model.md; `edge-omen demo --tiny` needs none")
    return BASE_MODEL


def untrained_tiny_car(path: Path) -> Path:
    """The stand-in for the base model in pipeline checks (the demo's and the experiments' tiny sizes): a
    loadable car model, not a good one: the tiny preset with seeded weights."""
    import torch

    from .. import durable
    from ..sim import SIM_VERSION
    from .checkpoint import CheckpointMeta, save_checkpoint
    from .config import preset
    from .sparse_drive import SparseDrive

    durable.make_dirs(path.parent)
    torch.manual_seed(0)
    save_checkpoint(path, SparseDrive(preset("tiny"), ["car"]), CheckpointMeta(["car"], {}, sim_version=SIM_VERSION))
    return path


def base_model_card() -> dict[str, Any]:
    """The provenance written when the model was shipped: command, minutes, data, scores."""
    return json.loads(BASE_MODEL.with_suffix(".json").read_text())
