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


def base_model_card() -> dict[str, Any]:
    """The provenance written when the model was shipped: command, minutes, data, scores."""
    return json.loads(BASE_MODEL.with_suffix(".json").read_text())
