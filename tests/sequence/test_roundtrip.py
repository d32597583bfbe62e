"""What is written is read back exactly, and stock MCAP tooling reads it too."""

import json
import math

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration as PbCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage as PbImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms as PbTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate as PbSceneUpdate
from mcap.reader import make_reader

from edge_omen.errors import BadInput
from edge_omen.sequence import format as fmt
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.records import Box3D, CanFrame, Pose, SequenceMeta
from edge_omen.sequence.sample import sample_cameras, write_sample_sequence
from edge_omen.sequence.writer import SequenceWriter

CAN_FRAMES = [
    CanFrame(1_000, 0x123, b"\x01\x02\x03", channel="can0"),
    CanFrame(2_000, 0x1ABCDEF0, bytes(range(8)), is_extended_id=True, channel="can1"),
    CanFrame(3_000, 0x7FF, b"", is_remote_frame=True, dlc=4),
    CanFrame(4_000, 0x0, b"\x00" * 4, is_error_frame=True),
    CanFrame(5_000, 0x456, bytes(range(64)), is_fd=True, bitrate_switch=True, error_state_indicator=True),
    CanFrame(6_000, 0x457, bytes(range(12)), is_fd=True, channel=None),
]


def _write(path, rng, keyframes=6):
    cams = sample_cameras(64, 48)
    meta = SequenceMeta(sequence_id="rt", source="drive", cameras=tuple(c.name for c in cams),
                        annotated_classes=("car",), pose_source="gnss", start_ns=0, extra={"vehicle": "v1"})
    written = []
    with SequenceWriter(path, meta, cams, flush_interval_s=0.5) as w:
        for f in CAN_FRAMES:
            w.write_can(f)
        for i in range(keyframes):
            t = 10_000 + i * 500_000_000
            images = {}
            for c in cams:
                ok, jpg = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
                images[c.name] = jpg.tobytes()
                w.write_image(c.name, t, images[c.name])
            pose = Pose((float(rng.normal()), float(rng.normal()), 0.1), (0.0, 0.0, math.sin(0.1 * i), math.cos(0.1 * i)))
            w.write_pose(t, pose)
            boxes = tuple(Box3D(int(k + 1), "car", tuple(rng.normal(size=3).tolist()), (4.1, 1.8, 1.5),
                                float(rng.uniform(-3, 3)), tuple(rng.normal(size=2).tolist()),
                                float(rng.uniform()), float(rng.uniform())) for k in range(3))
            masks = {c.name: rng.integers(0, 65535, (48, 64)).astype(np.uint16) for c in cams}
            labelled = i % 2 == 0
            w.write_keyframe(t, {c.name: t for c in cams}, boxes=boxes if labelled else None,
                             gt_boxes=boxes, gt_masks=masks)
            written.append((t, images, pose, boxes if labelled else None, masks))
    return cams, meta, written


def test_round_trip_is_exact(tmp_path):
    path = tmp_path / "rt.mcap"
    cams, meta, written = _write(path, np.random.default_rng(0))
    assert not (tmp_path / "rt.mcap.part").exists()
    reader = SequenceReader(path)
    assert reader.meta.sequence_id == "rt" and reader.meta.pose_source == "gnss"
    assert reader.meta.annotated_classes == ("car",) and reader.meta.extra == {"vehicle": "v1"}
    kfs = list(reader.keyframes())
    assert [k.index for k in kfs] == list(range(len(written)))
    for kf, (t, images, pose, boxes, masks) in zip(kfs, written):
        assert kf.timestamp_ns == t
        assert kf.images == images  # byte-exact JPEG
        assert kf.ego_pose == pose
        assert kf.boxes == boxes  # floats exact, None for unlabelled keyframes
        for c in cams:
            assert kf.cameras[c.name] == c
            np.testing.assert_array_equal(kf.mask(c.name), masks[c.name])
    can = [fmt.decode_can(m.data) for m in reader.messages({"/can"})]
    assert [(c.timestamp_ns, c.arbitration_id, c.data, c.is_extended_id, c.is_remote_frame, c.is_error_frame,
             c.is_fd, c.bitrate_switch, c.error_state_indicator, c.length, c.channel) for c in can] == [
        (c.timestamp_ns, c.arbitration_id, c.data, c.is_extended_id, c.is_remote_frame, c.is_error_frame,
         c.is_fd, c.bitrate_switch, c.error_state_indicator, c.length, c.channel) for c in CAN_FRAMES]
    assert reader.scan_state.complete


