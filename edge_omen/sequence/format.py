"""The sequence format: version, topics, schemas, and how each record is encoded.

The human-readable contract is storage/sequence.md; a test keeps its topic table equal to TOPICS.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration as PbCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage as PbImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms as PbTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate as PbSceneUpdate
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor

from ..errors import BadInput, UnsupportedVersion
from .records import Box3D, CameraCalibration, CanFrame, Lane, LaneMap, Pose, SequenceMeta

FORMAT_VERSION = "1.1"  # major.minor: minor adds topics or fields readers may ignore
METADATA_NAME = "edge_omen.sequence"
EGO_FRAME = "base_link"
MAP_FRAME = "map"
PART_SUFFIX = ".part"  # a sequence being written is NAME.mcap.part until it is finished


@dataclass(frozen=True)
class Topic:
    name: str  # may contain {camera}
    schema: str
    encoding: str  # "protobuf" or "json"
    per_camera: bool
    description: str


TOPICS: tuple[Topic, ...] = (
    Topic("/calibration/{camera}", "foxglove.CameraCalibration", "protobuf", True,
          "intrinsics, at the start and whenever they change"),
    Topic("/camera/{camera}/image", "foxglove.CompressedImage", "protobuf", True,
          "JPEG frames; frame_id = camera name"),
    Topic("/tf_static", "foxglove.FrameTransforms", "protobuf", False,
          "camera extrinsics base_link -> camera (optical), at the start and on change"),
    Topic("/tf", "foxglove.FrameTransforms", "protobuf", False,
          "ego pose map -> base_link, at every keyframe and as often as the pose source gives it"),
    Topic("/can", "edge_omen.CanFrame", "json", False,
          "raw CAN / CAN-FD frames with all flags"),
    Topic("/annotations", "edge_omen.Box3DList", "json", False,
          "labelled 3D boxes per keyframe (the sequence's annotated classes only)"),
    Topic("/annotations/scene", "foxglove.SceneUpdate", "protobuf", False,
          "the same boxes as cubes, for viewing in Foxglove / Lichtblick"),
    Topic("/map", "edge_omen.LaneMap", "json", False,
          "lane, pavement and crosswalk centre lines in the map frame, at the start and on change (1.1; where the source has a map)"),
    Topic("/map/scene", "foxglove.SceneUpdate", "protobuf", False,
          "the same lines, for viewing in Foxglove / Lichtblick (1.1)"),
    Topic("/keyframe", "edge_omen.Keyframe", "json", False,
          "keyframe marker, written after the data it refers to"),
    Topic("/gt/instances", "edge_omen.Box3DList", "json", False,
          "GROUND TRUTH ONLY (simulated): every object at the keyframe, labelled or not"),
    Topic("/gt/{camera}/instance_mask", "foxglove.CompressedImage", "protobuf", True,
          "GROUND TRUTH ONLY (simulated): 16-bit PNG, pixel = track id, 0 = background"),
)


def topic_names(cameras: tuple[str, ...] | list[str]) -> list[tuple[str, Topic]]:
    out = []
    for t in TOPICS:
        if t.per_camera:
            out.extend((t.name.format(camera=c), t) for c in cameras)
        else:
            out.append((t.name, t))
    return out


def check_version(version: str, where: object) -> None:
    major = version.split(".", 1)[0]
    if major != FORMAT_VERSION.split(".", 1)[0]:
        raise UnsupportedVersion(
            f"{where}: sequence format version {version or '(none)'} is not supported "
            f"(this build reads {FORMAT_VERSION.split('.')[0]}.x)",
            "upgrade edge-omen or convert the file",
        )


# --- schema bytes ---------------------------------------------------------------------------------

_PROTOBUF = {
    "foxglove.CameraCalibration": PbCalibration,
    "foxglove.CompressedImage": PbImage,
    "foxglove.FrameTransforms": PbTransforms,
    "foxglove.SceneUpdate": PbSceneUpdate,
}


def _file_descriptor_set(fd: FileDescriptor) -> bytes:
    """A FileDescriptorSet holding `fd` and everything it imports, dependencies first."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(f: FileDescriptor) -> None:
        if f.name in seen:
            return
        seen.add(f.name)
        for dep in f.dependencies:
            add(dep)
        f.CopyToProto(fds.file.add())

    add(fd)
    return fds.SerializeToString()


