"""The evaluation core: sequences + the model's predictions -> every metric, in one report.

    frames = [read_sequence(p) for p in paths]          # labels and ego poses, no images
    report = evaluate_sequences(frames, predictions, classes=["car", "pedestrian"])
    report.summary()["All"]["mAP_f"], report.to_dict(), report.markdown()

`predictions` maps a sequence id to {keyframe timestamp_ns: [Prediction, ...]}, each Prediction in the
ego frame of its keyframe (edge_omen/prediction.py). Keyframes without an entry have no predictions.

What happens on the way:
- GT: every annotated box of every keyframe, moved into the world-fixed `map` frame with the keyframe's
  ego pose, in av2's GT layout (`gt_layout`): futures are then the same track in later keyframes, as av2
  builds them. A keyframe without labels becomes an empty frame (so futures stop there and predictions
  there are ignored). Sequences must be at 2 Hz (av2's 0.5 s step).
- Predictions: centres and every mode point moved into `map` the same way, modes cut to the forecast
  horizon, in av2's prediction layout (`prediction_layout`), track ids kept for AMOTA.
- `evaluate` then runs mAP_f (forecast.py), EPA (epa.py), detection AP (detection.py) and AMOTA
  (tracking.py) on those two layouts, restricted to `classes` (the classes learned so far).
The two layouts are what `edge-omen metrics` reads from files, so any tool's output scores the same way.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import BadInput
from ..prediction import Prediction
from ..sequence.reader import SequenceReader
from .classes import AV2_CATEGORIES, canonical, project_name
from .detection import DetectionResult, DetectionSettings, detection_ap
from .epa import EpaResult, EpaSettings, epa
from .forecast import ForecastResult, ForecastSettings, forecast_map, nanmean
from .layout import load_ground_truth, load_predictions
from .profiles import PROFILES
from .tracking import TrackingResult, TrackingSettings, amota

KEYFRAME_HZ = 2.0


@dataclass
class SequenceFrames:
    """What evaluation needs of one sequence: per keyframe its time, ego pose (4x4 base_link -> map) and
    annotations (None when the keyframe is not labelled)."""

    sequence_id: str
    timestamps_ns: list[int]
    ego_poses: list[np.ndarray]
    boxes: list[tuple[Any, ...] | None]
    annotated_classes: tuple[str, ...] = ()


def read_sequence(path: str | os.PathLike[str] | SequenceReader) -> SequenceFrames:
    """Labels and ego poses of a sequence file (images are not decoded)."""
    reader = path if isinstance(path, SequenceReader) else SequenceReader(path)
    meta = reader.meta
    if not math.isclose(meta.keyframe_hz, KEYFRAME_HZ):
        raise BadInput(f"{reader.path}: keyframes at {meta.keyframe_hz:g} Hz; the metrics need {KEYFRAME_HZ:g} Hz "
                       "(av2's 0.5 s step)")
    ts, poses, boxes = [], [], []
    for kf in reader.keyframes(with_images=False, with_gt=False):
        ts.append(kf.timestamp_ns)
        poses.append(kf.ego_pose.matrix())
        boxes.append(kf.boxes)
    reader.warn_if_torn(len(ts))
    return SequenceFrames(meta.sequence_id, ts, poses, boxes, tuple(meta.annotated_classes))


def _to_map(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) ego points -> map."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def gt_layout(sequences: Iterable[SequenceFrames]) -> dict[str, list[dict[str, Any]]]:
    """av2's GT layout (layout.py) in the map frame, one frame per keyframe."""
    out: dict[str, list[dict[str, Any]]] = {}
    for seq in sequences:
        if seq.sequence_id in out:
            raise BadInput(f"sequence id {seq.sequence_id!r} appears twice in the evaluation set")
        frames = []
        for t, pose, boxes in zip(seq.timestamps_ns, seq.ego_poses, seq.boxes):
            boxes = boxes or ()
            n = len(boxes)
            where = f"sequence {seq.sequence_id!r} keyframe at {t}"
            for b in boxes:
                problems = b.problems()
                if problems:
                    raise BadInput(f"{where}: box of track {b.track_id}: {'; '.join(problems)}")
            centres = _to_map(pose, np.array([b.center for b in boxes], dtype=np.float64).reshape(n, 3))
            yaw0 = math.atan2(pose[1, 0], pose[0, 0])
            vel = np.array([b.velocity for b in boxes], dtype=np.float64).reshape(n, 2) @ pose[:2, :2].T
            frames.append({
                "timestamp_ns": int(t),
                "track_id": [int(b.track_id) for b in boxes],
                "name": [canonical(b.label, f"{where} box of track {b.track_id}") for b in boxes],
                "translation_m": centres,
                "size": np.array([b.size for b in boxes], dtype=np.float64).reshape(n, 3),
                "yaw": np.array([b.yaw + yaw0 for b in boxes], dtype=np.float64),
                "velocity_m_per_s": np.concatenate([vel, np.zeros((n, 1))], axis=1),
                "label": np.array([AV2_CATEGORIES.index(canonical(b.label)) for b in boxes], dtype=np.int64),
                "ego_translation_m": np.tile(pose[:3, 3], (n, 1)),
                "ego_frame_translation_m": pose[:3, 3].copy(),
            })
        out[seq.sequence_id] = frames
    return out


