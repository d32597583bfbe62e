"""The thread count of training follows the cores other processes leave free (train/threads.py)."""

import os
import subprocess
import sys
import time

import pytest
import torch

from edge_omen.model.config import preset
from edge_omen.train import ClipDataset, TrainConfig, build_model, train
from edge_omen.train import threads as threads_mod
from edge_omen.train.cpu_quota import cpu_quota_cores
from edge_omen.train.loop import _Clock
from edge_omen.train.threads import (ThreadTuner, adaptive_threads, busy_seconds, phase_threads, threads_for,
                                     use_threads)

TINY = preset("tiny")
HOG = "import time\nt = time.monotonic()\nwhile time.monotonic() - t < 60: pass\n"
TWO_CORES = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs this process may use")


def test_a_core_counts_when_at_least_65_percent_of_it_is_free():
    assert [threads_for(2, load, 2) for load in (0.0, 0.05, 0.3, 0.4, 0.5, 1.0, 1.9, 5.0)] == [2, 2, 2, 1, 1, 1, 1, 1]
    assert threads_for(8, 2.5, 8) == 5 and threads_for(8, 2.7, 8) == 5 and threads_for(8, 2.0, 6) == 6
    assert threads_for(2, -1.0, 2) == 2 and threads_for(1, 0.0, 4) == 1


def _stat(path, cpu_ticks):
    """A /proc/stat with cpu0..cpuN: user, nice, system, idle, iowait, irq, softirq, steal (in ticks)."""
    lines = ["cpu  0 0 0 0 0 0 0 0 0 0"]
    lines += [f"cpu{i} {u} 0 0 {10_000 - u} 0 0 0 0 0 0" for i, u in enumerate(cpu_ticks)]
    path.write_text("\n".join([*lines, "intr 1 2 3", "ctxt 42", "procs_running 3"]) + "\n")


class _Machine:
    """Two cores whose busy ticks the test advances; this process's own CPU time alongside."""

    def __init__(self, path):
        self.path, self.t, self.own, self.ticks = path, 0.0, 0.0, [0, 0]
        self.calls = []
        _stat(path, self.ticks)

    def run(self, seconds, own_cores, other_cores):
        hz = os.sysconf("SC_CLK_TCK")
        busy = (own_cores + other_cores) * seconds * hz
        self.ticks = [self.ticks[0] + round(busy / 2), self.ticks[1] + round(busy / 2)]
        self.t += seconds
        self.own += own_cores * seconds
        _stat(self.path, self.ticks)

    def tuner(self, window_s=5.0, others_cores=None):
        return ThreadTuner(2, window_s, cpus={0, 1}, stat=self.path, clock=lambda: self.t,
                           process_cpu=lambda: self.own, set_threads=self.calls.append, quota=lambda: None,
                           others_cores=others_cores)


def test_the_tuner_drops_to_one_thread_beside_a_busy_process_and_comes_back(tmp_path):
    m = _Machine(tmp_path / "stat")
    tuner = m.tuner()
    assert m.calls == [2]
    m.run(2.0, 2.0, 0.0)
    assert tuner.poll() is None and m.calls == [2]  # inside the window: nothing read
    m.run(4.0, 2.0, 0.0)
    assert tuner.poll() is None and tuner.others_cores == pytest.approx(0.0, abs=0.02)
    m.run(5.0, 1.0, 1.0)  # another process takes a core (our starved thread gets nothing of it)
    assert tuner.poll() is None  # one window is not enough
    m.run(5.0, 1.0, 1.0)
    change = tuner.poll()
    assert change is not None and change.threads == 1 and change.others_cores == pytest.approx(1.0, abs=0.02)
    assert m.calls == [2, 1] and tuner.threads == 1 and change.at_s == pytest.approx(16.0)
    m.run(5.0, 1.0, 0.05)  # it went away: the recorder's few percent remain
    assert tuner.poll() is None
    m.run(5.0, 1.0, 0.05)
    assert tuner.poll().threads == 2 and m.calls == [2, 1, 2] and len(tuner.changes) == 2


