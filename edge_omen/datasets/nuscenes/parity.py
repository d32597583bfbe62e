"""The project's detection AP and AMOTA against the devkit's DetectionEval / TrackingEval, on one dataset.

Both score the same predictions on the same ground truth: the sequences (project) and their nuScenes
export (devkit), restricted to the evaluated classes. What makes the two see the same thing: the export
writes placeholder point counts (no box dropped for "no lidar points"), a LIDAR_TOP key frame whose ego
pose is the keyframe's (the ranges are measured from the same point), the annotations in keyframe box
order (equal distances go to the same box) and a custom split holding exactly the exported scenes.
The devkit averages mAP over its 10 classes, absent ones at 0; we compare per class and take the mean
over the evaluated classes on both sides. docs/nuscenes.md lists the differences left.

`perturbed_predictions` makes predictions that exercise the metrics from the ground truth: centres
off by ~0.1-2.5 m (so the four AP thresholds disagree), misses, false positives, scores loosely tied
to the error, and identity switches.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ... import durable
from ...metrics.classes import canonical
from ...metrics.detection import detection_ap
from ...metrics.evaluate import SequenceFrames, gt_layout, prediction_layout
from ...metrics.layout import load_ground_truth, load_predictions
from ...metrics.tracking import amota
from ...prediction import Prediction
from .classes import DEVKIT_NAME, PAPER_CLASSES
from .devkit import run_devkit
from .submission import Scene, results

HORIZON_STEPS = 1  # detection and tracking only: one future point per mode is enough


def perturbed_predictions(sequences: Sequence[SequenceFrames], seed: int = 0, miss_rate: float = 0.15,
                          false_positives_per_frame: float = 1.0, switch_rate: float = 0.1,
                          classes: Sequence[str] = PAPER_CLASSES) -> dict[str, dict[int, list[Prediction]]]:
    """Deterministic, model-like predictions of the ground truth of `classes` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    sigmas = np.array([0.1, 0.3, 0.7, 1.5, 2.5])
    out: dict[str, dict[int, list[Prediction]]] = {}
    next_id = 1_000_000
    for seq in sequences:
        frames: dict[int, list[Prediction]] = {}
        renamed: dict[int, int] = {}
        for t, boxes in zip(seq.timestamps_ns, seq.boxes):
            preds = []
            for b in boxes or ():
                if b.label not in classes or rng.random() < miss_rate:
                    continue
                if rng.random() < switch_rate:  # from here on this track carries a new id
                    renamed[b.track_id] = next_id
                    next_id += 1
                err = rng.normal(0.0, rng.choice(sigmas), 2)
                centre = (b.center[0] + err[0], b.center[1] + err[1], b.center[2])
                score = float(np.clip(0.9 - 0.2 * np.hypot(*err) + rng.normal(0, 0.1), 0.02, 0.99))
                preds.append(_prediction(renamed.get(b.track_id, b.track_id), b.label, score, centre, b.size,
                                         b.yaw + rng.normal(0, 0.1), b.velocity))
            for _ in range(rng.poisson(false_positives_per_frame)):
                label = str(rng.choice(list(classes)))
                r, a = rng.uniform(3, 45), rng.uniform(-math.pi, math.pi)
                preds.append(_prediction(next_id, label, float(rng.uniform(0.02, 0.6)),
                                         (r * math.cos(a), r * math.sin(a), 0.8), (2.0, 1.0, 1.5), a, (0.0, 0.0)))
                next_id += 1
            frames[t] = preds
        out[seq.sequence_id] = frames
    return out


def _prediction(track_id: int, label: str, score: float, centre: tuple[float, float, float],
                size: tuple[float, float, float], yaw: float, velocity: tuple[float, float]) -> Prediction:
    modes = np.tile(np.array(centre[:2]), (1, HORIZON_STEPS, 1))  # (K=1, T, 2)
    return Prediction(track_id=track_id, label=label, score=score, center=centre, size=size, yaw=float(yaw),
                      velocity=(float(velocity[0]), float(velocity[1])), modes=modes, mode_scores=np.ones(1))


@dataclass(frozen=True)
class ClassParity:
    project_ap: float
    devkit_ap: float
    project_ap_per_threshold: dict[str, float]
    devkit_ap_per_threshold: dict[str, float]
    project_amota: float
    devkit_amota: float
    num_gt_project: int
    num_gt_devkit: int


