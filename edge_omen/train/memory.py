"""Training inside a memory budget: measure what one sample costs, choose micro-batch and cache, adapt.

A training process's peak RSS (VmHWM) is the runtime (torch and its kernels' first use) + the model with
its gradients and AdamW moments + decoded images (the batch's clips and the image cache) + the
activations of one micro-batch. Before training, a probe runs one sample through two keyframes (forward
and backward, gradients thrown away) and measures the peak: that is the runtime, the model and one
sample. What one more sample adds is the probe's rise over a no-grad warm-up (it slightly overstates,
which errs on the safe side). The rest is counted: optimiser moments from the parameter count, images
from the camera rig. From these the plan picks the largest micro-batch that fits, then gives the image
cache what is left. If micro-batch 1 with a one-clip cache does not fit, training does not start
(ResourceLimit, exit 79). While training, the guard reads VmHWM after every optimiser step and halves
the micro-batch (then shrinks the cache) when the peak grows into the last 5 % of the budget.
Micro-batches give the whole batch's gradient (loop.forward_backward), so none of this changes the result.
"""

from __future__ import annotations

import ctypes
import math
import resource
from dataclasses import dataclass
from typing import Any, Callable

from ..errors import ResourceLimit

MB = 1024 ** 2
PLAN_FRACTION = 0.95  # plan for this share of the budget; the rest absorbs allocator noise
FIRST_STEP_MB = 80  # at least what torch's CPU kernels take on a first training step (measured on torch 2.13:
                    # 94 MB with the tiny preset, 135 MB with the default one), counted before the probe


def _status_mb(key: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    return None


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM), in MB."""
    v = _status_mb("VmHWM")
    return v if v is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def reset_peak_rss() -> bool:
    """Restart VmHWM from the current RSS (Linux's clear_refs "5"), so that a process running jobs in turn (the
    experiment harness) reports each job's peak instead of the largest so far. False where the kernel refuses."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


def release_free_memory() -> bool:
    """Hand the allocator's free pages back to the kernel (glibc's malloc_trim), so that RSS is what is live:
    memory a finished phase freed but the allocator kept would otherwise be reused unseen by a probe that
    measures what one more sample adds. False where there is no glibc."""
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def rss_mb() -> float:
    v = _status_mb("VmRSS")
    return v if v is not None else peak_rss_mb()


@dataclass(frozen=True)
class MemoryPlan:
    budget_mb: float
    probe_mb: float  # measured peak: runtime + model + gradients + one sample (one clip loaded and cached)
    per_sample_mb: float  # measured: what one more sample in a micro-batch adds
    clip_mb: float  # counted: the decoded images of one clip
    state_mb: float  # counted: AdamW moments (and the gradient buffer of a data-parallel rank)
    batch_size: int
    micro_batch_size: int
    cache_mb: float

    def predicted_mb(self, micro: int, cache_mb: float) -> float:
        """Peak RSS of training with this micro-batch and image cache."""
        return (self.probe_mb + (micro - 1) * self.per_sample_mb + (self.batch_size - 1) * self.clip_mb
                + (cache_mb - self.clip_mb) + self.state_mb)

    @property
    def floor_mb(self) -> float:
        return self.predicted_mb(1, self.clip_mb)

    def to_json(self) -> dict[str, Any]:
        return {k: round(v, 1) if isinstance(v, float) else v for k, v in self.__dict__.items()} | \
            {"floor_mb": round(self.floor_mb, 1), "predicted_mb": round(self.predicted_mb(self.micro_batch_size,
                                                                                           self.cache_mb), 1)}


def too_small(budget_mb: float, floor_mb: float, what: str) -> ResourceLimit:
    return ResourceLimit(f"memory budget {budget_mb:.0f} MB is below the measured floor of {floor_mb:.0f} MB ({what}) "
                         f"+ {1 - PLAN_FRACTION:.0%} headroom",
                         f"raise --memory-budget-mb to at least {math.ceil(floor_mb / PLAN_FRACTION)}, or train a "
                         "smaller model preset or shorter clips")


def measure_sample(warm_up: Callable[[], None], one_sample: Callable[[], None]) -> tuple[float, float]:
    """-> (peak RSS after one sample's forward and backward, MB one more sample adds)."""
    warm_up()
    before = peak_rss_mb()
    one_sample()
    peak = peak_rss_mb()
    return peak, max(peak - before, 1.0)


def plan_memory(budget_mb: float, batch_size: int, requested_cache_mb: float, probe_mb: float, per_sample_mb: float,
                clip_mb: float, state_mb: float) -> MemoryPlan:
    """The largest micro-batch that fits PLAN_FRACTION of the budget, then the cache; or ResourceLimit."""
    plan = MemoryPlan(budget_mb, probe_mb, per_sample_mb, clip_mb, state_mb, batch_size, 1, clip_mb)
    target = budget_mb * PLAN_FRACTION
    if plan.floor_mb > target:
        raise too_small(budget_mb, plan.floor_mb,
                        f"runtime, model and one sample {probe_mb:.0f} MB, optimiser {state_mb:.0f} MB, "
                        f"{batch_size} clips {batch_size * clip_mb:.0f} MB")
    micro = max(m for m in range(1, batch_size + 1) if plan.predicted_mb(m, clip_mb) <= target)
    room = target - plan.predicted_mb(micro, clip_mb)
    cache = max(clip_mb, min(float(requested_cache_mb), clip_mb + room))
    return MemoryPlan(budget_mb, probe_mb, per_sample_mb, clip_mb, state_mb, batch_size, micro, cache)


class MemoryGuard:
    """Watches VmHWM after each optimiser step; when the peak grows into the budget's last 5 %, halves the
    micro-batch, then (at micro-batch 1) shrinks the image cache to one clip."""

    def __init__(self, plan: MemoryPlan, set_cache_mb: Callable[[float], None], log: Callable[[dict[str, Any]], None]):
        self.plan = plan
        self.set_cache_mb = set_cache_mb
        self.log = log
        self.cache_mb = plan.cache_mb
        self.seen = peak_rss_mb()
        self.warned = False

    def check(self, micro: int) -> int:
        """-> the micro-batch size to use from the next keyframe on."""
        peak = peak_rss_mb()
        grew, self.seen = peak > self.seen, max(peak, self.seen)
        if grew and peak > self.plan.budget_mb * PLAN_FRACTION:
            if micro > 1:
                micro = (micro + 1) // 2
                self.log({"event": "memory_adapt", "peak_rss_mb": round(peak, 1), "micro_batch_size": micro})
            elif self.cache_mb > self.plan.clip_mb:
                self.cache_mb = self.plan.clip_mb
                self.set_cache_mb(self.cache_mb)
                self.log({"event": "memory_adapt", "peak_rss_mb": round(peak, 1), "cache_mb": round(self.cache_mb, 1)})
        if peak > self.plan.budget_mb and not self.warned:
            self.warned = True
            self.log({"event": "memory_over_budget", "peak_rss_mb": round(peak, 1), "budget_mb": self.plan.budget_mb})
        return micro
