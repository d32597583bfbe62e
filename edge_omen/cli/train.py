"""`edge-omen train`: train the forecasting model on sequences (stage 0 the image encoder alone, stage 1
detection/tracking, stage 2 all, stage 3 the motion head alone on a trained detector).

Stoppable and resumable: SIGINT / SIGTERM stop after the current optimiser step, write OUT.resume.pt and
exit 75; running the same command again continues exactly where it stopped (OUT.resume.pt is removed
once OUT is written). `--memory-budget-mb` keeps the peak RSS under a budget (exit 79 if it cannot);
`--plan-memory` only measures what it would choose, to size a budget (e.g. the trainer unit's MemoryMax). Under
`torchrun --nproc_per_node=N -m edge_omen train ...` it trains data-parallel; rank 0 writes and prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .. import durable
from ..errors import BadInput, UsageError
from ..model.config import PRESETS, ModelConfig, preset
from ..train.distributed import Dist
from ..train.loop import TrainConfig
from ..train.session import TrainRequest, run_training
from .arguments import add_device_flag, class_list, count, fraction, number
from .output import add_json_flag, emit
from .signals import stop_on_signals
from .threads import add_threads_flag

NAME = "train"
AUDIENCE = "researcher"
HELP = "train the forecasting model (compact SparseDrive) on sequences"

DEFAULTS = TrainConfig()
UNBOUNDED_MB = 10**7  # --plan-memory without a budget: one so large that the whole batch fits


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    p.add_argument("--data", nargs="+", required=True, metavar="DIR_OR_FILE", help="sequence directories or files")
    p.add_argument("--classes", required=True, type=class_list, help="comma-separated, in model order (e.g. car,pedestrian)")
    p.add_argument("--out", type=Path, required=True, metavar="CKPT", help="checkpoint to write")
    p.add_argument("--init", type=Path, metavar="CKPT", help="start from this checkpoint (new classes are appended)")
    p.add_argument("--stage", choices=("0", "1", "2", "3", "both", "all"), default="both",
                   help="0: the image encoder alone, on the dense heatmap + depth targets (cheap steps); "
                        "1: detection + tracking; 2: everything incl. the motion head; 3: the motion head alone on "
                        "the --init model's frozen detector (stage 2's epochs and rate, cheaper steps); "
                        "both: 1 then 2; all: 0, 1, 2")
    p.add_argument("--stage0-epochs", type=number(int, least=0), default=DEFAULTS.epochs_stage0, metavar="N",
                   help="epochs of stage 0 (its learning rate is stage 1's)")
    p.add_argument("--stage0-share", type=fraction, default=DEFAULTS.stage0_time_share, metavar="F",
                   help="with --max-minutes (or --max-steps) and --stage all: the share stage 0 gets")
    p.add_argument("--epochs", default=f"{DEFAULTS.epochs_stage1},{DEFAULTS.epochs_stage2}", metavar="N[,N2]",
                   help="epochs of stage 1 and 2 (one number: both)")
    p.add_argument("--lr", default=f"{DEFAULTS.lr_stage1:g},{DEFAULTS.lr_stage2:g}", metavar="LR[,LR2]",
                   help="peak learning rates of stage 1 and 2 (one number: stage 2 gets half)")
    p.add_argument("--batch-size", type=count, default=DEFAULTS.batch_size)
    p.add_argument("--clip-length", type=count, default=DEFAULTS.clip_length, help="consecutive keyframes per clip")
    p.add_argument("--max-minutes", type=number(least=0.0), default=0.0,
                   help="stop after this much training; the cosine schedule then follows time (0: epochs only)")
    p.add_argument("--max-steps", type=number(int, least=0), default=0, metavar="N",
                   help="stop after N optimiser steps of all stages (split between them like --max-minutes; the "
                        "epochs still cap it): unlike minutes, the same steps and schedule on any machine and load "
                        "(0: epochs only)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="what --max-minutes and --snapshot-every count: wall time, or process CPU time / threads")
    p.add_argument("--snapshot-every", type=number(least=0.0), default=0.0, metavar="MINUTES",
                   help="also write CKPT.snapshots/tMMM.MMmin-stageS-stepN.pt this often (learning curves)")
    p.add_argument("--model-preset", choices=sorted(PRESETS), default="default", help="model size (fresh models)")
    p.add_argument("--model-config", type=Path, metavar="JSON", help="model config fields overriding the preset")
    p.add_argument("--image-size", metavar="HxW", help="model input size, e.g. 128x352")
    p.add_argument("--half", action="store_true", help="store float16 weights (half the size, for shipping)")
    p.add_argument("--seed", type=int, default=0)
    add_threads_flag(p)
    add_device_flag(p, "the model trains (NCCL between GPU ranks); checkpoints hold CPU tensors either way")
    p.add_argument("--cache-mb", type=number(int, least=0), default=256, help="decoded-image cache (a memory budget may lower it)")
    p.add_argument("--micro-batch-size", type=number(int, least=0), default=0, metavar="N",
                   help="gradient accumulation: forward N clips at a time (same result; 0: the whole batch)")
    p.add_argument("--memory-budget-mb", type=number(int, least=0), default=0, metavar="N",
                   help="keep peak RSS under N MB: micro-batch and cache chosen from a measured floor (exit 79 if "
                        "it cannot fit); per process under torchrun")
    p.add_argument("--device-memory-mb", type=number(int, least=0), default=0, metavar="N",
                   help="on a GPU: torch allocates at most N MB there, leaving the rest to other users; a keyframe "
                        "that does not fit trains again at half the micro-batch (exit 79 at 1; 0: the whole GPU)")
    p.add_argument("--plan-memory", action="store_true",
                   help="measure the memory floor and what --memory-budget-mb would choose (micro-batch, cache, "
                        "predicted peak), then exit: nothing is trained or written (exit 79 below the floor)")
    p.add_argument("--checkpoint-every", type=number(int, least=0), default=200, metavar="STEPS",
                   help="write OUT.resume.pt every this many optimiser steps (and on SIGINT/SIGTERM; 0: only then)")
    p.add_argument("--assign-k", type=count, default=DEFAULTS.assign_k, metavar="K",
                   help="match up to K predictions per label (one-to-many, DETA-style; score it with eval "
                        "--nms-radius); default 1: one-to-one, as SparseDrive")
    p.add_argument("--nms-radius", type=number(least=0.0), metavar="M",
                   help="store this decode-time bird's-eye NMS radius in the checkpoint (eval, predict, steps and "
                        "the daemon use it; 0: off; default: the --init model's, else off)")
    p.add_argument("--mode-context", type=number(int, least=0), metavar="POINTS",
                   help="the motion head samples image features at this many points of each mode's path (0: off; "
                        "with --init the part is added with its output at 0, so stage 3 can train it alone; "
                        "default: the --init model's, else off)")
    p.add_argument("--map-context", type=number(int, least=0), metavar="POINTS",
                   help="the motion head reads the sequences' recorded map (/map) at this many points of each mode's "
                        "path (0: off; added as --mode-context is; default: the --init model's, else off)")
    p.add_argument("--log", type=Path, metavar="FILE", help="also append the JSON-line records to FILE")
    p.add_argument("--log-every", type=count, default=DEFAULTS.log_every, metavar="STEPS", help="steps between step records")
    add_json_flag(p)
    p.set_defaults(func=cmd_train)


def _pair(text: str, kind: type, what: str, second: Any = None) -> tuple[Any, Any]:
    parts = [s.strip() for s in text.split(",") if s.strip()]
    try:
        values = [kind(s) for s in parts]
    except ValueError:
        raise UsageError(f"--{what} {text!r}: expected one or two numbers") from None
    if len(values) == 1:
        return values[0], values[0] if second is None else second(values[0])
    if len(values) == 2:
        return values[0], values[1]
    raise UsageError(f"--{what} {text!r}: expected one or two numbers")


def model_config_from_args(args: argparse.Namespace) -> ModelConfig:
    fields = preset(args.model_preset).to_dict()
    if args.model_config:
        try:
            given = json.loads(args.model_config.read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"--model-config {args.model_config}: {e}") from None
        if not isinstance(given, dict):
            raise BadInput(f"--model-config {args.model_config}: a model config is a JSON object of fields, not "
                           f"{type(given).__name__}")
        fields.update(given)
    if args.image_size:
        try:
            h, w = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise UsageError(f"--image-size {args.image_size!r}: expected HxW, e.g. 128x352") from None
        fields.update(image_height=h, image_width=w)
    cfg = ModelConfig.from_dict(fields)
    cfg.validate()
    return cfg


def command_line(args: argparse.Namespace) -> list[str]:
    """The run as a complete command (every option spelled out), for the checkpoint's provenance."""
    cmd = ["edge-omen", "train", "--data", *map(str, args.data), "--classes", ",".join(args.classes), "--out", str(args.out)]
    for flag in ("init", "stage", "stage0_epochs", "stage0_share", "epochs", "lr", "batch_size", "clip_length",
                 "max_minutes", "max_steps", "clock", "snapshot_every", "model_preset", "model_config", "image_size", "seed", "threads", "device", "cache_mb", "micro_batch_size",
                 "memory_budget_mb", "device_memory_mb", "checkpoint_every", "assign_k", "nms_radius", "mode_context",
                 "map_context"):
        value = getattr(args, flag)
        if value is not None:
            cmd += [f"--{flag.replace('_', '-')}", "auto" if flag == "threads" and value == 0 else str(value)]
    return cmd + (["--half"] if args.half else [])


