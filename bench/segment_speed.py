"""Segmenter latency per six-camera keyframe, OpenCV DNN and onnxruntime side by side. Prints one JSON line.

For each runtime: the whole `segment()` call (letterbox six cameras, one batched run, decode with
masks at camera resolution) and the graph run alone, median over `--frames` keyframes after warm-up.
The runtimes alternate keyframe by keyframe, so a load change on a shared machine hits both alike;
`load_avg_1m` is printed beside the numbers. Images are real simulated keyframes (a surround
sequence is generated in a temporary directory unless `--sequence` is given).

    .venv/bin/python bench/segment_speed.py [--model M.onnx] [--sequence FILE] [--frames 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    from edge_omen.config import SegmentConfig
    from edge_omen.segment.letterbox import to_input
    from edge_omen.segment.segmenter import OnnxSegmenter
    from edge_omen.sequence.reader import SequenceReader

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=SegmentConfig().model)
    ap.add_argument("--sequence", type=Path)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        seq = args.sequence or _sequence(Path(tmp), args.frames + 2)
        frames = [{c: kf.image(c) for c in kf.images} for kf in SequenceReader(seq).keyframes(with_gt=False)]
    segs = {rt: OnnxSegmenter(args.model, rt, threads=args.threads) for rt in ("opencv", "onnxruntime")}
    names = list(next(iter(segs.values())).vocabulary)
    full: dict[str, list[float]] = {rt: [] for rt in segs}
    graph: dict[str, list[float]] = {rt: [] for rt in segs}
    instances: dict[str, list[int]] = {rt: [] for rt in segs}
    for k, images in enumerate(frames[:args.frames + 2]):
        batch, _ = to_input(list(images.values()), segs["opencv"].info.imgsz)
        for rt, seg in segs.items():
            t0 = time.perf_counter()
            result = seg.segment(images, names)
            t1 = time.perf_counter()
            seg.runner.run(batch)
            t2 = time.perf_counter()
            if k >= 2:  # the first two are warm-up
                full[rt].append(1000 * (t1 - t0))
                graph[rt].append(1000 * (t2 - t1))
                instances[rt].append(sum(len(v) for v in result.values()))
    med = {rt: round(statistics.median(v), 2) for rt, v in full.items()}
    out = {
        "bench": "segment_speed",
        "model": str(args.model), "layout": segs["opencv"].info.layout, "imgsz": list(segs["opencv"].info.imgsz),
        "cameras": len(frames[0]), "camera_hw": list(next(iter(frames[0].values())).shape[:2]),
        "frames": len(full["opencv"]), "threads": args.threads,
        "ms_per_keyframe": med,
        "graph_ms_per_keyframe": {rt: round(statistics.median(v), 2) for rt, v in graph.items()},
        "opencv_over_onnxruntime": round(med["opencv"] / med["onnxruntime"], 3),
        "same_instance_counts": instances["opencv"] == instances["onnxruntime"],
        "instances_per_keyframe": round(statistics.mean(instances["opencv"]), 1),
        "load_avg_1m": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
    }
    print(json.dumps(out))


def _sequence(tmp: Path, keyframes: int) -> Path:
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    (summary,) = generate_dataset(DatasetSpec(tmp, 1, 777, preset("surround"), keyframes=keyframes))
    return Path(summary.path)


if __name__ == "__main__":
    main()
