"""Motion queries of labelled objects (method.md §3), and per-frame image features, for replay selection.

The model runs over a whole sequence in time order, as at inference (the bank tracks). At each keyframe
every label with a positive weight (ground truth, or a confirmed pseudo-label) is matched to one
prediction with the training's Hungarian assignment (edge_omen.model.matching), and that prediction's
motion query (docs/model.md: `instance_feature + anchor_embedding` after the motion head's interaction
blocks) is kept with the label's class. An object is counted once per keyframe it is labelled in, matched
or not: a keyframe with more labels than the model has queries leaves some unmatched, and which ones
depends on the model's outputs, but whether a sequence holds a class must not.

For the image-diversity strategy, a frame's feature is the encoder's coarsest FPN level averaged over
space, one vector per camera, concatenated (**ours**: the model's own encoder stands in for DINOv3).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import BadInput
from ..model.inputs import frame_input
from ..model.matching import hungarian
from ..model.sparse_drive import SparseDrive
from ..sequence.reader import SequenceReader
from ..train.data import SequenceIndex, frame_targets


@dataclass(frozen=True)
class SequenceQueries:
    path: Path
    sequence_id: str
    labels: tuple[str, ...]  # class of each matched object occurrence
    queries: np.ndarray  # (M, D) float32 motion queries, one per entry of `labels`
    features: np.ndarray | None  # (F, C * D_f) float32 per-keyframe image features, or None
    objects: Mapping[str, int]  # labelled objects per class, matched or not

    def of(self, cls: str) -> np.ndarray:
        return self.queries[np.array([c == cls for c in self.labels], bool)] if self.labels else self.queries[:0]

    def count(self, cls: str) -> int:
        """Labelled objects of `cls` (occurrences over keyframes)."""
        return self.objects.get(cls, 0)


@torch.no_grad()
def sequence_queries(model: SparseDrive, index: SequenceIndex, with_features: bool = False,
                     on_keyframe: Callable[[], None] | None = None) -> SequenceQueries:
    """index: the sequence's labels as training sees them (train.data.build_index with its label source)."""
    model.eval()
    cams = tuple(index.meta.cameras)
    steps, max_range = model.cfg.future_steps, model.cfg.max_range_m
    state = None
    labels: list[str] = []
    objects: Counter[str] = Counter()
    queries: list[np.ndarray] = []
    features: list[np.ndarray] = []
    pos = -1
    for pos, kf in enumerate(SequenceReader(index.path).keyframes(with_gt=False)):
        if pos >= len(index) or index.timestamps_ns[pos] != kf.timestamp_ns:
            raise BadInput(f"{index.path}: keyframe {kf.index} does not match the sequence's label index")
        frame = frame_input(kf, cams, model.image_hw, str(index.path), model.map_range_m).to(model.device)
        out, state = model(frame, state)
        targets = frame_targets(index, pos, model.classes, steps, max_range).to(model.device)
        keep = targets.weights > 0
        if keep.any():
            objects.update(model.classes[int(c)] for c in targets.labels[keep])
            pred, gt = hungarian(out.cls[-1][0], out.boxes[-1][0], targets.labels[keep], targets.boxes[keep])
            assert out.motion_query is not None
            queries.append(out.motion_query[0, pred].cpu().numpy().astype(np.float32))  # (m, D)
            labels.extend(model.classes[int(c)] for c in targets.labels[keep][gt])
        if with_features:
            coarse = model.encoder(frame.images)[-1]  # (N_cam, F, h, w)
            features.append(coarse.mean(dim=(-2, -1)).reshape(-1).cpu().numpy().astype(np.float32))
        if on_keyframe:
            on_keyframe()
    if pos + 1 != len(index):
        raise BadInput(f"{index.path}: {pos + 1} keyframes read, the label index has {len(index)}")
    d = model.cfg.embed_dim
    return SequenceQueries(index.path, index.meta.sequence_id, tuple(labels),
                           np.concatenate(queries) if queries else np.zeros((0, d), np.float32),
                           np.stack(features) if with_features and features else None, dict(objects))
