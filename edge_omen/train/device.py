"""Which torch device a run uses: `--device auto|cpu|cuda|cuda:N` (train, eval, predict).

The vehicle trains on its CPU; a fleet backend trains the joint upper bound or a new base model on GPUs
with the same command. Under torchrun there is one process per GPU, as NCCL wants: a bare `cuda` (or
`auto` on a GPU node) means the GPU of this rank's LOCAL_RANK. Batches are built on the CPU and moved
(FrameInput.to, Targets.to); checkpoints are always written with CPU tensors, so a model trained on a GPU
loads on a vehicle unchanged.
"""

from __future__ import annotations

import os

import torch

from ..errors import Unavailable, UsageError

CHOICES = "auto, cpu, cuda or cuda:N"


def local_rank() -> int:
    """This process's GPU slot on its node under torchrun (0 alone)."""
    try:
        return int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError:
        raise UsageError(f"LOCAL_RANK={os.environ['LOCAL_RANK']!r} is not a number",
                         "start distributed runs with torchrun, which sets it") from None


def resolve_device(name: str, rank: int | None = None, setting: str = "--device") -> torch.device:
    """`name` -> the device to run on. A name that is no device: UsageError; a GPU this machine does not
    have: Unavailable (exit 69), each saying what to do. `setting`: where the name came from (a flag, or a
    configuration key such as daemon.trainer_device), for the messages."""
    rank = local_rank() if rank is None else rank
    to_cpu = f"use {setting} cpu" if setting.startswith("--") else f'set {setting} = "cpu" (or "auto")'
    text = name.strip().lower()
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(text)
    except RuntimeError:
        raise UsageError(f"{setting} {name!r} is not a device", f"use {CHOICES}") from None
    if dev.type == "cpu":
        return torch.device("cpu")
    if dev.type != "cuda":
        raise UsageError(f"{setting} {name!r}: edge-omen runs its model on the CPU or on CUDA GPUs", f"use {CHOICES}")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise Unavailable(f"{setting} {name}: no CUDA GPU is usable here (torch {torch.__version__} is {build}, "
                          f"{torch.cuda.device_count()} GPU(s) visible)",
                          f"{to_cpu}, or a GPU node with a CUDA build of torch")
    index = rank if dev.index is None else dev.index
    if index >= torch.cuda.device_count():
        raise Unavailable(f"{setting} {name}: GPU {index} asked for (LOCAL_RANK {rank}), but this node has "
                          f"{torch.cuda.device_count()}",
                          "start at most one torchrun process per GPU (--nproc-per-node), or name the GPU")
    torch.cuda.set_device(index)  # NCCL and all_gather_object use the current device
    return torch.device("cuda", index)
