"""Which clips go into which batch, per epoch: deterministic from (seed, epoch), shardable over ranks.

The global batch has `batch_size x world_size` slots; each slot is a *stream* that walks whole sequences
clip by clip in time order (the image cache then reads each sequence once per epoch, and consecutive
steps of a stream see consecutive parts of a drive, as SparseDrive's training does). Sequences are
shuffled per epoch and dealt to the shortest stream; an epoch has as many batches as the shortest stream
has clips. Rank r takes streams [r*B, (r+1)*B). Batch k of an epoch is always the same, so a resumed run
can skip to it.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

ClipId = tuple[int, int]  # (sequence, start keyframe)


class ClipSampler:
    def __init__(self, clips: list[ClipId], batch_size: int, seed: int = 0, rank: int = 0, world_size: int = 1) -> None:
        if batch_size < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad sampler geometry: batch {batch_size}, rank {rank} of {world_size}")
        self.clips = list(clips)
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world_size = world_size

    def batches(self, epoch: int) -> list[list[ClipId]]:
        rng = np.random.default_rng([self.seed, epoch])
        n_streams = self.batch_size * self.world_size
        by_seq: dict[int, list[ClipId]] = defaultdict(list)
        for c in sorted(self.clips):
            by_seq[c[0]].append(c)
        streams: list[list[ClipId]] = [[] for _ in range(n_streams)]
        if len(by_seq) >= n_streams:
            for s in rng.permutation(sorted(by_seq)):
                min(streams, key=len).extend(by_seq[int(s)])
        else:  # fewer sequences than slots: deal clips, not sequences
            for j, i in enumerate(rng.permutation(len(self.clips))):
                streams[j % n_streams].append(self.clips[int(i)])
        n = min(len(s) for s in streams)
        mine = streams[self.rank * self.batch_size:(self.rank + 1) * self.batch_size]
        return [[s[k] for s in mine] for k in range(n)]