def cmd_train(args: argparse.Namespace) -> int:
    from ..train.device import resolve_device
    from ..train.distributed import init_from_env, shutdown
    from ..train.threads import use_threads

    adaptive = use_threads(args.threads)
    if args.batch_size < 1 or min(args.micro_batch_size, args.memory_budget_mb, args.checkpoint_every, args.max_steps) < 0:
        raise UsageError("--batch-size must be positive; --micro-batch-size, --memory-budget-mb, "
                         "--checkpoint-every and --max-steps must not be negative")
    classes = list(args.classes)
    if args.nms_radius is not None and not args.nms_radius >= 0:
        raise UsageError(f"--nms-radius must be at least 0, got {args.nms_radius:g}")
    if args.assign_k < 1:
        raise UsageError(f"--assign-k must be at least 1, got {args.assign_k}")
    if args.stage0_epochs < 1 or not 0 < args.stage0_share < 1:
        raise UsageError(f"--stage0-epochs must be at least 1 and --stage0-share between 0 and 1 (exclusive), got "
                         f"{args.stage0_epochs} and {args.stage0_share:g}")
    e1, e2 = _pair(args.epochs, int, "epochs")
    lr1, lr2 = _pair(args.lr, float, "lr", second=lambda v: v / 2)
    if min(e1, e2) < 1 or not (math.isfinite(lr1) and math.isfinite(lr2) and lr1 > 0 and lr2 > 0):
        raise UsageError(f"--epochs must be at least 1 and --lr positive, got {args.epochs} and {args.lr}")
    if args.stage == "3" and args.init is None:
        raise UsageError("--stage 3 trains the motion head of a trained detector, and a new model has none",
                         "give the trained model with --init CKPT")
    stages = {"0": [0], "1": [1], "2": [2], "3": [3], "both": [1, 2], "all": [0, 1, 2]}[args.stage]
    cfg = TrainConfig(epochs_stage0=args.stage0_epochs, stage0_time_share=args.stage0_share, epochs_stage1=e1,
                      epochs_stage2=e2, lr_stage1=lr1, lr_stage2=lr2, batch_size=args.batch_size,
                      clip_length=args.clip_length, seed=args.seed, max_minutes=args.max_minutes,
                      max_steps=args.max_steps, snapshot_every_min=args.snapshot_every, clock=args.clock,
                      micro_batch_size=args.micro_batch_size,
                      memory_budget_mb=args.memory_budget_mb, device_memory_mb=args.device_memory_mb,
                      checkpoint_every=args.checkpoint_every, log_every=max(1, args.log_every), assign_k=args.assign_k,
                      adaptive_threads=adaptive)
    device = resolve_device(args.device)
    dist = init_from_env(device)
    try:
        code = _train(args, classes, stages, cfg, dist)
    except BaseException:
        shutdown(dist, wait=False)  # another rank may never reach a barrier now
        raise
    shutdown(dist)
    return code


