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
from edge_omen.model.inference import predict_sequence  # noqa: E402
from edge_omen.model.losses import LossNorm  # noqa: E402
from edge_omen.train import ClipDataset, build_model, collate  # noqa: E402
from edge_omen.train import device as train_device  # noqa: E402
from edge_omen.train.loop import forward_backward, row_noise  # noqa: E402

TINY = preset("tiny")


def cli(argv: list[str]) -> int:
    real = train_device.resolve_device
    train_device.resolve_device = lambda name, rank=None: (  # type: ignore[assignment]
        fake_gpu.DEVICE if name.startswith("fakegpu") else real(name, rank))
    from edge_omen.cli import main

    with fake_gpu.FakeGpu():
        return main(argv)


def _grads(model: torch.nn.Module, dataset: ClipDataset, device: torch.device, stage: int) -> dict[str, torch.Tensor]:
    """Gradients of two consecutive keyframes of two clips (the second with the bank carried: forced
    pairs, history), as stage `stage` takes them."""
    clips = [dataset.load_clip(*c) for c in dataset.clips[:2]]
    states: list = [None]
    model.zero_grad(set_to_none=True)
    dn_groups = 2 if stage == 1 else 0
    for f in range(2):
        frame, targets = collate(clips, f, device)
        forward_backward(model, frame, targets, [[0, 1]], states, LossNorm.of(targets, dn_groups),
                         with_motion=stage >= 2, dn_groups=dn_groups, dense=stage == 1,
                         noise=row_noise(0, (stage, f), 0, 2) if dn_groups else None)
    return {n: p.grad for n, p in model.named_parameters() if p.grad is not None}


def _context_grads(mapped: Path) -> dict:
    """Stage 2 of a model whose motion head samples image features and reads the recorded map."""
    dataset = ClipDataset(mapped, ["car"], (TINY.image_height, TINY.image_width), clip_length=2,
                          future_steps=TINY.future_steps, max_range=TINY.max_range_m)
    torch.manual_seed(0)
    model = build_model(dataset, TINY)
    model.set_motion_context(mode_points=2, map_points=2)
    model.train()
    on_cpu = copy.deepcopy(model)
    with fake_gpu.FakeGpu():
        model.to(fake_gpu.DEVICE)
        got = _grads(model, dataset, fake_gpu.DEVICE, 2)
    map_points = dataset.load_clip(*dataset.clips[0]).map_points
    return {**_grad_summary(_grads(on_cpu, dataset, torch.device("cpu"), 2), got),
            "map_points": 0 if not map_points or map_points[0] is None else len(map_points[0])}


def _grad_summary(want: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> dict:
    return {"parameters": sorted(want) == sorted(got) and len(got),
            "on_device": all(isinstance(g, fake_gpu.OnDevice) for g in got.values()),
            "max_abs_diff": max(float((got[n].cpu() - want[n]).abs().max()) for n in want),
            "max_abs_grad": max(float(g.abs().max()) for g in want.values())}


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
    model = build_model(dataset, TINY)
    with torch.no_grad():  # an untrained model detects nothing; these logits make it detect and track
        model.layers[-1].refine.cls[-1].bias.fill_(3.0)
    model.train()
    on_cpu = copy.deepcopy(model)
    with fake_gpu.FakeGpu():
        model.to(fake_gpu.DEVICE)
        for stage in (1, 2):
            want = _grads(on_cpu, dataset, torch.device("cpu"), stage)
            got = _grads(model, dataset, fake_gpu.DEVICE, stage)
            out[f"stage{stage}"] = _grad_summary(want, got)
        model.eval()
        seq = sorted(data.glob("*.mcap"))[0]
        device_preds = [p for _, preds in predict_sequence(model, seq) for p in preds]
    cpu_preds = [p for _, preds in predict_sequence(on_cpu.eval(), seq) for p in preds]
    out["predictions"] = {
        "cpu": len(cpu_preds), "device": len(device_preds),
        "same_tracks": [p.track_id for p in cpu_preds] == [p.track_id for p in device_preds],
        "max_score_diff": max((abs(a.score - b.score) for a, b in zip(cpu_preds, device_preds)), default=0.0),
        "max_mode_diff": max((float(abs(a.modes - b.modes).max()) for a, b in zip(cpu_preds, device_preds)), default=0.0),
    }
    out["stage2_context"] = _context_grads(mapped)
    return out


if __name__ == "__main__":
    if sys.argv[1] == "cli":
        sys.exit(cli(sys.argv[2:]))
    json.dump(compare(Path(sys.argv[2]), Path(sys.argv[3])), sys.stdout)
    sys.stdout.write("\n")
