"""The training loop: stage 0 (the image encoder alone, densely supervised), stage 1 (detection + tracking),
stage 2 (everything), stage 3 (the motion head alone on a frozen detector); AdamW + warm-up + cosine decay.

One optimiser step per keyframe: a batch is B clips of consecutive keyframes; frame f of every clip goes
through the model with the instance-bank state the clip's frame f-1 left (detached), so the temporal
parts train as SparseDrive's do. The bank starts empty at each clip.

The batch is split into micro-batches (`forward_backward`, shared with continual/trainer.py) that each
keep their own bank state, normalise their losses by the *whole* batch's label weights and pad denoising
queries to the batch's label count, so accumulation gives the full batch's gradient; a memory budget
(memory.py) chooses and adapts the split, and on a GPU a keyframe that runs out of the device's memory
is trained again at half the micro-batch (device_memory.py, `fit_keyframe`). The schedule is a pure
function of (step, total) or of elapsed time; the sampler is deterministic per (seed, epoch) and sharded
by rank under torchrun (distributed.py); denoising noise is a pure function of (seed, position, global
row). So a run stopped between two keyframes resumes exactly from its resume file, and ranks or
micro-batches do not change the result.
"""

from __future__ import annotations

import copy
import json
import math
import threading
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, NoReturn, TypeVar

import numpy as np
import torch

from ..errors import BadInput, EdgeOmenError, Interrupted
from ..model.anchors import kmeans_anchors, kmeans_motion_anchors
from ..model.checkpoint import CheckpointMeta, load_checkpoint, save_checkpoint
from ..model.config import ModelConfig
from ..model.denoising import make_denoising, usable_labels
from ..model.instance_bank import BankState
from ..model.losses import LossNorm, Targets, dense_terms, total_loss
from ..model.matching import matched_keys, track_keys
from ..model.sparse_drive import FrameInput, FrameOutput, SparseDrive
from .data import ClipDataset, collate
from .device_memory import halve_after_oom, is_device_oom, out_of_device_memory
from .distributed import Dist
from .memory import (FIRST_STEP_MB, MB, PLAN_FRACTION, MemoryGuard, MemoryPlan, measure_sample, peak_rss_mb,
                     plan_memory, too_small)
from .sampler import ClipSampler
from .state import bank_from_dict, bank_to_dict, merge_banks, rng_state, set_rng_state, split_bank
from .threads import adaptive_threads

Stage = Literal[0, 1, 2, 3]
MIN_LR_RATIO = 1e-3
MAX_BAD_STEPS = 20  # consecutive non-finite losses before giving up


class TrainingDiverged(EdgeOmenError):
    exit_code = 70  # EX_SOFTWARE


