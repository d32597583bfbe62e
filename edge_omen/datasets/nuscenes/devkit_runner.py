"""Runs inside the nuScenes devkit's own environment (`.venv-nuscenes`), never in edge-omen's.

It imports only the standard library and the devkit, reads one JSON request on stdin and writes one
JSON answer on stdout (the devkit's own prints go to stderr). edge_omen.datasets.nuscenes.devkit starts
it; keeping the devkit behind a process boundary keeps its numpy < 2 and OpenCV out of the main package.

Request: {"dataroot": DIR, "version": "v1.0-...", "tasks": [TASK, ...]} with TASK one of
  {"task": "versions"}                          -> devkit, motmetrics, numpy versions
  {"task": "splits"}                            -> create_splits_scenes()
  {"task": "dump"}                              -> every scene as the devkit reads it (see `_dump`)
  {"task": "detection", "results": FILE, "split": NAME, "output_dir": DIR}
                                                -> DetectionEval: AP per class and distance threshold
  {"task": "tracking", "results": FILE, "split": NAME, "output_dir": DIR[, "classes": [NAME, ...]]}
                                                -> TrackingEval: AMOTA and identity switches per class
Answer: {"ok": true, "results": [one per task]} or {"ok": false, "error": "...", "traceback": "..."}.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import traceback
from typing import Any


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {p: version(p) for p in ("nuscenes-devkit", "motmetrics", "numpy", "pandas")}


def _splits() -> dict[str, list[str]]:
    from nuscenes.utils.splits import create_splits_scenes

    return {k: list(v) for k, v in create_splits_scenes().items()}


def _pose(record: dict[str, Any]) -> dict[str, Any]:
    return {"translation": list(record["translation"]), "rotation": list(record["rotation"])}


def _finite(values: Any) -> list[float | None]:
    return [None if not math.isfinite(float(v)) else float(v) for v in values]


def _dump(nusc: Any) -> list[dict[str, Any]]:
    """Per scene, per sample: the LIDAR_TOP ego pose, every camera's calibration, ego pose and the devkit's
    projection of each annotation's centre into it, and every annotation with the devkit's velocity and yaw."""
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    scenes = []
    for scene in nusc.scene:
        samples = []
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            cameras = {}
            for channel, sd_token in sample["data"].items():
                sd = nusc.get("sample_data", sd_token)
                if sd["sensor_modality"] != "camera":
                    continue
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                path, boxes, k = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.NONE)
                proj = []
                for box in boxes:
                    uv = view_points(box.center.reshape(3, 1), k, normalize=True)[:2, 0]
                    proj.append([float(uv[0]), float(uv[1]), float(box.center[2])])
                cameras[channel] = {"filename": sd["filename"], "path": path, "width": sd["width"],
                                    "height": sd["height"], "timestamp": sd["timestamp"],
                                    "intrinsic": [list(map(float, row)) for row in cs["camera_intrinsic"]],
                                    "sensor": _pose(cs), "ego_pose": _pose(nusc.get("ego_pose", sd["ego_pose_token"])),
                                    "projections": proj}
            anns = []
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                box = nusc.get_box(ann_token)
                anns.append({"token": ann_token, "instance_token": ann["instance_token"], "category_name": ann["category_name"],
                             "translation": list(ann["translation"]), "size": list(ann["size"]),
                             "rotation": list(ann["rotation"]), "yaw": float(box.orientation.yaw_pitch_roll[0]),
                             "velocity": _finite(nusc.box_velocity(ann_token)),
                             "visibility_token": ann["visibility_token"],
                             "num_pts": ann["num_lidar_pts"] + ann["num_radar_pts"]})
            samples.append({"token": sample["token"], "timestamp": sample["timestamp"],
                            "ego_pose": _pose(nusc.get("ego_pose", lidar["ego_pose_token"])),
                            "cameras": cameras, "annotations": anns})
            token = sample["next"]
        scenes.append({"name": scene["name"], "token": scene["token"], "samples": samples})
    return scenes


def _detection(nusc: Any, task: dict[str, Any]) -> dict[str, Any]:
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), task["results"], task["split"],
                       task["output_dir"], verbose=False)
    metrics, _ = ev.evaluate()
    return {"label_aps": {c: {f"{th:g}": float(ap) for th, ap in aps.items()} for c, aps in metrics._label_aps.items()},
            "mean_dist_aps": {c: float(v) for c, v in metrics.mean_dist_aps.items()},
            "mean_ap": float(metrics.mean_ap),
            "num_gt": {c: sum(1 for b in ev.gt_boxes.all if b.detection_name == c) for c in metrics._label_aps}}


def _tracking(task: dict[str, Any], dataroot: str, version: str) -> dict[str, Any]:
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    ev = TrackingEval(config_factory("tracking_nips_2019"), task["results"], task["split"], task["output_dir"],
                      version, dataroot, verbose=False)
    if task.get("classes"):  # score only these (each class is scored on its own; the slow part is per class)
        ev.cfg.class_names = [c for c in ev.cfg.class_names if c in task["classes"]]
    metrics, _ = ev.evaluate()
    amota = metrics.label_metrics["amota"]
    return {"amota": {c: (None if not math.isfinite(v) else float(v)) for c, v in amota.items()},
            "mean_amota": float(metrics.compute_metric("amota")) if math.isfinite(metrics.compute_metric("amota"))
            else None,
            "ids": {c: (None if not math.isfinite(v) else float(v)) for c, v in metrics.label_metrics["ids"].items()}}


def _run(request: dict[str, Any]) -> list[Any]:
    dataroot, version = request.get("dataroot"), request.get("version")
    nusc = None
    out = []
    for task in request["tasks"]:
        kind = task["task"]
        if kind == "versions":
            out.append(_versions())
        elif kind == "splits":
            out.append(_splits())
        elif kind == "tracking":
            out.append(_tracking(task, dataroot, version))
        elif kind in ("dump", "detection"):
            if nusc is None:
                from nuscenes.nuscenes import NuScenes

                nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
            out.append(_dump(nusc) if kind == "dump" else _detection(nusc, task))
        else:
            raise ValueError(f"unknown task {kind!r}")
    return out


def main() -> int:
    answer: dict[str, Any]
    try:
        request = json.load(sys.stdin)
        with contextlib.redirect_stdout(sys.stderr):  # the devkit prints progress to stdout
            answer = {"ok": True, "results": _run(request)}
    except Exception as e:  # noqa: BLE001 - every failure goes back as one JSON answer
        answer = {"ok": False, "error": f"{type(e).__name__}: {e}".strip(), "traceback": traceback.format_exc()}
    json.dump(answer, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
