"""Against the official nuScenes devkit, run in its own environment (`make nuscenes-env`).

The export is loaded by `NuScenes(...)`; what the devkit reads (poses, boxes by pyquaternion, its own
camera projections, box_velocity) must equal the sequences; the import of the export must hold the
devkit's velocities; and the project's detection AP and AMOTA must equal DetectionEval's and
TrackingEval's on the same predictions, including where the devkit drops boxes without points.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge_omen.cli import main
from edge_omen.datasets.nuscenes import frames
from edge_omen.datasets.nuscenes.check import check_export
from edge_omen.datasets.nuscenes.classes import PAPER_CLASSES
from edge_omen.datasets.nuscenes.devkit import ENV_VAR, run_devkit
from edge_omen.datasets.nuscenes.images import ImageFit
from edge_omen.datasets.nuscenes.importer import Importer, ImportSpec
from edge_omen.datasets.nuscenes.official import official_splits
from edge_omen.datasets.nuscenes.parity import compare, perturbed_predictions
from edge_omen.datasets.nuscenes.submission import read_scene
from edge_omen.errors import Unavailable
from edge_omen.sequence.reader import read_keyframes
from nuscenes_helpers import SPLIT, VERSION, read_table, write_table


@pytest.fixture(scope="module")
def devkit_answers(exported: Path, devkit: Path) -> list[Any]:
    return run_devkit(exported, VERSION, [{"task": "versions"}, {"task": "splits"}, {"task": "dump"}])


def test_devkit_version_and_official_splits(devkit_answers: list[Any]) -> None:
    versions, splits, _ = devkit_answers
    assert versions["nuscenes-devkit"].startswith("1.2") and versions["numpy"].startswith("1.")
    assert {k: sorted(v) for k, v in splits.items()} == {k: sorted(v) for k, v in official_splits().items()}


def test_devkit_reads_what_the_sequences_hold(devkit_answers: list[Any], exported: Path, sim_files: list[Path]
                                              ) -> None:
    dump = devkit_answers[2]
    check = check_export(exported, VERSION, sim_files, dump)
    assert check.problems == []
    assert (check.scenes, check.samples) == (3, 23) and check.annotations > 200 and check.projections > 200
    assert check.max_centre_error_m < 1e-9 and check.max_size_error_m < 1e-12 and check.max_pose_error_m < 1e-12
    assert check.max_yaw_error_rad < 1e-9  # pyquaternion's yaw of the exported quaternion
    assert check.max_projection_error_px < 1e-6  # the devkit's own global -> ego -> camera -> pixels
    assert check.max_velocity_error_m_s < 1e-12 and check.max_timestamp_error_us == 0
    surround = next(s for s in dump if len(s["samples"][0]["cameras"]) == 6)
    assert set(surround["samples"][0]["cameras"]) == {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK",
                                                      "CAM_BACK_LEFT", "CAM_FRONT_LEFT"}


def test_import_of_the_export_holds_the_devkits_values(devkit_answers: list[Any], exported: Path, tmp_path: Path
                                                       ) -> None:
    list(Importer(ImportSpec(exported, VERSION, tmp_path, image_fit=ImageFit.parse("native"))).run())
    checked = 0
    for scene in devkit_answers[2]:
        keyframes = read_keyframes(tmp_path / f"{scene['name']}.mcap", with_images=False)
        for kf, sample in zip(keyframes, scene["samples"], strict=True):
            anns = [a for a in sample["annotations"] if a["category_name"] != "human.pedestrian.personal_mobility"]
            ego = frames.pose_from_record(sample["ego_pose"])
            assert np.abs(kf.ego_pose.matrix() - ego.matrix()).max() < 1e-12
            ids = {}
            for box, ann in zip(kf.boxes, anns, strict=True):
                centre, size, yaw = frames.box_to_ego(ann["translation"], ann["size"], ann["rotation"], ego)
                assert np.allclose(box.center, centre, atol=1e-12) and box.size == size
                v = ann["velocity"]
                want = (0.0, 0.0) if None in v else frames.velocity_to_ego(v, ego)
                assert np.allclose(box.velocity, want, atol=1e-12)
                assert ids.setdefault(ann["instance_token"], box.track_id) == box.track_id
                checked += 1
            for name, cam in sample["cameras"].items():
                k = np.array(cam["intrinsic"])
                assert np.allclose(kf.cameras[name].k_matrix, k, atol=1e-12)
    assert checked > 150


@pytest.fixture(scope="module")
def parity(exported: Path, sim_files: list[Path], tmp_path_factory: pytest.TempPathFactory, devkit: Path) -> Any:
    """Every 5th annotation without points (the devkit drops those), imported, scored both ways."""
    root = tmp_path_factory.mktemp("parity") / "data"
    shutil.copytree(exported, root)
    anns = read_table(root, "sample_annotation")
    for a in anns[::5]:
        a["num_lidar_pts"] = 0
    write_table(root, "sample_annotation", anns)
    seqs = root.parent / "seqs"
    list(Importer(ImportSpec(root, VERSION, seqs, image_fit=ImageFit.parse("native"))).run())
    scenes = [read_scene(p) for p in sorted(seqs.glob("*.mcap"))]
    truth = [read_scene(p).frames for p in sim_files]  # predictions of every box, the dropped ones too
    preds = perturbed_predictions(truth, seed=5)
    # TrackingEval takes seconds per class: AMOTA is compared on the two classes with the most tracks
    report, _ = compare(root, VERSION, SPLIT, scenes, preds, PAPER_CLASSES, workdir=root.parent,
                        tracking_classes=("car", "pedestrian"))
    return report


def test_detection_ap_and_amota_agree_with_the_devkit(parity: Any) -> None:
    rows = {c: p for c, p in parity.per_class.items() if p.num_gt_project}
    assert len(rows) >= 4  # car, pedestrian, truck, ... have GT in range
    for c, p in rows.items():
        assert p.num_gt_project == p.num_gt_devkit, c  # same boxes kept: range and point filters agree
        assert abs(p.project_ap - p.devkit_ap) < 1e-9, c
        for th, v in p.project_ap_per_threshold.items():
            assert abs(v - p.devkit_ap_per_threshold[th]) < 1e-9, (c, th)
        if c in ("car", "pedestrian"):
            assert abs(p.project_amota - p.devkit_amota) < 1e-9, c
        else:
            assert np.isnan(p.project_amota) and np.isnan(p.devkit_amota)
    aps = [p.project_ap for p in rows.values()]
    assert 0.05 < min(aps) and max(aps) < 0.95  # the perturbation makes it a real test
    assert any(p.project_ap_per_threshold["0.5"] < p.project_ap_per_threshold["4"] for p in rows.values())
    assert 0.05 < rows["car"].project_amota < 0.95 and 0.05 < rows["pedestrian"].project_amota < 0.95
    assert parity.max_ap_difference < 1e-9 and parity.max_amota_difference < 1e-9
    for c, p in parity.per_class.items():
        if not p.num_gt_project:  # the devkit counts an absent class as AP 0; the project leaves it out
            assert np.isnan(p.project_ap) and p.devkit_ap == 0.0


def test_check_without_the_devkit_is_one_line(monkeypatch: pytest.MonkeyPatch, sim_files: list[Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "no-python"))
    with pytest.raises(Unavailable, match="not executable"):
        run_devkit(None, None, [{"task": "versions"}])
    code = main(["export", "nuscenes", "--sequences", str(sim_files[0]), "--out", str(tmp_path / "x"), "--check"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 69 and len(err) == 1 and "make nuscenes-env" in err[0]
    assert not (tmp_path / "x").exists()  # checked before writing anything


def test_the_main_package_never_imports_the_devkit() -> None:
    import ast
    import importlib
    import pkgutil
    import sys

    import edge_omen.datasets as pkg
    from edge_omen.datasets.nuscenes import devkit

    for mod in pkgutil.walk_packages(pkg.__path__, "edge_omen.datasets."):
        if not mod.name.endswith("devkit_runner"):
            importlib.import_module(mod.name)
    assert "nuscenes" not in sys.modules
    tree = ast.parse(devkit.RUNNER.read_text())  # the runner runs without edge_omen installed
    imported = {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | \
        {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not [m for m in imported if m.startswith(("edge_omen", "."))]
