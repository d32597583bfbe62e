"""nuScenes import speed on nuScenes-sized images. Prints one JSON line.

There is no nuScenes download here, so the bench makes a stand-in: simulated six-camera scenes exported
as nuScenes, their images blown up to 1600x900 with sensor-like noise (JPEG quality 90, about nuScenes'
file size) and the intrinsics scaled to match. Then it imports the same scenes three ways in one run:
fitted to 704x256 (the paper's input, the default), to 256x96 (the simulated rig's) and `native` (bytes
copied, no decode: the floor set by reading and writing), and reports seconds per scene (40 samples x 6
cameras, nuScenes' scene length) and the ratios to native.

    .venv/bin/python bench/nuscenes_import.py [--scenes 2] [--keyframes 40]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from edge_omen.datasets.nuscenes.exporter import ExportSpec, export_nuscenes
from edge_omen.datasets.nuscenes.images import ImageFit
from edge_omen.datasets.nuscenes.importer import Importer, ImportSpec
from edge_omen.datasets.nuscenes.tables import load_tables
from edge_omen.sim.generate import DatasetSpec, generate_dataset
from edge_omen.sim.rig import preset

VERSION = "v1.0-trainval"
W, H = 1600, 900


def _blow_up(root: Path, seed: int) -> int:
    """Camera images -> 1600x900 JPEGs with noise; sample_data sizes and intrinsics to match. -> bytes per image."""
    rng = np.random.default_rng(seed)
    tables = root / VERSION
    sds = json.loads((tables / "sample_data.json").read_text())
    sizes = []
    for sd in sds:
        if not sd["filename"].endswith(".jpg"):
            continue
        img = cv2.imdecode(np.fromfile(root / sd["filename"], np.uint8), cv2.IMREAD_COLOR)
        sx, sy = W / sd["width"], H / sd["height"]
        big = cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC).astype(np.int16)
        big += rng.normal(0, 6, big.shape).astype(np.int16)
        data = cv2.imencode(".jpg", np.clip(big, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
        (root / sd["filename"]).write_bytes(data.tobytes())
        sizes.append(len(data))
        sd["width"], sd["height"] = W, H
    (tables / "sample_data.json").write_text(json.dumps(sds))
    cs = json.loads((tables / "calibrated_sensor.json").read_text())
    for c in cs:
        if c["camera_intrinsic"]:
            k = np.array(c["camera_intrinsic"])
            a = np.array([[sx, 0, 0.5 * (sx - 1)], [0, sy, 0.5 * (sy - 1)], [0, 0, 1.0]])  # same pixel-centre rule
            c["camera_intrinsic"] = (a @ k).tolist()
    (tables / "calibrated_sensor.json").write_text(json.dumps(cs))
    return int(np.mean(sizes))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--keyframes", type=int, default=40)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        sims = [s.path for s in generate_dataset(DatasetSpec(work / "sim", args.scenes, 7, preset("surround"),
                                                             keyframes=args.keyframes))]
        root = work / "nuscenes"
        export_nuscenes(ExportSpec(tuple(Path(p) for p in sorted(sims)), root, VERSION))
        jpeg_bytes = _blow_up(root, 7)
        t = time.perf_counter()
        tables = load_tables(root, VERSION)
        tables_s = time.perf_counter() - t
        runs = {}
        for size in ("704x256", "256x96", "native"):
            cpu0 = resource.getrusage(resource.RUSAGE_SELF).ru_utime
            t = time.perf_counter()
            results = list(Importer(ImportSpec(root, VERSION, work / size, image_fit=ImageFit.parse(size)), tables).run())
            wall = time.perf_counter() - t
            cpu = resource.getrusage(resource.RUSAGE_SELF).ru_utime - cpu0
            runs[size] = {"s_per_scene": round(wall / len(results), 3), "cpu_s_per_scene": round(cpu / len(results), 3),
                          "keyframes_per_s": round(sum(r.keyframes for r in results) / wall, 2),
                          "mib_per_scene": round(sum(os.path.getsize(r.path) for r in results) / len(results) / 2**20, 2)}
    native = runs["native"]["s_per_scene"]
    print(json.dumps({"bench": "nuscenes_import", "scenes": args.scenes, "samples_per_scene": args.keyframes,
                      "cameras": 6, "source_image": f"{W}x{H}", "source_jpeg_kib": round(jpeg_bytes / 1024, 1),
                      "tables_s": round(tables_s, 3), "runs": runs,
                      "ratio_704x256_to_native": round(runs["704x256"]["s_per_scene"] / native, 2),
                      "ratio_256x96_to_native": round(runs["256x96"]["s_per_scene"] / native, 2),
                      "load_average": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