def test_can_frames_round_trip_through_python_can(tmp_path):
    import can

    msgs = [f.to_can() for f in CAN_FRAMES]
    back = [CanFrame.from_can(m) for m in msgs]
    assert [m.to_can().equals(o, timestamp_delta=1e-9) for m, o in zip(back, msgs)] == [True] * len(msgs)
    assert isinstance(msgs[0], can.Message)


def test_can_encoding_is_what_json_dumps_gives():
    """encode_can builds its JSON by hand, for speed: it must be the general encoder's bytes, flags,
    CAN-FD, no channel and a channel that needs escaping included."""
    frames = list(CAN_FRAMES) + [
        CanFrame(2**63 - 1, 0x1FFFFFFF, bytes(range(64)), is_extended_id=True, is_fd=True, bitrate_switch=True,
                 error_state_indicator=True, channel=None),
        CanFrame(0, 0, b"", is_remote_frame=True, dlc=8, channel='can"0\\ü'),
        CanFrame(5, 7, b"\x01", is_error_frame=True, channel="vcan1"),
    ]
    for f in frames:
        want = json.dumps({"timestamp_ns": f.timestamp_ns, "arbitration_id": f.arbitration_id,
                           "is_extended_id": f.is_extended_id, "is_remote_frame": f.is_remote_frame,
                           "is_error_frame": f.is_error_frame, "is_fd": f.is_fd, "bitrate_switch": f.bitrate_switch,
                           "error_state_indicator": f.error_state_indicator, "dlc": f.length,
                           "data": f.data.hex(), "channel": f.channel}, separators=(",", ":")).encode()
        assert fmt.encode_can(f) == want
        assert fmt.decode_can(want) == f


def test_stock_reader_validates_crcs_and_foxglove_classes_decode(tmp_path):
    path = tmp_path / "rt.mcap"
    _write(path, np.random.default_rng(1))
    decoders = {"foxglove.CompressedImage": PbImage.FromString, "foxglove.CameraCalibration": PbCalibration.FromString,
                "foxglove.FrameTransforms": PbTransforms.FromString, "foxglove.SceneUpdate": PbSceneUpdate.FromString}
    seen = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for schema, channel, message in reader.iter_messages():
            if schema.encoding == "protobuf":
                obj = decoders[schema.name](message.data)
                assert obj.ByteSize() == len(message.data)
            else:
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                json.loads(schema.data)
                obj = json.loads(message.data)
            seen[channel.topic] = schema.name
    assert seen["/annotations/scene"] == "foxglove.SceneUpdate"
    assert seen["/camera/CAM_FRONT/image"] == "foxglove.CompressedImage"
    assert seen["/gt/CAM_BACK/instance_mask"] == "foxglove.CompressedImage"


def test_sample_sequence_is_deterministic(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write_sample_sequence(tmp_path / "a" / "s.mcap", keyframes=4).read_bytes()
    b = write_sample_sequence(tmp_path / "b" / "s.mcap", keyframes=4).read_bytes()
    assert a == b


def test_writer_refuses_nan_boxes_and_missing_images(tmp_path):
    cams = sample_cameras(32, 24)
    meta = SequenceMeta(sequence_id="bad", source="drive", cameras=tuple(c.name for c in cams))
    w = SequenceWriter(tmp_path / "bad.mcap", meta, cams)
    with pytest.raises(BadInput, match="non-finite"):
        w.write_keyframe(0, {c.name: 0 for c in cams}, boxes=[Box3D(1, "car", (math.nan, 0, 0), (1, 1, 1), 0.0)])
    with pytest.raises(BadInput, match="no image for"):
        w.write_keyframe(0, {cams[0].name: 0})
    w.close()


def test_storage_contract_lists_exactly_the_topics_the_writer_registers():
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "storage" / "sequence.md").read_text()
    table = doc.split("<!-- topics:", 1)[1].split("\n\n", 1)[0]
    rows = [r.split("|")[1:5] for r in table.splitlines() if r.startswith("| `")]
    documented = [tuple(c.strip().strip("`") for c in r) for r in rows]
    assert documented == [(t.name, t.schema, t.encoding, t.description) for t in fmt.TOPICS]
    for t in fmt.TOPICS:
        if t.encoding == "json":
            assert (Path(__file__).parents[2] / "storage" / "schemas" / f"{t.schema}.json").exists()


