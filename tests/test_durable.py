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
