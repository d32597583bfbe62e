"""The compact SparseDrive (spec/model.md): detection, tracking by query propagation, motion forecasting.

Read in this order: config -> box -> encoder -> anchors -> keypoints -> aggregation -> decoder ->
instance_bank -> motion -> sparse_drive (the model) -> matching -> losses -> inputs -> inference ->
checkpoint.
"""

from .checkpoint import CheckpointMeta, load_checkpoint, read_meta, save_checkpoint
from .config import ModelConfig
from .inference import Tracker, decode, predict_sequence
from .instance_bank import BankState
from .losses import LossNorm, Targets, total_loss
from .sparse_drive import FrameInput, FrameOutput, SparseDrive

__all__ = [
    "BankState", "CheckpointMeta", "FrameInput", "FrameOutput", "LossNorm", "ModelConfig", "SparseDrive",
    "Targets", "Tracker", "decode", "load_checkpoint", "predict_sequence", "read_meta", "save_checkpoint",
    "total_loss",
]