def test_a_tuner_started_beside_a_busy_process_starts_at_one_thread_and_reports_it_first(tmp_path):
    m = _Machine(tmp_path / "stat")
    tuner = m.tuner(others_cores=1.0)
    assert m.calls == [1] and tuner.threads == 1
    first = tuner.poll()  # the start is the first change a training loop hears of (to log it, and to time it)
    assert first is not None and (first.threads, first.others_cores, first.at_s) == (1, 1.0, 0.0)
    assert tuner.poll() is None and tuner.changes == [first]
    m.run(5.0, 1.0, 0.0)  # the load goes away: two windows later it is back at two
    assert tuner.poll() is None
    m.run(5.0, 1.0, 0.0)
    assert tuner.poll().threads == 2 and m.calls == [1, 2]
    quiet = _Machine(tmp_path / "quiet").tuner(others_cores=0.2)  # the recorder's few percent: every core
    assert quiet.threads == 2 and quiet.poll() is None and quiet.changes == []


def test_one_step_longer_than_two_windows_is_evidence_enough(tmp_path):
    m = _Machine(tmp_path / "stat")
    tuner = m.tuner()
    m.run(13.0, 1.0, 1.0)  # one optimiser step at 2 threads beside a busy core
    assert tuner.poll().threads == 1 and m.calls == [2, 1]
    m.run(7.0, 1.0, 0.0)  # the other process is gone: 7 s ask for 2 threads...
    assert tuner.poll() is None  # ...short of two windows
    m.run(3.0, 1.0, 0.0)
    assert tuner.poll() is None  # inside the window: not read
    m.run(2.0, 1.0, 0.0)
    assert tuner.poll().threads == 2 and m.calls == [2, 1, 2]


def test_a_burst_of_one_window_changes_nothing(tmp_path):
    m = _Machine(tmp_path / "stat")
    tuner = m.tuner()
    for others in (0.0, 1.0, 0.1, 1.0, 0.2, 0.9, 0.0):
        m.run(5.0, 2.0 - min(others, 1.0), others)
        assert tuner.poll() is None
    assert m.calls == [2] and tuner.changes == []


def test_an_unreadable_stat_skips_the_window_and_keeps_the_count(tmp_path):
    m = _Machine(tmp_path / "stat")
    tuner = m.tuner()
    m.run(5.0, 1.0, 1.0)
    for text in ("garbage\n", "cpu0 1 2\n", "cpu7 1 2 3 4 5 6 7 8\n"):  # cpu7: none of the allowed CPUs
        m.path.write_text(text)
        assert tuner.poll() is None and tuner.threads == 2 and tuner.others_cores is None
    with pytest.raises(ValueError, match="none of the allowed CPUs"):
        busy_seconds({0, 1}, m.path)
    m.path.write_text("cpu0 1 2\n")
    with pytest.raises(ValueError, match="cannot read the line 'cpu0 1 2'"):
        busy_seconds({0, 1}, m.path)


def test_no_proc_stat_means_no_tuner(tmp_path):
    assert ThreadTuner.start_if_possible(2, tmp_path / "missing") is None
    assert ThreadTuner.start_if_possible(2) is not None


@TWO_CORES
def test_the_real_machine_shows_a_busy_process_as_about_one_core():
    def others(hog):
        proc = subprocess.Popen([sys.executable, "-c", HOG]) if hog else None
        try:
            time.sleep(0.3)
            tuner = ThreadTuner(2, 0.0, set_threads=lambda n: None)
            time.sleep(1.0)
            tuner.poll()
            return tuner.others_cores
        finally:
            if proc:
                proc.kill()
                proc.wait()

    quiet, busy = others(False), others(True)
    assert busy > 0.6, (quiet, busy)  # the hog's core is seen, whatever else runs
    if quiet <= 0.5:  # a hog cannot add a core to a machine whose cores other work already holds
        assert busy - quiet > 0.6, (quiet, busy)


