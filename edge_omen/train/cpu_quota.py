"""How many cores of CPU time the cgroups above this process allow it (systemd's CPUQuota=, a container's
--cpus): a bandwidth limit the affinity mask does not show.

A trainer that counts cores from the affinity mask alone starts one thread per core; under a quota of one
core on a two-core machine both threads run until the period's budget is spent and then stall together,
and the tuner's /proc/stat reading sees the stalled cores as idle. The limit is read once, from cgroup v2
(`cpu.max`) or the v1 cpu controller (`cpu.cfs_quota_us` / `cpu.cfs_period_us`), at the process's own
cgroup and every ancestor up to the mount: the smallest limit on the way is the one that binds.
"""

from __future__ import annotations

from pathlib import Path


def _limit(directory: Path) -> float | None:
    """Cores allowed by this one cgroup's own setting, None where it sets none (or the file is unreadable)."""
    try:
        if (directory / "cpu.max").exists():
            quota, _, period = (directory / "cpu.max").read_text().strip().partition(" ")
            return None if quota == "max" else int(quota) / int(period or 100000)
        if (directory / "cpu.cfs_quota_us").exists():
            quota_us = int((directory / "cpu.cfs_quota_us").read_text())
            period_us = int((directory / "cpu.cfs_period_us").read_text())
            return None if quota_us < 0 else quota_us / period_us
    except (OSError, ValueError, ZeroDivisionError):
        return None  # a limit we cannot read is not one we can honour; the affinity mask still applies
    return None


def _mounts(mountinfo: str) -> list[tuple[str, Path, bool]]:
    """(root inside the hierarchy, mount point, is v2) of every cgroup v2 and v1-cpu mount."""
    found = []
    for line in mountinfo.splitlines():
        head, sep, tail = line.partition(" - ")
        fields, rest = head.split(), tail.split()
        if not sep or len(fields) < 5 or len(rest) < 3:
            continue
        if rest[0] == "cgroup2" or (rest[0] == "cgroup" and "cpu" in rest[2].split(",")):
            found.append((fields[3], Path(fields[4]), rest[0] == "cgroup2"))
    return found


def cpu_quota_cores(proc: Path = Path("/proc/self")) -> float | None:
    """The tightest CPU bandwidth limit on this process, in cores (1.5 = 150 % of one core); None: none
    set, or no cgroup information to read (not Linux, /proc not mounted)."""
    try:
        membership = (proc / "cgroup").read_text()
        mountinfo = (proc / "mountinfo").read_text()
    except OSError:
        return None
    paths = {}  # v2: the "0::" line; v1: the line whose controllers include cpu
    for line in membership.splitlines():
        hid, _, rest = line.partition(":")
        controllers, _, path = rest.partition(":")
        if hid == "0" and not controllers:
            paths[True] = path
        elif "cpu" in controllers.split(","):
            paths[False] = path
    limits = []
    for root, mount_point, v2 in _mounts(mountinfo):
        path = paths.get(v2)
        if path is None or not (path == root or path.startswith(root.rstrip("/") + "/")):
            continue
        directory = mount_point / path[len(root.rstrip("/")):].lstrip("/")
        while True:
            cores = _limit(directory)
            if cores is not None:
                limits.append(cores)
            if directory == mount_point or mount_point not in directory.parents:
                break
            directory = directory.parent
    return min(limits) if limits else None
