"""The stage-2 sampler: every clip of the step's own data once per epoch, plus replay clips for a fixed
share of the samples (method.md §4: about 25 % of each batch).

With N new clips, R = round(N * f / (1 - f)) replay clips join the epoch, so R / (N + R) is f up to
one clip; they sit at evenly spaced positions of the epoch's sample order, so every stretch of
batches holds its share (with 2 clips per batch, every other batch holds one replay clip). New clips
come sequence by sequence (sequences shuffled per epoch, clips in time order), as train.sampler's
streams do; replay sequences are shuffled per epoch and cycled when more clips are needed than they
hold. Deterministic per (seed, epoch); the last batch may be short.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from ..train.sampler import ClipId

REPLAY_FRACTION = 0.25


def _by_sequence_order(clips: list[ClipId], rng: np.random.Generator) -> list[ClipId]:
    by_seq: dict[int, list[ClipId]] = defaultdict(list)
    for c in sorted(clips):
        by_seq[c[0]].append(c)
    return [c for s in rng.permutation(sorted(by_seq)) for c in by_seq[int(s)]]


class ReplayMixSampler:
    def __init__(self, new_clips: list[ClipId], replay_clips: list[ClipId], batch_size: int,
                 fraction: float = REPLAY_FRACTION, seed: int = 0) -> None:
        if batch_size < 1 or not 0.0 <= fraction < 1.0:
            raise ValueError(f"bad replay mix: batch {batch_size}, fraction {fraction}")
        overlap = {c[0] for c in new_clips} & {c[0] for c in replay_clips}
        if overlap:
            raise ValueError(f"sequences {sorted(overlap)} are both new and replay")
        self.new_clips, self.replay_clips = list(new_clips), list(replay_clips)
        self.batch_size, self.fraction, self.seed = batch_size, fraction, seed

    def replay_count(self) -> int:
        if not self.replay_clips or not self.new_clips:
            return 0
        return int(round(len(self.new_clips) * self.fraction / (1.0 - self.fraction)))

    def batches(self, epoch: int) -> list[list[ClipId]]:
        rng = np.random.default_rng([self.seed, epoch, 2])
        new = _by_sequence_order(self.new_clips, rng)
        r = self.replay_count()
        replay: list[ClipId] = []
        while len(replay) < r:
            replay += _by_sequence_order(self.replay_clips, rng)
        replay = replay[:r]
        total = len(new) + r
        order: list[ClipId] = []
        ni = ri = 0
        for p in range(total):  # position p holds a replay clip when floor((p+1) r / total) steps up
            if r and (p + 1) * r // total > p * r // total:
                order.append(replay[ri])
                ri += 1
            else:
                order.append(new[ni])
                ni += 1
        return [order[i:i + self.batch_size] for i in range(0, total, self.batch_size)]
