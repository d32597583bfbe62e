"""How big one experiment run is: data per step, buffer, epochs, how many steps, where the base model comes from.

N_replay / N_S stays near the paper's 30 / 300 (a tenth) in every size but `tiny`, which only checks the
pipeline. Time estimates are in docs/experiments.md with how they were measured.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

from ..errors import UsageError


@dataclass(frozen=True)
class Size:
    name: str
    preset: str  # the simulated rig (edge_omen.sim.rig)
    keyframes: int  # per sequence (2 Hz)
    sequences: int  # N_S: sequences per step
    replay: int  # N_replay
    validation: int  # held-out sequences, every class labelled
    steps: int  # incremental steps after step 0 (per-class: at most 6; the group setting has 2 whatever this says)
    epochs: tuple[int, int]  # stage 1, stage 2, the same for every method row and step
    clip_length: int
    filter: Literal["segmenter", "masks"]  # OMEN's filter: the shipped segmenter, or the simulator's own masks
    base: Literal["shipped", "tiny"]  # the step-0 car model: the shipped one, or an untrained tiny one (tests)
    group_base_epochs: tuple[int, int]  # the group setting's step 0 (vehicles), trained by the harness

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


SIZES: dict[str, Size] = {s.name: s for s in (
    Size("tiny", "tiny", 8, 2, 1, 1, 2, (1, 1), 4, "masks", "tiny", (1, 1)),
    Size("quick", "surround", 20, 20, 2, 4, 1, (1, 1), 8, "segmenter", "shipped", (2, 1)),
    Size("default", "surround", 20, 50, 5, 8, 3, (1, 1), 8, "segmenter", "shipped", (2, 1)),
    Size("full", "surround", 40, 300, 30, 50, 6, (10, 2), 8, "segmenter", "shipped", (30, 30)),
)}


def size(name: str) -> Size:
    if name not in SIZES:
        raise UsageError(f"unknown size {name!r}", "one of " + ", ".join(SIZES))
    return SIZES[name]
