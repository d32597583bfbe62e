"""edge-omen sequences -> a nuScenes-format dataset (v1.0 tables + camera images) that the devkit loads.

Layout under OUT: `VERSION/*.json` (the 13 tables), `VERSION/splits.json` (a custom split holding every
exported scene, which the devkit's DetectionEval / TrackingEval accept by name), `samples/CAM_*/*.jpg`
(the sequences' JPEGs, byte for byte), `samples/LIDAR_TOP/*.pcd.bin` (empty point clouds) and
`maps/edge-omen-blank.png` (the devkit wants one map record).

One sequence = one log and one scene (named by the sequence id, or by its nuScenes name when it was
imported); one keyframe = one sample with a key frame per camera and a LIDAR_TOP key frame, which the
devkit needs for every sample (it measures evaluation ranges from that sample_data's ego pose). Every
sample_data's ego pose is the keyframe's ego pose: the camera extrinsics of a sequence already place
each camera in the keyframe's base_link. One track = one instance; boxes become annotations in the
global frame with `num_lidar_pts = 1` (a placeholder: the devkit drops boxes with no points from
evaluation, and there is no lidar here), `num_radar_pts = 0`, the visibility bin of their visibility
and an attribute from their class and speed. Tokens are MD5 hex digests of what they name, so the same
sequences always export to the same tables; sequences that came from a nuScenes import keep their
original scene and sample tokens, so result files fit the original dataset too.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ... import durable
from ...errors import BadInput, UsageError
from ...sequence.reader import SequenceReader
from ...sequence.records import CameraCalibration, Keyframe, SequenceMeta
from . import frames
from .classes import ATTRIBUTES, CATEGORIES, CLASS_TO_CATEGORY, attribute_for

DEFAULT_VERSION = "v1.0-trainval"
DEFAULT_SPLIT = "edge_omen"
LIDAR = "LIDAR_TOP"
# A LIDAR_TOP mount like nuScenes' (on the roof, x to the right): only for tools that want one.
LIDAR_MOUNT = {"translation": [0.943713, 0.0, 1.84023], "rotation": [math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)]}
PLACEHOLDER_LIDAR_POINTS = 1
MAP_FILE = "maps/edge-omen-blank.png"
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")


def token(*parts: object) -> str:
    """A nuScenes-style token (32 hex digits) for what `parts` name."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def to_us(t_ns: int) -> int:
    return int(round(t_ns / 1000))


def scene_name(meta: SequenceMeta) -> str:
    return meta.extra.get("nuscenes.scene_name", meta.sequence_id)


def sample_tokens(meta: SequenceMeta, timestamps_ns: list[int]) -> list[str]:
    """The sample token of each keyframe: the original ones for an imported nuScenes scene, else derived."""
    original = json.loads(meta.extra.get("nuscenes.sample_tokens", "[]"))
    if len(original) == len(timestamps_ns):
        return [str(t) for t in original]
    return [token("sample", meta.sequence_id, t) for t in timestamps_ns]



def is_folder_name(name: str) -> bool:
    """A table folder's name: one plain path component, so the export cannot land outside --out."""
    return bool(re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name)) and ".." not in name

@dataclass(frozen=True)
class ExportSpec:
    sequences: tuple[Path, ...]
    out: Path
    version: str = DEFAULT_VERSION
    split_name: str = DEFAULT_SPLIT
    overwrite: bool = False


@dataclass(frozen=True)
class ExportResult:
    out: str
    version: str
    split_name: str
    scenes: list[str]
    tables: dict[str, int]  # table -> records
    images: int
    image_bytes: int
    boxes_without_category: int  # boxes of classes nuScenes has no category for (not written)
    seconds: float


class _Tables:
    """The tables being built, with the shared records (categories, sensors, ...) made once."""

    def __init__(self) -> None:
        self.rows: dict[str, list[dict[str, Any]]] = {t: [] for t in TABLES}
        self.rows["category"] = [{"token": token("category", n), "name": n, "description": d} for n, d in CATEGORIES]
        self.rows["attribute"] = [{"token": token("attribute", n), "name": n, "description": d} for n, d in ATTRIBUTES]
        self.rows["visibility"] = [{"token": t, "level": lv, "description": frames.VISIBILITY_DESCRIPTIONS[t]}
                                   for t, lv, _, _ in frames.VISIBILITY_BINS]
        self._sensors: set[str] = set()
        self._calibrations: dict[tuple[Any, ...], str] = {}

    def sensor(self, channel: str, modality: str) -> str:
        tok = token("sensor", channel)
        if channel not in self._sensors:
            self._sensors.add(channel)
            self.rows["sensor"].append({"token": tok, "channel": channel, "modality": modality})
        return tok

    def calibrated_sensor(self, scene: str, channel: str, record: dict[str, Any], modality: str = "camera") -> str:
        key = (scene, channel, json.dumps(record, sort_keys=True))
        if key not in self._calibrations:
            tok = token("calibrated_sensor", scene, channel, len(self._calibrations))
            self._calibrations[key] = tok
            self.rows["calibrated_sensor"].append({"token": tok, "sensor_token": self.sensor(channel, modality),
                                                   **record})
        return self._calibrations[key]


