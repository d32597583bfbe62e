"""The nuScenes v1.0 JSON tables, read with the standard library.

Reading the tables ourselves keeps the devkit (numpy < 2, its own OpenCV) out of the main package; the
devkit stays the independent check (tests/datasets). Only what an import needs is kept: sweeps
(non-key-frame sample_data) and their ego poses are dropped right after loading, which is most of
sample_data.json and ego_pose.json on v1.0-trainval. Every record is checked for the fields the
importer reads, so a malformed table is one clear error, not a KeyError deep in a conversion.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ...errors import BadInput, InputMissing

VERSIONS: tuple[str, ...] = ("v1.0-mini", "v1.0-trainval", "v1.0-test")

# table -> the fields the importer reads (others are kept, unchecked).
REQUIRED: dict[str, tuple[str, ...]] = {
    "category": ("token", "name"),
    "visibility": ("token", "level"),
    "instance": ("token", "category_token"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
    "log": ("token", "logfile", "location"),
    "scene": ("token", "name", "log_token", "first_sample_token", "nbr_samples"),
    "sample": ("token", "timestamp", "scene_token", "next"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                    "filename", "is_key_frame", "width", "height"),
    "sample_annotation": ("token", "sample_token", "instance_token", "visibility_token", "translation", "size",
                          "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"),
}

Record = dict[str, Any]


@dataclass
class Tables:
    """The tables of one nuScenes version, indexed by token, with the reverse indexes an import needs."""

    dataroot: Path
    version: str
    records: dict[str, dict[str, Record]]  # table -> token -> record
    keyframe_data: dict[str, dict[str, Record]] = field(default_factory=dict)  # sample -> channel -> sample_data
    sample_annotations: dict[str, list[Record]] = field(default_factory=dict)  # sample -> annotations, table order

    def get(self, table: str, token: str, where: str = "") -> Record:
        try:
            return self.records[table][token]
        except KeyError:
            raise BadInput(f"{self.table_path(table)}: no record with token {token!r}"
                           + (f" (referred to by {where})" if where else ""), "the tables are inconsistent") from None

    def table_path(self, table: str) -> Path:
        return self.dataroot / self.version / f"{table}.json"

    def scenes(self) -> list[Record]:
        """Scenes in table order."""
        return list(self.records["scene"].values())

    def samples(self, scene: Record) -> list[Record]:
        """The scene's samples in time order (its `first_sample_token`, then `next`)."""
        out: list[Record] = []
        token = scene["first_sample_token"]
        while token:
            sample = self.get("sample", token, f"scene {scene['name']}")
            out.append(sample)
            if len(out) > len(self.records["sample"]):
                raise BadInput(f"{self.table_path('sample')}: the samples of scene {scene['name']} form a loop")
            token = sample["next"]
        return out

    def channel(self, sample_data: Record) -> tuple[str, str]:
        """(channel, modality) of a sample_data record, e.g. ("CAM_FRONT", "camera")."""
        cs = self.get("calibrated_sensor", sample_data["calibrated_sensor_token"], f"sample_data {sample_data['token']}")
        sensor = self.get("sensor", cs["sensor_token"], f"calibrated_sensor {cs['token']}")
        return sensor["channel"], sensor["modality"]

    def category(self, annotation: Record) -> str:
        inst = self.get("instance", annotation["instance_token"], f"sample_annotation {annotation['token']}")
        return self.get("category", inst["category_token"], f"instance {inst['token']}")["name"]

    def sample(self, token: str, where: str = "") -> Record:
        return self.get("sample", token, where)


def _read_table(path: Path, name: str) -> list[Record]:
    try:
        with open(path, "rb") as f:
            rows = json.load(f)
    except FileNotFoundError:
        raise InputMissing(path, f"nuScenes table {name}.json",
                           "the version folder must hold the v1.0 tables (category.json, sample.json, ...)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadInput(f"{path}: not a readable JSON table ({e})") from None
    if not isinstance(rows, list):
        raise BadInput(f"{path}: a nuScenes table is a JSON list of records, got {type(rows).__name__}")
    need = REQUIRED.get(name, ("token",))
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise BadInput(f"{path}: record {i} is not an object")
        missing = [k for k in need if k not in r]
        if missing:
            raise BadInput(f"{path}: record {i} (token {r.get('token')!r}) lacks {', '.join(missing)}")
    return rows


def load_tables(dataroot: str | Path, version: str) -> Tables:
    """Read the tables of `dataroot/version/` (e.g. /data/nuscenes, v1.0-mini)."""
    root = Path(dataroot)
    if root.exists() and not root.is_dir():
        raise BadInput(f"nuScenes dataroot {root} is a file, not a folder", "pass the folder holding v1.0-*/, "
                       "samples/ and sweeps/")
    if not root.is_dir():
        raise InputMissing(root, "nuScenes dataroot", "the folder holding v1.0-*/, samples/ and sweeps/")
    if not (root / version).is_dir():
        present = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir())
        raise InputMissing(root / version, f"nuScenes version {version}",
                           f"versions in {root}: {', '.join(present) or 'none'}")
    records: dict[str, dict[str, Record]] = {}
    for name in REQUIRED:
        rows = _read_table(root / version / f"{name}.json", name)
        if name == "sample_data":
            rows = [r for r in rows if r["is_key_frame"]]  # sweeps are not imported
        records[name] = {r["token"]: r for r in rows}
    used_poses = {sd["ego_pose_token"] for sd in records["sample_data"].values()}
    records["ego_pose"] = {t: r for t, r in records["ego_pose"].items() if t in used_poses}
    tables = Tables(root, version, records)
    for sd in records["sample_data"].values():
        channel, _ = tables.channel(sd)
        tables.keyframe_data.setdefault(sd["sample_token"], {})[channel] = sd
    for ann in records["sample_annotation"].values():
        tables.sample_annotations.setdefault(ann["sample_token"], []).append(ann)
    return tables
