"""A cgroup CPU quota caps the trainer's thread count (train/cpu_quota.py, train/threads.py)."""

import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from edge_omen.train.cpu_quota import cpu_quota_cores
from edge_omen.train.threads import ThreadTuner, threads_for

V2_MOUNT = "42 32 0:39 {root} {mount} rw,relatime - cgroup2 cgroup2 rw\n"
V1_MOUNTS = ("33 32 0:30 {root} {mount} rw,relatime - cgroup cgroup rw,cpu,cpuacct\n"
             "36 32 0:33 / {other} rw,relatime - cgroup cgroup rw,memory\n")


def _proc(tmp_path: Path, cgroup: str, mountinfo: str) -> Path:
    proc = tmp_path / "proc"
    proc.mkdir(exist_ok=True)
    (proc / "cgroup").write_text(cgroup)
    (proc / "mountinfo").write_text(mountinfo)
    return proc


def _write(directory: Path, **files: str) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (directory / name.replace("_", ".", 1)).write_text(text + "\n")


def test_v2_the_tightest_limit_between_the_process_and_the_mount_binds(tmp_path):
    mount = tmp_path / "unified"
    _write(mount / "system.slice", cpu_max="150000 100000")  # CPUQuota=150% on the slice
    _write(mount / "system.slice" / "trainer.service", cpu_max="max 100000")  # the unit itself: no limit
    _write(mount, cpu_max="50000 100000")  # the mount point is a cgroup too (a container's own)
    proc = _proc(tmp_path, "0::/system.slice/trainer.service\n", V2_MOUNT.format(root="/", mount=mount))
    assert cpu_quota_cores(proc) == 0.5
    (mount / "cpu.max").write_text("max 100000\n")
    assert cpu_quota_cores(proc) == 1.5


def test_v1_quota_and_period_from_the_cpu_controller_only(tmp_path):
    mount, memory = tmp_path / "cpu,cpuacct", tmp_path / "memory"
    _write(mount / "edge", cpu_cfs_quota_us="-1", cpu_cfs_period_us="100000")
    _write(mount / "edge" / "trainer", cpu_cfs_quota_us="250000", cpu_cfs_period_us="100000")
    _write(memory / "edge" / "trainer", cpu_cfs_quota_us="10000", cpu_cfs_period_us="100000")  # not the cpu hierarchy
    cgroup = "4:memory:/edge/trainer\n2:cpu,cpuacct:/edge/trainer\n0::/\n"
    proc = _proc(tmp_path, cgroup, V1_MOUNTS.format(root="/", mount=mount, other=memory))
    assert cpu_quota_cores(proc) == 2.5


def test_a_mount_of_a_subtree_maps_the_process_path_below_its_root(tmp_path):
    """A container sees its own cgroup mounted at the mount point: /proc/self/cgroup names the host path."""
    mount = tmp_path / "cg"
    _write(mount / "job", cpu_max="100000 100000")
    proc = _proc(tmp_path, "0::/docker/abc/job\n", V2_MOUNT.format(root="/docker/abc", mount=mount))
    assert cpu_quota_cores(proc) == 1.0


def test_no_limit_no_cgroup_or_unreadable_files_mean_none(tmp_path):
    mount = tmp_path / "unified"
    _write(mount / "a", cpu_max="max 100000")
    assert cpu_quota_cores(_proc(tmp_path, "0::/a\n", V2_MOUNT.format(root="/", mount=mount))) is None
    (mount / "a" / "cpu.max").write_text("garbage\n")
    assert cpu_quota_cores(tmp_path / "proc") is None
    assert cpu_quota_cores(_proc(tmp_path, "0::/a\n", "")) is None  # no cgroup mounted
    assert cpu_quota_cores(tmp_path / "no-proc-here") is None


def test_the_quota_caps_the_count_and_the_tuner():
    assert threads_for(2, 0.0, 2, 1.0) == 1 and threads_for(2, 0.0, 2, 1.7) == 2 and threads_for(8, 0.0, 8, 2.5) == 2
    assert threads_for(8, 7.5, 8, 4.0) == 1 and threads_for(2, 0.0, 2, 0.2) == 1
    calls = []
    tuner = ThreadTuner(2, 0.0, cpus={0, 1}, set_threads=calls.append, quota=lambda: 1.0)
    assert tuner.threads == 1 and tuner.max_threads == 1 and calls == [1]


def _v1_cpu_root() -> Path | None:
    root = Path("/sys/fs/cgroup/cpu")
    ok = (root / "cpu.cfs_quota_us").exists() and os.access(root, os.W_OK)
    return root if ok else None


@pytest.mark.skipif(_v1_cpu_root() is None, reason="needs a writable cgroup v1 cpu hierarchy (root here)")
def test_a_real_cgroup_quota_reaches_the_auto_thread_count():
    """The kernel's own files: a child cgroup limited to one core, a process started in it."""
    group = _v1_cpu_root() / f"edge-omen-test-{uuid.uuid4().hex[:8]}"
    group.mkdir()
    try:
        (group / "cpu.cfs_quota_us").write_text("100000")  # one core per 100 ms period
        code = ("import torch; from edge_omen.train.threads import use_threads; "
                "from edge_omen.train.cpu_quota import cpu_quota_cores; use_threads(0); "
                "print(cpu_quota_cores(), torch.get_num_threads())")
        script = f'echo $$ > {group}/cgroup.procs && exec "{sys.executable}" -c "{code}"'
        out = subprocess.run(["sh", "-c", script], capture_output=True, text=True, timeout=120, check=True).stdout
        assert out.split() == ["1.0", "1"]
    finally:
        group.rmdir()