def prediction_layout(sequences: Iterable[SequenceFrames], predictions: Mapping[str, Mapping[int, Sequence[Prediction]]],
                      horizon_steps: int) -> dict[str, dict[int, list[dict[str, Any]]]]:
    """av2's prediction layout in the map frame. Modes longer than horizon_steps are cut to it (a
    challenge submission of N steps); shorter ones are an error."""
    poses = {s.sequence_id: dict(zip(s.timestamps_ns, s.ego_poses)) for s in sequences}
    out: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for seq_id, frames in predictions.items():
        if seq_id not in poses:
            continue  # not in the evaluation set
        out[seq_id] = {}
        for t, preds in frames.items():
            pose = poses[seq_id].get(int(t))
            if pose is None:
                raise BadInput(f"predictions for sequence {seq_id!r} at timestamp_ns {t}: no such keyframe")
            agents = []
            for i, p in enumerate(preds):
                where = f"prediction {i} of sequence {seq_id!r} at timestamp_ns {t}"
                modes = np.asarray(p.modes, dtype=np.float64)
                if modes.ndim != 3 or modes.shape[2] != 2 or modes.shape[1] < horizon_steps:
                    raise BadInput(f"{where}: modes have shape {modes.shape}, need (K, >= {horizon_steps}, 2)")
                centre = _to_map(pose, np.asarray(p.center, dtype=np.float64))
                k = modes.shape[0]
                pts = np.concatenate([modes[:, :horizon_steps], np.full((k, horizon_steps, 1), p.center[2])], axis=-1)
                agents.append({
                    "current_translation_m": centre[:2],
                    "prediction_m": _to_map(pose, pts)[..., :2],
                    "score": np.asarray(p.mode_scores, dtype=np.float64),
                    "detection_score": float(p.score),
                    "name": p.label,
                    "track_id": int(p.track_id),
                })
            out[seq_id][int(t)] = agents
    return out