def schema_data(name: str) -> tuple[str, bytes]:
    """(schema encoding, schema bytes) as registered in the MCAP file."""
    if name in _PROTOBUF:
        return "protobuf", _file_descriptor_set(_PROTOBUF[name].DESCRIPTOR.file)
    return "jsonschema", resources.files(__package__).joinpath("schemas", f"{name}.json").read_bytes()


# --- encoding -------------------------------------------------------------------------------------


def _stamp(msg: Any, t_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(t_ns, 1_000_000_000)


def _ns(stamp: Any) -> int:
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_calibration(cal: CameraCalibration, t_ns: int) -> bytes:
    m = PbCalibration(frame_id=cal.name, width=cal.width, height=cal.height,
                      distortion_model=cal.distortion_model, D=list(cal.D), K=list(cal.K),
                      R=[1, 0, 0, 0, 1, 0, 0, 0, 1])
    k = cal.K
    m.P.extend([k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0])
    _stamp(m, t_ns)
    return m.SerializeToString()


def decode_calibration(data: bytes, extrinsic: Pose) -> CameraCalibration:
    m = PbCalibration.FromString(data)
    return CameraCalibration(name=m.frame_id, width=m.width, height=m.height, K=tuple(m.K),
                             extrinsic=extrinsic, D=tuple(m.D), distortion_model=m.distortion_model)


def encode_image(frame_id: str, t_ns: int, data: bytes, fmt: str) -> bytes:
    m = PbImage(frame_id=frame_id, data=data, format=fmt)
    _stamp(m, t_ns)
    return m.SerializeToString()


def decode_image(data: bytes) -> tuple[str, int, bytes, str]:
    m = PbImage.FromString(data)
    return m.frame_id, _ns(m.timestamp), m.data, m.format


def encode_transforms(t_ns: int, items: list[tuple[str, str, Pose]]) -> bytes:
    m = PbTransforms()
    for parent, child, pose in items:
        tf = m.transforms.add(parent_frame_id=parent, child_frame_id=child)
        _stamp(tf, t_ns)
        tf.translation.x, tf.translation.y, tf.translation.z = pose.translation
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = pose.rotation
    return m.SerializeToString()


def decode_transforms(data: bytes) -> list[tuple[int, str, str, Pose]]:
    out = []
    for tf in PbTransforms.FromString(data).transforms:
        pose = Pose((tf.translation.x, tf.translation.y, tf.translation.z),
                    (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w))
        out.append((_ns(tf.timestamp), tf.parent_frame_id, tf.child_frame_id, pose))
    return out


_JSON_BOOL = ("false", "true")


@lru_cache(maxsize=64)
def _json_str(s: str | None) -> str:
    return json.dumps(s)


def encode_can(f: CanFrame) -> bytes:
    """The bytes json.dumps gives for the frame's fields (a test holds them equal), from an f-string: CAN
    is a thousand messages per second of drive, and the general encoder cost 2.5 times as much."""
    b = _JSON_BOOL
    return (f'{{"timestamp_ns":{int(f.timestamp_ns)},"arbitration_id":{int(f.arbitration_id)},'
            f'"is_extended_id":{b[bool(f.is_extended_id)]},"is_remote_frame":{b[bool(f.is_remote_frame)]},'
            f'"is_error_frame":{b[bool(f.is_error_frame)]},"is_fd":{b[bool(f.is_fd)]},'
            f'"bitrate_switch":{b[bool(f.bitrate_switch)]},"error_state_indicator":{b[bool(f.error_state_indicator)]},'
            f'"dlc":{int(f.length)},"data":"{f.data.hex()}","channel":{_json_str(f.channel)}}}').encode()


def decode_can(data: bytes) -> CanFrame:
    d = _load(data, "edge_omen.CanFrame")
    try:
        return CanFrame(timestamp_ns=int(d["timestamp_ns"]), arbitration_id=int(d["arbitration_id"]),
                        data=bytes.fromhex(d["data"]), is_extended_id=bool(d["is_extended_id"]),
                        is_remote_frame=bool(d["is_remote_frame"]), is_error_frame=bool(d["is_error_frame"]),
                        is_fd=bool(d["is_fd"]), bitrate_switch=bool(d["bitrate_switch"]),
                        error_state_indicator=bool(d["error_state_indicator"]), dlc=int(d["dlc"]),
                        channel=d["channel"])
    except (KeyError, TypeError, ValueError) as e:
        raise BadInput(f"malformed edge_omen.CanFrame message: {e!r}") from None


def box_to_json(b: Box3D) -> dict[str, Any]:
    return {"track_id": b.track_id, "label": b.label, "center": list(b.center), "size": list(b.size),
            "yaw": b.yaw, "velocity": list(b.velocity), "visibility": b.visibility, "weight": b.weight}


def box_from_json(d: dict[str, Any]) -> Box3D:
    try:
        c, s, v = d["center"], d["size"], d["velocity"]
        if len(c) != 3 or len(s) != 3 or len(v) != 2:
            raise ValueError("center, size and velocity must have 3, 3 and 2 numbers")
        return Box3D(track_id=int(d["track_id"]), label=str(d["label"]),
                     center=(float(c[0]), float(c[1]), float(c[2])),
                     size=(float(s[0]), float(s[1]), float(s[2])), yaw=float(d["yaw"]),
                     velocity=(float(v[0]), float(v[1])), visibility=float(d["visibility"]),
                     weight=float(d["weight"]))
    except (KeyError, TypeError, ValueError) as e:
        raise BadInput(f"malformed box {d!r}: {e}") from None


def encode_boxes(t_ns: int, boxes: tuple[Box3D, ...] | list[Box3D]) -> bytes:
    for b in boxes:
        if not all(math.isfinite(x) for x in (*b.center, *b.size, b.yaw, *b.velocity)):
            raise BadInput(f"box of track {b.track_id} ({b.label}) has a non-finite value: {b}",
                           "fix the labels before writing")
    return _json({"timestamp_ns": t_ns, "frame_id": EGO_FRAME, "boxes": [box_to_json(b) for b in boxes]})


def decode_boxes(data: bytes) -> tuple[int, tuple[Box3D, ...]]:
    d = _load(data, "edge_omen.Box3DList")
    try:
        return int(d["timestamp_ns"]), tuple(box_from_json(b) for b in d["boxes"])
    except (KeyError, TypeError) as e:
        raise BadInput(f"malformed edge_omen.Box3DList message: {e!r}") from None


_CLASS_COLOURS = {  # RGBA 0..1 for the Foxglove view
    "car": (0.2, 0.6, 1.0), "pedestrian": (1.0, 0.3, 0.3), "truck": (1.0, 0.7, 0.1),
    "trailer": (0.7, 0.5, 0.2), "motorcycle": (0.8, 0.2, 0.9), "bicycle": (0.2, 0.9, 0.4),
    "bus": (1.0, 0.9, 0.2), "scooter": (0.1, 0.9, 0.9),
}


def encode_scene(t_ns: int, boxes: tuple[Box3D, ...] | list[Box3D]) -> bytes:
    m = PbSceneUpdate()
    d = m.deletions.add(type=1)  # ALL: every keyframe replaces the previous boxes
    _stamp(d, t_ns)
    for b in boxes:
        e = m.entities.add(frame_id=EGO_FRAME, id=f"track-{b.track_id}")
        _stamp(e, t_ns)
        cube = e.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = b.center
        q = Pose.from_xy_yaw(0, 0, b.yaw).rotation
        cube.pose.orientation.x, cube.pose.orientation.y, cube.pose.orientation.z, cube.pose.orientation.w = q
        cube.size.x, cube.size.y, cube.size.z = b.size
        r, g, bl = _CLASS_COLOURS.get(b.label, (0.8, 0.8, 0.8))
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = r, g, bl, 0.5
        text = e.texts.add(text=f"{b.label} {b.track_id}", billboard=True, font_size=14, scale_invariant=True)
        text.pose.position.x, text.pose.position.y = b.center[0], b.center[1]
        text.pose.position.z = b.center[2] + b.size[2] / 2 + 0.3
        text.pose.orientation.w = 1.0
        text.color.r = text.color.g = text.color.b = text.color.a = 1.0
    return m.SerializeToString()


MAP_DECIMALS = 2  # centimetres: finer than any map's accuracy, and half the bytes of full floats


def encode_lane_map(t_ns: int, lane_map: LaneMap) -> bytes:
    return _json({"timestamp_ns": t_ns, "frame_id": MAP_FRAME, "lanes": [
        {"id": ln.lane_id, "kind": ln.kind,
         "points": [[round(x, MAP_DECIMALS), round(y, MAP_DECIMALS)] for x, y in ln.points]}
        for ln in lane_map.lanes]})


def decode_lane_map(data: bytes) -> tuple[int, LaneMap]:
    d = _load(data, "edge_omen.LaneMap")
    try:
        lanes = []
        for ln in d["lanes"]:
            if ln["kind"] not in ("lane", "pavement", "crosswalk"):
                raise ValueError(f"lane kind {ln['kind']!r} is not lane, pavement or crosswalk")
            lanes.append(Lane(int(ln["id"]), ln["kind"], tuple((float(x), float(y)) for x, y in ln["points"])))
        return int(d["timestamp_ns"]), LaneMap(tuple(lanes))
    except (KeyError, TypeError, ValueError) as e:
        raise BadInput(f"malformed edge_omen.LaneMap message: {e!r}") from None


_LANE_COLOURS = {"lane": (0.9, 0.9, 0.9), "pavement": (0.5, 0.5, 0.5), "crosswalk": (1.0, 1.0, 0.4)}


def encode_map_scene(t_ns: int, lane_map: LaneMap) -> bytes:
    m = PbSceneUpdate()
    d = m.deletions.add(type=1)  # ALL: a new map replaces the old one
    _stamp(d, t_ns)
    e = m.entities.add(frame_id=MAP_FRAME, id="map")
    _stamp(e, t_ns)
    for ln in lane_map.lanes:
        line = e.lines.add(type=0, thickness=2, scale_invariant=True)  # LINE_STRIP, in pixels
        line.pose.orientation.w = 1.0
        for x, y in ln.points:
            line.points.add(x=x, y=y, z=0.0)
        line.color.r, line.color.g, line.color.b = _LANE_COLOURS[ln.kind]
        line.color.a = 1.0
    return m.SerializeToString()


def encode_keyframe(t_ns: int, index: int, images: dict[str, int]) -> bytes:
    return _json({"timestamp_ns": t_ns, "index": index, "images": images})


def decode_keyframe(data: bytes) -> tuple[int, int, dict[str, int]]:
    d = _load(data, "edge_omen.Keyframe")
    try:
        return int(d["timestamp_ns"]), int(d["index"]), {str(k): int(v) for k, v in d["images"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise BadInput(f"malformed edge_omen.Keyframe message: {e!r}") from None


def _load(data: bytes, schema: str) -> Any:
    try:
        d = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"malformed {schema} message (not JSON): {e}") from None
    if not isinstance(d, dict):
        raise BadInput(f"malformed {schema} message: expected an object")
    return d


# --- metadata -------------------------------------------------------------------------------------


def meta_to_record(meta: SequenceMeta) -> dict[str, str]:
    rec = {
        "format_version": FORMAT_VERSION, "sequence_id": meta.sequence_id, "source": meta.source,
        "cameras": ",".join(meta.cameras), "keyframe_hz": repr(float(meta.keyframe_hz)),
        "annotated_classes": ",".join(meta.annotated_classes), "pose_source": meta.pose_source,
        "start_ns": str(int(meta.start_ns)),
    }
    if meta.sim_version is not None:
        rec["sim_version"] = meta.sim_version
    for k, v in meta.extra.items():
        rec[f"x.{k}"] = v
    return rec


def meta_from_record(rec: dict[str, str], where: object) -> SequenceMeta:
    check_version(rec.get("format_version", ""), where)
    split = lambda s: tuple(x for x in s.split(",") if x)  # noqa: E731
    try:
        return SequenceMeta(
            sequence_id=rec["sequence_id"], source=rec["source"],  # type: ignore[arg-type]
            cameras=split(rec["cameras"]), keyframe_hz=float(rec["keyframe_hz"]),
            annotated_classes=split(rec.get("annotated_classes", "")), sim_version=rec.get("sim_version"),
            pose_source=rec.get("pose_source", "unknown"), start_ns=int(rec.get("start_ns", "0")),
            format_version=rec["format_version"],
            extra={k[2:]: v for k, v in rec.items() if k.startswith("x.")},
        )
    except (KeyError, ValueError) as e:
        raise BadInput(f"{where}: malformed {METADATA_NAME} metadata: {e!r}") from None

