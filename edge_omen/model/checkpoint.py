"""Model checkpoints that load without unpickling anything.

A checkpoint is a `torch.save` archive holding only tensors and one JSON string:
    {"format": "edge-omen-model", "version": 1, "meta": "<json>", "state_dict": {name: tensor},
     "extra": {name: tensor or plain data}, "sha256": "<hex>"}   (extra: optimiser / scheduler state of a
     resumable run; sha256: of meta and state_dict, since torch's zip reader checks no CRC and a flipped
     bit in a weight would otherwise load; files from before it load unchecked)
`meta` records the ordered class list, the model config, the SIM_VERSION of the training data (None for
real data), the training history and scores. Loading uses `torch.load(weights_only=True)`, which refuses
any pickled Python object; that refusal becomes a BadInput naming the file. Writes are atomic
(durable.atomic_write): a crash leaves the old checkpoint or the new one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import time
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..durable import atomic_write
from ..errors import BadInput, UnsupportedVersion, require_file
from .config import ModelConfig
from .sparse_drive import SparseDrive

FORMAT = "edge-omen-model"
VERSION = 1
ZIP_MAGIC = b"PK\x03\x04"


@dataclass
class CheckpointMeta:
    classes: list[str]
    model_config: dict[str, Any]
    sim_version: str | None = None  # of the data the weights were trained on
    stages: list[int] = field(default_factory=list)  # training stages this checkpoint has been through
    history: list[dict[str, Any]] = field(default_factory=list)  # per-epoch summaries, oldest first
    scores: dict[str, Any] = field(default_factory=dict)  # evaluation results, if any
    train: dict[str, Any] = field(default_factory=dict)  # how it was trained (command, data, time)
    created_unix: float = 0.0

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: object) -> CheckpointMeta:
        try:
            return cls(**d)
        except TypeError as e:
            raise BadInput(f"{where}: checkpoint metadata is malformed: {e}") from None


def save_checkpoint(path: str | os.PathLike[str], model: SparseDrive, meta: CheckpointMeta,
                    extra: dict[str, Any] | None = None, half: bool = False) -> None:
    """Write atomically. half=True stores floating-point weights as float16 (for shipping; loads as float32)."""
    meta.classes = list(model.classes)
    meta.model_config = model.cfg.to_dict()
    meta.created_unix = meta.created_unix or time.time()
    state = {k: (v.detach().half() if half and v.is_floating_point() else v.detach()).cpu().contiguous()
             for k, v in model.state_dict().items()}  # CPU tensors: a checkpoint loads on any machine
    meta_json = json.dumps(meta.__dict__, sort_keys=True)
    payload = {"format": FORMAT, "version": VERSION, "meta": meta_json, "state_dict": state, "extra": _on_cpu(extra or {}),
               "sha256": content_digest(meta_json, state)}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write(path, buf.getvalue())


def _on_cpu(obj: Any) -> Any:
    """Every tensor in nested dicts / lists (an optimiser's state of a GPU run) as a CPU tensor."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_on_cpu(v) for v in obj)
    return obj


def content_digest(meta_json: str, state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of the metadata and of every weight's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256(meta_json.encode())
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _read(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(path)
    require_file(path, "model checkpoint")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != ZIP_MAGIC:  # torch.save's archive; a legacy pickle or anything else is refused unread
        raise BadInput(f"{path} is not an {FORMAT} checkpoint (not a torch zip archive: it starts with {head!r})",
                       "pass a checkpoint written by edge-omen train or step")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch warns about foreign pickle protocols before refusing them
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise BadInput(f"{path} holds a pickled Python object, which edge-omen refuses to load ({first})",
                       "checkpoints hold only tensors and JSON; re-export it with edge-omen") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as e:
        first = str(e).split(". ")[0].strip() or type(e).__name__  # torch appends paragraphs of advice
        raise BadInput(f"{path} is not a readable checkpoint: {first}",
                       "it is truncated or corrupt: copy or train it again") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise BadInput(f"{path} is not an {FORMAT} checkpoint")
    if obj.get("version") != VERSION:
        raise UnsupportedVersion(f"{path}: checkpoint version {obj.get('version')} (this build reads {VERSION})")
    if not isinstance(obj.get("meta"), str) or not isinstance(obj.get("state_dict"), dict):
        raise BadInput(f"{path}: checkpoint lacks its metadata or weights")
    want = obj.get("sha256")
    if want is not None and (not all(isinstance(t, torch.Tensor) for t in obj["state_dict"].values())
                             or content_digest(obj["meta"], obj["state_dict"]) != want):
        raise BadInput(f"{path} is damaged: its weights and metadata do not hash to the SHA-256 it was written "
                       "with", "copy it again, or train it again")
    return obj


def read_meta(path: str | os.PathLike[str]) -> CheckpointMeta:
    """Only the metadata (classes, config, SIM_VERSION, history, scores)."""
    obj = _read(path)
    return CheckpointMeta.from_dict(json.loads(obj["meta"]), path)


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[SparseDrive, CheckpointMeta, dict[str, Any]]:
    """-> (model in eval mode, metadata, extra state)."""
    obj = _read(path)
    meta = CheckpointMeta.from_dict(json.loads(obj["meta"]), path)
    fields = dict(meta.model_config)
    fields.setdefault("dense_aux", False)  # written before the training-only dense head existed
    cfg = ModelConfig.from_dict(fields)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in obj["state_dict"].items()}
    anchors = state.get("bank.anchor")
    motion = state.get("motion.anchors")
    if anchors is None or motion is None:
        raise BadInput(f"{path}: checkpoint weights lack the anchors")
    model = SparseDrive(cfg, meta.classes, anchors=anchors, motion_anchors=motion)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise BadInput(f"{path}: weights do not fit the recorded model config: {str(e).splitlines()[0]}") from None
    model.eval()
    return model, meta, obj.get("extra") or {}