def _train(args: argparse.Namespace, classes: list[str], stages: list[int], cfg: TrainConfig, dist: Dist) -> int:
    try:
        log_file = open(args.log, "a") if args.log and dist.is_main else None
    except OSError as e:
        raise durable.os_error(e, args.log) from None

    def log(record: dict[str, Any]) -> None:
        if not dist.is_main:
            return
        line = json.dumps(record)
        if record.get("event") == "warning" and not args.json:  # the one record a person must see
            sys.stderr.write(f"edge-omen: warning: {record['message']}\n")
        if args.json:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()
        if log_file:
            log_file.write(line + "\n")
            log_file.flush()

    durable.make_dirs(args.out.parent)  # now, not at the first checkpoint minutes into training
    req = TrainRequest(data=args.data, classes=classes, out=args.out, stages=stages, train=cfg,  # type: ignore[arg-type]
                       model=model_config_from_args(args), init=args.init, cache_mb=args.cache_mb,
                       snapshot_dir=args.out.with_name(args.out.name + ".snapshots") if args.snapshot_every else None,
                       half=args.half, nms_radius_m=args.nms_radius,
                       mode_context_points=args.mode_context, map_context_points=args.map_context,
                       command=command_line(args), device=dist.device)
    if args.plan_memory:
        return _plan_memory(req, log, args, dist)
    stop = threading.Event()
    undo = stop_on_signals(stop)
    try:
        summary = run_training(req, log, progress=sys.stderr.isatty() and dist.is_main, stop=stop, dist=dist)
    finally:
        undo()
        if log_file:
            log_file.close()
            log_file = None
    if not dist.is_main:
        return 0
    if args.json:
        log({"event": "done", **summary, "out": str(args.out)})
    else:
        emit(args, summary, lambda s: (f"wrote {args.out}: classes {','.join(s['classes'])}, stages {s['stages']}, "
                                       f"{s['steps']} steps in {s['train_minutes']:.1f} min on {s['sequences']} "
                                       f"sequences, peak RSS {s['peak_rss_mb']:.0f} MB"))
    return 0