@dataclass(frozen=True)
class TrainConfig:
    epochs_stage0: int = 1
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
    max_steps: int = 0  # 0: run the planned epochs; else stop after this many optimiser steps of all stages
    stage0_time_share: float = 0.2  # of max_minutes, when stage 0 runs before other stages
    stage1_time_share: float = 0.75  # of what stage 0 leaves of max_minutes, when stages 1 and 2 run
    snapshot_every_min: float = 0.0  # 0: no snapshots
    denoising_groups: int = 3  # stage 1 query denoising (annotated labels only); 0: off
    dense_aux: bool = True  # stage 1 dense heatmap + depth supervision of the image features (if the model has it)
    clock: Literal["wall", "cpu"] = "wall"  # what max_minutes and snapshots count (cpu: CPU seconds / threads)
    checkpoint_every: int = 0  # optimiser steps between resume files (0: only when stopped)
    memory_budget_mb: int = 0  # 0: none; else peak RSS (VmHWM) stays under it (fit_memory_budget)
    device_memory_mb: int = 0  # on a GPU, torch allocates at most this much there (device_memory.py); 0: all of it
    assign_k: int = 1  # predictions matched per label; > 1: one-to-many (matching.one_to_many), evaluate with NMS
    adaptive_threads: bool = False  # follow the cores other processes leave free (threads.py); not bit-repeatable

    def epochs(self, stage: Stage) -> int:
        """Stage 3 runs stage 2's epochs."""
        return (self.epochs_stage0, self.epochs_stage1, self.epochs_stage2, self.epochs_stage2)[stage]

    def lr(self, stage: Stage) -> float:
        """Stage 0 trains at stage 1's peak learning rate, stage 3 at stage 2's."""
        return self.lr_stage2 if stage >= 2 else self.lr_stage1

    def time_shares(self, stages: list[Stage]) -> dict[Stage, float]:
        """The share of max_minutes (or max_steps) each of `stages` gets."""
        share: dict[Stage, float] = {}
        rest = 1.0
        if 0 in stages and len(stages) > 1:
            share[0] = self.stage0_time_share
            rest -= self.stage0_time_share
        later = [s for s in stages if s != 0]
        if len(later) == 2:
            share[1], share[2] = rest * self.stage1_time_share, rest * (1 - self.stage1_time_share)
        elif later:
            share[later[0]] = rest
        else:
            share[0] = 1.0
        return share

    def stage_seconds(self, stages: list[Stage], index: int, used_s: float) -> float:
        """The time budget of stages[index] when the earlier stages used `used_s` seconds: what is left of
        max_minutes, divided among this and the later stages by their shares, so a stage that ends early
        (stage 0 at its epoch cap) hands its unused time on instead of losing it; 0 when nothing is left
        (the stage ends at once) or there is no max_minutes (the epochs decide)."""
        if self.max_minutes <= 0:
            return 0.0
        share = self.time_shares(stages)
        left = max(self.max_minutes * 60 - used_s, 0.0)
        return left * share[stages[index]] / sum(share[s] for s in stages[index:])

    def stage_steps(self, stages: list[Stage], planned: dict[Stage, int]) -> dict[Stage, int]:
        """Each stage's optimiser steps: the epochs' `planned` steps, capped under max_steps by what is left,
        split among this and the later stages by their shares (a stage whose epochs plan fewer hands the
        rest on). A step budget, unlike a time budget, gives the same steps and schedule on any machine."""
        if self.max_steps <= 0:
            return dict(planned)
        share, left, out = self.time_shares(stages), self.max_steps, {}
        for i, s in enumerate(stages):
            out[s] = min(planned[s], round(left * share[s] / sum(share[t] for t in stages[i:])))
            left -= out[s]
        return out


def build_model(dataset: ClipDataset, model_cfg: ModelConfig, seed: int = 0) -> SparseDrive:
    """A fresh model whose detection anchors and motion anchors come from k-means over the training labels,
    its weights initialised from `seed` (torch seeds each process differently: the same run, another model)."""
    stats = dataset.statistics()
    centres = np.concatenate([s["centres"].reshape(-1, 3) for s in stats.values()])
    sizes = np.concatenate([s["sizes"].reshape(-1, 3) for s in stats.values()])
    anchors = kmeans_anchors(centres, sizes, model_cfg.num_anchors, model_cfg.max_range_m, seed)
    motion = np.stack([kmeans_motion_anchors(stats[c]["futures"], model_cfg.num_modes, model_cfg.future_steps, seed)
                       for c in dataset.classes])
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return SparseDrive(model_cfg, dataset.classes, anchors=anchors, motion_anchors=motion)


def stage_parameters(model: SparseDrive, stage: Stage) -> list[torch.nn.Parameter]:
    """Stage 0 trains the image encoder and the dense head; stage 1 everything but the motion head; stage 2
    everything; stage 3 the motion head alone."""
    if stage == 0:
        return [p for name, p in model.named_parameters() if name.startswith(("encoder.", "dense."))]
    if stage == 3:
        return [p for name, p in model.named_parameters() if name.startswith("motion.")]
    return [p for name, p in model.named_parameters() if stage == 2 or not name.startswith("motion.")]