def _camera_record(cam: CameraCalibration) -> dict[str, Any]:
    return {**frames.pose_to_record(cam.extrinsic), "camera_intrinsic": cam.k_matrix.tolist()}


class Exporter:
    def __init__(self, spec: ExportSpec) -> None:
        self.spec = spec
        self.t = _Tables()
        self.images = 0
        self.image_bytes = 0
        self.without_category = 0
        self.scenes: list[str] = []

    def run(self) -> ExportResult:
        start = time.perf_counter()
        if not is_folder_name(self.spec.version):
            raise UsageError(f"--version {self.spec.version!r} must be a folder name (letters, digits, '.', '-', '_'), "
                             "not a path", "e.g. v1.0-mini")
        table_dir = self.spec.out / self.spec.version
        if (table_dir / "scene.json").exists() and not self.spec.overwrite:
            raise UsageError(f"{table_dir} already holds a nuScenes dataset", "use --overwrite or another --out")
        if not self.spec.split_name.isidentifier():
            raise UsageError(f"--split-name {self.spec.split_name!r} must be a plain name (letters, digits, _)")
        seen: dict[str, Path] = {}
        for path in self.spec.sequences:
            reader = SequenceReader(path)
            name = scene_name(reader.meta)
            if name in seen:
                raise BadInput(f"{path} and {seen[name]} both hold scene {name!r}", "export each sequence once")
            seen[name] = path
            self._sequence(reader)
        log_tokens = [r["token"] for r in self.t.rows["log"]]
        self.t.rows["map"] = [{"token": token("map", "blank"), "log_tokens": log_tokens, "category": "semantic_prior",
                               "filename": MAP_FILE}]
        self._write_file(MAP_FILE, cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes())
        durable.make_dirs(table_dir)
        for name, rows in self.t.rows.items():
            durable.atomic_write(table_dir / f"{name}.json", json.dumps(rows, indent=0) + "\n")
        durable.atomic_write_json(table_dir / "splits.json", {self.spec.split_name: self.scenes})
        return ExportResult(str(self.spec.out), self.spec.version, self.spec.split_name, list(self.scenes),
                            {k: len(v) for k, v in self.t.rows.items()}, self.images, self.image_bytes,
                            self.without_category, time.perf_counter() - start)

    def _write_file(self, rel: str, data: bytes) -> None:
        path = self.spec.out / rel
        durable.make_dirs(path.parent)
        try:
            with durable.create_file(path) as f:
                f.write(data)
        except OSError as e:
            raise durable.os_error(e, path) from e

    def _sequence(self, reader: SequenceReader) -> None:
        meta = reader.meta
        keyframes = list(reader.keyframes(with_images=True, with_gt=False))
        if not keyframes:
            raise BadInput(f"{reader.path} has no keyframes to export")
        name = scene_name(meta)
        self.scenes.append(name)
        seq = meta.sequence_id
        log_tok = token("log", seq)
        date = datetime.datetime.fromtimestamp(keyframes[0].timestamp_ns / 1e9, datetime.timezone.utc)
        self.t.rows["log"].append({"token": log_tok, "logfile": meta.extra.get("nuscenes.log", seq),
                                   "vehicle": "edge-omen", "date_captured": date.strftime("%Y-%m-%d"),
                                   "location": meta.extra.get("nuscenes.location", meta.source)})
        scene_tok = meta.extra.get("nuscenes.scene_token") or token("scene", seq)
        samples = sample_tokens(meta, [kf.timestamp_ns for kf in keyframes])
        self.t.rows["scene"].append({
            "token": scene_tok, "log_token": log_tok, "nbr_samples": len(keyframes), "first_sample_token": samples[0],
            "last_sample_token": samples[-1], "name": name,
            "description": meta.extra.get("nuscenes.description", f"edge-omen {meta.source} sequence {seq}")})
        for i, kf in enumerate(keyframes):
            self.t.rows["sample"].append({"token": samples[i], "timestamp": to_us(kf.timestamp_ns),
                                          "prev": samples[i - 1] if i else "",
                                          "next": samples[i + 1] if i + 1 < len(keyframes) else "",
                                          "scene_token": scene_tok})
        self._sample_data(meta, name, keyframes, samples)
        self._annotations(meta, keyframes, samples)

    def _sample_data(self, meta: SequenceMeta, scene: str, keyframes: list[Keyframe], samples: list[str]) -> None:
        seq = meta.sequence_id
        lidar_cs = self.t.calibrated_sensor(scene, LIDAR, {**LIDAR_MOUNT, "camera_intrinsic": []}, "lidar")
        for ch in (*meta.cameras, LIDAR):
            tokens = [token("sample_data", seq, ch, kf.timestamp_ns) for kf in keyframes]
            for i, kf in enumerate(keyframes):
                if ch == LIDAR:
                    t_us, cs, w, h = to_us(kf.timestamp_ns), lidar_cs, 0, 0
                    rel, fileformat, data = f"samples/{LIDAR}/{seq}__{LIDAR}__{t_us}.pcd.bin", "pcd", b""
                else:
                    cam = kf.cameras[ch]
                    t_us, w, h = to_us(kf.image_times_ns[ch]), cam.width, cam.height
                    cs = self.t.calibrated_sensor(scene, ch, _camera_record(cam))
                    rel, fileformat, data = f"samples/{ch}/{seq}__{ch}__{t_us}.jpg", "jpg", kf.images[ch]
                    self.images += 1
                    self.image_bytes += len(data)
                self._write_file(rel, data)
                self.t.rows["ego_pose"].append({"token": tokens[i], "timestamp": t_us,
                                                **frames.pose_to_record(kf.ego_pose)})
                self.t.rows["sample_data"].append({
                    "token": tokens[i], "sample_token": samples[i], "ego_pose_token": tokens[i],
                    "calibrated_sensor_token": cs, "timestamp": t_us, "fileformat": fileformat, "is_key_frame": True,
                    "height": h, "width": w, "filename": rel, "prev": tokens[i - 1] if i else "",
                    "next": tokens[i + 1] if i + 1 < len(keyframes) else ""})

    def _annotations(self, meta: SequenceMeta, keyframes: list[Keyframe], samples: list[str]) -> None:
        seq = meta.sequence_id
        tracks: dict[int, list[tuple[str, str]]] = {}  # track id -> [(annotation token, label)] in time order
        rows: dict[str, dict[str, Any]] = {}
        for i, kf in enumerate(keyframes):
            for b in kf.boxes or ():
                if b.label not in CLASS_TO_CATEGORY:
                    self.without_category += 1
                    continue
                tok = token("sample_annotation", seq, kf.timestamp_ns, b.track_id)
                if tok in rows:
                    raise BadInput(f"{seq} keyframe {kf.index}: track {b.track_id} appears twice")
                attr = attribute_for(b.label, math.hypot(*b.velocity))
                rows[tok] = {"token": tok, "sample_token": samples[i], "instance_token": token("instance", seq, b.track_id),
                             "visibility_token": frames.visibility_token(b.visibility),
                             "attribute_tokens": [token("attribute", attr)] if attr else [],
                             **frames.box_to_global(b.center, b.size, b.yaw, kf.ego_pose), "prev": "", "next": "",
                             "num_lidar_pts": PLACEHOLDER_LIDAR_POINTS, "num_radar_pts": 0}
                tracks.setdefault(b.track_id, []).append((tok, b.label))
        for track_id in sorted(tracks):
            chain = tracks[track_id]
            labels = {label for _, label in chain}
            if len(labels) > 1:
                raise BadInput(f"{seq}: track {track_id} changes class ({', '.join(sorted(labels))})",
                               "a nuScenes instance has one category")
            for j, (tok, _) in enumerate(chain):
                rows[tok]["prev"] = chain[j - 1][0] if j else ""
                rows[tok]["next"] = chain[j + 1][0] if j + 1 < len(chain) else ""
            self.t.rows["instance"].append({
                "token": token("instance", seq, track_id), "category_token": token("category", CLASS_TO_CATEGORY[chain[0][1]]),
                "nbr_annotations": len(chain), "first_annotation_token": chain[0][0], "last_annotation_token": chain[-1][0]})
        self.t.rows["sample_annotation"].extend(rows.values())


def export_nuscenes(spec: ExportSpec) -> ExportResult:
    return Exporter(spec).run()
