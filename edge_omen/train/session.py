"""One training run end to end, as `edge-omen train` does it: data -> model (fresh or from a checkpoint,
with new classes appended) -> stages -> checkpoint with its provenance.

The run's resume file is OUT.resume.pt (`resume_path`): written every `train.checkpoint_every` steps and
when stopped, read when it exists (the same command continues the run), removed once OUT is written.
Under torchrun every rank runs this; rank 0 alone writes files.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import durable
from ..errors import BadInput
from ..model.anchors import kmeans_motion_anchors
from ..model.checkpoint import CheckpointMeta, load_checkpoint, save_checkpoint
from ..model.config import ModelConfig
from ..model.sparse_drive import SparseDrive
from .data import ClipDataset, LabelSource
from .device_memory import cap_device_memory, device_peak_mb
from .distributed import Dist
from .loop import Log, Stage, TrainConfig, build_model, check_data, fit_memory_budget, train
from .memory import MemoryPlan, peak_rss_mb


@dataclass
class TrainRequest:
    data: list[str | Path]  # directories and/or sequence files
    classes: list[str]  # in model order; with `init`, its classes must come first
    out: Path
    stages: list[Stage]
    train: TrainConfig = field(default_factory=TrainConfig)
    model: ModelConfig = field(default_factory=ModelConfig)  # for a fresh model; `init` brings its own
    init: Path | None = None
    label_source: LabelSource | None = None
    cache_mb: int = 256
    snapshot_dir: Path | None = None  # checkpoints every train.snapshot_every_min (learning curves)
    half: bool = False  # store float16 weights (shipping)
    nms_radius_m: float | None = None  # decode-time NMS stored in the checkpoint's config (None: keep)
    mode_context_points: int | None = None  # the motion head's scene context (None: keep the model's)
    map_context_points: int | None = None  # the motion head's reading of the recorded map (None: keep the model's)
    command: list[str] = field(default_factory=list)  # recorded in the checkpoint
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))  # device.resolve_device


def _load_init(req: TrainRequest) -> tuple[SparseDrive | None, CheckpointMeta | None]:
    """The checkpoint to start from, if any, checked against the requested classes."""
    if req.init is None:
        return None, None
    model, meta, _ = load_checkpoint(req.init)
    old = list(model.classes)
    if req.classes[:len(old)] != old:
        raise BadInput(f"--classes {','.join(req.classes)} must start with the classes of {req.init} ({','.join(old)})",
                       "new classes are appended after the old ones")
    return model, meta


def resume_path(out: Path) -> Path:
    return out.with_name(out.name + ".resume.pt")


def _prepare(req: TrainRequest, log: Log) -> tuple[SparseDrive, ClipDataset, CheckpointMeta | None]:
    """The model to train (new, or --init with any new classes appended) and its data."""
    torch.manual_seed(req.train.seed)  # new heads of appended classes: the same run, the same weights
    model, init_meta = _load_init(req)
    cfg = model.cfg if model is not None else req.model
    dataset = ClipDataset(req.data, req.classes, (cfg.image_height, cfg.image_width), req.train.clip_length,
                          cfg.future_steps, cfg.max_range_m, req.label_source, cache_bytes=req.cache_mb * 1024 ** 2)
    learnt = req.classes if model is None else req.classes[len(model.classes):]  # --init knows its own already
    unlabelled = [c for c in learnt if c not in dataset.annotated]
    if unlabelled and req.label_source is None:  # label sets may bring them; the files' own annotations do not
        raise BadInput(f"no sequence in the data is annotated for {', '.join(unlabelled)}: the model would learn "
                       f"{'it' if len(unlabelled) == 1 else 'them'} from no label at all",
                       "train on sequences labelled for every class in --classes (`edge-omen seq info` shows "
                       "what a sequence is annotated for)")
    if model is None:
        model = build_model(dataset, cfg, req.train.seed)
    else:
        new = req.classes[len(model.classes):]
        if new:  # motion anchors of a new class: k-means over its ground-truth futures
            stats = dataset.statistics()
            anchors = np.stack([kmeans_motion_anchors(stats[c]["futures"], cfg.num_modes, cfg.future_steps)
                                for c in new])
            model.expand_classes(new, motion_anchors=anchors)
        if init_meta and init_meta.sim_version != dataset.sim_version:
            log({"event": "warning", "message": f"{req.init} was trained on sim {init_meta.sim_version}, "
                                                f"the data is sim {dataset.sim_version}"})
    if req.nms_radius_m is not None:  # decode-only: no weight depends on it
        model.cfg = replace(model.cfg, nms_radius_m=req.nms_radius_m)
    model.set_motion_context(mode_points=req.mode_context_points, map_points=req.map_context_points)
    return model.to(req.device), dataset, init_meta


def plan_memory(req: TrainRequest, log: Log, world_size: int = 1) -> MemoryPlan:
    """What the run would do under `req.train.memory_budget_mb` (micro-batch, cache, predicted peak) and
    the floor no budget can go below, measured with the same one-sample probe, without training or
    writing anything; for one rank of `world_size` (a data-parallel rank holds a gradient buffer more).
    Raises ResourceLimit when the budget is below the floor."""
    model, dataset, _ = _prepare(req, log)
    check_data(model, dataset, req.train, list(req.stages))
    return fit_memory_budget(model, dataset, req.train, list(req.stages), world_size)


def run_training(req: TrainRequest, log: Log, progress: bool = True, stop: threading.Event | None = None,
                 dist: Dist | None = None) -> dict[str, Any]:
    """Train and write the checkpoint; returns a summary (also the checkpoint's `train` record).
    Raises Interrupted when `stop` is set (the resume file is written first)."""
    dist = dist or Dist()
    durable.check_target(req.out)
    t0 = time.monotonic()
    model, dataset, init_meta = _prepare(req, log)
    if capped := cap_device_memory(req.device, req.train.device_memory_mb):
        log(capped)
    sim_version = dataset.sim_version
    prep_s = time.monotonic() - t0

    def snapshot(m: SparseDrive, when: dict[str, float], history: list[dict[str, Any]]) -> None:
        assert req.snapshot_dir is not None
        req.snapshot_dir.mkdir(parents=True, exist_ok=True)
        when = {k: round(v, 3) for k, v in when.items()}
        meta = CheckpointMeta([], {}, sim_version, list(req.stages), list(history), {}, when)
        name = f"t{when['minutes']:06.2f}min-stage{int(when['stage'])}-step{int(when['step']):06d}.pt"
        save_checkpoint(req.snapshot_dir / name, m, meta, half=True)
        log({"event": "snapshot", **when})

    history = train(model, dataset, req.train, req.stages, log, snapshot if req.snapshot_dir else None, progress,
                    resume=resume_path(req.out), stop=stop, dist=dist)
    minutes = history[-1]["minutes"] if history else 0.0
    summary = {
        "command": req.command, "classes": list(model.classes), "stages": list(req.stages),
        "data": [str(p) for p in req.data], "sequences": len(dataset.sequences), "clips": len(dataset.clips),
        "sim_version": sim_version, "init": str(req.init) if req.init else None,
        "train_minutes": minutes, "clock": req.train.clock,
        "wall_minutes": history[-1]["wall_minutes"] if history else 0.0,
        "cpu_minutes": history[-1]["cpu_minutes"] if history else 0.0, "prepare_s": round(prep_s, 1), "peak_rss_mb": round(peak_rss_mb(), 1),
        "steps": sum(h["steps"] for h in history), "config": req.train.__dict__, "device": str(req.device),
        **({"device_peak_mb": peak} if (peak := device_peak_mb(req.device)) is not None else {}),
    }
    prev_stages = init_meta.stages if init_meta else []
    prev_history = init_meta.history if init_meta else []
    meta = CheckpointMeta([], {}, sim_version, prev_stages + list(req.stages), prev_history + history, {}, summary)
    if dist.is_main:
        save_checkpoint(req.out, model, meta, half=req.half)
        durable.durable_unlink(resume_path(req.out))
    dist.barrier()
    return summary
