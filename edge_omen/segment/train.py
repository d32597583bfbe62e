"""Train the simulated-world segmenter and export it as a YOLO-seg ONNX file.

One visible loop: draw a batch (rare classes' images more often, data.sampling_weights), letterbox and augment it, forward, loss, step; an exponential
moving average of the weights (as Ultralytics keeps) is what gets exported. The learning rate
follows a cosine over the time budget (`minutes`), not over a step count, so a run fits the minutes
it is given. Minutes are compute minutes: the process's CPU time divided by its threads, so on a
shared machine other work stretches the wall time, not the training (a 30-minute run on 2 threads
trains as much as 30 minutes of 2 free cores, however long that takes). The export carries
Ultralytics' metadata (names = the classes trained, in the world's order) plus `sim_version` and
`train_command`, so the vehicle code loads it like any YOLO-seg export and a test can tell when the
world has moved on.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..durable import atomic_write, make_dirs
from ..errors import BadInput, InputMissing, UsageError
from ..sequence.find import find_sequences
from .data import Sample, load_samples, make_batch, sampling_weights
from .export import export_onnx
from .loss import seg_loss
from .net import NetConfig, SegNet, parameter_count
from .yolo import LAYOUTS, Layout

LOG_EVERY_S = 30.0


@dataclass(frozen=True)
class TrainConfig:
    data: tuple[Path, ...]
    out: Path
    names: tuple[str, ...]
    layout: Layout = "v8"
    minutes: float = 30.0
    imgsz: tuple[int, int] = (128, 352)
    width: int = 16
    batch: int = 16
    lr: float = 2e-3
    weight_decay: float = 5e-4
    every: int = 1  # use every n-th keyframe
    seed: int = 0
    threads: int = 2
    ema_decay: float = 0.999
    extra_metadata: dict[str, str] = field(default_factory=dict)
    export_both: bool = False  # also write the other layout beside `out` (both heads are always trained)
    checkpoint_minutes: float = 5.0  # compute minutes between exports of the EMA weights to `out` (0: only at the end)
    init: Path | None = None  # start from these weights (a `.pt` this trainer wrote; any imgsz)

    def check(self) -> None:
        if self.layout not in LAYOUTS:
            raise UsageError(f"--layout {self.layout!r}: choose one of {', '.join(LAYOUTS)}")
        if not 0 < self.minutes <= 24 * 60:
            raise UsageError(f"--minutes must be in (0, 1440], got {self.minutes}")
        if self.imgsz[0] % 32 or self.imgsz[1] % 32:
            raise UsageError(f"--imgsz {self.imgsz} must be multiples of 32")
        if self.batch < 1 or self.every < 1:
            raise UsageError("--batch and --every must be at least 1")


@dataclass
class TrainReport:
    out: str
    layout: str
    steps: int
    images: int
    samples: int
    seconds: float  # wall
    compute_seconds: float  # CPU time / threads: what --minutes budgets
    parameters: int
    final_loss: float
    bytes: int


def train(cfg: TrainConfig, log: Callable[[str], None] = print) -> TrainReport:
    cfg.check()
    make_dirs(cfg.out.parent)  # now, not at the first checkpoint minutes into training
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    files = find_sequences(list(cfg.data))
    samples = load_samples(files, cfg.names, cfg.every)
    log(f"{len(samples)} camera images from {len(files)} sequences")
    model = SegNet(NetConfig(cfg.names, cfg.imgsz, width=cfg.width)).train()
    if cfg.init is not None:
        load_weights(model, cfg.init)
        log(f"starting from {cfg.init}")
    ema = copy.deepcopy(model).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 else decay).append(p)  # no weight decay on biases and BatchNorm
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.999))
    budget = cfg.minutes * 60.0
    start = last_log = time.monotonic()
    cpu0 = time.process_time()
    next_checkpoint = cfg.checkpoint_minutes * 60.0
    step = 0
    loss_avg = float("nan")
    weights = sampling_weights(samples, len(cfg.names))
    while (elapsed := (time.process_time() - cpu0) / cfg.threads) < budget:
        lr = cfg.lr * _schedule(elapsed / budget, step)
        for group in opt.param_groups:
            group["lr"] = lr
        batch_samples: list[Sample] = [samples[j] for j in rng.choice(len(samples), cfg.batch, p=weights)]
        images, targets = make_batch(batch_samples, cfg.imgsz, rng)
        out = model.raw(torch.from_numpy(images))
        loss, parts = seg_loss(out, targets, model.anchors, model.strides)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        _ema_update(ema, model, min(cfg.ema_decay, (1 + step) / (10 + step)))
        del out, loss  # free the graph before the next batch is built
        step += 1
        loss_avg = parts_total(parts) if math.isnan(loss_avg) else 0.98 * loss_avg + 0.02 * parts_total(parts)
        if cfg.checkpoint_minutes and elapsed >= next_checkpoint:
            next_checkpoint += cfg.checkpoint_minutes * 60.0
            atomic_write(cfg.out, export_onnx(ema, cfg.layout, dict(cfg.extra_metadata) | {
                "train_steps": str(step), "train_images": str(step * cfg.batch),
                "train_compute_minutes": f"{elapsed / 60:.1f}", "train_state": "checkpoint"}))
            save_weights(ema, weights_path(cfg.out))
            log(f"checkpoint {cfg.out} at step {step}")
        if time.monotonic() - last_log > LOG_EVERY_S:
            last_log = time.monotonic()
            log(f"{elapsed / 60:5.1f} compute min ({(last_log - start) / 60:.1f} wall)  step {step}  lr {lr:.2e}  "
                f"loss {loss_avg:.3f}  (box {parts.box:.3f} cls {parts.cls_o2m:.3f}/{parts.cls_o2o:.3f} "
                f"mask {parts.mask:.3f}, {parts.positives} positives)")
    seconds = time.monotonic() - start
    compute = (time.process_time() - cpu0) / cfg.threads
    meta = dict(cfg.extra_metadata) | {"train_steps": str(step), "train_images": str(step * cfg.batch),
                                        "train_compute_minutes": f"{compute / 60:.1f}", "train_state": "final"}
    data = export_onnx(ema, cfg.layout, meta)
    atomic_write(cfg.out, data)
    save_weights(ema, weights_path(cfg.out))
    log(f"wrote {cfg.out} ({len(data) / 1e6:.2f} MB, {cfg.layout} layout) after {step} steps, "
        f"{compute / 60:.1f} compute min ({seconds / 60:.1f} wall)")
    if cfg.export_both:
        other: Layout = "end2end" if cfg.layout == "v8" else "v8"
        path = other_layout_path(cfg.out, other)
        atomic_write(path, export_onnx(ema, other, meta))
        log(f"wrote {path} ({other} layout, the same weights)")
    return TrainReport(str(cfg.out), cfg.layout, step, step * cfg.batch, len(samples), round(seconds, 1),
                       round(compute, 1), parameter_count(model), round(loss_avg, 4), len(data))


def weights_path(out: Path) -> Path:
    """M.onnx -> M.pt: the EMA weights, to start another run from (`--init`)."""
    return out.with_suffix(".pt")


def save_weights(model: SegNet, path: Path) -> None:
    """Tensors and plain values only, so loading needs no unpickling of objects (weights_only=True)."""
    import io

    buf = io.BytesIO()
    cfg = model.cfg
    torch.save({"names": list(cfg.names), "width": cfg.width, "imgsz": list(cfg.imgsz),
                "state": {k: v.detach().clone() for k, v in model.state_dict().items()}}, buf)
    atomic_write(path, buf.getvalue())


def load_weights(model: SegNet, path: Path) -> None:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputMissing(path, "weights file (--init)") from None
    except Exception as e:  # noqa: BLE001  (torch raises many kinds for a bad file)
        first = str(e).split(". ")[0].strip()[:200] or type(e).__name__  # torch appends advice, some of it unsafe
        raise BadInput(f"{path} is not a weights file this trainer wrote: {first}",
                       "pass the .pt that `edge-omen segment train` wrote (it holds tensors only)") from None
    if blob.get("names") != list(model.cfg.names) or blob.get("width") != model.cfg.width:
        raise BadInput(f"{path} holds a width-{blob.get('width')} net for classes {blob.get('names')}; this run "
                       f"trains width {model.cfg.width} for {list(model.cfg.names)}")
    model.load_state_dict(blob["state"])


def other_layout_path(out: Path, layout: Layout) -> Path:
    """M.onnx -> M.end2end.onnx (or M.v8.onnx): where --export-both puts the other layout."""
    return out.with_name(f"{out.stem}.{layout}{out.suffix}")


def parts_total(p) -> float:  # noqa: ANN001  (LossParts)
    from .loss import GAIN_BOX, GAIN_CLS, GAIN_MASK

    return GAIN_BOX * p.box + GAIN_CLS * (p.cls_o2m + p.cls_o2o) + GAIN_MASK * p.mask


def _schedule(progress: float, step: int, warmup_steps: int = 200) -> float:
    """Linear warm-up over the first steps, then cosine from 1 to 0.05 over the time budget."""
    warm = min(1.0, (step + 1) / warmup_steps)
    return warm * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))


@torch.no_grad()
def _ema_update(ema: SegNet, model: SegNet, decay: float) -> None:
    for e, m in zip(ema.state_dict().values(), model.state_dict().values()):
        if e.dtype.is_floating_point:
            e.mul_(decay).add_(m.detach(), alpha=1.0 - decay)
        else:
            e.copy_(m)
