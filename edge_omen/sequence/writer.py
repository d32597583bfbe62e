"""Write one sequence as one MCAP file, safely.

Rules that make a sequence survive a crash (storage/sequence.md):
- every channel is registered before the first message, so any complete chunk is self-describing;
- a power cut loses at most `flush_interval_s` of recorded time: every half of it the writer closes the
  open chunk and hands it to disk, and each hand-off waits until the one before it is fsynced (the
  fsync, on the file's own thread, overlaps the next half interval: write_behind.py);
- the file is written as NAME.mcap.part and renamed to NAME.mcap (directory fsynced) when finished;
- a keyframe's marker is written after its data, so a surviving marker means a complete keyframe.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from .. import __version__, durable
from ..errors import BadInput, OutputError
from . import format as fmt
from .records import Box3D, CameraCalibration, CanFrame, LaneMap, Pose, SequenceMeta
from .write_behind import WriteBehindFile

HAND_OFFS_PER_FLUSH = 2  # chunks handed to disk (each fsynced) per flush interval: see the module docstring


class SequenceWriter:
    """Writes a sequence file. Use as a context manager; `close()` finishes and renames it.

    keep_torn: what an error inside the `with` leaves: the durable part as NAME.mcap.part (a recording,
    which only this file holds), or nothing (a file made from other data, as generate or import
    do: they make it again, and a disk that filled should not keep its half).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        meta: SequenceMeta,
        cameras: list[CameraCalibration],
        *,
        flush_interval_s: float = 1.0,
        chunk_bytes: int = 1024 * 1024,
        compression: str = "zstd",
        keep_torn: bool = True,
    ) -> None:
        self.path = Path(path)
        self.keep_torn = keep_torn
        if self.path.suffix != ".mcap":
            raise OutputError(f"sequence path must end in .mcap: {self.path}")
        names = [c.name for c in cameras]
        if tuple(names) != tuple(meta.cameras) or len(set(names)) != len(names):
            raise BadInput(f"calibrations {names} do not match the sequence's cameras {list(meta.cameras)}")
        self.meta = meta
        self.part_path = self.path.with_name(self.path.name + fmt.PART_SUFFIX)
        self._hand_off_ns = int(flush_interval_s * 1e9) // HAND_OFFS_PER_FLUSH
        self._last_hand_off_ns: int | None = None
        self._keyframes = 0
        self._closed = False
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._labels: Counter[str] = Counter()
        self._size = 0
        part = durable.create_file(self.part_path)
        durable.fsync_dir(self.part_path.parent)  # so the .part file itself survives a power cut
        self._file = WriteBehindFile(part)
        self._mcap = Writer(self._file, chunk_size=chunk_bytes,
                            compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE)
        self._channels: dict[str, int] = {}
        self._cameras = {c.name: c for c in cameras}
        try:
            self._start(meta, cameras)
        except BaseException as e:
            self._file.close()
            if isinstance(e, OSError):
                raise durable.os_error(e, self.part_path) from e
            raise

    def _start(self, meta: SequenceMeta, cameras: list[CameraCalibration]) -> None:
        self._mcap.start(profile="", library=f"edge-omen {__version__}")
        self._mcap.add_metadata(fmt.METADATA_NAME, fmt.meta_to_record(meta))
        self._file.sync()  # a disk that cannot take the header fails the sequence here, at its start
        schema_ids: dict[str, int] = {}
        for topic, spec in fmt.topic_names(meta.cameras):
            if spec.schema not in schema_ids:
                enc, data = fmt.schema_data(spec.schema)
                schema_ids[spec.schema] = self._mcap.register_schema(spec.schema, enc, data)
            self._channels[topic] = self._mcap.register_channel(topic, spec.encoding, schema_ids[spec.schema])
        t0 = meta.start_ns
        for cam in cameras:
            self._add(f"/calibration/{cam.name}", t0, fmt.encode_calibration(cam, t0))
        self._add("/tf_static", t0, self._static_tf(t0))

    # --- writing ---------------------------------------------------------------------------------

    def write_calibration(self, cam: CameraCalibration, t_ns: int) -> None:
        """Record a change of a camera's intrinsics or extrinsic."""
        if cam.name not in self._cameras:
            raise BadInput(f"camera {cam.name} is not one of this sequence's cameras {list(self.meta.cameras)}")
        old = self._cameras[cam.name]
        self._cameras[cam.name] = cam
        if (old.K, old.D, old.width, old.height) != (cam.K, cam.D, cam.width, cam.height):
            self._add(f"/calibration/{cam.name}", t_ns, fmt.encode_calibration(cam, t_ns))
        if old.extrinsic != cam.extrinsic:
            self._add("/tf_static", t_ns, self._static_tf(t_ns))

    def write_image(self, camera: str, t_ns: int, jpeg: bytes) -> None:
        if camera not in self._cameras:
            raise BadInput(f"camera {camera} is not one of this sequence's cameras {list(self.meta.cameras)}")
        self._add(f"/camera/{camera}/image", t_ns, fmt.encode_image(camera, t_ns, jpeg, "jpeg"))

    def write_pose(self, t_ns: int, pose: Pose) -> None:
        """Ego pose: base_link in map."""
        self._add("/tf", t_ns, fmt.encode_transforms(t_ns, [(fmt.MAP_FRAME, fmt.EGO_FRAME, pose)]))

    def write_map(self, t_ns: int, lane_map: LaneMap) -> None:
        """The map from `t_ns` on: once at the start, again only if it changes (a reader keeps the latest)."""
        self._add("/map", t_ns, fmt.encode_lane_map(t_ns, lane_map))
        self._add("/map/scene", t_ns, fmt.encode_map_scene(t_ns, lane_map))

    def write_can(self, frame: CanFrame) -> None:
        self._add("/can", frame.timestamp_ns, fmt.encode_can(frame))

    def write_keyframe(
        self,
        t_ns: int,
        image_times_ns: dict[str, int],
        *,
        boxes: list[Box3D] | tuple[Box3D, ...] | None = None,
        gt_boxes: list[Box3D] | tuple[Box3D, ...] | None = None,
        gt_masks: dict[str, np.ndarray] | None = None,
    ) -> int:
        """Write a keyframe's labels and its marker; images and the pose at `t_ns` must be written first.

        Returns the keyframe's index. `boxes` are annotations (None = unlabelled keyframe, [] = labelled,
        nothing there). `gt_masks` are uint16 arrays (pixel = track id) per camera.
        """
        missing = set(self.meta.cameras) - set(image_times_ns)
        if missing:
            raise BadInput(f"keyframe at {t_ns} has no image for {sorted(missing)}")
        if boxes is not None:
            self._add("/annotations", t_ns, fmt.encode_boxes(t_ns, boxes))
            self._labels.update(b.label for b in boxes)
            self._add("/annotations/scene", t_ns, fmt.encode_scene(t_ns, boxes))
        if gt_boxes is not None:
            self._add("/gt/instances", t_ns, fmt.encode_boxes(t_ns, gt_boxes))
        for cam, mask in (gt_masks or {}).items():
            if mask.dtype != np.uint16 or mask.ndim != 2:
                raise BadInput(f"ground-truth mask of {cam} must be a 2-D uint16 array, got {mask.dtype} {mask.shape}")
            ok, png = cv2.imencode(".png", mask)
            if not ok:
                raise BadInput(f"could not encode the ground-truth mask of {cam} as PNG")
            self._add(f"/gt/{cam}/instance_mask", t_ns, fmt.encode_image(cam, t_ns, png.tobytes(), "png"))
        index = self._keyframes
        self._add("/keyframe", t_ns, fmt.encode_keyframe(t_ns, index, dict(image_times_ns)))
        self._keyframes += 1
        return index

    # --- lifecycle -------------------------------------------------------------------------------

    def flush(self) -> None:
        """Close the open chunk and make everything written so far durable."""
        self._flush(self._file.sync)

    def _flush(self, then: Callable[[], None]) -> None:
        try:
            self._mcap.flush()
            then()
        except OSError as e:
            raise durable.os_error(e, self.part_path) from e

    def close(self) -> Path:
        """Finish the file (summary and indexes), fsync it and rename it to its final name."""
        if self._closed:
            return self.path
        try:
            self._mcap.finish()
            self._file.sync()
            self._size = self._file.tell()
            self._file.close()
            durable.durable_replace(self.part_path, self.path)
        except FileNotFoundError as e:
            if self.part_path.parent.is_dir() and not self.part_path.exists():
                raise OutputError(f"{self.part_path} was removed or renamed while it was being recorded",
                                  "let one process at a time use the store: a second recorder, or "
                                  "`edge-omen store recover` while recording, takes its open file") from e
            raise durable.os_error(e, self.part_path) from e
        except OSError as e:
            raise durable.os_error(e, self.part_path) from e
        self._closed = True
        return self.path

    def abandon(self) -> Path:
        """Stop writing but keep what is durable as NAME.mcap.part, for recovery later."""
        if not self._closed:
            self._closed = True
            try:
                self._mcap.flush()
                self._file.sync()
            except (OSError, ValueError):
                pass
            try:
                self._file.close()
            except OSError:
                pass  # a disk that is full fails the close's last write too: what was synced is kept
        return self.part_path

    def discard(self) -> None:
        """Stop writing and remove the file: nothing of it is kept."""
        if not self._closed:
            self._closed = True
            try:
                self._file.close()
            except (OSError, ValueError):
                pass
        try:
            durable.durable_unlink(self.part_path)
        except OSError:
            pass  # what removes it is an error path already: the error that brought us here is the one to tell

    @property
    def keyframes(self) -> int:
        return self._keyframes

    def summary(self) -> dict[str, Any]:
        """What the store catalogues about the finished file (the fields of `store._describe`)."""
        if not self._closed or not self.path.exists():
            raise OutputError(f"{self.path} is not finished")
        return dict(content_sha256=self._file.sha256.hexdigest(), bytes=self._size,
                    start_ns=self._first_ns or 0, end_ns=self._last_ns or 0, keyframes=self._keyframes,
                    source=self.meta.source, cameras=tuple(self.meta.cameras), classes=dict(self._labels),
                    annotated_classes=tuple(self.meta.annotated_classes), sim_version=self.meta.sim_version)

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        if et is not None and self.keep_torn:
            self.abandon()
            return
        if et is not None:
            self.discard()
            return
        try:
            self.close()
        except BaseException:
            if not self.keep_torn:
                self.discard()
            raise

    # --- internals -------------------------------------------------------------------------------

    def _static_tf(self, t_ns: int) -> bytes:
        return fmt.encode_transforms(t_ns, [(fmt.EGO_FRAME, c.name, c.extrinsic) for c in self._cameras.values()])

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        if self._closed:
            raise OutputError(f"{self.path} is already closed")
        try:
            self._mcap.add_message(self._channels[topic], log_time=t_ns, publish_time=t_ns, data=data)
        except OSError as e:
            raise durable.os_error(e, self.part_path) from e
        self._first_ns = t_ns if self._first_ns is None else min(self._first_ns, t_ns)
        self._last_ns = t_ns if self._last_ns is None else max(self._last_ns, t_ns)
        if self._last_hand_off_ns is None:
            self._last_hand_off_ns = t_ns
        elif t_ns - self._last_hand_off_ns >= self._hand_off_ns:
            self._flush(self._file.hand_off)
            self._last_hand_off_ns = t_ns
