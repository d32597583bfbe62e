"""Training inside a share of a GPU's memory: cap torch's allocator there, and when the GPU runs out, train
the keyframe again with half the micro-batch.

memory.py bounds the process's RSS, which on a discrete GPU does not see the device's memory. On a vehicle
the GPU also runs the driving stack's models, so a parked step must leave them their share:
`device_memory_mb` caps torch's caching allocator on that device (set_per_process_memory_fraction), and an
allocation past the cap raises torch.OutOfMemoryError instead of taking the rest of the GPU. The loops catch
it around one keyframe's forward and backward, drop that keyframe's partial gradients, free the allocator's
cache and run the keyframe again at half the micro-batch (the same gradient, loop.forward_backward). At
micro-batch 1 there is nothing left to halve: ResourceLimit (exit 79), after the caller saved its resume
state, so a larger share continues from there. There is no probe as on the CPU: the allocator itself
says when the share is spent, at the first keyframe that does not fit.
"""

from __future__ import annotations

import gc
from typing import Any, Callable

import torch

from ..errors import ResourceLimit, UsageError

MB = 1024 ** 2


def _backend(device: torch.device) -> Any:
    return getattr(torch, device.type)  # torch.cuda for a GPU (tests: their fake device's module)


def on_gpu(device: torch.device) -> bool:
    return device.type != "cpu"


def cap_device_memory(device: torch.device, mb: int, setting: str = "--device-memory-mb") -> dict[str, Any]:
    """Let torch allocate at most `mb` MB on `device` (0: the whole device). -> the log record of what was set
    ({} when nothing was asked). Nothing to cap on the CPU, whose memory the RSS budget bounds (memory.py):
    the record is then a warning that says so."""
    if not mb:
        return {}
    if not on_gpu(device):
        return {"event": "warning", "message": f"{setting} caps a GPU's memory; on the CPU the memory budget "
                                               "bounds the process (--memory-budget-mb, daemon.memory_budget_mb)"}
    free, total = _backend(device).mem_get_info(device)
    if mb * MB > total:
        raise UsageError(f"{setting} {mb} is more than {device}'s {total / MB:.0f} MB",
                         f"give at most {total // MB} (0: the whole device)")
    _backend(device).set_per_process_memory_fraction(mb * MB / total, device)
    return {"event": "device_memory", "device_memory_mb": mb, "device_total_mb": round(total / MB),
            "device_free_mb": round(free / MB)}


def device_peak_mb(device: torch.device) -> float | None:
    """The most torch has held allocated on the GPU so far, in MB (None on the CPU)."""
    if not on_gpu(device):
        return None
    return round(_backend(device).max_memory_allocated(device) / MB, 1)


def is_device_oom(error: BaseException, device: torch.device) -> bool:
    return on_gpu(device) and isinstance(error, torch.OutOfMemoryError)


def halve_after_oom(device: torch.device, micro: int, log: Callable[[dict[str, Any]], None],
                    where: dict[str, Any]) -> int:
    """After the GPU ran out at micro-batch `micro` (> 1): free the allocator's cached blocks, -> the
    micro-batch to train the same keyframe again with."""
    gc.collect()  # the failed keyframe's frames and tensors may sit in reference cycles
    _backend(device).empty_cache()
    micro = (micro + 1) // 2
    log({"event": "device_memory_adapt", **where, "micro_batch_size": micro,
         "device_peak_mb": device_peak_mb(device)})
    return micro


def out_of_device_memory(device: torch.device, cap_mb: int, setting: str = "--device-memory-mb") -> ResourceLimit:
    share = f"its share of {cap_mb} MB ({setting})" if cap_mb else "all of its memory"
    fix = f"raise {setting}" if cap_mb else "free the GPU"
    return ResourceLimit(f"{device} ran out of memory at micro-batch 1: one clip's keyframe needs more than {share}",
                         f"{fix}, train shorter clips or a smaller model preset, or run on the CPU; the run "
                         "continues from its resume state")


def out_of_memory(error: BaseException, during: str = "") -> ResourceLimit:
    """torch's own out-of-memory error where no smaller micro-batch can help (inference, the optimiser's
    moments), as one line: the first of torch's, which says how much it tried to allocate and what there was."""
    first = str(error).strip().splitlines()[0][:300] if str(error).strip() else type(error).__name__
    return ResourceLimit(f"out of memory{f' during {during}' if during else ''}: {first}",
                         "free the GPU or raise its share (--device-memory-mb, daemon.trainer_device_memory_mb), "
                         "use shorter clips or a smaller model, or run on the CPU")
