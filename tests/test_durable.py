import errno
import os

import pytest

from edge_omen import durable
from edge_omen.errors import DiskError, OutputError


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "state.json"
    durable.atomic_write_json(p, {"a": 1})
    durable.atomic_write_json(p, {"a": 2})
    assert p.read_text() == '{\n  "a": 2\n}\n'
    assert os.listdir(tmp_path) == ["state.json"]


def test_atomic_write_fsyncs_file_and_directory_before_returning(tmp_path, monkeypatch):
    calls = []
    real_fsync = os.fsync

    def spy(fd):
        calls.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", spy)
    durable.atomic_write(tmp_path / "x", b"1")
    assert calls[0].endswith(".tmp") and calls[-1] == tmp_path.name  # file data, then the rename


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "x"
    durable.atomic_write(p, b"old")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(DiskError, match="disk full while writing"):
        durable.atomic_write(p, b"new")
    monkeypatch.undo()
    assert p.read_bytes() == b"old" and os.listdir(tmp_path) == ["x"]


def test_missing_directory_is_a_named_error(tmp_path):
    with pytest.raises(OutputError, match="directory does not exist"):
        durable.atomic_write(tmp_path / "no" / "x", b"1")
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match="it is a directory"):
        durable.atomic_write(tmp_path / "d", b"1")
    assert os.listdir(tmp_path / "d") == [] and sorted(os.listdir(tmp_path)) == ["d"]  # no temp file left
    if os.path.isdir("/proc/self"):  # a folder that exists but takes no new files: not "does not exist"
        with pytest.raises(OutputError, match="/proc/self does not allow new files"):
            durable.atomic_write("/proc/self/edge-omen-test", b"1")


def _state(directory):
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())}


def test_power_cut_at_every_point_of_an_atomic_write_leaves_old_or_new(tmp_path):
    p = tmp_path / "x"
    durable.atomic_write(p, b"old")
    with durable.simulate(durable.Faults()) as probe:
        durable.atomic_write(p, b"new")
    total = probe.ops
    assert total >= 4
    for cut in range(1, total + 1):
        durable.atomic_write(p, b"old")
        faults = durable.Faults(cut_at_op=cut)
        with pytest.raises(durable.PowerCut), durable.simulate(faults):
            durable.atomic_write(p, b"new")
        faults.cut()
        assert _state(tmp_path) in ({"x": b"old"}, {"x": b"new"}), cut


def test_power_cut_drops_unsynced_data_and_unsynced_renames(tmp_path):
    faults = durable.Faults()
    with durable.simulate(faults):
        with durable.create_file(tmp_path / "a") as f:
            f.write(b"durable")
            durable.fsync_file(f)
            f.write(b" lost")
        durable.fsync_dir(tmp_path)
        with durable.create_file(tmp_path / "b") as f:  # created, but its directory never fsynced
            f.write(b"gone")
            durable.fsync_file(f)
        os.replace(tmp_path / "a", tmp_path / "c")  # a rename outside the layer is not made durable...
        faults.after_replace(("replace", str(tmp_path / "a"), str(tmp_path / "c"), None))
    faults.cut()
    assert _state(tmp_path) == {"a": b"durable"}


def test_unlink_is_undone_unless_the_directory_was_fsynced(tmp_path):
    (tmp_path / "keep").write_bytes(b"1")
    (tmp_path / "drop").write_bytes(b"2")
    faults = durable.Faults()
    with durable.simulate(faults):
        assert durable.durable_unlink(tmp_path / "drop")
    faults.cut()
    assert _state(tmp_path) == {"keep": b"1"}


def test_enospc_is_injected_and_named(tmp_path):
    with durable.simulate(durable.Faults(enospc_after_bytes=10)):
        with pytest.raises(DiskError, match="disk full"):
            durable.atomic_write(tmp_path / "x", b"0123456789abcdef")
    assert list(tmp_path.iterdir()) == []


def test_make_dirs_names_a_file_in_the_way_instead_of_a_missing_directory(tmp_path):
    from edge_omen.errors import OutputError

    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match=f"{tmp_path / 'f'} is a file, not a folder"):
        durable.make_dirs(tmp_path / "f")
    with pytest.raises(OutputError, match=f"cannot create the folder {tmp_path / 'f' / 'a' / 'b'}: {tmp_path / 'f'} is a file"):
        durable.make_dirs(tmp_path / "f" / "a" / "b")
    assert (tmp_path / "f").read_text() == "x" and durable.make_dirs(tmp_path / "d" / "e").is_dir()


def test_a_copy_that_fills_the_disk_names_the_copy_and_leaves_neither_it_nor_a_temp(tmp_path):
    src = tmp_path / "store" / "seq.mcap"
    src.parent.mkdir()
    src.write_bytes(os.urandom(50_000))
    out = tmp_path / "out"
    out.mkdir()
    with durable.simulate(durable.Faults(enospc_after_bytes=10_000)), pytest.raises(DiskError) as e:
        durable.atomic_copy(src, out / "seq.mcap")
    assert f"disk full while writing {out / 'seq.mcap'}" in str(e.value)  # not the store's own file
    assert list(out.iterdir()) == [] and src.stat().st_size == 50_000
    durable.atomic_copy(src, out / "seq.mcap")
    assert (out / "seq.mcap").read_bytes() == src.read_bytes()
