"""`edge-omen segment info` and `segment run`: JSON shapes, overlays, one-line errors."""

from __future__ import annotations

import json

import cv2
from segment_helpers import NAMES

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT
from edge_omen.sequence.sample import SAMPLE_CAMERAS, write_sample_sequence


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_info_json(capsys, tiny):
    code, out, _ = run(capsys, "segment", "info", str(tiny["end2end"].path), "--json")
    info = json.loads(out)
    assert code == 0
    assert info["names"] == list(NAMES) and info["nc"] == 3 and info["imgsz"] == [96, 160]
    assert info["layout"] == "end2end" and info["layout_from"] == "metadata end2end=True" and info["batch"] == "dynamic"
    assert info["runtimes"] == {"opencv": "ok", "onnxruntime": "ok"}
    assert [o["name"] for o in info["outputs"]] == ["output0", "output1"]
    code, out, _ = run(capsys, "segment", "info", str(tiny["v8"].path))
    assert code == 0 and "v8 layout (metadata end2end=False), input 96x160" in out and "car, pedestrian, truck" in out


def test_run_counts_and_overlays(tmp_path, capsys, tiny):
    seq = write_sample_sequence(tmp_path / "s.mcap", keyframes=3)
    out_dir = tmp_path / "ov"
    code, out, _ = run(capsys, "segment", "run", "--model", str(tiny["v8"].path), "--sequence", str(seq),
                       "--classes", "car,pedestrian", "--out", str(out_dir), "--runtime", "onnxruntime", "--json")
    r = json.loads(out)
    assert code == 0 and r["runtime"] == "onnxruntime" and r["keyframes"] == 3 and r["classes"] == ["car", "pedestrian"]
    assert [f["index"] for f in r["frames"]] == [0, 1, 2]
    assert all(set(f["cameras"]) == set(SAMPLE_CAMERAS) for f in r["frames"])
    assert r["totals"]["car"] == sum(f["cameras"][c]["car"] for f in r["frames"] for c in SAMPLE_CAMERAS)
    assert len(r["overlays"]) == 6 and sorted(p.name for p in out_dir.iterdir()) == sorted(
        f"kf{i:04d}_{c}.png" for i in range(3) for c in SAMPLE_CAMERAS)
    assert cv2.imread(r["overlays"][0]).shape == (96, 160, 3)
    code, out, _ = run(capsys, "segment", "run", "--model", str(tiny["v8"].path), "--sequence", str(seq),
                       "--keyframes", "1")
    assert code == 0 and "1 keyframes with tiny_v8.onnx on opencv (v8)" in out


def test_run_with_an_unknown_class_fails_with_the_vocabulary(tmp_path, capsys, tiny):
    seq = write_sample_sequence(tmp_path / "s.mcap", keyframes=1)
    code, _, err = run(capsys, "segment", "run", "--model", str(tiny["v8"].path), "--sequence", str(seq),
                       "--classes", "car,bicycle")
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1
    assert "does not know class(es) bicycle; its vocabulary: car, pedestrian, truck" in err


def test_run_on_a_sequence_with_an_undecodable_image_fails_with_one_line(tmp_path, capsys, tiny):
    from edge_omen.sequence.records import Pose, SequenceMeta
    from edge_omen.sequence.sample import sample_cameras
    from edge_omen.sequence.writer import SequenceWriter

    cams = sample_cameras()
    path = tmp_path / "bad.mcap"
    meta = SequenceMeta(sequence_id="bad", source="sim", cameras=tuple(c.name for c in cams), start_ns=10**18)
    with SequenceWriter(path, meta, cams) as w:
        for c in cams:
            w.write_image(c.name, 10**18, b"\xff\xd8 this is not a JPEG")
        w.write_pose(10**18, Pose.identity())
        w.write_keyframe(10**18, {c.name: 10**18 for c in cams})
    code, _, err = run(capsys, "segment", "run", "--model", str(tiny["v8"].path), "--sequence", str(path))
    assert code == EXIT_BAD_INPUT and err.count("\n") == 1 and "is not a decodable JPEG" in err