def test_the_cpu_clock_counts_each_stretch_at_its_own_thread_count():
    torch.set_num_threads(2)
    clock = _Clock("cpu", cpu_s=10.0)

    def burn(seconds):
        t = time.process_time()
        while time.process_time() - t < seconds:
            pass

    burn(0.4)  # one busy thread at a count of 2: half of it counts
    first = clock.cpu()
    assert first == pytest.approx(10.2, abs=0.05)
    clock.set_threads(1)
    burn(0.4)
    assert clock.cpu() == pytest.approx(first + 0.4, abs=0.05)


@TWO_CORES
def test_training_beside_a_busy_process_drops_to_one_thread_and_restores_the_count(sample_dir, monkeypatch):
    monkeypatch.setattr(threads_mod, "WINDOW_S", 0.25)
    ds = ClipDataset(sample_dir, ["car", "pedestrian"], (TINY.image_height, TINY.image_width), clip_length=4,
                     future_steps=TINY.future_steps)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    records = []
    torch.set_num_threads(2)
    hog = subprocess.Popen([sys.executable, "-c", HOG])
    try:
        train(model, ds, TrainConfig(epochs_stage1=2, clip_length=4, warmup_steps=2, adaptive_threads=True), [1],
              records.append, progress=False)
    finally:
        hog.kill()
        hog.wait()
    changes = [r for r in records if r["event"] == "threads"]
    assert changes and changes[0]["threads"] == 1 and changes[0]["others_cores"] > 0.35, changes
    assert torch.get_num_threads() == 2


@TWO_CORES
def test_a_phase_follows_load_that_arrives_after_it_started_and_restores_the_count(monkeypatch, caplog):
    """An inference pass started alone runs two threads; a busy process arriving mid-pass takes it to one
    between two keyframes (`between()`), as an optimiser step's poll would; afterwards the count is back."""
    monkeypatch.setattr(threads_mod, "WINDOW_S", 0.25)
    monkeypatch.setattr(threads_mod, "others_cores_now", lambda **kw: 0.0)  # it starts alone, whatever else runs
    torch.set_num_threads(2)
    x = torch.randn(256, 256)
    with caplog.at_level("INFO", logger="edge_omen.threads"), phase_threads(True, "pseudo_label") as between:
        started = torch.get_num_threads()
        hog = subprocess.Popen([sys.executable, "-c", HOG])
        try:
            deadline = time.monotonic() + 10
            while torch.get_num_threads() == 2 and time.monotonic() < deadline:
                for _ in range(20):  # a "keyframe" of work
                    x = torch.tanh(x @ x)
                between()
            during = torch.get_num_threads()
        finally:
            hog.kill()
            hog.wait()
    assert (started, during, torch.get_num_threads()) == (2, 1, 2)
    assert any("event=threads phase=pseudo_label threads=1" in r.getMessage() for r in caplog.records)
    with phase_threads(False, "gate") as between:  # a fixed count stays fixed
        between()
        assert torch.get_num_threads() == 2


def test_the_context_restores_the_count_and_gives_none_when_off():
    torch.set_num_threads(2)
    with adaptive_threads(False) as tuner:
        assert tuner is None
    with adaptive_threads(True) as tuner:  # at the count the load as it started left free (another test's, here)
        assert tuner is not None and tuner.others_cores is not None
        assert tuner.threads == threads_for(len(os.sched_getaffinity(0)), tuner.others_cores, 2, cpu_quota_cores())
        torch.set_num_threads(1)
    assert torch.get_num_threads() == 2


def test_auto_starts_from_every_allowed_core():
    quota = cpu_quota_cores()
    allowed = len(os.sched_getaffinity(0)) if quota is None else threads_for(len(os.sched_getaffinity(0)), 0, 99, quota)
    assert use_threads(0) is True and torch.get_num_threads() == allowed
    assert use_threads(1) is False and torch.get_num_threads() == 1
