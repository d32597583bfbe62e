"""Data-parallel training under torchrun: which rank this process is, and the few collectives the loop needs.

The loop does not wrap the model in DistributedDataParallel: a step runs several forwards (micro-batches,
each with its own bank state) before one optimiser step, and stage 1 leaves whole heads without
gradients, both of which DDP's per-backward hooks handle only with no_sync() and unused-parameter
searches. Instead, once per keyframe: the loss normalisers of the *global* batch are summed over ranks
before the forward (so every rank's losses are shares of one global loss), and after the backward one
flat all-reduce sums the gradients (plus a flag per parameter saying whether any rank has one, and the
stop / non-finite flags, so all ranks skip or stop at the same step). Summed gradients of shares of one
loss are that loss's gradient: a world of 2 x batch 1 trains as 1 x batch 2. The backend is NCCL when
the ranks train on GPUs (one each, device.py) and gloo on CPUs; collectives run on the training device.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def sum_(self, t: torch.Tensor) -> torch.Tensor:
        """The sum over ranks, on t's device (reduced on the training device, which NCCL needs)."""
        return self._reduce(t, torch.distributed.ReduceOp.SUM)

    def max_(self, t: torch.Tensor) -> torch.Tensor:
        return self._reduce(t, torch.distributed.ReduceOp.MAX)

    def _reduce(self, t: torch.Tensor, op: Any) -> torch.Tensor:
        if not self.enabled:
            return t
        x = t.to(self.device)
        torch.distributed.all_reduce(x, op=op)
        return x.to(t.device)

    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Every rank starts from rank 0's weights."""
        if self.enabled:
            for t in module.state_dict().values():
                torch.distributed.broadcast(t, src=0)  # the module lives on the training device

    def sync_gradients(self, params: list[torch.nn.Parameter], flags: list[float]) -> list[float]:
        """Sum gradients (and `flags`) over ranks in one all-reduce; a parameter no rank has a gradient
        for keeps None (AdamW then leaves it alone, as in a single process). Returns the summed flags."""
        if not self.enabled:
            return flags
        dev = self.device
        grads = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), device=dev) for p in params]
        has = torch.tensor([p.grad is not None for p in params], dtype=torch.float32, device=dev)
        flat = torch.cat([*grads, has, torch.tensor(flags, dtype=torch.float32, device=dev)])
        torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM)
        offset = 0
        for p in params:
            n = p.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone()
            offset += n
        present = flat[offset:offset + len(params)].tolist()  # one copy to the host, not one per parameter
        for p, h in zip(params, present):
            if h == 0:
                p.grad = None
        return flat[offset + len(params):].tolist()

    def gather(self, obj: Any) -> list[Any]:
        """`obj` of every rank, in rank order, on every rank."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()


def init_from_env(device: torch.device = torch.device("cpu")) -> Dist:
    """Join the process group torchrun describes (RANK, WORLD_SIZE, MASTER_ADDR/PORT); alone otherwise.
    `device`: where this rank trains (device.resolve_device): NCCL for a GPU, gloo for the CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(device=device)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(torch.distributed.get_rank(), torch.distributed.get_world_size(), device)


def shutdown(d: Dist, wait: bool = True) -> None:
    """Leave the process group; `wait`: first a barrier, so no rank exits while another still works."""
    if d.enabled and torch.distributed.is_initialized():
        if wait:
            torch.distributed.barrier()
        torch.distributed.destroy_process_group()
