"""Import on purpose-bent tables: class map, point filter, velocities, visibility, resuming, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_omen.cli import main
from edge_omen.datasets.nuscenes import frames
from edge_omen.datasets.nuscenes.classes import CATEGORY_TO_CLASS, PAPER_CLASSES, parse_classes
from edge_omen.datasets.nuscenes.images import ImageFit
from edge_omen.datasets.nuscenes.importer import Importer, ImportSpec
from edge_omen.datasets.nuscenes.tables import load_tables
from edge_omen.datasets.nuscenes.velocity import box_velocity
from edge_omen.errors import BadInput, UsageError
from edge_omen.sequence.reader import SequenceReader, read_keyframes
from nuscenes_helpers import VERSION, read_table, write_table


@pytest.fixture
def bent(exported: Path, tmp_path: Path) -> Path:
    """A copy of the export whose first scene's tables we may change."""
    root = tmp_path / "bent"
    shutil.copytree(exported, root)
    return root


def _first_scene(root: Path) -> tuple[str, set[str]]:
    scene = read_table(root, "scene")[0]
    samples = {s["token"] for s in read_table(root, "sample") if s["scene_token"] == scene["token"]}
    return scene["name"], samples


def _import(root: Path, out: Path, **kw: object) -> list:
    name, _ = _first_scene(root)
    kw.setdefault("image_fit", ImageFit.parse("native"))
    spec = ImportSpec(root, VERSION, out, scenes=(name,), **kw)  # type: ignore[arg-type]
    return list(Importer(spec).run())


def test_class_map_is_the_devkits_restricted_to_the_paper_classes() -> None:
    assert set(CATEGORY_TO_CLASS.values()) == set(PAPER_CLASSES) | {"scooter"}
    assert CATEGORY_TO_CLASS["human.pedestrian.police_officer"] == "pedestrian"
    assert CATEGORY_TO_CLASS["vehicle.bus.bendy"] == "bus"
    for dropped in ("vehicle.construction", "vehicle.emergency.police", "human.pedestrian.stroller",
                    "static_object.bicycle_rack", "movable_object.trafficcone", "animal"):
        assert dropped not in CATEGORY_TO_CLASS
    assert parse_classes(None) == PAPER_CLASSES
    assert parse_classes(["bus,car", "car"]) == ("bus", "car")
    with pytest.raises(UsageError, match="unknown class barrier"):
        parse_classes(["barrier"])


def test_boxes_without_points_and_other_categories_are_dropped(bent: Path, tmp_path: Path) -> None:
    _, samples = _first_scene(bent)
    anns = read_table(bent, "sample_annotation")
    mine = [a for a in anns if a["sample_token"] in samples]
    for a in mine[:5]:
        a["num_lidar_pts"] = 0
    mine[5]["num_radar_pts"], mine[5]["num_lidar_pts"] = 3, 0  # radar points alone keep a box
    write_table(bent, "sample_annotation", anns)
    construction = {"token": "c" * 32, "name": "vehicle.construction", "description": ""}
    write_table(bent, "category", read_table(bent, "category") + [construction])
    insts = read_table(bent, "instance")
    target = next(i for i in insts if i["token"] == mine[10]["instance_token"])
    target["category_token"] = construction["token"]
    write_table(bent, "instance", insts)
    n_construction = sum(a["instance_token"] == target["token"] for a in mine)
    (r,) = _import(bent, tmp_path / "a", classes=PAPER_CLASSES + ("scooter",))
    assert r.dropped == {"class": n_construction, "no_points": 5}
    assert sum(r.boxes.values()) == len(mine) - 5 - n_construction
    (kept,) = _import(bent, tmp_path / "b", classes=PAPER_CLASSES + ("scooter",), keep_empty_boxes=True)
    assert kept.dropped == {"class": n_construction, "no_points": 0}
    (cars,) = _import(bent, tmp_path / "c", classes=("car",))
    boxes = [b for k in read_keyframes(cars.path, with_images=False) for b in k.boxes]
    assert boxes and {b.label for b in boxes} == {"car"}
    ids = sorted({b.track_id for b in boxes})
    assert ids == list(range(1, len(ids) + 1))  # the imported instances only, numbered 1..N
    assert SequenceReader(cars.path).meta.annotated_classes == ("car",)


def test_unknown_velocity_is_zero_and_counted(bent: Path, tmp_path: Path) -> None:
    anns = read_table(bent, "sample_annotation")
    _, samples = _first_scene(bent)
    lonely = next(a for a in anns if a["sample_token"] in samples and a["prev"] == "" and a["next"] != "")
    for a in anns:  # cut the chain after the first annotation: a single-annotation track to the devkit
        if a["token"] == lonely["next"]:
            a["prev"] = ""
    lonely["next"] = ""
    write_table(bent, "sample_annotation", anns)
    tables = load_tables(bent, VERSION)
    assert np.isnan(box_velocity(tables, lonely["token"])).all()
    (r,) = _import(bent, tmp_path / "out", classes=PAPER_CLASSES + ("scooter",))
    assert r.velocity_unknown >= 1


def test_box_velocity_time_limits(bent: Path) -> None:
    tables = load_tables(bent, VERSION)
    ann = next(a for a in tables.records["sample_annotation"].values() if a["prev"] and a["next"])
    v = box_velocity(tables, ann["token"])
    prev, nxt = (tables.get("sample_annotation", ann[k]) for k in ("prev", "next"))
    dt = (tables.sample(nxt["sample_token"])["timestamp"] - tables.sample(prev["sample_token"])["timestamp"]) / 1e6
    assert np.allclose(v, (np.array(nxt["translation"]) - prev["translation"]) / dt)
    assert np.isnan(box_velocity(tables, ann["token"], max_time_diff_s=dt / 2 - 1e-3)).all()  # centred: 2x limit
    assert np.isfinite(box_velocity(tables, ann["token"], max_time_diff_s=dt / 2 + 1e-3)).all()