def _plan_memory(req: TrainRequest, log: Callable[[dict[str, Any]], None], args: argparse.Namespace,
                 dist: Dist) -> int:
    """Every rank probes (its own process is what the budget bounds); rank 0 reports."""
    from ..train.session import plan_memory

    if not req.train.memory_budget_mb:  # no budget: what the whole batch would take, and the floor
        req = dataclasses.replace(req, train=dataclasses.replace(req.train, memory_budget_mb=UNBOUNDED_MB))
    plan = plan_memory(req, log, dist.world_size).to_json() | {"world_size": dist.world_size}
    if not dist.is_main:
        return 0
    if args.json:
        log({"event": "memory_plan", **plan})
    else:
        budget = f"{plan['budget_mb']:.0f} MB" if args.memory_budget_mb else "no budget"
        if dist.enabled:
            budget += f" per rank, {dist.world_size} ranks"
        emit(args, plan, lambda p: (f"memory plan ({budget}): floor {p['floor_mb']:.0f} MB (micro-batch 1, one clip "
                                    f"cached); micro-batch {p['micro_batch_size']} of {p['batch_size']}, cache "
                                    f"{p['cache_mb']:.0f} MB, predicted peak {p['predicted_mb']:.0f} MB; "
                                    f"each further sample {p['per_sample_mb']:.0f} MB"))
    return 0
