"""The training loop: stage 1 (detection + tracking), stage 2 (everything), AdamW + warm-up + cosine decay.

One optimiser step per keyframe: a batch is B clips of consecutive keyframes; frame f of every clip goes
through the model with the instance-bank state the clip's frame f-1 left (detached), so the temporal
parts train as SparseDrive's do. The bank starts empty at each clip.

Written for what comes next (training issue): the batch is already split into micro-batches (default:
one) that each keep their own bank state and normalise their losses by the *whole* batch's label
weights, so accumulation gives the full batch's gradient; the schedule is a pure function of (step, total)
or of elapsed time; the sampler is deterministic per (seed, epoch) and shardable by rank.
"""

from __future__ import annotations

import math
import resource
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Callable, Literal

import numpy as np
import torch

from ..errors import BadInput, EdgeOmenError
from ..model.anchors import kmeans_anchors, kmeans_motion_anchors
from ..model.config import ModelConfig
from ..model.denoising import make_denoising
from ..model.instance_bank import BankState
from ..model.losses import LossNorm, Targets, total_loss
from ..model.matching import matched_keys, track_keys
from ..model.sparse_drive import FrameOutput, SparseDrive
from .data import ClipDataset, collate
from .sampler import ClipSampler

Stage = Literal[1, 2]
MIN_LR_RATIO = 1e-3
MAX_BAD_STEPS = 20  # consecutive non-finite losses before giving up


class TrainingDiverged(EdgeOmenError):
    exit_code = 70  # EX_SOFTWARE


@dataclass(frozen=True)
class TrainConfig:
    epochs_stage1: int = 10
    epochs_stage2: int = 2
    batch_size: int = 2
    micro_batch_size: int = 0  # 0: the whole batch at once
    clip_length: int = 8
    lr_stage1: float = 2e-4
    lr_stage2: float = 1e-4
    weight_decay: float = 1e-3
    grad_clip: float = 10.0
    warmup_steps: int = 200
    seed: int = 0
    log_every: int = 10  # steps between JSON step records
    max_minutes: float = 0.0  # 0: run the planned epochs; else stop at this wall time (schedule follows time)
    stage1_time_share: float = 0.75  # of max_minutes, when both stages run
    snapshot_every_min: float = 0.0  # 0: no snapshots
    denoising_groups: int = 3  # stage 1 query denoising (annotated labels only); 0: off
    dense_aux: bool = True  # stage 1 dense heatmap + depth supervision of the image features (if the model has it)
    clock: Literal["wall", "cpu"] = "wall"  # what max_minutes and snapshots count (cpu: CPU seconds / threads)

    def epochs(self, stage: Stage) -> int:
        return self.epochs_stage1 if stage == 1 else self.epochs_stage2

    def lr(self, stage: Stage) -> float:
        return self.lr_stage1 if stage == 1 else self.lr_stage2


def build_model(dataset: ClipDataset, model_cfg: ModelConfig, seed: int = 0) -> SparseDrive:
    """A fresh model whose detection anchors and motion anchors come from k-means over the training labels."""
    stats = dataset.statistics()
    centres = np.concatenate([s["centres"].reshape(-1, 3) for s in stats.values()])
    sizes = np.concatenate([s["sizes"].reshape(-1, 3) for s in stats.values()])
    anchors = kmeans_anchors(centres, sizes, model_cfg.num_anchors, model_cfg.max_range_m, seed)
    motion = np.stack([kmeans_motion_anchors(stats[c]["futures"], model_cfg.num_modes, model_cfg.future_steps, seed)
                       for c in dataset.classes])
    return SparseDrive(model_cfg, dataset.classes, anchors=anchors, motion_anchors=motion)


def stage_parameters(model: SparseDrive, stage: Stage) -> list[torch.nn.Parameter]:
    """Stage 1 trains everything but the motion head; stage 2 trains everything."""
    return [p for name, p in model.named_parameters() if stage == 2 or not name.startswith("motion.")]


