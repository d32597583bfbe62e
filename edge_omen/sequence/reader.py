"""Read a sequence file: its metadata, its messages, and time-aligned keyframes.

Reading is front to back and tolerant of a torn tail: a file cut by a crash yields every keyframe
whose marker survived, and `scan_state` says afterwards how much was missing.
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema

from ..errors import BadInput, InputMissing, TruncatedInput, unreadable
from . import format as fmt
from .records import Box3D, CameraCalibration, Keyframe, LaneMap, Pose, SequenceMeta
from .scan import ScanState, scan

log = logging.getLogger("edge_omen.sequence")


@dataclass(frozen=True)
class RawMessage:
    topic: str
    schema: str
    log_time_ns: int
    data: bytes


class SequenceReader:
    """A sequence on disk. Each iteration re-reads the file, so a reader can be iterated many times."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise InputMissing(self.path, "sequence file")
        if not self.path.is_file():
            raise BadInput(f"{self.path} is not a file", "name a sequence file (.mcap); commands that take a "
                           "folder of them say so in their --help")
        self.scan_state: ScanState | None = None
        self.meta = self._read_meta()

    # --- low level -------------------------------------------------------------------------------

    def _open(self) -> tuple[BinaryIO, int]:
        try:
            f = open(self.path, "rb")
        except OSError as e:
            raise unreadable(e, self.path, "sequence file") from None
        return f, os.fstat(f.fileno()).st_size

    def _read_meta(self) -> SequenceMeta:
        f, size = self._open()
        state = ScanState(size)
        found = None
        with f:
            try:
                for record in scan(f, size, state, where=self.path):
                    if isinstance(record, Metadata) and record.name == fmt.METADATA_NAME:
                        found = record
                        break
                    if isinstance(record, (Message, Channel, Schema)):
                        break
            except BadInput as e:
                if not state.good_bytes:  # not an MCAP file at all
                    raise
                # damage before the record that says what the file is: `seq recover` cannot help
                raise BadInput(f"{e.message}, before its {fmt.METADATA_NAME} record",
                               "nothing in it can be recovered: copy it again") from None
        if found is not None:
            return fmt.meta_from_record(found.metadata, self.path)
        if state.tail_problem:
            raise TruncatedInput(f"{self.path} is torn before its {fmt.METADATA_NAME} record "
                                 f"({state.tail_problem})", "nothing in it can be recovered")
        raise BadInput(f"{self.path} has no {fmt.METADATA_NAME} metadata record: not an edge-omen sequence",
                       "was it written by edge-omen?")

    def messages(self, topics: set[str] | None = None, *, skip_corrupt: bool = False) -> Iterator[RawMessage]:
        """Every message in file order (optionally only some topics). Sets `scan_state` when done."""
        f, size = self._open()
        state = ScanState(size)
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        with f:
            for record in scan(f, size, state, where=self.path, skip_corrupt=skip_corrupt):
                if isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        if skip_corrupt:
                            continue  # its channel record was in a lost chunk
                        raise BadInput(f"{self.path}: message on unknown channel {record.channel_id}")
                    if topics is None or ch.topic in topics:
                        schema = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
                        yield RawMessage(ch.topic, schema, record.log_time, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Schema):
                    schemas[record.id] = record
        self.scan_state = state

    def warn_if_torn(self, keyframes: int) -> None:
        """After a full read: say on the log that a torn file gave only `keyframes` (its readable part)."""
        state = self.scan_state
        if state is not None and not state.complete and not state.data_end_seen:
            log.warning("event=torn_sequence path=%s keyframes=%d problem=%r hint=%r", self.path, keyframes,
                        state.tail_problem, "using the keyframes before the tear; `edge-omen seq recover` "
                        "rewrites the file whole")

    # --- keyframes -------------------------------------------------------------------------------

    def keyframe_count(self) -> int:
        """How many keyframes `keyframes()` will give (a progress bar's total): from the summary's message
        counts of a finished file, without reading its chunks; a torn one is scanned for its markers."""
        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, OSError, ValueError, StopIteration, struct.error):
            summary = None
        if summary is not None and summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
            return sum(counts.get(i, 0) for i, ch in summary.channels.items() if ch.topic == "/keyframe")
        return sum(1 for _ in self.messages({"/keyframe"}))

    def keyframes(self, *, with_images: bool = True, with_gt: bool = True) -> Iterator[Keyframe]:
        """Keyframes in order, each with everything it refers to."""
        cams = self.meta.cameras
        topics = {"/tf", "/tf_static", "/annotations", "/keyframe", "/map"} | {f"/calibration/{c}" for c in cams}
        if with_images:
            topics |= {f"/camera/{c}/image" for c in cams}
        if with_gt:
            topics |= {"/gt/instances"} | {f"/gt/{c}/instance_mask" for c in cams}
        intrinsics: dict[str, bytes] = {}
        extrinsics: dict[str, Pose] = {}
        images: dict[str, dict[int, bytes]] = {c: {} for c in cams}
        masks: dict[int, dict[str, bytes]] = {}
        poses: list[tuple[int, Pose]] = []
        boxes: dict[int, tuple[Box3D, ...]] = {}
        gt_boxes: dict[int, tuple[Box3D, ...]] = {}
        lane_map: LaneMap | None = None
        for m in self.messages(topics):
            t = m.log_time_ns
            if m.topic == "/keyframe":
                kf = self._assemble(m.data, intrinsics, extrinsics, images, poses, boxes, gt_boxes, masks,
                                    with_images)
                kf.lane_map = lane_map
                yield kf
            elif m.topic == "/map":
                lane_map = fmt.decode_lane_map(m.data)[1]
            elif m.topic.startswith("/camera/"):
                frame_id, _, data, _ = fmt.decode_image(m.data)
                images[frame_id][t] = data
            elif m.topic == "/tf":
                for _, parent, child, pose in fmt.decode_transforms(m.data):
                    if (parent, child) == (fmt.MAP_FRAME, fmt.EGO_FRAME):
                        poses.append((t, pose))
                del poses[:-64]
            elif m.topic == "/annotations":
                boxes[t] = fmt.decode_boxes(m.data)[1]
            elif m.topic == "/gt/instances":
                gt_boxes[t] = fmt.decode_boxes(m.data)[1]
            elif m.topic.startswith("/gt/"):
                frame_id, _, data, _ = fmt.decode_image(m.data)
                masks.setdefault(t, {})[frame_id] = data
            elif m.topic.startswith("/calibration/"):
                intrinsics[m.topic.rsplit("/", 1)[1]] = m.data
            elif m.topic == "/tf_static":
                for _, parent, child, pose in fmt.decode_transforms(m.data):
                    if parent == fmt.EGO_FRAME:
                        extrinsics[child] = pose

    def _assemble(self, marker: bytes, intrinsics: dict[str, bytes], extrinsics: dict[str, Pose],
                  images: dict[str, dict[int, bytes]], poses: list[tuple[int, Pose]],
                  boxes: dict[int, tuple[Box3D, ...]], gt_boxes: dict[int, tuple[Box3D, ...]],
                  masks: dict[int, dict[str, bytes]], with_images: bool) -> Keyframe:
        t, index, image_times = fmt.decode_keyframe(marker)
        where = f"{self.path}: keyframe {index}"
        cameras: dict[str, CameraCalibration] = {}
        for cam in self.meta.cameras:
            if cam not in intrinsics or cam not in extrinsics:
                raise BadInput(f"{where}: no calibration for {cam} before it")
            cameras[cam] = fmt.decode_calibration(intrinsics[cam], extrinsics[cam])
        frames: dict[str, bytes] = {}
        if with_images:
            for cam in self.meta.cameras:
                if cam not in image_times or image_times[cam] not in images[cam]:
                    raise BadInput(f"{where} refers to an image of {cam} that the file does not hold")
                frames[cam] = images[cam][image_times[cam]]
                for old in [k for k in images[cam] if k <= image_times[cam]]:
                    del images[cam][old]
        pose = next((p for pt, p in reversed(poses) if pt <= t), None)
        if pose is None:
            raise BadInput(f"{where} has no ego pose at or before it")
        kf = Keyframe(index=index, timestamp_ns=t, images=frames, image_times_ns=image_times, cameras=cameras,
                      ego_pose=pose, boxes=boxes.pop(t, None), gt_boxes=gt_boxes.pop(t, None),
                      gt_masks=masks.pop(t, None))
        for table in (boxes, gt_boxes, masks):
            for old in [k for k in table if k < t]:
                del table[old]
        return kf


def read_keyframes(path: str | os.PathLike[str], **kw: bool) -> list[Keyframe]:
    return list(SequenceReader(path).keyframes(**kw))
