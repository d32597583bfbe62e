"""Sequences -> nuScenes export -> import: what must survive does, with this package's own table reader."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from edge_omen.datasets.nuscenes import frames
from edge_omen.datasets.nuscenes.classes import IMPORTABLE_CLASSES
from edge_omen.datasets.nuscenes.exporter import ExportSpec, export_nuscenes
from edge_omen.datasets.nuscenes.images import ImageFit
from edge_omen.datasets.nuscenes.importer import Importer, ImportSpec
from edge_omen.errors import UsageError
from edge_omen.sequence.reader import SequenceReader, read_keyframes
from nuscenes_helpers import SPLIT, VERSION, read_table


@pytest.fixture(scope="module")
def imported(exported: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("imported")
    spec = ImportSpec(exported, VERSION, out, classes=IMPORTABLE_CLASSES, image_fit=ImageFit.parse("native"))
    results = list(Importer(spec).run())
    assert [r.skipped for r in results] == [False] * 3
    return out


def _angle(a: float) -> float:
    return abs((a + math.pi) % (2 * math.pi) - math.pi)


def test_tables_are_complete_and_linked(exported: Path, sim_files: list[Path]) -> None:
    scenes = read_table(exported, "scene")
    assert [s["name"] for s in scenes] == [SequenceReader(p).meta.sequence_id for p in sim_files]
    samples = {s["token"]: s for s in read_table(exported, "sample")}
    sds = read_table(exported, "sample_data")
    channels = {s["token"]: s["channel"] for s in read_table(exported, "sensor")}
    cs = {c["token"]: channels[c["sensor_token"]] for c in read_table(exported, "calibrated_sensor")}
    per_sample: dict[str, set[str]] = {}
    for sd in sds:
        per_sample.setdefault(sd["sample_token"], set()).add(cs[sd["calibrated_sensor_token"]])
        assert sd["ego_pose_token"] == sd["token"] and sd["is_key_frame"]
        assert (exported / sd["filename"]).is_file()
    assert "LIDAR_TOP" in set.intersection(*per_sample.values())  # the devkit needs it in every sample
    assert set(per_sample) == set(samples)
    assert sum(s["nbr_samples"] for s in scenes) == len(samples) == 3 + 10 + 10
    anns = read_table(exported, "sample_annotation")
    assert anns and all(a["num_lidar_pts"] + a["num_radar_pts"] > 0 for a in anns)
    by_token = {a["token"]: a for a in anns}
    for inst in read_table(exported, "instance"):  # each instance's chain runs first -> last, nbr long
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(by_token[tok])
            tok = by_token[tok]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
        assert {a["instance_token"] for a in chain} == {inst["token"]}
    splits = json.loads((exported / VERSION / "splits.json").read_text())
    assert splits == {SPLIT: [s["name"] for s in scenes]}
    assert len(read_table(exported, "map")[0]["log_tokens"]) == 3


def test_export_is_deterministic_and_refuses_to_overwrite(exported: Path, sim_files: list[Path], tmp_path: Path) -> None:
    export_nuscenes(ExportSpec(tuple(sim_files), tmp_path, VERSION, SPLIT))
    for name in ("sample", "sample_annotation", "instance", "calibrated_sensor"):
        assert read_table(tmp_path, name) == read_table(exported, name)
    with pytest.raises(UsageError, match="already holds a nuScenes dataset"):
        export_nuscenes(ExportSpec(tuple(sim_files), tmp_path, VERSION, SPLIT))


def test_boxes_poses_calibration_and_tracks_survive(sim_files: list[Path], imported: Path) -> None:
    boxes_compared = 0
    for src in sim_files:
        before = read_keyframes(src, with_gt=False)
        dst = imported / f"{SequenceReader(src).meta.sequence_id}.mcap"
        after = read_keyframes(dst, with_gt=False)
        assert [k.timestamp_ns for k in after] == [k.timestamp_ns for k in before]
        all_tracks = sorted({b.track_id for k in before for b in k.boxes or ()})
        rank = {t: i + 1 for i, t in enumerate(all_tracks)}  # ids become 1..N, in the same order
        for a, b in zip(after, before):
            assert np.abs(a.ego_pose.matrix() - b.ego_pose.matrix()).max() < 1e-12
            assert a.image_times_ns == b.image_times_ns
            assert a.images == b.images  # native: the JPEG bytes themselves
            for cam in b.cameras:
                ca, cb = a.cameras[cam], b.cameras[cam]
                assert (ca.width, ca.height) == (cb.width, cb.height)
                assert np.allclose(ca.K, cb.K, atol=1e-12)
                assert np.abs(ca.extrinsic.matrix() - cb.extrinsic.matrix()).max() < 1e-12
            assert len(a.boxes) == len(b.boxes)
            for x, y in zip(a.boxes, b.boxes):
                assert x.track_id == rank[y.track_id] and x.label == y.label
                assert np.abs(np.subtract(x.center, y.center)).max() < 1e-9
                assert np.abs(np.subtract(x.size, y.size)).max() < 1e-12
                assert _angle(x.yaw - y.yaw) < 1e-9
                assert frames.visibility_token(x.visibility) == frames.visibility_token(y.visibility)
                boxes_compared += 1
    assert boxes_compared > 200


def test_velocities_are_the_devkit_rule_on_the_positions(sim_files: list[Path], imported: Path) -> None:
    """box_velocity: centred difference of global positions (one-sided at the ends), in ego axes."""
    src = sim_files[1]
    before = read_keyframes(src, with_images=False, with_gt=False)
    after = read_keyframes(imported / f"{SequenceReader(src).meta.sequence_id}.mcap", with_images=False)
    glob = [{b.track_id: (k.timestamp_ns / 1e9, k.ego_pose.matrix() @ np.array([*b.center, 1.0])) for b in k.boxes}
            for k in before]
    checked = 0
    for i, (k, kb) in enumerate(zip(after, before)):
        for x, y in zip(k.boxes, kb.boxes):
            prev = glob[i - 1].get(y.track_id) if i else None
            nxt = glob[i + 1].get(y.track_id) if i + 1 < len(glob) else None
            if prev is None and nxt is None:
                assert x.velocity == (0.0, 0.0)  # the devkit: unknown
                continue
            (t0, p0), (t1, p1) = prev or glob[i][y.track_id], nxt or glob[i][y.track_id]
            v = (p1 - p0)[:3] / (t1 - t0)
            expect = k.ego_pose.matrix()[:3, :3].T @ v
            assert np.allclose(x.velocity, expect[:2], atol=1e-9)
            checked += 1
    assert checked > 50


def test_import_metadata(imported: Path, exported: Path) -> None:
    meta = SequenceReader(sorted(imported.glob("*.mcap"))[0]).meta
    assert meta.source == "import" and meta.pose_source == "nuscenes" and meta.keyframe_hz == 2.0
    assert meta.annotated_classes == IMPORTABLE_CLASSES
    tokens = json.loads(meta.extra["nuscenes.sample_tokens"])
    scene = next(s for s in read_table(exported, "scene") if s["name"] == meta.sequence_id)
    assert tokens[0] == scene["first_sample_token"] and tokens[-1] == scene["last_sample_token"]
    assert meta.extra["nuscenes.splits"] == ""  # not an official nuScenes scene
    settings = json.loads(meta.extra["nuscenes.import"])
    assert settings["image_size"] == "native" and settings["classes"] == list(IMPORTABLE_CLASSES)


def test_reexport_of_an_import_keeps_the_tokens(imported: Path, exported: Path, tmp_path: Path) -> None:
    export_nuscenes(ExportSpec(tuple(sorted(imported.glob("*.mcap"))), tmp_path, VERSION, SPLIT))
    assert sorted(s["token"] for s in read_table(tmp_path, "sample")) == \
        sorted(s["token"] for s in read_table(exported, "sample"))
    assert sorted(s["token"] for s in read_table(tmp_path, "scene")) == \
        sorted(s["token"] for s in read_table(exported, "scene"))
    assert len(read_table(tmp_path, "sample_annotation")) == len(read_table(exported, "sample_annotation"))


def test_cli_export(sim_files: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from edge_omen.cli import main

    argv = ["export", "nuscenes", "--sequences", str(sim_files[0]), "--out", str(tmp_path), "--json"]
    assert main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["scenes"] == 1 and r["tables"]["sample"] == 3 and r["images"] == 3 * 6 and r["check"] is None
    assert r["split"] == SPLIT and (tmp_path / VERSION / "splits.json").is_file()
    assert main(argv) == 2  # refuses to write over it
    assert "--overwrite" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0
