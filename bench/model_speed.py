"""Speed and memory of the forecasting model on this machine. Prints one JSON line.

* inference: ms per six-camera keyframe (batch 1, eval mode, instance bank carried, motion head on),
  median over `--frames` after warm-up;
* training: seconds per optimiser step at the default batch (forward of one keyframe per clip, losses
  with ~20 labels per keyframe, backward, clipping, AdamW step), median over `--steps`; the same for a
  stage-3 step (the motion head alone on the frozen detector) and its ratio to the full step;
* peak RSS (VmHWM) of a process that only trains at the default batch.
Each part runs in its own child process so the peak RSS is the training's alone. Inputs are random
images at the model's input size with the sim's 6-camera rig; timings do not depend on the pixels.
The machine may be shared: `load_avg_1m` is printed beside the numbers.

    .venv/bin/python bench/model_speed.py [--threads 2] [--frames 20] [--steps 20] [--batch 2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _inputs(cfg, batch: int, t: float):  # noqa: ANN001, ANN202
    import numpy as np
    import torch

    from edge_omen.model.inputs import resize_matrix
    from edge_omen.model.sparse_drive import FrameInput
    from edge_omen.sim.rig import preset

    rig = preset("surround")
    l2i = np.stack([resize_matrix(c.width, c.height, (cfg.image_height, cfg.image_width)) @ c.ego_to_image()
                    for c in rig.calibrations()]).astype(np.float32)
    images = torch.randint(0, 256, (batch, len(l2i), 3, cfg.image_height, cfg.image_width), dtype=torch.uint8)
    return FrameInput(images, torch.from_numpy(l2i)[None].repeat(batch, 1, 1, 1),
                      torch.full((batch,), t, dtype=torch.float64), torch.eye(4, dtype=torch.float64)[None].repeat(batch, 1, 1))


def _targets(cfg, n: int, seed: int):  # noqa: ANN001, ANN202
    import numpy as np
    import torch

    from edge_omen.model.box import encode_boxes
    from edge_omen.model.losses import Targets

    rng = np.random.default_rng(seed)
    centres = np.c_[rng.uniform(-45, 45, (n, 2)), np.full(n, 0.8)]
    steps = np.arange(1, cfg.future_steps + 1)[None, :, None] * rng.uniform(-4, 4, (n, 1, 2))
    return Targets(torch.from_numpy(encode_boxes(centres, np.tile([4.6, 1.9, 1.7], (n, 1)), rng.uniform(-3, 3, n),
                                                 rng.uniform(-5, 5, (n, 2)))),
                   torch.zeros(n, dtype=torch.long), torch.ones(n), torch.from_numpy(steps.astype(np.float32)),
                   torch.ones(n, cfg.future_steps, dtype=torch.bool), torch.arange(1, n + 1))


def train_step(model, opt, state, i: int, batch: int):  # noqa: ANN001, ANN201
    """One optimiser step on random images with ~20 labels per keyframe; -> the next bank state."""
    from edge_omen.model import total_loss

    frame = _inputs(model.cfg, batch, 0.5 * i)
    targets = [_targets(model.cfg, 20, 10 * i + r) for r in range(batch)]
    out, state = model(frame, state)
    loss, _ = total_loss(out, targets, with_motion=True)
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    return state


def child_infer(frames: int) -> dict:
    import torch

    from edge_omen.model import ModelConfig, SparseDrive

    cfg = ModelConfig()
    model = SparseDrive(cfg, ["car"]).eval()
    times, state = [], None
    with torch.no_grad():
        for i in range(frames + 3):
            frame = _inputs(cfg, 1, 0.5 * i)
            t = time.perf_counter()
            _, state = model(frame, state)
            if i >= 3:
                times.append(time.perf_counter() - t)
    return {"inference_ms_per_keyframe": round(1000 * statistics.median(times), 1),
            "inference_ms_p90": round(1000 * sorted(times)[int(0.9 * len(times))], 1),
            "parameters": sum(p.numel() for p in model.parameters()),
            "cameras": 6, "image": f"{cfg.image_height}x{cfg.image_width}"}


def child_train(steps: int, batch: int, stage: int = 2) -> dict:
    """Stage 2 (everything) or stage 3 (the motion head alone, the rest frozen as training freezes it)."""
    import torch

    from edge_omen.model import ModelConfig, SparseDrive
    from edge_omen.train.loop import frozen_except, stage_parameters

    torch.manual_seed(0)
    model = SparseDrive(ModelConfig(), ["car"]).train()
    params = stage_parameters(model, stage)  # type: ignore[arg-type]
    opt = torch.optim.AdamW(params, lr=2e-4, weight_decay=1e-3, fused=True)
    with frozen_except(model, params, stage == 3):
        times = _train_steps(model, opt, params, batch, steps)
    key = "train_step" if stage == 2 else "motion_step"
    out = {f"{key}_s": round(statistics.median(times), 3), f"{key}_p90_s": round(sorted(times)[int(0.9 * len(times))], 3)}
    if stage == 2:
        out.update(train_peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1), batch_size=batch)
    return out


def _train_steps(model, opt, params, batch: int, steps: int) -> list[float]:  # noqa: ANN001
    """Seconds of each optimiser step after three of warm-up."""
    import torch

    from edge_omen.model import total_loss

    state, times = None, []
    cfg = model.cfg
    for i in range(steps + 3):
        frame = _inputs(cfg, batch, 0.5 * i)
        targets = [_targets(cfg, 20, 10 * i + b) for b in range(batch)]
        t = time.perf_counter()
        out, state = model(frame, state)
        loss, _ = total_loss(out, targets, with_motion=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        del out, loss
        if i >= 3:
            times.append(time.perf_counter() - t)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--child", choices=("infer", "train", "motion"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        import torch

        torch.set_num_threads(args.threads)
        result = child_infer(args.frames) if args.child == "infer" else \
            child_train(args.steps, args.batch, 3 if args.child == "motion" else 2)
        print(json.dumps(result))
        return
    out = {"bench": "model_speed", "threads": args.threads}
    for part in ("infer", "train", "motion"):
        cmd = [sys.executable, __file__, "--child", part, "--threads", str(args.threads), "--frames", str(args.frames),
               "--steps", str(args.steps), "--batch", str(args.batch)]
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
        out.update(json.loads(res.stdout.strip().splitlines()[-1]))
    out["motion_step_ratio"] = round(out["motion_step_s"] / out["train_step_s"], 3)
    out["load_avg_1m"] = round(os.getloadavg()[0], 2)
    out["note"] = "2 cores may be shared with other work: compare load_avg_1m"
    print(json.dumps(out))


if __name__ == "__main__":
    main()