@dataclass(frozen=True)
class ParityReport:
    per_class: dict[str, ClassParity]  # project class names

    def _mean(self, attr: str) -> float:
        """Mean over the evaluated classes that have GT and a value (the devkit's own mAP also averages
        absent classes, at 0)."""
        vals = [getattr(c, attr) for c in self.per_class.values() if c.num_gt_project and
                not math.isnan(getattr(c, attr))]
        return float(np.mean(vals)) if vals else float("nan")

    def _max_difference(self, ours: str, theirs: str) -> float:
        """Largest |ours - theirs| over classes with GT; nan on both sides is agreement, on one side inf."""
        out = 0.0
        for c in self.per_class.values():
            a, b = getattr(c, ours), getattr(c, theirs)
            if c.num_gt_project and not (math.isnan(a) and math.isnan(b)):
                out = max(out, math.inf if math.isnan(a) or math.isnan(b) else abs(a - b))
        return out

    @property
    def max_ap_difference(self) -> float:
        return self._max_difference("project_ap", "devkit_ap")

    @property
    def max_amota_difference(self) -> float:
        return self._max_difference("project_amota", "devkit_amota")

    def to_dict(self) -> dict[str, Any]:
        def j(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {"per_class": {k: {f: (j(v) if isinstance(v, float) else v) for f, v in vars(c).items()}
                              for k, c in self.per_class.items()},
                "mAP": {"project": j(self._mean("project_ap")), "devkit": j(self._mean("devkit_ap"))},
                "AMOTA": {"project": j(self._mean("project_amota")), "devkit": j(self._mean("devkit_amota"))},
                "max_ap_difference": self.max_ap_difference, "max_amota_difference": self.max_amota_difference}


def write_results(scenes: Sequence[Scene], predictions: Mapping[str, Mapping[int, Sequence[Prediction]]],
                  workdir: Path, split: str, tracking_classes: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Write the result files into `workdir` -> the devkit tasks that score them (detection, tracking).

    tracking_classes: the classes TrackingEval scores (default: all seven); it takes seconds per class."""
    files = results(scenes, predictions)
    durable.atomic_write_json(workdir / "detection.json", files.detection)
    durable.atomic_write_json(workdir / "tracking.json", files.tracking)
    tasks: list[dict[str, Any]] = [
        {"task": kind, "results": str(workdir / f"{kind}.json"), "split": split, "output_dir": str(workdir / kind)}
        for kind in ("detection", "tracking")]
    if tracking_classes is not None:
        tasks[1]["classes"] = [DEVKIT_NAME[c] for c in tracking_classes if c in DEVKIT_NAME]
    return tasks


def report(scenes: Sequence[Scene], predictions: Mapping[str, Mapping[int, Sequence[Prediction]]],
           dk_detection: dict[str, Any], dk_tracking: dict[str, Any],
           classes: Sequence[str] = PAPER_CLASSES) -> ParityReport:
    """The project's scores of `predictions` on `scenes`, beside the devkit's answers to `write_results`' tasks."""
    classes = [c for c in classes if c in DEVKIT_NAME]
    frames = [s.frames for s in scenes]
    gt = load_ground_truth(gt_layout(frames))
    preds = load_predictions(prediction_layout(frames, predictions, HORIZON_STEPS), gt)
    det = detection_ap(gt, preds, classes=classes)
    trk = amota(gt, preds, classes=classes)
    out = {}
    for c in classes:
        cat, name = canonical(c), DEVKIT_NAME[c]
        dk_amota = dk_tracking["amota"].get(name)  # None: not scored (or no GT)
        out[c] = ClassParity(
            project_ap=det.per_class[cat], devkit_ap=float(dk_detection["mean_dist_aps"][name]),
            project_ap_per_threshold={f"{th:g}": v for th, v in det.ap[cat].items()},
            devkit_ap_per_threshold=dict(dk_detection["label_aps"][name]),
            project_amota=trk.per_class[cat].amota if name in dk_tracking["amota"] else float("nan"),
            devkit_amota=float("nan") if dk_amota is None else float(dk_amota),
            num_gt_project=det.num_gt[cat], num_gt_devkit=int(dk_detection["num_gt"].get(name, 0)))
    return ParityReport(out)


def compare(dataroot: Path, version: str, split: str, scenes: Sequence[Scene],
            predictions: Mapping[str, Mapping[int, Sequence[Prediction]]],
            classes: Sequence[str] = PAPER_CLASSES, workdir: Path | None = None,
            extra_tasks: Sequence[dict[str, Any]] = (), tracking_classes: Sequence[str] | None = None
            ) -> tuple[ParityReport, list[Any]]:
    """Score `predictions` with the project's metrics on `scenes` and with the devkit on their export (one
    devkit run, which also answers `extra_tasks`, e.g. a dump) -> (report, answers to extra_tasks).
    AMOTA is compared for `tracking_classes` (default: every evaluated class)."""
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        tasks = write_results(scenes, predictions, Path(tmp), split, tracking_classes)
        answers = run_devkit(dataroot, version, [*extra_tasks, *tasks])
    *extra, dk_det, dk_trk = answers
    return report(scenes, predictions, dk_det, dk_trk, classes), extra
