"""Runs model and training code on tests/fake_gpu.py's device, in a process of its own (the backend it
registers cannot be unregistered).

    python fake_gpu_child.py cli ARGS...     `edge-omen ARGS...` with `--device fakegpu:0` resolving to it
    python fake_gpu_child.py compare DATA MAPPED    one JSON line: the same steps on the CPU and on the
                                             device (MAPPED: sequences with a recorded map)
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

import fake_gpu  # noqa: E402
from edge_omen.model.config import preset  # noqa: E402
from edge_omen.train import ClipDataset, build_model  # noqa: E402
from edge_omen.train import device as train_device  # noqa: E402
from edge_omen.train.device_check import grad_parity, keyframe_grads, make_detect, prediction_parity  # noqa: E402

TINY = preset("tiny")


def cli(argv: list[str]) -> int:
    real = train_device.resolve_device
    train_device.resolve_device = lambda name, rank=None: (  # type: ignore[assignment]
        fake_gpu.DEVICE if name.startswith("fakegpu") else real(name, rank))
    from edge_omen.cli import main

    with fake_gpu.FakeGpu():
        return main(argv)


def _context_grads(mapped: Path) -> dict:
    """Stage 2 of a model whose motion head samples image features and reads the recorded map."""
    dataset = ClipDataset(mapped, ["car"], (TINY.image_height, TINY.image_width), clip_length=2,
                          future_steps=TINY.future_steps, max_range=TINY.max_range_m)
    torch.manual_seed(0)
    model = build_model(dataset, TINY)
    model.set_motion_context(mode_points=2, map_points=2)
    on_cpu = copy.deepcopy(model)
    with fake_gpu.FakeGpu():
        got = keyframe_grads(model.to(fake_gpu.DEVICE), dataset, 2)
    map_points = dataset.load_clip(*dataset.clips[0]).map_points
    return {**grad_parity(keyframe_grads(on_cpu, dataset, 2), got),
            "map_points": 0 if not map_points or map_points[0] is None else len(map_points[0])}


def compare(data: Path, mapped: Path) -> dict:
    out: dict = {}
    with fake_gpu.FakeGpu():
        try:
            torch.ones(3, device=fake_gpu.DEVICE) + torch.ones(3)
            out["mixing_raises"] = False
        except fake_gpu.DeviceMismatch:
            out["mixing_raises"] = True
    dataset = ClipDataset(data, ["car", "pedestrian"], (TINY.image_height, TINY.image_width), clip_length=2,
                          future_steps=TINY.future_steps)
    torch.manual_seed(0)
    model = make_detect(build_model(dataset, TINY))
    on_cpu = copy.deepcopy(model)
    with fake_gpu.FakeGpu():
        model.to(fake_gpu.DEVICE)
        for stage in (1, 2):
            got = keyframe_grads(model, dataset, stage)
            out[f"stage{stage}"] = {**grad_parity(keyframe_grads(on_cpu, dataset, stage), got),
                                    "wrapped": all(isinstance(g, fake_gpu.OnDevice) for g in got.values())}
        out["predictions"] = prediction_parity(on_cpu.eval(), model.eval(), sorted(data.glob("*.mcap"))[0])
    out["stage2_context"] = _context_grads(mapped)
    return out


if __name__ == "__main__":
    if sys.argv[1] == "cli":
        sys.exit(cli(sys.argv[2:]))
    json.dump(compare(Path(sys.argv[2]), Path(sys.argv[3])), sys.stdout)
    sys.stdout.write("\n")