@dataclass
class EvaluationReport:
    """Every metric of one evaluation, classes named in the project's vocabulary where it has them."""

    classes: list[str]  # av2 categories evaluated
    forecast: ForecastResult
    epa: EpaResult
    detection: DetectionResult
    tracking: TrackingResult | None
    prediction_frames_ignored: int = 0  # prediction frames with no GT frame
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, dict[str, float]]:
        """{class (project name) or "All": {EPA, AP_f_static, AP_f_linear, AP_f_non-linear, mAP_f, AP, AMOTA}};
        "All" is the mean over classes (paper style), EPA's too."""
        rows: dict[str, dict[str, float]] = {}
        for c in self.classes:
            row = {"EPA": self.epa.per_class[c].epa if c in self.epa.per_class else float("nan")}
            for pr in PROFILES:
                row[f"AP_f_{pr}"] = self.forecast.cells[c][pr].mAP_F
            row["mAP_f"] = self.forecast.paper["per_class"][c]
            row["AP"] = self.detection.per_class.get(c, float("nan"))
            row["AMOTA"] = self.tracking.per_class[c].amota if self.tracking else float("nan")
            rows[project_name(c)] = row
        keys = list(next(iter(rows.values())).keys()) if rows else []
        rows["All"] = {k: nanmean(r[k] for r in rows.values()) for k in keys}
        return rows

    def to_dict(self) -> dict[str, Any]:
        summary = {c: {k: (None if math.isnan(v) else v) for k, v in r.items()} for c, r in self.summary().items()}
        return {"classes": [project_name(c) for c in self.classes], "summary": summary,
                "forecast": self.forecast.to_dict(), "epa": self.epa.to_dict(), "detection": self.detection.to_dict(),
                "tracking": self.tracking.to_dict() if self.tracking else None,
                "prediction_frames_ignored": self.prediction_frames_ignored, "notes": self.notes}

    def markdown(self) -> str:
        """A per-class table in percent, with the settings that produced it."""
        from .tables import percent

        s = self.summary()
        cols = list(next(iter(s.values())).keys()) if s else []
        lines = ["| class | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
        for c, r in s.items():
            lines.append(f"| {c} | " + " | ".join(percent(r[k]) for k in cols) + " |")
        lines += ["", f"mAP_f: {self.forecast.settings.describe()}. {self.epa.settings.describe()}.",
                  "Detection AP: nuScenes formula, centre distance 0.5 / 1 / 2 / 4 m. AMOTA: nuScenes, 2 m."]
        lines += self.notes
        return "\n".join(lines) + "\n"


def evaluate(gt_obj: Mapping[str, Any], pred_obj: Mapping[str, Any], classes: Iterable[str] | None = None,
             forecast: ForecastSettings | None = None, epa_settings: EpaSettings | None = None,
             detection: DetectionSettings | None = None, tracking: TrackingSettings | None = None) -> EvaluationReport:
    """Every metric from av2-layout GT and predictions (in memory). `classes`: default every GT class."""
    gt = load_ground_truth(gt_obj)
    preds = load_predictions(pred_obj, gt)
    cats = ([AV2_CATEGORIES[i] for i in sorted(set(gt.box_cat.tolist()))] if classes is None
            else list(dict.fromkeys(canonical(c, "classes") for c in classes)))
    fs = forecast or ForecastSettings(horizon_steps=12)
    es = epa_settings or EpaSettings(horizon_steps=fs.horizon_steps)
    forecast_result = forecast_map(gt, preds, fs, cats)
    notes = forecast_result.notes
    if len(preds) and not preds.has_tracks:
        track = None
        notes.append("AMOTA not computed: some predictions carry no track_id.")
    else:
        track = amota(gt, preds, tracking, cats)
    return EvaluationReport(cats, forecast_result, epa(gt, preds, es, cats), detection_ap(gt, preds, detection, cats),
                            track, preds.dropped_frames, notes)


def evaluate_sequences(sequences: Iterable[SequenceFrames | str | os.PathLike[str]],
                       predictions: Mapping[str, Mapping[int, Sequence[Prediction]]],
                       classes: Iterable[str] | None = None, forecast: ForecastSettings | None = None,
                       epa_settings: EpaSettings | None = None, detection: DetectionSettings | None = None,
                       tracking: TrackingSettings | None = None) -> EvaluationReport:
    """Score the model's predictions on a set of sequences (paths or read_sequence() results).

    classes: the evaluated classes (default: every class annotated in the GT). The forecast horizon
    defaults to 12 steps (6 s, the paper's nuScenes setting) with horizon scaling."""
    seqs = [s if isinstance(s, SequenceFrames) else read_sequence(s) for s in sequences]
    fs = forecast or ForecastSettings(horizon_steps=12)
    return evaluate(gt_layout(seqs), prediction_layout(seqs, predictions, fs.horizon_steps), classes, fs,
                    epa_settings, detection, tracking)
