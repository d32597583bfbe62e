"""A disk that is really full: a small tmpfs mounted in a mount namespace of the test's own
(`unshare -m`, so nothing outlives the test), for the paths that fault injection cannot reach: SQLite's
own writes, a lock file, the close of a buffered file. Needs root (CAP_SYS_ADMIN); skipped without it."""

import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from edge_omen.errors import DiskError
from edge_omen.store.store import Store

from store_helpers import record


def _can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                           capture_output=True)
    return probe.returncode == 0


small_disk = pytest.mark.skipif(not _can_mount(), reason="needs root and unshare to mount a small tmpfs")
EDGE_OMEN = [sys.executable, "-m", "edge_omen"]


def on_small_disk(tmp_path, size: str, script: str) -> subprocess.CompletedProcess:
    """Run `script` (sh) with a tmpfs of `size` at $D; $E runs edge-omen. The tmpfs goes with the namespace."""
    disk = tmp_path / "disk"
    disk.mkdir()
    body = f"mount -t tmpfs -o size={size} tmpfs {disk} || exit 90\nD={disk}\nE='{' '.join(EDGE_OMEN)}'\n"
    proc = subprocess.run(["unshare", "-m", "sh", "-c", body + textwrap.dedent(script)], capture_output=True,
                          text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode != 90, proc.stderr
    return proc


def test_a_catalog_that_cannot_grow_is_a_disk_error_and_the_transaction_is_gone(tmp_path):
    """SQLITE_FULL (here from max_page_count, which SQLite reports as a full disk) inside a transaction
    or at its COMMIT is the DiskError callers handle for files, and leaves no transaction open."""
    with Store(tmp_path / "s", quota_bytes=10**9) as store:
        record(store, "a", 0, keyframes=2)
        db = store.catalog.db
        db.execute(f"PRAGMA max_page_count = {db.execute('PRAGMA page_count').fetchone()[0]}")
        with pytest.raises(DiskError, match="disk full while writing the store catalog"):
            with store.catalog.transaction():
                db.executemany("INSERT INTO alarms VALUES (?, ?, 0)", [(f"x{i}", "y" * 2000) for i in range(500)])
        assert not db.in_transaction and [r.id for r in store.catalog.sequences()] == ["a"]


@small_disk
def test_recording_on_a_disk_smaller_than_the_watermarks_evicts_and_never_fills_it(tmp_path):
    """The default watermarks (5 GiB low) on a 1 MB disk: every pass evicts down to the newest sequence.
    The catalog's WAL grows ~4 MB before SQLite reuses it, so retention gives it back first; before
    it did, the WAL filled this disk within a minute of drive."""
    proc = on_small_disk(tmp_path, "1m", """
        $E --set store.root=$D/store --set paths.state_dir=$D/state --set sim.preset=tiny --set sim.speed=8 \\
           --set sequence.duration_s=2 record --duration 6 || exit $?
        ls $D/store/sequences
        $E --set store.root=$D/store store verify
    """)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "0 disk errors" in proc.stdout and "Traceback" not in proc.stderr
    assert "event=retention_evicted" in proc.stderr and "why=low_space" in proc.stderr
    kept = [n for n in proc.stdout.split() if n.endswith(".mcap")]
    assert len(kept) == 1 and "0 bad" in proc.stdout and "catalog: ok" in proc.stdout


@small_disk
def test_a_disk_that_fills_during_a_recording_is_said_in_lines_and_loses_no_finished_sequence(tmp_path):
    """Another process takes every free byte while the recorder runs: its writes and the catalog's fail
    as one-line disk errors (no traceback), `record` exits 74, and what it had finished is intact."""
    proc = on_small_disk(tmp_path, "8m", """
        A="--set store.root=$D/store --set paths.state_dir=$D/state --set sim.preset=tiny --set sim.speed=4 \\
           --set sequence.duration_s=2 --set store.free_low_bytes=1000000 --set store.free_high_bytes=2000000 \\
           --set store.reserve_bytes=262144"
        (while [ "$(ls $D/store/sequences/ 2>/dev/null | grep -c '\\.mcap$')" -lt 3 ]; do sleep 0.1; done
         dd if=/dev/zero of=$D/filler bs=64k 2>/dev/null; echo "disk filled") &
        $E $A record --duration 10
        echo "record exited $?"
        wait
        rm $D/filler
        $E $A store recover && $E $A store verify
    """)
    assert "disk filled" in proc.stdout and "record exited 74" in proc.stdout, proc.stdout + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "disk full while writing" in proc.stderr
    assert proc.returncode == 0 and "0 bad" in proc.stdout and "catalog: ok" in proc.stdout, proc.stdout
    # the reserve let retention evict the oldest drives, and recording went on in the room they left
    after = proc.stderr[proc.stderr.index("event=reserve_released"):]
    assert "event=retention_evicted" in after and "event=sequence_finished" in after, proc.stderr[-3000:]


@small_disk
def test_generate_on_a_full_disk_says_so_and_leaves_no_half_file(tmp_path):
    proc = on_small_disk(tmp_path, "300k", """
        $E sim generate --out $D/d --sequences 6 --seed 1 --preset tiny
        echo "exited $?"
        ls $D/d
    """)
    assert "exited 74" in proc.stdout and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\\n") == 0 and "disk full while writing" in proc.stderr
    files = proc.stdout.split()
    assert "dataset.json" in files and not [f for f in files if f.endswith(".part")]
    assert 1 <= len([f for f in files if f.endswith(".mcap")]) < 6


@small_disk
def test_a_store_on_a_disk_already_full_is_one_line(tmp_path):
    proc = on_small_disk(tmp_path, "256k", """
        dd if=/dev/zero of=$D/filler bs=64k 2>/dev/null
        $E --set store.root=$D/store --set paths.state_dir=$D/state --set sim.preset=tiny record --duration 2
    """)
    assert proc.returncode == 74 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "disk full while writing the store catalog" in proc.stderr