def test_visibility_bins() -> None:
    assert [frames.visibility_from_level(lv, "t") for _, lv, _, _ in frames.VISIBILITY_BINS] == [0.2, 0.5, 0.7, 0.9]
    assert [frames.visibility_token(v) for v in (0.0, 0.39, 0.4, 0.65, 0.8, 1.0)] == ["1", "1", "2", "3", "4", "4"]
    with pytest.raises(BadInput, match="visibility level 'high'"):
        frames.visibility_from_level("high", "annotation x")


def test_resume_skips_finished_scenes_and_redoes_torn_ones(bent: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    (first,) = _import(bent, out)
    path = Path(first.path)
    stamp = path.stat().st_mtime_ns
    (again,) = _import(bent, out)
    assert again.skipped and again.keyframes == first.keyframes and again.boxes == first.boxes
    assert path.stat().st_mtime_ns == stamp
    path.rename(path.with_name(path.name + ".part"))  # as if killed before the rename
    (redone,) = _import(bent, out)
    assert not redone.skipped and path.exists()
    with pytest.raises(UsageError, match=r"image_size 'native' \(now '256x96'\)"):
        _import(bent, out, image_fit=ImageFit.parse("256x96"))
    assert not _import(bent, out, overwrite=True)[0].skipped


def test_image_fit_scales_and_crops_with_the_intrinsics() -> None:
    fit = ImageFit.parse("704x256")
    assert fit.plan(1600, 900) == (704, 396, 0, 140)  # the paper's: scale to 704 wide, crop the top
    assert ImageFit.parse("256x96").plan(1600, 900) == (256, 144, 0, 48)
    assert ImageFit.parse("300x300").plan(1600, 900) == (533, 300, 116, 0)  # taller: crop both sides
    k = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    img = np.full((900, 1600, 3), 40, np.uint8)
    point = np.array([2.0, 0.5, 12.0])  # camera frame
    uv = (k @ point)[:2] / point[2]
    cv2.circle(img, (int(round(uv[0])), int(round(uv[1]))), 12, (255, 255, 255), -1)
    out = cv2.imdecode(np.frombuffer(fit.apply(cv2.imencode(".jpg", img)[1].tobytes(), 1600, 900, "t"), np.uint8),
                       cv2.IMREAD_GRAYSCALE)
    assert out.shape == (256, 704)
    ys, xs = np.nonzero(out > 150)
    k2 = fit.intrinsics(k, 1600, 900)
    uv2 = (k2 @ point)[:2] / point[2]
    assert abs(xs.mean() - uv2[0]) < 0.6 and abs(ys.mean() - uv2[1]) < 0.6  # the dot is where K' puts it
    assert ImageFit.parse("native").apply(b"not even a jpeg", 10, 10, "t") == b"not even a jpeg"
    for bad in ("704", "0x0", "wide"):
        with pytest.raises(UsageError):
            ImageFit.parse(bad)


def test_bad_input_is_one_line(bent: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def run(*argv: str) -> tuple[int, str]:
        code = main(["import", "nuscenes", "--version", VERSION, "--out", str(tmp_path / "o"), *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("edge-omen: error: ")  # no traceback
        return code, err[0]

    assert run("--dataroot", str(tmp_path / "nowhere"))[0] == 66
    code, msg = main(["import", "nuscenes", "--version", "v1.0-mini", "--dataroot", str(bent), "--out",
                      str(tmp_path / "o")]), capsys.readouterr().err
    assert code == 66 and "versions in" in msg and VERSION in msg
    code, msg = run("--dataroot", str(bent), "--scenes", "scene-9999")
    assert code == 2 and "scene-9999" in msg
    code, msg = run("--dataroot", str(bent), "--classes", "barrier")
    assert code == 2
    sd = read_table(bent, "sample_data")
    (bent / sd[0]["filename"]).unlink()
    code, msg = run("--dataroot", str(bent))
    assert code == 66 and "camera image" in msg
    assert not list((tmp_path / "o").glob("*.mcap*"))  # checked before any file was started
    (bent / VERSION / "sample.json").write_text("[{\"token\": 1")
    code, msg = run("--dataroot", str(bent))
    assert code == 65 and "sample.json" in msg
    write_table(bent, "sample", [{"token": "x"}])
    code, msg = run("--dataroot", str(bent))
    assert code == 65 and "lacks timestamp, scene_token, next" in msg


def test_cli_import_reports_json(exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["import", "nuscenes", "--dataroot", str(exported), "--version", VERSION, "--out", str(tmp_path),
                 "--image-size", "64x32", "--json"])
    r = json.loads(capsys.readouterr().out)
    assert code == 0 and r["imported"] == 3 and r["skipped"] == 0 and r["keyframes"] == 23
    assert r["image_size"] == "64x32" and set(r["boxes"]) == set(PAPER_CLASSES)
    kf = read_keyframes(tmp_path / r["files"][0], with_gt=False)[0]
    assert kf.image(kf.cameras and next(iter(kf.cameras))).shape == (32, 64, 3)
    assert all((c.width, c.height) == (64, 32) for c in kf.cameras.values())


def test_tables_without_annotations_import_unlabelled(bent: Path, tmp_path: Path) -> None:
    write_table(bent, "sample_annotation", [])  # as v1.0-test
    (r,) = _import(bent, tmp_path)
    assert r.boxes == {c: 0 for c in PAPER_CLASSES}
    assert SequenceReader(r.path).meta.annotated_classes == ()
    assert all(k.boxes is None for k in read_keyframes(r.path, with_images=False))
