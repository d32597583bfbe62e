"""Running a trained model over a sequence: keyframes in time order, the instance bank carried along, and
each keyframe's detections decoded into `Prediction` records (ego frame of that keyframe).

Score = max class probability x centerness probability (Sparse4Dv3). Every returned detection has a
track id (the bank gives one to each slot that reaches `track_threshold`, and `min_score` is never below
it). Modes are sorted by mode score, descending; mode scores are the softmax over the K mode logits.

`nms_radius_m` > 0 adds a bird's-eye circle NMS (CenterPoint's): a detection whose centre lies within
that distance of a better-scoring one of the same class is dropped. Sparse4D needs none once its
one-to-one matching has taught the queries to suppress duplicates; a briefly trained model has not
learned that yet (docs/model.md measures it), so it is an option, off by default. The radius a model
was shipped with lives in its config (`nms_radius_m`, set by `train --nms-radius`); `None` below means
that one, so every caller (eval, predict, pseudo-labels, the daemon's gate) decodes the same way.
"""

from __future__ import annotations

import os
from typing import Iterator

import numpy as np
import torch

from ..errors import UsageError
from ..prediction import Prediction
from ..sequence.reader import SequenceReader
from ..sequence.records import Keyframe
from .box import decode_box
from .inputs import frame_input
from .instance_bank import BankState
from .sparse_drive import FrameOutput, SparseDrive

DEFAULT_MIN_SCORE = 0.05
DEFAULT_MAX_DETECTIONS = 100


def circle_nms(centres: np.ndarray, labels: np.ndarray, radius_m: float) -> np.ndarray:
    """centres (N, 2) and labels (N,), best first -> bool (N,) kept."""
    keep = np.ones(len(centres), dtype=bool)
    for i in range(len(centres)):
        if keep[i]:
            near = np.hypot(*(centres[i + 1:] - centres[i]).T) <= radius_m
            keep[i + 1:] &= ~(near & (labels[i + 1:] == labels[i]))
    return keep


def decode(out: FrameOutput, classes: list[str], b: int = 0, min_score: float = DEFAULT_MIN_SCORE,
           max_detections: int = DEFAULT_MAX_DETECTIONS, nms_radius_m: float = 0.0) -> list[Prediction]:
    """Batch element b of a frame's output -> predictions, best score first (decoded on the host, whatever
    device ran the model)."""
    def host(t: torch.Tensor) -> torch.Tensor:
        return t[b].detach().cpu()

    score = host(out.score)  # (N,)
    order = torch.argsort(score, descending=True)
    order = order[score[order] >= min_score]
    labels = host(out.cls[-1]).argmax(dim=-1)  # (N,)
    boxes = host(out.boxes[-1]).numpy()
    track_id, keypoints = host(out.track_id), host(out.keypoints)
    motion_query = None if out.motion_query is None else host(out.motion_query).numpy()
    trajectories = None if out.trajectories is None else host(out.trajectories).numpy()
    mode_logits = None if out.mode_logits is None else host(out.mode_logits)
    if nms_radius_m > 0:
        kept = circle_nms(boxes[order.numpy(), :2].astype(np.float64), labels[order].numpy(), nms_radius_m)
        order = order[torch.from_numpy(kept)]
    order = order[:max_detections]
    preds = []
    for i in order.tolist():
        fields = decode_box(boxes[i])
        centre = np.asarray(fields["center"][:2])
        if trajectories is not None and mode_logits is not None:
            probs = mode_logits[i].softmax(dim=-1).numpy()  # (K,)
            rank = np.argsort(-probs, kind="stable")
            modes = trajectories[i][rank] + centre  # (K, T, 2)
            mode_scores = probs[rank]
        else:
            modes, mode_scores = np.zeros((0, 0, 2)), np.zeros(0)
        preds.append(Prediction(
            track_id=int(track_id[i]),
            label=classes[int(labels[i])],
            score=float(score[i]),
            center=fields["center"],  # type: ignore[arg-type]
            size=fields["size"],  # type: ignore[arg-type]
            yaw=float(fields["yaw"]),  # type: ignore[arg-type]
            velocity=fields["velocity"],  # type: ignore[arg-type]
            modes=modes.astype(np.float32),
            mode_scores=mode_scores.astype(np.float32),
            keypoints=keypoints[i].numpy().astype(np.float32),
            motion_query=None if motion_query is None else motion_query[i].astype(np.float32),
        ))
    return preds


class Tracker:
    """Feeds keyframes of one sequence, in order, to the model and keeps its instance bank between them."""

    def __init__(self, model: SparseDrive, cameras: tuple[str, ...], min_score: float = DEFAULT_MIN_SCORE,
                 max_detections: int = DEFAULT_MAX_DETECTIONS, nms_radius_m: float | None = None) -> None:
        if min_score < model.cfg.track_threshold:
            raise UsageError(f"a minimum score of {min_score:g} is below the model's track threshold "
                             f"{model.cfg.track_threshold:g}: detections below it are not tracked",
                             f"ask for {model.cfg.track_threshold:g} or more")
        self.model = model.eval()
        self.cameras = cameras
        self.min_score = min_score
        self.max_detections = max_detections
        self.nms_radius_m = model.cfg.nms_radius_m if nms_radius_m is None else nms_radius_m
        self.state: BankState | None = None

    def reset(self) -> None:
        self.state = None

    @torch.no_grad()
    def step(self, kf: Keyframe, where: str = "") -> tuple[list[Prediction], FrameOutput]:
        frame = frame_input(kf, self.cameras, self.model.image_hw, where, self.model.map_range_m)
        out, self.state = self.model(frame.to(self.model.device), self.state)
        return decode(out, self.model.classes, 0, self.min_score, self.max_detections, self.nms_radius_m), out


def predict_sequence(model: SparseDrive, path: str | os.PathLike[str], min_score: float = DEFAULT_MIN_SCORE,
                     max_detections: int = DEFAULT_MAX_DETECTIONS, nms_radius_m: float | None = None
                     ) -> Iterator[tuple[Keyframe, list[Prediction]]]:
    """Every keyframe of a sequence file with its predictions, in time order."""
    reader = SequenceReader(path)
    tracker = Tracker(model, tuple(reader.meta.cameras), min_score, max_detections, nms_radius_m)
    for kf in reader.keyframes(with_gt=False):
        preds, _ = tracker.step(kf, str(path))
        yield kf, preds
