"""The multi-view aggregation as it is (model/aggregation.py: only the cameras that see a keypoint are
sampled, all cameras side by side in one image per level) against the all-camera formula it replaced,
side by side in one process, interleaved round by round: a training step of the shipped base model
(forward, losses, backward, AdamW) and its inference per six-camera keyframe on the simulated world's
surround rig, and the largest difference between the two formulas' outputs. Prints ONE JSON line.

    .venv/bin/python bench/aggregation_speed.py [--threads 2] [--rounds 6] [--steps 8] [--frames 8]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.model_speed import _inputs, train_step  # noqa: E402
from edge_omen.model import aggregation, load_checkpoint, shipped, sparse_drive  # noqa: E402


def all_cameras_forward(self: aggregation.DeformableAggregation, feature: torch.Tensor, box: torch.Tensor,
                        anchor_embed: torch.Tensor, maps: list[torch.Tensor], lidar2img: torch.Tensor,
                        image_hw: tuple[int, int]) -> torch.Tensor:
    """The aggregation as first written: every camera sampled by a 2-D grid_sample of its own feature maps
    [(B*C, F, H, W)], the weighted sum by einsum (the weights are the module's own). The baseline here and
    the reference of tests/model."""
    b, n, _ = feature.shape
    c, p, g = lidar2img.shape[1], self.num_points, self.num_groups
    grid, visible = aggregation.project_points(self.keypoints(box, feature), lidar2img, image_hw)
    weights = self.sample_weights(feature, anchor_embed, visible, lidar2img, image_hw)  # (B, N, C, L, P, G)
    out = feature.new_zeros(b, n, g, maps[0].shape[1] // g)
    for level, fmap in enumerate(maps):
        f = fmap.shape[1]
        s = F.grid_sample(fmap, grid.reshape(b * c, n, p, 2), mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out + torch.einsum("bkgfnp,bnkpg->bngf", s.reshape(b, c, g, f // g, n, p), weights[:, :, :, level])
    return feature + self.drop(self.output_proj(out.reshape(b, n, -1)))


@contextlib.contextmanager
def all_cameras() -> Iterator[None]:
    """Run the model with the all-camera formula (the decoder layers get the plain feature maps)."""
    forward, strips = aggregation.DeformableAggregation.forward, sparse_drive.camera_strips
    aggregation.DeformableAggregation.forward = all_cameras_forward  # type: ignore[method-assign]
    sparse_drive.camera_strips = lambda maps, n_cam: maps  # type: ignore[assignment]
    try:
        yield
    finally:
        aggregation.DeformableAggregation.forward = forward  # type: ignore[method-assign]
        sparse_drive.camera_strips = strips


def infer_ms(model: sparse_drive.SparseDrive, frames: int) -> float:
    times, state = [], None
    with torch.no_grad():
        for i in range(frames + 2):
            frame = _inputs(model.cfg, 1, 0.5 * i)
            t = time.perf_counter()
            _, state = model(frame, state)
            if i >= 2:
                times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def train_s(model: sparse_drive.SparseDrive, steps: int, batch: int) -> float:
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5, weight_decay=1e-3, fused=True)
    times, state = [], None
    for i in range(steps + 2):
        t = time.perf_counter()
        state = train_step(model, opt, state, i, batch)
        if i >= 2:
            times.append(time.perf_counter() - t)
    return statistics.median(times)


def max_difference(model: sparse_drive.SparseDrive) -> dict[str, float]:
    """Largest difference of the final boxes, class logits and trajectories (metres) over three keyframes."""
    outs = []
    for ctx in (contextlib.nullcontext(), all_cameras()):
        torch.manual_seed(1)  # the same random images for both
        with ctx, torch.no_grad():
            state, got = None, []
            for i in range(3):
                out, state = model(_inputs(model.cfg, 1, 0.5 * i), state)
                got += [out.boxes[-1], out.cls[-1], out.trajectories]
            outs.append(got)
    names = ("boxes", "class_logits", "trajectories_m") * 3
    diff: dict[str, float] = {}
    for name, a, b in zip(names, *outs):
        diff[name] = max(diff.get(name, 0.0), float((a - b).abs().max()))
    return diff


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=6, help="alternations of the two formulas")
    ap.add_argument("--steps", type=int, default=8, help="training steps per round and formula")
    ap.add_argument("--frames", type=int, default=8, help="inference keyframes per round and formula")
    ap.add_argument("--batch", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    base, _, _ = load_checkpoint(shipped.base_model_path())
    base = base.float().eval()
    diff = max_difference(base)
    times: dict[str, dict[str, list[float]]] = {"strips": {"infer": [], "train": []}, "all": {"infer": [], "train": []}}
    for _ in range(args.rounds):
        for name, ctx in (("strips", contextlib.nullcontext), ("all", all_cameras)):
            with ctx():
                times[name]["infer"].append(infer_ms(base.eval(), args.frames))
                times[name]["train"].append(train_s(copy.deepcopy(base).train(), args.steps, args.batch))
    med = {name: {k: statistics.median(v) for k, v in parts.items()} for name, parts in times.items()}
    print(json.dumps({
        "bench": "aggregation_speed", "threads": args.threads, "batch_size": args.batch,
        "train_step_s": round(med["strips"]["train"], 4), "train_step_s_all_cameras": round(med["all"]["train"], 4),
        "train_speedup": round(med["all"]["train"] / med["strips"]["train"], 3),
        "inference_ms": round(med["strips"]["infer"], 2), "inference_ms_all_cameras": round(med["all"]["infer"], 2),
        "inference_speedup": round(med["all"]["infer"] / med["strips"]["infer"], 3),
        "max_abs_difference": diff, "model": "shipped base car model", "load_avg_1m": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
