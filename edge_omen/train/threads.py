"""How many CPU threads training uses: the cores that the other processes leave free, read from /proc/stat.

torch's CPU kernels run on an OpenMP team whose threads meet at a barrier after every operation, so a
team is as fast as its slowest thread. When another process keeps one of the cores busy, the thread on
that core gets a sliver of it (less still at the trainer's SCHED_IDLE priority) and every barrier waits
for it: measured on 2 cores (bench/thread_count.py, docs/training.md), two threads beside one busy
process train 8x (normal priority) to 35x (SCHED_IDLE) slower than one thread would; alone, two threads
are 1.15-1.6x faster than one. OpenMP's spin settings do not help: OMP_WAIT_POLICY=PASSIVE takes 40-50 %
of the idle machine's steps and is slower than one thread beside the busy core. So the count follows
the machine: every `window_s`, the busy CPU time of the allowed cores minus this process's own is the
others' load; the count is the number of cores it leaves at least 65 % free (one at least, `max_threads`
at most), changed once readings covering two windows in a row ask for it, so a short burst does not make
it flap (a single step longer than that, as at 2 threads beside a busy core, is evidence enough).

A tuner starts at the count the load over a short sample leaves free, not at the most; passes without
optimiser steps (pseudo-labelling, the filter, replay selection, the gate, the trial) poll one between
keyframes (`phase_threads`; the trial runs its two models in turn, so a change falls on both). Without
the start reading the tiny demo's step beside one busy core (`yes`) took 10.5 minutes (14 s alone): every
inference pass and every stage's first windows ran two threads.

A CPU bandwidth limit on the trainer's cgroup (systemd's CPUQuota=, cpu_quota.py) caps the free cores the
same way: a quota of 1.5 cores leaves at most 1.5 of them, whatever /proc/stat says.

Changing the count changes the order of floating-point sums, so a run with a tuner is not bit-for-bit
repeatable; runs that must be (tests of exact resume, recipes measured in CPU minutes) keep a fixed count.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from .cpu_quota import cpu_quota_cores

log = logging.getLogger("edge_omen.threads")

FREE_FRACTION = 0.65  # a core counts as free when at least this share of it is idle (the measured crossover)
WINDOW_S = 5.0
SAMPLE_S = 0.5  # the load reading a phase starts from (/proc/stat counts in 10 ms ticks: 1 % of a core here)
AGREE_WINDOWS = 2  # a new count needs this many windows' worth of consecutive readings asking for it


@dataclass(frozen=True)
class ThreadChange:
    threads: int
    others_cores: float  # the other processes' load over the last window, in cores
    at_s: float  # seconds since the tuner started


def busy_seconds(cpus: set[int], stat: Path = Path("/proc/stat")) -> float:
    """CPU seconds the allowed cores spent not idle (user, nice, system, irq, softirq, steal) since boot.
    Steal counts as busy: a hypervisor that takes the core makes it as unavailable as a process does."""
    tick = os.sysconf("SC_CLK_TCK")
    total, seen = 0, set()
    for line in stat.read_text().splitlines():
        name, _, rest = line.partition(" ")
        if not (name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cpus):
            continue
        try:
            f = [int(x) for x in rest.split()]
            total += f[0] + f[1] + f[2] + f[5] + f[6] + (f[7] if len(f) > 7 else 0)
        except (ValueError, IndexError):
            raise ValueError(f"{stat}: cannot read the line {line!r}") from None
        seen.add(int(name[3:]))
    if not seen:
        raise ValueError(f"{stat} lists none of the allowed CPUs {sorted(cpus)}")
    return total / tick


def threads_for(cpus: int, others_cores: float, max_threads: int, quota_cores: float | None = None) -> int:
    """The cores `others_cores` of load (and a cgroup quota, if any) leave at least FREE_FRACTION free,
    between 1 and max_threads."""
    free = cpus - min(max(others_cores, 0.0), cpus)
    if quota_cores is not None:
        free = min(free, quota_cores)
    return max(1, min(max_threads, math.floor(free + 1 - FREE_FRACTION + 1e-9)))


class ThreadTuner:
    """Call `poll()` once per optimiser step; it sets torch's thread count and returns a ThreadChange when
    it changed it."""

    def __init__(self, max_threads: int, window_s: float = WINDOW_S, *, cpus: set[int] | None = None,
                 stat: Path = Path("/proc/stat"), clock: Callable[[], float] = time.monotonic,
                 process_cpu: Callable[[], float] = time.process_time,
                 set_threads: Callable[[int], None] = torch.set_num_threads,
                 quota: Callable[[], float | None] = cpu_quota_cores, others_cores: float | None = None) -> None:
        """`others_cores`: the other processes' load as it starts (None: unknown, start at the most)."""
        self.cpus = cpus if cpus is not None else os.sched_getaffinity(0)
        self.quota_cores = quota()
        self.max_threads = threads_for(len(self.cpus), 0.0, max_threads, self.quota_cores)
        self.window_s, self.stat = window_s, stat
        self.clock, self.process_cpu, self.set_threads = clock, process_cpu, set_threads
        self.threads = threads_for(len(self.cpus), others_cores or 0.0, self.max_threads, self.quota_cores)
        self.set_threads(self.threads)
        self.start = self.clock()
        self.changes: list[ThreadChange] = []
        self._asked, self._agreed_s = self.threads, 0.0
        self.others_cores = others_cores  # the last reading
        self._start_change: ThreadChange | None = None  # poll() reports a start below the most first
        if self.threads < self.max_threads:
            self._start_change = ThreadChange(self.threads, round(others_cores or 0.0, 3), 0.0)
            self.changes.append(self._start_change)
        self._mark = self._sample()

    @classmethod
    def start_if_possible(cls, max_threads: int, stat: Path = Path("/proc/stat")) -> ThreadTuner | None:
        """A tuner at the count the load now leaves free, or None where the machine has no /proc/stat to
        read (the count stays as it is)."""
        try:
            return cls(max_threads, WINDOW_S, stat=stat, others_cores=others_cores_now(stat=stat))
        except (OSError, ValueError, AttributeError):  # AttributeError: no sched_getaffinity (not Linux)
            return None

    def _sample(self) -> tuple[float, float, float]:
        return self.clock(), busy_seconds(self.cpus, self.stat), self.process_cpu()

    def poll(self) -> ThreadChange | None:
        if self._start_change is not None:
            change, self._start_change = self._start_change, None
            return change
        if self.clock() - self._mark[0] < self.window_s:
            return None
        try:
            now = self._sample()
        except (OSError, ValueError):
            return None  # an unreadable sample skips a window; the count stays
        mark, self._mark = self._mark, now
        t0, t1 = mark[0], now[0]
        others = self.others_cores = _others_cores(mark, now)
        want = threads_for(len(self.cpus), others, self.max_threads, self.quota_cores)
        if want == self.threads:
            self._agreed_s = 0.0
            return None
        self._agreed_s = (self._agreed_s if want == self._asked else 0.0) + (t1 - t0)
        self._asked = want
        if self._agreed_s < AGREE_WINDOWS * self.window_s:
            return None
        self.threads, self._agreed_s = want, 0.0
        self.set_threads(want)
        change = ThreadChange(want, round(others, 3), round(t1 - self.start, 3))
        self.changes.append(change)
        return change


