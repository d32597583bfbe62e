"""nuScenes scenes -> edge-omen sequences, one scene per file (`OUT/<scene name>.mcap`).

Per sample (keyframe, ~2 Hz): the keyframe time and ego pose are the LIDAR_TOP key frame's (the pose the
devkit measures evaluation ranges from); every camera's key frame image, fitted to one size
(images.py), with its intrinsics and its extrinsic in the keyframe's base_link (ego motion to the
camera's own exposure folded in, frames.camera_extrinsic); the annotations of the chosen classes in the
ego frame, with

- track ids: the scene's instances of the chosen classes numbered 1..N in instance-table order (stable
  across imports of the same tables and classes);
- velocities: the devkit's `box_velocity` (velocity.py) in ego axes, 0 where the devkit has none
  (counted as `velocity_unknown`);
- visibility: the middle of the annotation's visibility bin (frames.py);
- boxes without a single lidar or radar point dropped, as the devkit drops them from evaluation
  (`keep_empty_boxes` keeps them).

Resumable: a scene whose `.mcap` exists is skipped if it was imported with the same settings (stored in
the file's metadata as `x.nuscenes.import`) and refused otherwise; a torn `.mcap.part` is redone.
Scenes are checked whole before their file is started, so bad tables never leave half a scene.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from ... import durable
from ...errors import BadInput, InputMissing, UsageError, unreadable
from ...sequence.reader import SequenceReader
from ...sequence.records import Box3D, CameraCalibration, Pose, SequenceMeta
from ...sequence.writer import SequenceWriter
from . import frames
from .classes import CATEGORY_TO_CLASS, PAPER_CLASSES
from .images import DEFAULT_SIZE, ImageFit
from .official import splits_of_scene
from .tables import Record, Tables, load_tables
from .velocity import box_velocity

IMPORT_FORMAT = "1"  # bump when the same tables would import differently
KEYFRAME_HZ = 2.0
CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
LIDAR = "LIDAR_TOP"


@dataclass(frozen=True)
class ImportSpec:
    dataroot: Path
    version: str
    out: Path
    scenes: tuple[str, ...] | None = None  # scene names; None: every scene of the version
    classes: tuple[str, ...] = PAPER_CLASSES
    image_fit: ImageFit = field(default_factory=lambda: ImageFit.parse(DEFAULT_SIZE))
    keep_empty_boxes: bool = False
    overwrite: bool = False

    def settings(self) -> dict[str, Any]:
        """What decides a scene's output: a finished file made with other settings is not reused."""
        return {"format": IMPORT_FORMAT, "version": self.version, "classes": list(self.classes),
                "image_size": self.image_fit.describe(), "jpeg_quality": self.image_fit.jpeg_quality,
                "keep_empty_boxes": self.keep_empty_boxes}


@dataclass(frozen=True)
class SceneResult:
    scene: str
    path: str
    skipped: bool  # already imported with these settings
    keyframes: int
    boxes: dict[str, int]  # class -> boxes written
    dropped: dict[str, int]  # reason -> annotations not written: "class" (not chosen / not mapped), "no_points"
    velocity_unknown: int
    seconds: float


@dataclass
class _Keyframe:
    t_ns: int
    pose: Pose
    cameras: list[CameraCalibration]
    images: list[tuple[str, int, Path, int, int]]  # camera, time, file, source width, height
    boxes: list[Box3D] | None