@contextmanager
def frozen_except(model: SparseDrive, params: list[torch.nn.Parameter], freeze: bool) -> Iterator[None]:
    """With `freeze`, every parameter but `params` stops requiring gradients for the block, so autograd
    keeps no activations of the frozen parts and the backward pass runs through `params`' modules only."""
    keep = {id(p) for p in params}
    frozen = [p for p in model.parameters() if freeze and id(p) not in keep and p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in frozen:
            p.requires_grad_(True)


def check_stages(model: SparseDrive, cfg: TrainConfig, stages: list[Stage]) -> None:
    if 0 in stages and (model.dense is None or not cfg.dense_aux):
        raise BadInput("stage 0 trains the image encoder through the dense auxiliary head, which this model or "
                       "run does not have (dense_aux is off)", "train stages 1 and 2 only")
    if 3 in stages and len(stages) > 1:
        raise BadInput("stage 3 trains the motion head of a detector that is already trained, so it runs alone",
                       "train stages 1 and 2 first, then stage 3 with --init on their checkpoint")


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


class _Clock:
    """Training time that leaves out pauses (snapshots): wall seconds, or process CPU seconds / threads
    ("cpu": what an idle machine with that many cores would need at least; stable on a shared machine)."""

    def __init__(self, kind: str = "wall", wall_s: float = 0.0, cpu_s: float = 0.0) -> None:
        """`wall_s`, `cpu_s`: what an earlier run of the same training already counted (resume)."""
        self.kind = kind
        self.threads = max(1, torch.get_num_threads())
        self.start_wall, self.start_cpu = time.monotonic() - wall_s, time.process_time()
        self.cpu_before = cpu_s  # counted at earlier thread counts
        self.paused_wall = self.paused_cpu = 0.0

    def wall(self) -> float:
        return time.monotonic() - self.start_wall - self.paused_wall

    def cpu(self) -> float:
        return self.cpu_before + (time.process_time() - self.start_cpu - self.paused_cpu) / self.threads

    def set_threads(self, threads: int) -> None:
        """The CPU time so far counts at the old thread count, from now on at `threads`."""
        self.cpu_before, self.start_cpu, self.paused_cpu = self.cpu(), time.process_time(), 0.0
        self.threads = max(1, threads)

    def seconds(self) -> float:
        return self.cpu() if self.kind == "cpu" else self.wall()

    def pause(self, fn: Callable[[], None]) -> None:
        w, c = time.monotonic(), time.process_time()
        fn()
        self.paused_wall += time.monotonic() - w
        self.paused_cpu += time.process_time() - c


Log = Callable[[dict[str, Any]], None]
Snapshot = Callable[[SparseDrive, dict[str, float], list[dict[str, Any]]], None]  # (model, {minutes, wall, cpu}, history)
Extra = Callable[[FrameOutput, list[int], list[Targets]], tuple[torch.Tensor, dict[str, float]]]
Noise = torch.Generator | list[torch.Generator] | None  # one for the batch, or one per batch row


def micro_batches(batch: int, micro: int) -> list[list[int]]:
    """Rows of each micro-batch of a batch (micro 0: the whole batch)."""
    micro = micro or batch
    return [list(range(i, min(i + micro, batch))) for i in range(0, batch, micro)]


def forward_backward(model: SparseDrive, frame: FrameInput, targets: list[Targets], micro_rows: list[list[int]],
                     states: list[BankState | None], norm: LossNorm, *, with_motion: bool, dn_groups: int,
                     dense: bool, noise: Noise = None, dn_pad: int | None = None,
                     extra: Extra | None = None, assign_k: int = 1) -> tuple[bool, dict[str, float]]:
    """One keyframe of a batch, forward and backward micro-batch by micro-batch into the parameters' .grad.

    Each micro-batch carries its own bank state (`states[m]`, replaced in place) and every loss is
    normalised by `norm`, the whole (global) batch's, and denoising queries are padded to the batch's
    label count (`dn_pad`, default this batch's), so the gradients add up to the batch's whatever the split.
    `extra(out, rows, targets)` adds a loss term per micro-batch (LwF). -> (all finite, summed loss parts).
    """
    if dn_pad is None:
        dn_pad = max((len(usable_labels(t)) for t in targets), default=0) if dn_groups else 0
    parts: dict[str, float] = defaultdict(float)
    finite = True
    for m, rows in enumerate(micro_rows):
        sub = [targets[r] for r in rows]
        gen = [noise[r] for r in rows] if isinstance(noise, list) else noise
        dn = make_denoising(sub, dn_groups, generator=gen, pad_to=dn_pad) if dn_groups else None
        prev = states[m]
        out, states[m] = model(frame.select(rows), prev, with_motion=with_motion, denoising=dn, dense=dense)
        loss, p = total_loss(out, sub, with_motion, norm, dn, None if prev is None else prev.gt_track, assign_k)
        keep_tracks(states[m], out, sub)  # type: ignore[arg-type]
        if extra is not None:
            d, dp = extra(out, rows, sub)
            loss = loss + d
            p.update(dp)
        if not torch.isfinite(loss):  # the whole optimiser step is skipped by the caller
            finite = False
        elif loss.requires_grad:  # stage 3 on a keyframe whose labels no query matched: nothing to learn
            loss.backward()
        for k, v in p.items():
            parts[k] += v
        del out, loss
    return finite, parts


T = TypeVar("T")


def fit_keyframe(run: Callable[[list[list[int]], list[BankState | None]], T], rows: list[list[int]],
                 states: list[BankState | None], device: torch.device, log: Log, where: dict[str, Any],
                 zero_grad: Callable[[], None], give_up: Callable[[list[BankState | None]], NoReturn]
                 ) -> tuple[T, list[list[int]], list[BankState | None]]:
    """`run(rows, states)`: one keyframe's forward and backward (forward_backward, which replaces `states`'
    items). When the GPU runs out of memory in it, its partial gradients are dropped and the keyframe runs
    again from the same bank states at half the micro-batch; at micro-batch 1 `give_up(states before)`
    (which saves a resume state and raises). -> (what run returned, the rows and states it ran with)."""
    n = sum(len(r) for r in rows)
    while True:
        before = list(states)
        try:
            return run(rows, states), rows, states
        except torch.OutOfMemoryError as e:
            if not is_device_oom(e, device):
                raise
        zero_grad()  # outside the except: its traceback no longer holds the keyframe's activations
        if len(rows[0]) == 1:
            give_up(before)
        rows = micro_batches(n, halve_after_oom(device, len(rows[0]), log, where))
        states = split_bank(merge_banks(before), rows)


def dense_backward(model: SparseDrive, frame: FrameInput, targets: list[Targets], micro_rows: list[list[int]],
                   norm: LossNorm) -> tuple[bool, dict[str, float]]:
    """Stage 0, one keyframe of a batch: the image encoder and the dense head alone on the labels (no queries,
    no bank). Per step the dense loss falls about as in stage 1, at a fifth of the step's cost (docs/model.md)."""
    assert model.dense is not None
    parts: dict[str, float] = defaultdict(float)
    finite = True
    for rows in micro_rows:
        sub = frame.select(rows)
        terms = dense_terms(model.dense(model.encoder(sub.images)), [targets[r] for r in rows], sub.lidar2img.float(),
                            model.image_hw, norm)
        loss = sum(terms.values())
        if torch.isfinite(loss):
            loss.backward()
        else:
            finite = False
        for k, v in terms.items():
            parts[k] += float(v.detach())
    return finite, parts


def row_noise(seed: int, where: tuple[int, ...], first_row: int, rows: int) -> list[torch.Generator]:
    """Denoising noise per global batch row, a pure function of (seed, position, row): the same whatever
    micro-batch or rank the row is in, and after a resume."""
    return [torch.Generator().manual_seed(int(np.random.SeedSequence([seed, *where, first_row + r]).generate_state(1)[0]))
            for r in range(rows)]


@dataclass
class _Position:
    """Where a run is (the next keyframe to train) and what it has accumulated: a resume file's content."""

    stage_index: int = 0
    epoch: int = 0
    batch: int = 0
    frame: int = 0
    step: int = 0  # optimiser steps of this stage
    bad: int = 0  # consecutive non-finite steps
    n_steps: int = 0  # of this epoch
    sums: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    history: list[dict[str, Any]] = field(default_factory=list)
    stage_seconds: float = 0.0  # training time of this stage so far
    wall_s: float = 0.0  # the clock's readings so far (--max-minutes and snapshots count across runs)
    cpu_s: float = 0.0
    last_snapshot: float = 0.0

    def to_json(self) -> str:
        return json.dumps({**self.__dict__, "sums": dict(self.sums)})

    @classmethod
    def from_json(cls, text: str) -> _Position:
        d = json.loads(text)
        return cls(**{**d, "sums": defaultdict(float, d["sums"])})


def _fingerprint(cfg: TrainConfig, stages: list[Stage], dataset: ClipDataset, world_size: int,
                 steps_planned: dict[Stage, int]) -> str:
    """What the run's result depends on; a resume file written under anything else is refused."""
    keep = {k: v for k, v in cfg.__dict__.items()
            if k not in ("micro_batch_size", "log_every", "snapshot_every_min", "checkpoint_every", "memory_budget_mb",
                         "device_memory_mb", "adaptive_threads")}
    return json.dumps({"config": keep, "stages": list(stages), "world_size": world_size, "classes": dataset.classes,
                       "sequences": [str(p) for p in dataset.sequences], "steps": {str(k): v for k, v in steps_planned.items()}},
                      sort_keys=True)


def check_data(model: SparseDrive, dataset: ClipDataset, cfg: TrainConfig, stages: list[Stage]) -> None:
    """What training `model` on `dataset` needs of both, checked before any work."""
    if list(model.classes) != list(dataset.classes):
        raise BadInput(f"model classes {model.classes} differ from the data's {dataset.classes}")
    if dataset.clip_length != cfg.clip_length:
        raise ValueError(f"dataset clips have {dataset.clip_length} keyframes, the config says {cfg.clip_length}")
    if not dataset.clips:
        raise BadInput(f"no clip of {cfg.clip_length} keyframes in the data", "use shorter clips or longer sequences")
    check_stages(model, cfg, stages)


def fit_memory_budget(model: SparseDrive, dataset: ClipDataset, cfg: TrainConfig, stages: list[Stage],
                      world_size: int = 1, warm: bool = False) -> MemoryPlan:
    """Measure the floor with a one-sample probe and plan micro-batch and cache (memory.py); raises
    ResourceLimit, before any training, when micro-batch 1 with a one-clip cache does not fit. `warm`: this
    process has trained before (a step's second stage), so torch's first-step allocations are in its RSS."""
    budget = float(cfg.memory_budget_mb)
    n_cams = len(dataset.cameras or ())
    h, w = dataset.image_hw
    clip_mb = cfg.clip_length * n_cams * (3 * h * w + 16 * 4) / MB
    params = sum(p.numel() for p in model.parameters())
    state_mb = params * 4 * (3 if world_size > 1 else 2) / MB  # AdamW moments (+ the all-reduce buffer)
    now, first = peak_rss_mb(), 0 if warm else FIRST_STEP_MB
    if now + first + 2 * clip_mb + state_mb > budget * PLAN_FRACTION:  # refuse before the probe can pass it
        parts = f"{now:.0f} MB used before training" + (f" + at least {first} MB for torch's first step" if first else "")
        raise too_small(budget, now + first + 2 * clip_mb + state_mb, parts + ", without a sample's activations")
    requested = dataset.cache_bytes / MB
    dataset.set_cache_bytes(cache_bytes_for(clip_mb))  # the probe reads one clip, not a cache full
    clip = dataset.load_clip(*dataset.clips[0])
    with_motion, dense = max(stages) >= 2, cfg.dense_aux and (0 in stages or 1 in stages)  # the full model: an upper bound
    dn_groups = cfg.denoising_groups if 1 in stages else 0
    probe_model = copy.deepcopy(model)  # the probe trains a copy: the model, its RNG and buffers stay as they are
    device = model.device
    probe_model.train()
    opt = torch.optim.AdamW(stage_parameters(probe_model, max(stages)), lr=0.0, fused=True)

    def warm_up() -> None:
        with torch.no_grad():
            frame, _ = collate([clip], 0, device)
            probe_model(frame, None, with_motion=with_motion, dense=dense)

    def one_sample() -> None:  # as training does it: forward, backward, clipping and AdamW step
        states: list[BankState | None] = [None]
        for f in range(min(2, cfg.clip_length)):
            frame, targets = collate([clip], f, device)
            forward_backward(probe_model, frame, targets, [[0]], states, LossNorm.of(targets, dn_groups),
                             with_motion=with_motion, dn_groups=dn_groups, dense=dense,
                             noise=row_noise(cfg.seed, (0, f), 0, 1))  # stage 0: no training step's noise
            torch.nn.utils.clip_grad_norm_(probe_model.parameters(), cfg.grad_clip)
            opt.step()
            opt.zero_grad(set_to_none=True)

    with torch.random.fork_rng():
        probe, per_sample = measure_sample(warm_up, one_sample)
    plan = plan_memory(budget, cfg.batch_size, requested, probe, per_sample, clip_mb, state_mb)
    dataset.set_cache_bytes(cache_bytes_for(plan.cache_mb))
    return plan


def cache_bytes_for(mb: float) -> int:
    return math.ceil(mb * MB) + 4096  # never a byte short of the clip it must hold


def train(model: SparseDrive, dataset: ClipDataset, cfg: TrainConfig, stages: list[Stage], log: Log,
          snapshot: Snapshot | None = None, progress: bool = True, *, resume: Path | None = None,
          stop: threading.Event | None = None, dist: Dist | None = None) -> list[dict[str, Any]]:
    """Train in place; returns the per-epoch history. Every `log` record is one JSON-able dict.

    `resume`: a resume file; when it exists the run continues exactly where it stopped (weights, optimiser,
    schedule position, RNG states, data position down to the keyframe and the bank states in flight, the
    clock); it is written every `cfg.checkpoint_every` optimiser steps and when `stop` is set, after which
    Interrupted is raised. `dist`: this process's rank under torchrun (distributed.py); rank 0 alone logs,
    shows progress and writes the resume file. `cfg.memory_budget_mb`: see fit_memory_budget and memory.py.
    """
    check_data(model, dataset, cfg, stages)
    device = model.device  # the caller placed the model (device.py); batches follow it
    dist = dist or Dist()
    if not dist.is_main:
        log, progress = (lambda record: None), False
    torch.manual_seed(cfg.seed)
    dist.broadcast_module(model)
    sampler = ClipSampler(dataset.clips, cfg.batch_size, cfg.seed, dist.rank, dist.world_size)
    plans = {s: [sampler.batches(e) for e in range(cfg.epochs(s))] for s in stages}
    steps_planned = cfg.stage_steps(stages, {s: sum(len(b) for b in plans[s]) * cfg.clip_length for s in stages})
    micro = cfg.micro_batch_size or cfg.batch_size
    guard = None
    if cfg.memory_budget_mb:
        mem = fit_memory_budget(model, dataset, cfg, stages, dist.world_size)
        micro = min(micro, mem.micro_batch_size)
        guard = MemoryGuard(mem, lambda mb: dataset.set_cache_bytes(cache_bytes_for(mb)), log)
        log({"event": "memory_plan", **mem.to_json()})
    fingerprint = _fingerprint(cfg, stages, dataset, dist.world_size, steps_planned)
    pos, saved_opt, saved_bank = _Position(), None, None
    if resume is not None and resume.exists():
        pos, saved_opt, saved_bank = _load_resume(resume, fingerprint, model, dist.rank)
        log({"event": "resume", "from": str(resume), "stage": stages[pos.stage_index], "epoch": pos.epoch,
             "batch": pos.batch, "frame": pos.frame, "step": pos.step})
    clock = _Clock(cfg.clock, pos.wall_s, pos.cpu_s)
    bar = _progress(progress, sum(steps_planned.values()),
                    sum(steps_planned[s] for s in stages[:pos.stage_index]) + pos.step)
    log({"event": "start", "stages": stages, "steps_planned": {str(k): v for k, v in steps_planned.items()},
         "clips": len(dataset.clips), "sequences": len(dataset.sequences), "batch_size": cfg.batch_size,
         "micro_batch_size": micro, "world_size": dist.world_size, "parameters": sum(p.numel() for p in model.parameters())})

    def save(states: list[BankState | None], at: tuple[int, int, int], opt: torch.optim.Optimizer, stage_t0: float) -> None:
        """The resume file (rank 0 writes it; every rank's bank states and RNG go in)."""
        e, b, f = at
        snap = _Position(**{**pos.__dict__, "epoch": e, "batch": b, "frame": f,
                            "stage_seconds": clock.seconds() - stage_t0, "wall_s": clock.wall(), "cpu_s": clock.cpu()})
        ranks = dist.gather({"bank": bank_to_dict(merge_banks(states) if f else None), "rng": rng_state()})
        if dist.is_main and resume is not None:
            extra = {"fingerprint": fingerprint, "position": snap.to_json(), "optimizer": opt.state_dict(), "ranks": ranks}
            save_checkpoint(resume, model, CheckpointMeta([], {}, stages=list(stages)), extra=extra)
        dist.barrier()

    with bar, adaptive_threads(cfg.adaptive_threads) as tuner, \
            frozen_except(model, stage_parameters(model, 3), 3 in stages):  # stage 3 runs alone (check_stages)
        for si in range(pos.stage_index, len(stages)):
            stage = stages[si]
            pos.stage_index = si
            with_motion = stage >= 2
            dn_groups = cfg.denoising_groups if stage == 1 else 0
            params = stage_parameters(model, stage)
            opt = torch.optim.AdamW(params, lr=cfg.lr(stage), weight_decay=cfg.weight_decay, fused=True)  # ~3x faster on CPU
            if saved_opt is not None:
                opt.load_state_dict(saved_opt)
                saved_opt = None
            model.train()
            stage_t0 = clock.seconds() - pos.stage_seconds
            used_s = float(dist.max_(torch.tensor([stage_t0], dtype=torch.float64))[0])  # one budget on every rank
            budget_s = cfg.stage_seconds(stages, si, used_s)
            log({"event": "stage", "stage": stage, "budget_minutes": round(budget_s / 60, 3),
                 "steps_planned": steps_planned[stage]})
            total, done = steps_planned[stage], False
            for epoch in range(pos.epoch, len(plans[stage])):
                batches = plans[stage][epoch]
                for bi in range(pos.batch, len(batches)):
                    clips = [dataset.load_clip(*c) for c in batches[bi]]
                    rows = micro_batches(len(clips), micro)
                    states = split_bank(saved_bank, rows)
                    saved_bank = None
                    for f in range(pos.frame, cfg.clip_length):
                        prog = pos.step / total if total else 1.0
                        if cfg.max_minutes > 0:  # every rank follows the slowest clock; no time left: done
                            elapsed = float(dist.max_(torch.tensor([clock.seconds() - stage_t0], dtype=torch.float64))[0])
                            prog = max(prog, elapsed / budget_s) if budget_s > 0 else 1.0
                        if prog >= 1.0:
                            done = True
                            break
                        lr = cfg.lr(stage) * lr_factor(prog, pos.step, cfg.warmup_steps)
                        for group in opt.param_groups:
                            group["lr"] = lr
                        t_step = time.monotonic()
                        frame, targets = collate(clips, f, device)
                        norm, dn_pad = _global_norm(targets, dn_groups, dist)
                        noise = row_noise(cfg.seed, (stage, epoch, bi, f), dist.rank * cfg.batch_size, len(targets)) \
                            if dn_groups else None

                        def keyframe(rows: list[list[int]], states: list[BankState | None]
                                     ) -> tuple[bool, dict[str, float]]:
                            if stage == 0:
                                return dense_backward(model, frame, targets, rows, norm)
                            return forward_backward(model, frame, targets, rows, states, norm, with_motion=with_motion,
                                                    dn_groups=dn_groups, dense=cfg.dense_aux and stage == 1,
                                                    noise=noise, dn_pad=dn_pad, assign_k=cfg.assign_k)

                        def give_up(before: list[BankState | None]) -> NoReturn:
                            if dist.world_size == 1:  # a resume file needs every rank (a gather): alone only
                                save(before, (epoch, bi, f), opt, stage_t0)
                            raise out_of_device_memory(device, cfg.device_memory_mb)

                        (finite, parts), new_rows, states = fit_keyframe(
                            keyframe, rows, states, device, log, {"stage": stage, "step": pos.step},
                            lambda: opt.zero_grad(set_to_none=True), give_up)
                        if new_rows is not rows:  # the GPU ran out: the smaller micro-batch from now on
                            rows, micro = new_rows, len(new_rows[0])
                        nonfinite, stops = dist.sync_gradients(params, [float(not finite),
                                                                        float(stop is not None and stop.is_set())])
                        if nonfinite:
                            opt.zero_grad(set_to_none=True)
                            pos.bad += 1
                            log({"event": "non_finite_loss", "stage": stage, "step": pos.step})
                            if pos.bad > MAX_BAD_STEPS:
                                raise TrainingDiverged(f"{pos.bad} consecutive non-finite losses at stage {stage} step "
                                                       f"{pos.step}", "lower the learning rate")
                        else:
                            pos.bad = 0
                            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
                            opt.step()
                            opt.zero_grad(set_to_none=True)
                            pos.step += 1
                            pos.n_steps += 1
                            parts["loss"] = sum(v for k, v in parts.items() if k != "loss")
                            for k, v in parts.items():
                                pos.sums[k] += v
                            bar.advance(parts["loss"])
                            if pos.step % cfg.log_every == 0:
                                log({"event": "step", "stage": stage, "epoch": epoch, "step": pos.step, "steps": total,
                                     **{k: round(v, 5) for k, v in parts.items()}, "lr": lr,
                                     "grad_norm": round(grad_norm, 3), "step_s": round(time.monotonic() - t_step, 3),
                                     "micro_batch_size": len(rows[0]), "minutes": round(clock.seconds() / 60, 3),
                                     "wall_minutes": round(clock.wall() / 60, 3), "cpu_minutes": round(clock.cpu() / 60, 3)})
                        if tuner is not None and (change := tuner.poll()) is not None:
                            clock.set_threads(change.threads)
                            log({"event": "threads", "threads": change.threads, "others_cores": change.others_cores,
                                 "step": pos.step, "stage": stage})
                        if guard is not None:
                            new = guard.check(micro)
                            if new != micro:
                                micro = new
                                old_rows, rows = rows, micro_batches(len(clips), micro)
                                states = split_bank(merge_banks(states), rows) if old_rows != rows else states
                        stopping = bool(stops)
                        if stopping or (cfg.checkpoint_every and not nonfinite and pos.step % cfg.checkpoint_every == 0):
                            save(states, (epoch, bi, f + 1) if f + 1 < cfg.clip_length else (epoch, bi + 1, 0), opt, stage_t0)
                        if stopping:
                            raise Interrupted(f"stopped after optimiser step {pos.step} of {total} in stage {stage}"
                                              + (f"; resume state in {resume}" if resume else ""),
                                              "run the same command again to continue")
                        if snapshot and dist.is_main and cfg.snapshot_every_min and \
                                clock.seconds() - pos.last_snapshot >= cfg.snapshot_every_min * 60:
                            pos.last_snapshot = clock.seconds()
                            when = {"minutes": pos.last_snapshot / 60, "wall_minutes": clock.wall() / 60,
                                    "cpu_minutes": clock.cpu() / 60, "step": pos.step, "stage": stage}
                            clock.pause(lambda: snapshot(model, when, pos.history))
                            model.train()
                    pos.frame = 0
                    del clips
                    if done:
                        break
                pos.batch = 0
                record = {"event": "epoch", "stage": stage, "epoch": epoch, "steps": pos.n_steps,
                          "minutes": round(clock.seconds() / 60, 3), "wall_minutes": round(clock.wall() / 60, 3),
                          "cpu_minutes": round(clock.cpu() / 60, 3),
                          **{k: round(v / max(pos.n_steps, 1), 5) for k, v in pos.sums.items()}}
                pos.history.append(record)
                log(record)
                pos.sums, pos.n_steps = defaultdict(float), 0
                if done:
                    break
            pos.epoch, pos.step, pos.bad, pos.stage_seconds = 0, 0, 0, 0.0
    log({"event": "end", "minutes": round(clock.seconds() / 60, 3), "wall_minutes": round(clock.wall() / 60, 3),
         "cpu_minutes": round(clock.cpu() / 60, 3), "peak_rss_mb": round(peak_rss_mb(), 1)})
    model.eval()
    return pos.history


def _global_norm(targets: list[Targets], dn_groups: int, dist: Dist) -> tuple[LossNorm, int]:
    """The global batch's loss normalisers (summed over ranks) and denoising label count (max over ranks)."""
    norm = LossNorm.of(targets, dn_groups)
    pad = max((len(usable_labels(t)) for t in targets), default=0) if dn_groups else 0
    if not dist.enabled:
        return norm, pad
    sums = dist.sum_(torch.tensor([norm.detection, norm.motion_steps, norm.motion_agents, norm.denoising],
                                  dtype=torch.float64)).tolist()
    return LossNorm(*sums), int(dist.max_(torch.tensor([pad]))[0])


def _load_resume(path: Path, fingerprint: str, model: SparseDrive, rank: int
                 ) -> tuple[_Position, dict[str, Any], BankState | None]:
    saved, _, extra = load_checkpoint(path)
    if extra.get("fingerprint") != fingerprint:
        raise BadInput(f"{path} was written by another training run (data, stages, epochs, batch or seed differ)",
                       "remove it to start over, or use the original settings to continue")
    model.load_state_dict(saved.state_dict())
    mine = extra["ranks"][rank]
    set_rng_state(mine["rng"])
    return (_Position.from_json(extra["position"]), extra["optimizer"],
            bank_from_dict(mine["bank"], model.device))


class _progress:
    """A rich progress bar on stderr with ETA (or nothing, for tests and pipes that asked for none)."""

    def __init__(self, enabled: bool, total: int, completed: int = 0) -> None:
        self.enabled = enabled
        self.total = total
        self.completed = completed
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
            self.task = self.bar.add_task("train", total=self.total, completed=self.completed, loss="-")
        return self

    def advance(self, loss: float) -> None:
        if self.enabled:
            self.loss = loss if self.loss is None else 0.95 * self.loss + 0.05 * loss
            self.bar.update(self.task, advance=1, loss=f"{self.loss:.3f}")

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self.bar.__exit__(*exc)  # type: ignore[arg-type]
