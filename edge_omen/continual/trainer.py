"""One training stage of an incremental step, stoppable at any optimiser step and resumable exactly.

Stage 1 (detection and tracking, the motion head frozen) runs on the step's own sequences; stage 2
(everything) on those plus the replay buffer, mixed by `mixing.ReplayMixSampler`. The optimiser step is
the training loop's (edge_omen.train.loop): one step per keyframe, B clips per batch, the bank state of
frame f-1 (detached) feeding frame f and reset at each clip, the model's losses with per-label weights,
AdamW with weight decay, linear warm-up then cosine decay, gradient clipping, and in stage 1 query denoising from annotated labels only (model/denoising.py: never
from pseudo-labels or label sets) and the dense auxiliary head (model/auxiliary.py). What this adds:
any batch plan (a sampler's `batches(epoch)`), a teacher for LwF, and a resume file. Batches go to
the device the model's weights are on (the teacher's must be the same).

Resume file (`save_checkpoint` format, written atomically every `checkpoint_every` steps and when
`stop` is set): weights, optimiser state, position (epoch, batch, frame, step), the bank states of the
clip in progress (student and teacher), the RNG state and the running epoch sums. Loading it and going
on gives the same weights as never stopping: the plan is a pure function of (seed, epoch), the schedule
of the step count, and the images are decoded again the same way (a test checks bit-equality).
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NoReturn

import torch

from ..errors import BadInput, Interrupted
from ..model.checkpoint import CheckpointMeta, load_checkpoint, save_checkpoint
from ..model.instance_bank import BankState
from ..model.losses import LossNorm, Targets
from ..model.sparse_drive import FrameOutput, SparseDrive
from ..train.data import ClipDataset, collate
from ..train.device_memory import out_of_device_memory
from ..train.loop import (MAX_BAD_STEPS, Stage, TrainingDiverged, fit_keyframe, forward_backward, lr_factor,
                          micro_batches, stage_parameters)
from ..train.sampler import ClipId
from ..train.memory import MemoryGuard
from ..train.state import bank_from_dict, bank_to_dict, merge_banks, rng_state, set_rng_state, split_bank
from ..train.threads import ThreadChange, adaptive_threads
from .distill import distill_loss, with_teacher_labels

Plan = Callable[[int], list[list[ClipId]]]  # epoch -> batches of clips


@dataclass(frozen=True)
class StageConfig:
    stage: Stage
    epochs: int
    lr: float  # peak learning rate
    batch_size: int = 2
    micro_batch_size: int = 0  # 0: the whole batch at once
    clip_length: int = 8
    weight_decay: float = 1e-3
    grad_clip: float = 10.0
    warmup_steps: int = 200  # capped at a tenth of the stage
    checkpoint_every: int = 200  # optimiser steps between resume files
    denoising_groups: int = 3  # stage 1 query denoising from annotated labels only (never pseudo-labels); 0: off
    dense_aux: bool = True  # stage 1 dense heatmap + depth supervision of the image features (if the model has it)
    seed: int = 0  # of the denoising noise
    adaptive_threads: bool = False  # follow the cores other processes leave free (train/threads.py); not bit-repeatable
    device_memory_mb: int = 0  # the GPU share torch was capped at (train/device_memory.py), for the message at its end
    device_memory_setting: str = "--device-memory-mb"


@dataclass(frozen=True)
class Teacher:
    """The frozen old model whose detections above theta LwF distils on."""

    model: SparseDrive
    theta: float


def _check_divergence(bad: int, stage: int, step: int) -> None:
    if bad > MAX_BAD_STEPS:
        raise TrainingDiverged(f"{bad} consecutive non-finite losses in stage {stage} at step {step}",
                               "lower the learning rate")


def train_stage(model: SparseDrive, dataset: ClipDataset, cfg: StageConfig, plan: Plan, resume: Path, *,
                teacher: Teacher | None = None, stop: threading.Event | None = None,
                progress: Callable[[float], None] | None = None, guard: MemoryGuard | None = None,
                log: Callable[[dict[str, Any]], None] = lambda record: None) -> list[dict[str, Any]]:
    """Train `model` in place for one stage; returns its per-epoch history. Raises Interrupted when
    `stop` (a threading.Event) is set, after the current optimiser step and a resume file. `guard` (a
    memory budget's, train/memory.py) may shrink the micro-batch or the image cache after any step; `log`
    gets the records of a GPU that runs out (train/device_memory.py)."""
    if list(model.classes) != list(dataset.classes):
        raise BadInput(f"model classes {model.classes} differ from the data's {dataset.classes}")
    stage, length = cfg.stage, cfg.clip_length
    with_motion = stage == 2
    batches = [plan(e) for e in range(cfg.epochs)]
    total = sum(len(b) for b in batches) * length
    if total == 0:
        raise BadInput(f"stage {stage} has nothing to train on (no clip of {length} keyframes)")
    warmup = max(1, min(cfg.warmup_steps, total // 10))
    fingerprint = json.dumps({"stage": stage, "epochs": cfg.epochs, "lr": cfg.lr, "batches": [len(b) for b in batches],
                              "clip_length": length, "sequences": [str(p) for p in dataset.sequences]})
    params = stage_parameters(model, stage)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    dn_groups = cfg.denoising_groups if stage == 1 else 0
    noise = torch.Generator().manual_seed(cfg.seed * 10 + stage)
    micro = cfg.micro_batch_size or cfg.batch_size
    epoch = bi = f0 = step = bad = 0
    history: list[dict[str, Any]] = []
    sums: dict[str, float] = defaultdict(float)
    n_steps = 0
    resumed_states: tuple[BankState | None, BankState | None] | None = None  # the whole batch's, the teacher's
    if resume.exists():
        saved, _, extra = load_checkpoint(resume)
        if extra.get("fingerprint") != fingerprint:
            raise BadInput(f"{resume} was written by another training plan", "remove it or use the original step settings")
        model.load_state_dict(saved.state_dict())
        opt.load_state_dict(extra["optimizer"])
        pos = extra["position"]
        epoch, bi, f0, step, bad, n_steps = (int(pos[k]) for k in ("epoch", "batch", "frame", "step", "bad", "n_steps"))
        history = json.loads(extra["history"])
        sums = defaultdict(float, json.loads(extra["sums"]))
        if isinstance(extra["rng"], dict):
            set_rng_state(extra["rng"])
        else:  # a resume file from before steps ran on GPUs: the CPU generator's state alone
            torch.set_rng_state(extra["rng"])
        noise.set_state(extra["noise_rng"])
        # the whole batch's bank state (an older file holds one per micro-batch: merged in row order)
        resumed_states = (merge_banks([bank_from_dict(d, model.device) for d in extra["bank"]]),
                          bank_from_dict(extra["teacher_bank"], model.device))
    model.train()

    def save(states: list[BankState | None], t_state: BankState | None, e: int, b: int, f: int) -> None:
        """The bank goes in as the whole batch's, so a resume may split it into other micro-batches."""
        pos = {"epoch": e, "batch": b, "frame": f, "step": step, "bad": bad, "n_steps": n_steps}
        extra = {"fingerprint": fingerprint, "optimizer": opt.state_dict(), "position": pos,
                 "bank": [bank_to_dict(merge_banks(states))], "teacher_bank": bank_to_dict(t_state),
                 "history": json.dumps(history), "sums": json.dumps(dict(sums)), "rng": rng_state(),
                 "noise_rng": noise.get_state()}
        save_checkpoint(resume, model, CheckpointMeta([], {}, stages=[stage]), extra=extra)

    with adaptive_threads(cfg.adaptive_threads):
        thread_changes: list[ThreadChange] = []
        while epoch < cfg.epochs:
            while bi < len(batches[epoch]):
                batch = batches[epoch][bi]
                clips = [dataset.load_clip(*c) for c in batch]
                micro_rows = micro_batches(len(batch), micro)
                states: list[BankState | None] = [None] * len(micro_rows)
                t_state: BankState | None = None
                if resumed_states is not None:
                    states, t_state = split_bank(resumed_states[0], micro_rows), resumed_states[1]
                    resumed_states = None
                for f in range(f0, length):
                    lr = cfg.lr * lr_factor(step / total, step, warmup)
                    for group in opt.param_groups:
                        group["lr"] = lr
                    frame, targets = collate(clips, f, model.device)
                    rows = None
                    t_out = None
                    t_prev = t_state
                    if teacher is not None:
                        with torch.no_grad():
                            t_out, t_state = teacher.model(frame, t_state, with_motion=with_motion)
                        targets, rows = with_teacher_labels(targets, t_out, teacher.theta)
                    norm = LossNorm.of(targets, dn_groups)  # the whole batch's: micro-batches add up exactly
                    pairs = float(sum(len(r.teacher_index) for r in rows)) if rows else 0.0

                    def lwf(out: FrameOutput, mrows: list[int], sub: list[Targets]) -> tuple[torch.Tensor, dict[str, float]]:
                        assert t_out is not None and rows is not None
                        return distill_loss(out, t_out, sub, [rows[r] for r in mrows], mrows, with_motion, pairs)

                    noise_at = noise.get_state()

                    def keyframe(rows_: list[list[int]], states_: list[BankState | None]
                                 ) -> tuple[bool, dict[str, float]]:
                        noise.set_state(noise_at)  # a keyframe run again after the GPU ran out draws the same noise
                        return forward_backward(model, frame, targets, rows_, states_, norm, with_motion=with_motion,
                                                dn_groups=dn_groups, dense=cfg.dense_aux and stage == 1, noise=noise,
                                                extra=lwf if t_out is not None else None)

                    def give_up(before: list[BankState | None]) -> NoReturn:
                        save(before, t_prev, epoch, bi, f)
                        raise out_of_device_memory(model.device, cfg.device_memory_mb, cfg.device_memory_setting)

                    (finite, parts), new_rows, states = fit_keyframe(
                        keyframe, micro_rows, states, model.device, log, {"stage": stage, "step": step},
                        lambda: opt.zero_grad(set_to_none=True), give_up)
                    if new_rows is not micro_rows:  # the smaller micro-batch from now on
                        micro_rows, micro = new_rows, len(new_rows[0])
                    if not finite:
                        opt.zero_grad(set_to_none=True)
                        bad += 1
                        _check_divergence(bad, stage, step)
                    else:
                        bad = 0
                        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                        opt.step()
                        opt.zero_grad(set_to_none=True)
                        step += 1
                        n_steps += 1
                        parts["loss"] = sum(v for k, v in parts.items() if k != "loss")
                        for k, v in parts.items():
                            sums[k] += v
                    if progress:
                        progress(min(step / total, 1.0))
                    if guard is not None and (new := guard.check(micro)) != micro:
                        micro, old_rows, micro_rows = new, micro_rows, micro_batches(len(batch), new)
                        states = split_bank(merge_banks(states), micro_rows) if micro_rows != old_rows else states
                    stopping = stop is not None and stop.is_set()
                    if stopping or (step and step % cfg.checkpoint_every == 0 and finite):
                        nxt = (bi, f + 1) if f + 1 < length else (bi + 1, 0)
                        save(states if f + 1 < length else [None] * len(micro_rows),
                             t_state if f + 1 < length else None, epoch, *nxt)
                    if stopping:
                        raise Interrupted(f"stopped in stage {stage} after optimiser step {step} of {total}; "
                                          f"resume state in {resume}", "run the same step again to continue")
                f0 = 0
                bi += 1
                del clips
            history.append({"stage": stage, "epoch": epoch, "steps": n_steps, "lr_peak": cfg.lr, "at_unix": round(time.time()),
                            **{k: round(v / max(n_steps, 1), 5) for k, v in sums.items()},
                            **({"threads": [c.threads for c in thread_changes]} if thread_changes else {})})
            thread_changes = []
            sums, n_steps = defaultdict(float), 0
            epoch += 1
            bi = 0
    model.eval()
    return history