def others_cores_now(sample_s: float = SAMPLE_S, stat: Path = Path("/proc/stat")) -> float:
    """The other processes' load on this process's cores, in cores, over the next `sample_s` (it sleeps)."""
    cpus = os.sched_getaffinity(0)
    start = time.monotonic(), busy_seconds(cpus, stat), time.process_time()
    time.sleep(sample_s)
    return _others_cores(start, (time.monotonic(), busy_seconds(cpus, stat), time.process_time()))


def _others_cores(start: tuple[float, float, float], end: tuple[float, float, float]) -> float:
    """Cores of load other than this process's between two (clock, busy CPU s of the cores, own CPU s) samples."""
    (t0, busy0, own0), (t1, busy1, own1) = start, end
    return max(0.0, (busy1 - busy0) - (own1 - own0)) / max(t1 - t0, 1e-9)


def use_threads(threads: int) -> bool:
    """Set torch's thread count to `threads`, or for 0 to every core this process may use (its affinity
    mask, capped by its cgroup's CPU quota); True for 0, when training should then follow the free cores
    (the `--threads auto` and `daemon.trainer_threads = 0` rule)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    torch.set_num_threads(threads or threads_for(cpus, 0.0, cpus, cpu_quota_cores()))
    return threads == 0


@contextlib.contextmanager
def adaptive_threads(enabled: bool) -> Iterator[ThreadTuner | None]:
    """A tuner for the block (None when not enabled, or where it cannot read the machine); afterwards the
    thread count is what it was before, so evaluation after training does not inherit a busy moment's count."""
    before = torch.get_num_threads()
    tuner = ThreadTuner.start_if_possible(before) if enabled else None
    try:
        yield tuner
    finally:
        if tuner is not None:
            torch.set_num_threads(before)


@contextlib.contextmanager
def phase_threads(enabled: bool, phase: str) -> Iterator[Callable[[], None]]:
    """For a pass without optimiser steps: a tuner as training has (when `enabled` and the machine can be
    read), starting at the count the load as it starts leaves free. Yields `between()`, which the pass
    calls between its units of work (keyframes) in place of an optimiser step's poll; afterwards the
    count is what it was before."""
    with adaptive_threads(enabled) as tuner:
        def between() -> None:
            if tuner is not None and (change := tuner.poll()) is not None:
                log.info("event=threads phase=%s threads=%d others_cores=%.2f at_s=%.1f", phase, change.threads,
                         change.others_cores, change.at_s)

        yield between