class Importer:
    """Load the tables once, then import scene by scene (`run()` yields one SceneResult per scene)."""

    def __init__(self, spec: ImportSpec, tables: Tables | None = None) -> None:
        self.spec = spec
        self.tables = tables or load_tables(spec.dataroot, spec.version)
        by_name = {s["name"]: s for s in self.tables.scenes()}
        if spec.scenes is None:
            self.scenes = list(by_name.values())
        else:
            unknown = [n for n in spec.scenes if n not in by_name]
            if unknown:
                raise UsageError(f"--scenes: {', '.join(unknown)} not in {spec.version}",
                                 f"it has {len(by_name)} scenes, e.g. {', '.join(list(by_name)[:3])}")
            self.scenes = [by_name[n] for n in dict.fromkeys(spec.scenes)]
        self._instance_order = {t: i for i, t in enumerate(self.tables.records["instance"])}
        self.labelled = len(self.tables.records["sample_annotation"]) > 0  # v1.0-test has no annotations

    def run(self) -> Iterator[SceneResult]:
        durable.make_dirs(self.spec.out)
        for scene in self.scenes:
            yield self.import_scene(scene)

    def output_path(self, scene: Record) -> Path:
        name = str(scene["name"])
        if not name or "/" in name or name.startswith(".") or "\\" in name:
            raise BadInput(f"{self.tables.table_path('scene')}: scene name {name!r} cannot name a file")
        return self.spec.out / f"{name}.mcap"

    # --- one scene -------------------------------------------------------------------------------

    def import_scene(self, scene: Record) -> SceneResult:
        start = time.perf_counter()
        path = self.output_path(scene)
        if path.exists() and not self.spec.overwrite:
            return self._already_done(scene, path, start)
        keyframes, counts, dropped, unknown_v = self._plan(scene)
        meta = self._meta(scene, keyframes, counts)
        where = f"scene {scene['name']}"
        with SequenceWriter(path, meta, keyframes[0].cameras, flush_interval_s=5.0, keep_torn=False) as w:
            for kf in keyframes:
                for cam in kf.cameras:
                    w.write_calibration(cam, kf.t_ns)
                w.write_pose(kf.t_ns, kf.pose)
                times = {}
                for name, t_img, file, width, height in kf.images:
                    w.write_image(name, t_img, self.spec.image_fit.apply(_read(file), width, height,
                                                                          f"{where}: {file}"))
                    times[name] = t_img
                w.write_keyframe(kf.t_ns, times, boxes=kf.boxes)
        return SceneResult(str(scene["name"]), str(path), False, len(keyframes), counts, dropped, unknown_v,
                           time.perf_counter() - start)

    def _already_done(self, scene: Record, path: Path, start: float) -> SceneResult:
        meta = SequenceReader(path).meta
        if meta.extra.get("nuscenes.scene_token") != scene["token"]:
            raise UsageError(f"{path} exists and is not scene {scene['name']} of this dataset",
                             "use another --out, or --overwrite to replace it")
        try:
            done_with = json.loads(meta.extra.get("nuscenes.import", "{}"))
        except ValueError:
            done_with = {}
        differ = [f"{k} {done_with.get(k)!r} (now {v!r})" for k, v in self.spec.settings().items()
                  if done_with.get(k) != v]
        if differ:
            raise UsageError(f"{path} was imported with other settings: {', '.join(differ)}",
                             "use another --out, or --overwrite to redo it")
        counts = json.loads(meta.extra.get("nuscenes.boxes", "{}"))
        tokens = json.loads(meta.extra.get("nuscenes.sample_tokens", "[]"))
        return SceneResult(str(scene["name"]), str(path), True, len(tokens), counts, {}, 0,
                           time.perf_counter() - start)

    def _plan(self, scene: Record) -> tuple[list[_Keyframe], dict[str, int], dict[str, int], int]:
        """Everything but the pixels, checked: keyframes, box counts, dropped counts, unknown velocities."""
        t = self.tables
        where = f"scene {scene['name']}"
        samples = t.samples(scene)
        if not samples:
            raise BadInput(f"{where} has no samples")
        anns = [a for s in samples for a in t.sample_annotations.get(s["token"], [])]
        labels = {a["instance_token"]: CATEGORY_TO_CLASS.get(t.category(a)) for a in anns}
        instances = sorted((tok for tok, label in labels.items() if label in self.spec.classes),
                           key=lambda tok: self._instance_order.get(tok, math.inf))
        track_ids = {tok: i + 1 for i, tok in enumerate(instances)}  # the imported instances, 1..N
        cameras: tuple[str, ...] | None = None
        counts = {c: 0 for c in self.spec.classes}
        dropped = {"class": 0, "no_points": 0}
        unknown_v = 0
        keyframes = []
        for s in samples:
            here = f"{where} sample {s['token']}"
            data = t.keyframe_data.get(s["token"], {})
            if LIDAR not in data:
                raise BadInput(f"{here} has no {LIDAR} key frame",
                               "the devkit and this import take a keyframe's ego pose from it")
            pose = frames.pose_from_record(t.get("ego_pose", data[LIDAR]["ego_pose_token"], here))
            cams = tuple(sorted((ch for ch, sd in data.items() if t.channel(sd)[1] == "camera"), key=_camera_key))
            if cameras is None:
                if not cams:
                    raise BadInput(f"{here} has no camera key frames")
                cameras = cams
            elif cams != cameras:
                raise BadInput(f"{here} has cameras {list(cams)}, the scene's first sample {list(cameras)}")
            calibs, images = [], []
            for ch in cameras:
                sd = data[ch]
                cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], here)
                cam_pose = frames.pose_from_record(t.get("ego_pose", sd["ego_pose_token"], here))
                extrinsic = frames.camera_extrinsic(frames.pose_from_record(cs), cam_pose, pose)
                w, h = int(sd["width"]), int(sd["height"])
                k = self.spec.image_fit.intrinsics(frames.intrinsic_matrix(cs["camera_intrinsic"], ch, here), w, h)
                fw, fh = (w, h) if self.spec.image_fit.width is None else \
                    (self.spec.image_fit.width, self.spec.image_fit.height)
                calibs.append(frames.calibration(ch, fw, fh, k, extrinsic))  # type: ignore[arg-type]
                file = self.spec.dataroot / sd["filename"]
                if not file.is_file():
                    raise InputMissing(file, "camera image", "the samples/ folder of this version must be there too")
                images.append((ch, int(sd["timestamp"]) * 1000, file, w, h))
            boxes: list[Box3D] | None = None
            if self.labelled:
                boxes = []
                for ann in t.sample_annotations.get(s["token"], []):
                    label = labels[ann["instance_token"]]
                    if label not in self.spec.classes:
                        dropped["class"] += 1
                        continue
                    if not self.spec.keep_empty_boxes and ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                        dropped["no_points"] += 1
                        continue
                    box, known = self._box(ann, label, track_ids[ann["instance_token"]], pose)
                    unknown_v += not known
                    counts[label] += 1
                    boxes.append(box)
            keyframes.append(_Keyframe(int(s["timestamp"]) * 1000, pose, calibs, images, boxes))
        return keyframes, counts, dropped, unknown_v

    def _box(self, ann: Record, label: str, track_id: int, ego: Pose) -> tuple[Box3D, bool]:
        where = f"sample_annotation {ann['token']}"
        centre, size, yaw = frames.box_to_ego(ann["translation"], ann["size"], ann["rotation"], ego)
        v = box_velocity(self.tables, ann["token"])
        known = bool(all(math.isfinite(x) for x in v))
        vel = frames.velocity_to_ego(v, ego) if known else (0.0, 0.0)
        level = self.tables.get("visibility", ann["visibility_token"], where)["level"]
        box = Box3D(track_id, label, centre, size, yaw, vel, frames.visibility_from_level(level, where), 1.0)
        problems = box.problems()
        if problems:
            raise BadInput(f"{self.tables.table_path('sample_annotation')}: {where}: {'; '.join(problems)}")
        return box, known

    def _meta(self, scene: Record, keyframes: list[_Keyframe], counts: dict[str, int]) -> SequenceMeta:
        t = self.tables
        log = t.get("log", scene["log_token"], f"scene {scene['name']}")
        samples = t.samples(scene)
        start = min([kf.t_ns for kf in keyframes] + [im[1] for kf in keyframes for im in kf.images])
        extra = {
            "nuscenes.version": self.spec.version,
            "nuscenes.scene_token": scene["token"],
            "nuscenes.scene_name": str(scene["name"]),
            "nuscenes.description": str(scene.get("description", "")),
            "nuscenes.log": str(log["logfile"]),
            "nuscenes.location": str(log["location"]),
            "nuscenes.splits": ",".join(splits_of_scene(str(scene["name"]))),
            "nuscenes.sample_tokens": json.dumps([s["token"] for s in samples]),
            "nuscenes.boxes": json.dumps(counts),
            "nuscenes.import": json.dumps(self.spec.settings(), sort_keys=True),
        }
        return SequenceMeta(sequence_id=str(scene["name"]), source="import",
                            cameras=tuple(c.name for c in keyframes[0].cameras), keyframe_hz=KEYFRAME_HZ,
                            annotated_classes=self.spec.classes if self.labelled else (), pose_source="nuscenes",
                            start_ns=start, extra=extra)


def _camera_key(channel: str) -> tuple[int, str]:
    return (CAMERA_ORDER.index(channel) if channel in CAMERA_ORDER else len(CAMERA_ORDER), channel)


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputMissing(path, "camera image", "the samples/ folder of this version must be downloaded too") from None
    except OSError as e:
        raise unreadable(e, path, "camera image") from None
