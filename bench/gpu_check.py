"""The GPU check, for a session lent a GPU: the model on `--device` against the CPU. Prints ONE JSON line.

- parity: gradients of two keyframes (stage 1 with denoising and the dense head; stage 2 with the motion
  head) on the device against the CPU's, as a fraction of the largest gradient (train/device_check.py);
  predictions of a sequence: same classes and track ids, the largest score and mode differences;
- speed, side by side in the same run: optimiser steps per second of stage 2 (forward, backward, AdamW)
  on each, and inference per keyframe, with their ratios; the GPU's peak memory;
- the command: `edge-omen train --device DEVICE --max-steps N` in a child, its checkpoint loaded here and
  all of it CPU tensors;
- the share (a GPU only): the same command within `--device-memory-mb` of 80 % of its peak there, which
  should halve its micro-batch (`device_memory_adapt`) and stay under the cap, or stop with exit 79;
- the step: `edge-omen step --device DEVICE` (OMEN) against the same step on the CPU: seconds side by side,
  the filter's counts and the buffer, and how far the weights are apart.

Here (CPU only) `--device cpu` runs it as a smoke test; on the device machine, whose image lacks some of
edge-omen's dependencies (docs/training.md, "On GPUs"):

    make gpu-wheels        # here, once: .whl/ for the machine's Python 3.12
    python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && \\
        PYTHONPATH=/tmp/site:. python3 bench/gpu_check.py --device cuda     # there, with carry [".whl"]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from edge_omen.errors import EdgeOmenError  # noqa: E402
from edge_omen.model.checkpoint import load_checkpoint  # noqa: E402
from edge_omen.model.config import preset  # noqa: E402
from edge_omen.model.inference import Tracker  # noqa: E402
from edge_omen.model.losses import LossNorm  # noqa: E402
from edge_omen.model.sparse_drive import SparseDrive  # noqa: E402
from edge_omen.sequence.reader import SequenceReader  # noqa: E402
from edge_omen.sequence.sample import write_sample_sequence  # noqa: E402
from edge_omen.train import ClipDataset, build_model, collate  # noqa: E402
from edge_omen.train.device import resolve_device  # noqa: E402
from edge_omen.train.device_check import grad_parity, keyframe_grads, make_detect, prediction_parity  # noqa: E402
from edge_omen.train.loop import forward_backward, stage_parameters  # noqa: E402

CLASSES = ["car", "pedestrian"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(device: torch.device, fn: Callable[[], None], repeats: int) -> float:
    """Seconds per call after one warm-up call."""
    fn()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    _sync(device)
    return (time.perf_counter() - t0) / repeats


def steps_per_s(model: SparseDrive, dataset: ClipDataset, steps: int) -> float:
    """Stage 2 optimiser steps (two keyframes of a batch of two clips each) per second."""
    device = model.device
    clips = [dataset.load_clip(*c) for c in dataset.clips[:2]]
    frames = [collate(clips, f, device) for f in range(2)]
    params = stage_parameters(model, 2)
    opt = torch.optim.AdamW(params, lr=1e-5, fused=True)
    model.train()

    def step() -> None:
        states: list = [None]
        for frame, targets in frames:
            forward_backward(model, frame, targets, [[0, 1]], states, LossNorm.of(targets),
                             with_motion=True, dn_groups=0, dense=False)
            opt.step()
            opt.zero_grad(set_to_none=True)

    return 2 / _timed(device, step, steps)


def inference_s(model: SparseDrive, sequence: Path, repeats: int) -> float:
    """Seconds per keyframe (model and decoding; the sequence's images decoded beforehand)."""
    reader = SequenceReader(sequence)
    keyframes = list(reader.keyframes(with_gt=False))
    tracker = Tracker(model, tuple(reader.meta.cameras))

    def run() -> None:
        tracker.reset()
        for kf in keyframes:
            tracker.step(kf)

    return _timed(model.device, run, repeats) / len(keyframes)


def _edge_omen(cmd: list[str]) -> subprocess.CompletedProcess:
    """An edge-omen command in a child, this checkout ahead of what PYTHONPATH holds (the wheels there)."""
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": path}, check=False)


def the_command(data: Path, out: Path, device: str, model_preset: str, steps: int, *more: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "edge_omen", "train", "--data", str(data), "--classes", ",".join(CLASSES),
           "--out", str(out), "--model-preset", model_preset, "--epochs", "1", "--clip-length", "2",
           "--max-steps", str(steps), "--device", device, "--json", *more]
    t0 = time.perf_counter()
    p = _edge_omen(cmd)
    took = time.perf_counter() - t0
    records = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
    adapted = [r["micro_batch_size"] for r in records if r.get("event") == "device_memory_adapt"]
    if p.returncode != 0:
        return {"rc": p.returncode, "error": p.stderr.strip().splitlines()[-1:] or [""], "adapted_to": adapted}
    done = records[-1]
    model, _, _ = load_checkpoint(out)
    return {"rc": 0, "seconds": round(took, 1), "steps": done["steps"], "device": done["device"],
            "checkpoint_devices": sorted({str(t.device) for t in model.state_dict().values()}),
            **({"device_peak_mb": done["device_peak_mb"], "adapted_to": adapted} if "device_peak_mb" in done else {})}


def the_step(d: Path, device: str, model_preset: str, keyframes: int) -> dict[str, Any]:
    """`edge-omen step` (OMEN, filtered with the simulator's own masks) from one car model, on the CPU and
    on the device: seconds on each, and how far the device's result is from the CPU's."""
    from edge_omen.continual.masks import ground_truth_masks
    from edge_omen.model.checkpoint import CheckpointMeta, save_checkpoint
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset as rig

    new, masks = d / "step-new", d / "step-masks"
    masks.mkdir()
    for s in generate_dataset(DatasetSpec(new, 2, 202, rig("tiny"), classes=("pedestrian",), keyframes=keyframes)):
        ground_truth_masks(s.path, ["car"], masks / f"{SequenceReader(s.path).meta.sequence_id}.npz")
    torch.manual_seed(0)
    save_checkpoint(d / "car.pt", make_detect(SparseDrive(preset(model_preset), ["car"])), CheckpointMeta(["car"], {}))
    runs: list[dict[str, Any]] = []
    for i, name in enumerate(("cpu", device)):
        out = d / f"step-{i}" / "s.pt"
        out.parent.mkdir()
        cmd = [sys.executable, "-m", "edge_omen", "step", "--model", str(d / "car.pt"), "--new", str(new),
               "--classes", "pedestrian", "--masks", str(masks), "--out", str(out), "--epochs", "1",
               "--clip-length", "4", "--replay-size", "2", "--threads", "2", "--device", name, "--json"]
        t0 = time.perf_counter()
        p = _edge_omen(cmd)
        if p.returncode != 0:
            return {"rc": p.returncode, "on": name, "error": p.stderr.strip().splitlines()[-1:] or [""]}
        runs.append({"seconds": time.perf_counter() - t0, "report": json.loads(p.stdout),
                     "weights": load_checkpoint(out)[0].state_dict()})
    a, b = runs
    base = load_checkpoint(d / "car.pt")[0].state_dict()
    rel = sorted(float((a["weights"][k] - b["weights"][k]).norm() / (a["weights"][k] - base[k]).norm())
                 for k in base if a["weights"][k].shape == base[k].shape and (a["weights"][k] - base[k]).any())
    return {"rc": 0, "seconds": {"cpu": round(a["seconds"], 1), "device": round(b["seconds"], 1)},
            "cpu_over_device": round(a["seconds"] / b["seconds"], 2), "device": b["report"]["device"],
            "phase_seconds": {"cpu": a["report"]["phase_seconds"], "device": b["report"]["phase_seconds"]},
            "same_filter_stats": a["report"]["filter_stats"] == b["report"]["filter_stats"],
            "same_buffer": [e["sequence_id"] for e in a["report"]["buffer"]] == [e["sequence_id"] for e in b["report"]["buffer"]],
            # a few AdamW steps carry rounding far: tests/continual/test_step_device.py measured 0.04 / 0.26
            # on the fake device, as much as the CPU's own result moves for weights nudged by 1e-6
            "weights_relative": {"median": round(rel[len(rel) // 2], 4), "max": round(rel[-1], 4)}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda", help="the device to check against the CPU")
    ap.add_argument("--preset", default="default", help="model preset (tiny: a quick smoke run)")
    ap.add_argument("--steps", type=int, default=10, help="timed optimiser steps on each device")
    ap.add_argument("--keyframes", type=int, default=8, help="keyframes per generated sequence")
    args = ap.parse_args()
    try:
        device = resolve_device(args.device)
    except EdgeOmenError as e:
        print(json.dumps({"bench": "gpu_check", "device": args.device, "skipped": str(e)}))
        return e.exit_code
    cfg = preset(args.preset)
    with tempfile.TemporaryDirectory() as d:
        data = Path(d) / "data"
        data.mkdir()
        for i in range(2):
            write_sample_sequence(data / f"seq{i}.mcap", keyframes=args.keyframes, seed=i)
        dataset = ClipDataset(data, CLASSES, (cfg.image_height, cfg.image_width), clip_length=2,
                              future_steps=cfg.future_steps)
        torch.manual_seed(0)
        on_cpu = make_detect(build_model(dataset, cfg))
        on_device = copy.deepcopy(on_cpu).to(device)
        out: dict[str, Any] = {"bench": "gpu_check", "device": str(device), "torch": torch.__version__,
                               "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                               "preset": args.preset}
        for stage in (1, 2):
            out[f"grads_stage{stage}"] = grad_parity(keyframe_grads(on_cpu, dataset, stage),
                                                     keyframe_grads(on_device, dataset, stage))
        sequence = data / "seq0.mcap"
        out["predictions"] = prediction_parity(on_cpu.eval(), on_device.eval(), sequence)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        speed = {"cpu": steps_per_s(on_cpu, dataset, args.steps), "device": steps_per_s(on_device, dataset, args.steps)}
        out["train_steps_per_s"] = {**{k: round(v, 3) for k, v in speed.items()},
                                    "device_over_cpu": round(speed["device"] / speed["cpu"], 2)}
        ms = {"cpu": 1e3 * inference_s(on_cpu, sequence, 1), "device": 1e3 * inference_s(on_device, sequence, 3)}
        out["inference_ms_per_keyframe"] = {**{k: round(v, 1) for k, v in ms.items()},
                                            "cpu_over_device": round(ms["cpu"] / ms["device"], 2)}
        if device.type == "cuda":
            out["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
        out["command"] = the_command(data, Path(d) / "m.pt", args.device, args.preset, args.steps)
        if out["command"].get("device_peak_mb"):  # a GPU: the same run within 80 % of what it took there
            cap = max(1, int(0.8 * out["command"]["device_peak_mb"]))
            out["share"] = {"device_memory_mb": cap, **the_command(data, Path(d) / "share.pt", args.device, args.preset,
                                                                   args.steps, "--device-memory-mb", str(cap))}
        out["step"] = the_step(Path(d), args.device, args.preset, args.keyframes)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
