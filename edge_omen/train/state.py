"""What a resume file holds besides weights and optimiser: bank states in flight and the RNG states.

Both training loops (train/loop.py, continual/trainer.py) stop between two keyframes of a clip, so the
instance-bank state the last keyframe left must be saved and handed to the next one. A resume file is a
checkpoint (tensors and plain data only, loaded with weights_only=True), so the states go in as dicts
of CPU tensors (whatever device trained: ranks exchange them, and a resume may run elsewhere) and the
numpy / Python RNG states as JSON.
"""

from __future__ import annotations

import json
import random
from typing import Any

import numpy as np
import torch

from ..model.instance_bank import BankState


def bank_to_dict(s: BankState | None) -> dict[str, torch.Tensor]:
    return {} if s is None else {k: v.detach().to("cpu", copy=True) for k, v in s.__dict__.items()}


def bank_from_dict(d: dict[str, torch.Tensor], device: torch.device | None = None) -> BankState | None:
    return BankState(**{k: v.to(device) for k, v in d.items()}) if d else None


def merge_banks(states: list[BankState | None]) -> BankState | None:
    """The micro-batches' states as one state of the whole batch (rows in micro-batch order)."""
    if not states or states[0] is None:
        return None
    return BankState(**{k: torch.cat([getattr(s, k) for s in states]) for k in states[0].__dict__})  # type: ignore[union-attr]


def split_bank(state: BankState | None, micro_rows: list[list[int]]) -> list[BankState | None]:
    """A whole batch's state cut into micro-batches (any split: each row's state is its own)."""
    if state is None:
        return [None] * len(micro_rows)
    return [state.select(torch.tensor(rows, device=state.feature.device)) for rows in micro_rows]


def rng_state() -> dict[str, Any]:
    """torch (CPU, and CUDA once a GPU was used: dropout draws there), numpy and Python's global RNG states."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()  # type: ignore[misc]
    out = {"torch": torch.get_rng_state(),
           "numpy": json.dumps([kind, [int(k) for k in keys], int(pos), int(has_gauss), float(gauss)]),
           "python": json.dumps(random.getstate())}
    if torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state()  # the current device's: one GPU per rank
    return out


def set_rng_state(d: dict[str, Any]) -> None:
    torch.set_rng_state(d["torch"])
    if "cuda" in d and torch.cuda.is_initialized():
        torch.cuda.set_rng_state(d["cuda"])
    kind, keys, pos, has_gauss, gauss = json.loads(d["numpy"])
    np.random.set_state((kind, np.asarray(keys, np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = json.loads(d["python"])
    random.setstate((version, tuple(internal), gauss_next))