def lr_factor(progress: float, step: int, warmup_steps: int) -> float:
    """Linear warm-up over the first steps, then cosine from 1 down to MIN_LR_RATIO at progress 1."""
    warm = min(1.0, (step + 1) / max(warmup_steps, 1))
    cos = MIN_LR_RATIO + (1 - MIN_LR_RATIO) * 0.5 * (1 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
    return warm * cos


def keep_tracks(state: BankState, out: FrameOutput, targets: list[Targets]) -> None:
    """Record in the next frame's state which label track each carried instance was matched to."""
    assert out.matches is not None
    keys = [track_keys(t.track_id, t.from_annotation) for t in targets]
    slot_keys = matched_keys(out.matches, keys, out.score.shape[1])  # (B, N)
    state.gt_track = slot_keys.gather(1, state.source_slot)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


class _Clock:
    """Training time that leaves out pauses (snapshots): wall seconds, or process CPU seconds / threads
    ("cpu": what an idle machine with that many cores would need at least; stable on a shared machine)."""

    def __init__(self, kind: str = "wall") -> None:
        self.kind = kind
        self.threads = max(1, torch.get_num_threads())
        self.start_wall, self.start_cpu = time.monotonic(), time.process_time()
        self.paused_wall = self.paused_cpu = 0.0

    def wall(self) -> float:
        return time.monotonic() - self.start_wall - self.paused_wall

    def cpu(self) -> float:
        return (time.process_time() - self.start_cpu - self.paused_cpu) / self.threads

    def seconds(self) -> float:
        return self.cpu() if self.kind == "cpu" else self.wall()

    def pause(self, fn: Callable[[], None]) -> None:
        w, c = time.monotonic(), time.process_time()
        fn()
        self.paused_wall += time.monotonic() - w
        self.paused_cpu += time.process_time() - c


Log = Callable[[dict[str, Any]], None]
Snapshot = Callable[[SparseDrive, dict[str, float], list[dict[str, Any]]], None]  # (model, {minutes, wall, cpu}, history)


def train(model: SparseDrive, dataset: ClipDataset, cfg: TrainConfig, stages: list[Stage], log: Log,
          snapshot: Snapshot | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Train in place; returns the per-epoch history. Every `log` record is one JSON-able dict."""
    if list(model.classes) != list(dataset.classes):
        raise BadInput(f"model classes {model.classes} differ from the data's {dataset.classes}")
    if dataset.clip_length != cfg.clip_length:
        raise ValueError(f"dataset clips have {dataset.clip_length} keyframes, the config says {cfg.clip_length}")
    if not dataset.clips:
        raise BadInput(f"no clip of {cfg.clip_length} keyframes in the data", "use shorter clips or longer sequences")
    torch.manual_seed(cfg.seed)
    sampler = ClipSampler(dataset.clips, cfg.batch_size, cfg.seed)
    micro = cfg.micro_batch_size or cfg.batch_size
    micro_rows = [list(range(i, min(i + micro, cfg.batch_size))) for i in range(0, cfg.batch_size, micro)]
    plans = {s: [sampler.batches(e) for e in range(cfg.epochs(s))] for s in stages}
    steps_planned = {s: sum(len(b) for b in plans[s]) * cfg.clip_length for s in stages}
    budget_s = {s: 0.0 for s in stages}
    if cfg.max_minutes > 0:
        share = {1: cfg.stage1_time_share, 2: 1 - cfg.stage1_time_share} if len(stages) == 2 else {stages[0]: 1.0}
        budget_s = {s: cfg.max_minutes * 60 * share[s] for s in stages}
    clock = _Clock(cfg.clock)
    history: list[dict[str, Any]] = []
    last_snapshot = 0.0
    bar = _progress(progress, sum(steps_planned.values()))
    log({"event": "start", "stages": stages, "steps_planned": {str(k): v for k, v in steps_planned.items()},
         "clips": len(dataset.clips), "sequences": len(dataset.sequences), "batch_size": cfg.batch_size,
         "micro_batch_size": micro, "parameters": sum(p.numel() for p in model.parameters())})
    with bar:
        for stage in stages:
            with_motion = stage == 2
            params = stage_parameters(model, stage)
            opt = torch.optim.AdamW(params, lr=cfg.lr(stage), weight_decay=cfg.weight_decay, fused=True)  # ~3x faster on CPU
            model.train()
            step, bad, stage_t0, done = 0, 0, clock.seconds(), False
            total = steps_planned[stage]
            for epoch, batches in enumerate(plans[stage]):
                sums: dict[str, float] = defaultdict(float)
                n_steps = 0
                for batch in batches:
                    clips = [dataset.load_clip(*c) for c in batch]
                    states: list[Any] = [None] * len(micro_rows)
                    for f in range(cfg.clip_length):
                        elapsed = clock.seconds() - stage_t0
                        prog = step / total if not budget_s[stage] else max(step / total, elapsed / budget_s[stage])
                        if prog >= 1.0:
                            done = True
                            break
                        lr = cfg.lr(stage) * lr_factor(prog, step, cfg.warmup_steps)
                        for group in opt.param_groups:
                            group["lr"] = lr
                        t_step = time.monotonic()
                        frame, targets = collate(clips, f)
                        dn_groups = cfg.denoising_groups if stage == 1 else 0
                        norm = LossNorm.of(targets, dn_groups)  # the whole batch's: micro-batches add up exactly
                        parts: dict[str, float] = defaultdict(float)
                        finite = True
                        for m, rows in enumerate(micro_rows):
                            sub = [targets[r] for r in rows]
                            dn = make_denoising(sub, dn_groups) if dn_groups else None
                            prev = states[m]
                            out, states[m] = model(frame.select(rows), prev, with_motion=with_motion, denoising=dn,
                                                   dense=cfg.dense_aux and stage == 1)
                            loss, p = total_loss(out, sub, with_motion, norm, dn, None if prev is None else prev.gt_track)
                            keep_tracks(states[m], out, sub)
                            finite = finite and bool(torch.isfinite(loss))
                            if finite:
                                loss.backward()
                            for k, v in p.items():
                                parts[k] += v
                            del out, loss
                        if not finite:
                            opt.zero_grad(set_to_none=True)
                            bad += 1
                            log({"event": "non_finite_loss", "stage": stage, "step": step})
                            if bad > MAX_BAD_STEPS:
                                raise TrainingDiverged(f"{bad} consecutive non-finite losses at stage {stage} step {step}",
                                                       "lower the learning rate")
                            continue
                        bad = 0
                        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
                        opt.step()
                        opt.zero_grad(set_to_none=True)
                        step += 1
                        n_steps += 1
                        parts["loss"] = sum(v for k, v in parts.items() if k != "loss")
                        for k, v in parts.items():
                            sums[k] += v
                        bar.advance(parts["loss"])
                        if step % cfg.log_every == 0:
                            log({"event": "step", "stage": stage, "epoch": epoch, "step": step, "steps": total,
                                 **{k: round(v, 5) for k, v in parts.items()}, "lr": lr, "grad_norm": round(grad_norm, 3),
                                 "step_s": round(time.monotonic() - t_step, 3),
                                 "minutes": round(clock.seconds() / 60, 3), "wall_minutes": round(clock.wall() / 60, 3),
                                 "cpu_minutes": round(clock.cpu() / 60, 3)})
                        if snapshot and cfg.snapshot_every_min and clock.seconds() - last_snapshot >= cfg.snapshot_every_min * 60:
                            last_snapshot = clock.seconds()
                            when = {"minutes": last_snapshot / 60, "wall_minutes": clock.wall() / 60,
                                    "cpu_minutes": clock.cpu() / 60, "step": step, "stage": stage}
                            clock.pause(lambda: snapshot(model, when, history))
                            model.train()
                    del clips
                    if done:
                        break
                record = {"event": "epoch", "stage": stage, "epoch": epoch, "steps": n_steps,
                          "minutes": round(clock.seconds() / 60, 3), "wall_minutes": round(clock.wall() / 60, 3),
                          "cpu_minutes": round(clock.cpu() / 60, 3),
                          **{k: round(v / max(n_steps, 1), 5) for k, v in sums.items()}}
                history.append(record)
                log(record)
                if done:
                    break
    log({"event": "end", "minutes": round(clock.seconds() / 60, 3), "wall_minutes": round(clock.wall() / 60, 3),
         "cpu_minutes": round(clock.cpu() / 60, 3), "peak_rss_mb": round(peak_rss_mb(), 1)})
    model.eval()
    return history


class _progress:
    """A rich progress bar on stderr with ETA (or nothing, for tests and pipes that asked for none)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled = enabled
        self.total = total
        self.loss: float | None = None

    def __enter__(self) -> _progress:
        if self.enabled:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self.bar = Progress(TextColumn("training"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"),
                                TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                console=Console(stderr=True), transient=False)
            self.bar.__enter__()
            self.task = self.bar.add_task("train", total=self.total, loss="-")
        return self

    def advance(self, loss: float) -> None:
        if self.enabled:
            self.loss = loss if self.loss is None else 0.95 * self.loss + 0.05 * loss
            self.bar.update(self.task, advance=1, loss=f"{self.loss:.3f}")

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self.bar.__exit__(*exc)  # type: ignore[arg-type]