def test_writer_summary_equals_what_a_reader_finds(tmp_path):
    from edge_omen.store.store import _describe

    path = tmp_path / "rt.mcap"
    cams = sample_cameras(32, 24)
    meta = SequenceMeta(sequence_id="rt", source="drive", cameras=tuple(c.name for c in cams),
                        annotated_classes=("car",), start_ns=5)
    w = SequenceWriter(path, meta, cams)
    for i in range(3):
        t = 5 + i * 500_000_000
        for c in cams:
            w.write_image(c.name, t, b"\xff\xd8 not really a jpeg")
        w.write_pose(t, Pose.identity())
        w.write_can(CanFrame(t + 7, 1, b"\x01"))
        w.write_keyframe(t, {c.name: t for c in cams}, boxes=[Box3D(1, "car", (1, 2, 0.5), (4, 2, 1.5), 0.0)] * i)
    w.close()
    assert w.summary() == _describe(path)


def test_a_map_is_read_back_to_the_centimetre_with_every_keyframe_and_views_as_lines(tmp_path):
    from edge_omen.sequence.records import Lane, LaneMap

    cams = sample_cameras(32, 24)
    meta = SequenceMeta(sequence_id="map", source="drive", cameras=tuple(c.name for c in cams))
    first = LaneMap((Lane(1, "lane", ((0.0, 0.0), (50.123456, 1.0), (90.0, 8.5))),
                     Lane(2, "crosswalk", ((10.0, -6.0), (10.0, 6.0)))))
    second = LaneMap((Lane(7, "pavement", ((-1.0, 3.0), (4.0, 3.0))),))
    jpg = cv2.imencode(".jpg", np.zeros((24, 32, 3), np.uint8))[1].tobytes()
    with SequenceWriter(tmp_path / "map.mcap", meta, cams) as w:
        w.write_map(0, first)
        for i, t in enumerate((10, 20, 30)):
            if i == 2:
                w.write_map(25, second)
            for c in cams:
                w.write_image(c.name, t, jpg)
            w.write_pose(t, Pose.from_xy_yaw(float(i), 0.0, 0.0))
            w.write_keyframe(t, {c.name: t for c in cams})
    kfs = list(SequenceReader(tmp_path / "map.mcap").keyframes())
    assert [len(k.lane_map.lanes) for k in kfs] == [2, 2, 1]  # the latest map at or before each keyframe
    got = kfs[0].lane_map.lanes[0]
    assert (got.lane_id, got.kind) == (1, "lane") and got.points[1] == (50.12, 1.0)
    assert kfs[2].lane_map.lanes[0].kind == "pavement"
    # in the ego frame of the second keyframe (1 m ahead along x), the lane starts 1 m behind
    assert np.allclose(kfs[1].lane_map.in_ego_frame(kfs[1].ego_pose)[0][0], (-1.0, 0.0))
    with open(tmp_path / "map.mcap", "rb") as f:
        scenes = [PbSceneUpdate.FromString(m.data) for _, ch, m in make_reader(f).iter_messages()
                  if ch.topic == "/map/scene"]
    assert [[len(line.points) for line in s.entities[0].lines] for s in scenes] == [[3, 2], [2]]
    assert scenes[0].entities[0].frame_id == "map"


def test_without_a_map_keyframes_have_none(tmp_path):
    kfs = list(SequenceReader(write_sample_sequence(tmp_path / "s.mcap", keyframes=3)).keyframes(with_images=False))
    assert len(kfs) == 3 and all(k.lane_map is None for k in kfs)


@pytest.mark.parametrize("lanes, problem", [
    ('[{"id":1,"kind":"road","points":[[0,0],[1,1]]}]', "kind 'road'"),
    ('[{"id":1,"kind":"lane","points":[[0,0]]}]', "at least two points"),
    ('[{"id":1,"kind":"lane","points":[[0,0],[1]]}]', "malformed edge_omen.LaneMap"),
    ('[{"kind":"lane","points":[[0,0],[1,1]]}]', "'id'"),
    ('[{"id":1,"kind":"lane","points":[[0,0],[NaN,1]]}]', "non-finite"),
])
def test_a_malformed_map_message_is_named(lanes, problem):
    with pytest.raises(BadInput, match="malformed edge_omen.LaneMap") as e:
        fmt.decode_lane_map(('{"timestamp_ns":0,"frame_id":"map","lanes":%s}' % lanes).encode())
    assert problem in str(e.value)
