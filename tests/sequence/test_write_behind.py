import errno
import hashlib
import io
import os
import threading

import pytest

from edge_omen import durable
from edge_omen.sequence.write_behind import WriteBehindFile


class Synced(durable.Faults):
    """Remembers the file size at every fsync."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.sizes: list[int] = []

    def after_fsync(self, f):
        super().after_fsync(f)
        self.sizes.append(os.fstat(f.fileno()).st_size)


def test_bytes_hash_and_position_are_those_of_a_plain_write(tmp_path):
    blocks = [os.urandom(n) for n in (1, 70_000, 3, 1 << 20, 0, 12_345)]
    f = WriteBehindFile(durable.create_file(tmp_path / "a"), max_pending_bytes=100_000)
    for b in blocks:
        assert f.write(b) == len(b)
    assert f.tell() == sum(map(len, blocks))
    f.sync()
    f.close()
    data = (tmp_path / "a").read_bytes()
    assert data == b"".join(blocks)
    assert f.sha256.hexdigest() == hashlib.sha256(data).hexdigest()


def test_a_hand_off_returns_once_the_one_before_is_fsynced(tmp_path):
    with durable.simulate(Synced()) as disk:
        f = WriteBehindFile(durable.create_file(tmp_path / "a"))
        f.write(b"x" * 100)
        f.hand_off()  # the first: nothing before it to wait for
        f.write(b"y" * 50)
        f.hand_off()
        assert disk.sizes and disk.sizes[0] == 100  # the first hand-off's bytes are durable
        f.write(b"z" * 7)
        f.sync()
        assert disk.sizes[-1] == 157
        f.close()


def test_a_full_disk_on_the_thread_is_raised_to_the_writer(tmp_path):
    with durable.simulate(durable.Faults(enospc_after_bytes=1000)):
        f = WriteBehindFile(durable.create_file(tmp_path / "a"))
        f.write(b"a" * 600)
        f.write(b"b" * 600)  # fails on the thread
        with pytest.raises(OSError) as e:
            f.sync()
        assert e.value.errno == errno.ENOSPC
        with pytest.raises(OSError):  # and keeps failing: nothing after a failed write may land
            f.write(b"c")
        f.close()
    assert (tmp_path / "a").read_bytes() == b"a" * 600 + b"b" * 400  # what a full disk takes, nothing more


def test_after_close_a_write_or_sync_is_refused_instead_of_waiting_for_a_thread_that_is_gone(tmp_path):
    f = WriteBehindFile(durable.create_file(tmp_path / "a"))
    f.write(b"a" * 10)
    f.close()
    done = []

    def late():  # what a writer's abandon() after a failed close does
        for op in (lambda: f.write(b"b"), f.sync, f.hand_off, f.flush):
            with pytest.raises(ValueError, match="closed"):
                op()
            done.append(op)
        f.close()  # a second close lets go too

    t = threading.Thread(target=late, daemon=True)
    t.start()
    t.join(timeout=10)
    assert len(done) == 4 and not t.is_alive()
    assert (tmp_path / "a").read_bytes() == b"a" * 10


def test_a_power_cut_on_the_thread_is_raised_to_the_writer(tmp_path):
    with durable.simulate(durable.Faults(cut_at_op=3)):  # create, write, then the second write
        f = WriteBehindFile(durable.create_file(tmp_path / "a"))
        f.write(b"a")
        f.write(b"b")
        with pytest.raises(durable.PowerCut):
            f.sync()
        f.close()


class Gate(io.RawIOBase):
    """A file whose writes wait until the test opens the gate."""

    def __init__(self):
        self.open, self.got = threading.Event(), []

    def writable(self):
        return True

    def write(self, b):
        self.open.wait(10)
        self.got.append(bytes(b))
        return len(b)


def test_a_slow_disk_blocks_the_writer_once_the_pending_bytes_reach_the_bound():
    gate = Gate()
    f = WriteBehindFile(gate, max_pending_bytes=1000)  # type: ignore[arg-type]
    f.write(b"a" * 600)  # taken by the thread, which now waits at the gate
    f.write(b"b" * 600)  # 1200 pending: over the bound
    third = threading.Thread(target=f.write, args=(b"c" * 10,))
    third.start()
    third.join(0.3)
    assert third.is_alive()  # blocked: the disk has not taken anything yet
    gate.open.set()
    third.join(5)
    assert not third.is_alive()
    f.close()
    assert b"".join(gate.got) == b"a" * 600 + b"b" * 600 + b"c" * 10
