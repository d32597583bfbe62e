"""Files and folders this user may not read or write: one line naming the file and the way out, never a
traceback. Root reads and writes everything, so as root the commands run with CAP_DAC_OVERRIDE and
CAP_DAC_READ_SEARCH dropped (setpriv), which makes the file modes apply to root too."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from edge_omen.errors import EXIT_BAD_INPUT, EXIT_CANT_CREATE, EXIT_CONFIG, EXIT_IO
from edge_omen.sequence.sample import write_sample_sequence
from edge_omen.store.store import Store

from store_helpers import record

if os.geteuid() == 0:
    SETPRIV = shutil.which("setpriv")
    PREFIX = [SETPRIV, "--bounding-set", "-dac_override,-dac_read_search", "--inh-caps=-all"] if SETPRIV else None
else:
    PREFIX = []
pytestmark = pytest.mark.skipif(PREFIX is None, reason="running as root without setpriv to drop its file access")

# Runs many commands in one interpreter (one torch import): each one's exit code and stderr, as JSON.
RUNNER = """
import io, json, sys
from edge_omen.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    sys.stdout, sys.stderr = io.StringIO(), io.StringIO()
    code = main(argv)
    out.append([code, sys.stderr.getvalue(), sys.stdout.getvalue()])
sys.__stdout__.write(json.dumps(out))
"""


def run_unprivileged(*argvs):
    proc = subprocess.run([*PREFIX, sys.executable, "-c", RUNNER, json.dumps(argvs)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    d = tmp_path_factory.mktemp("perm")
    seq = write_sample_sequence(d / "seq.mcap", keyframes=2)
    for name, src in (("locked.mcap", seq), ("locked.pt", None), ("locked.pack", None), ("locked.toml", None)):
        if src is not None:
            shutil.copy(src, d / name)
        else:
            (d / name).write_bytes(b"x" * 64)
    (d / "folder").mkdir()
    shutil.copy(seq, d / "folder" / "a.mcap")
    (d / "trust").mkdir()
    (d / "trust" / "fleet.pub").write_text("a key this user may not list")
    with Store(d / "store", quota_bytes=10**9) as s:
        record(s, "seq-0", keyframes=2)
    (d / "readonly").mkdir()
    Store(d / "recording", quota_bytes=10**9).close()
    os.chmod(d / "recording" / "sequences", 0o555)  # the catalog can be written, the sequence files cannot
    for name in ("locked.mcap", "locked.pt", "locked.pack", "locked.toml"):
        os.chmod(d / name, 0)
    os.chmod(d / "folder", 0)
    os.chmod(d / "trust", 0)
    for p in [d / "store", *(d / "store").rglob("*"), d / "readonly"]:
        os.chmod(p, 0o555 if p.is_dir() else 0o444)
    yield d
    for p in [d / "folder", d / "trust", d / "recording" / "sequences", d / "store", *(d / "store").rglob("*"), d / "readonly"]:
        os.chmod(p, 0o755)


def test_unreadable_inputs_and_unwritable_outputs_are_named(place):
    d = str(place)
    cases = [
        (["predict", "--model", f"{d}/locked.pt", "--sequence", f"{d}/seq.mcap"], EXIT_BAD_INPUT,
         f"cannot read model checkpoint {d}/locked.pt: Permission denied (check its owner and mode)"),
        (["pack", "verify", f"{d}/locked.pack", "--trust", d], EXIT_BAD_INPUT, f"cannot read pack {d}/locked.pack"),
        (["pack", "verify", f"{d}/seq.mcap", "--trust", f"{d}/trust"], EXIT_BAD_INPUT,
         f"cannot read trust store {d}/trust: Permission denied"),  # not 'unknown key' for every pack
        (["sim", "mix", f"{d}/folder"], EXIT_BAD_INPUT, f"cannot read folder {d}/folder: Permission denied"),
        (["seq", "info", f"{d}/locked.mcap"], EXIT_BAD_INPUT, f"cannot read sequence file {d}/locked.mcap"),
        (["--config", f"{d}/locked.toml", "status"], EXIT_CONFIG, f"cannot read config file {d}/locked.toml"),
        (["sim", "preview", f"{d}/seq.mcap", "--out", f"{d}/readonly/p.png"], EXIT_CANT_CREATE,
         f"cannot write {d}/readonly/p.png: Permission denied"),  # the file asked for, not its temporary name
        (["sim", "generate", "--out", f"{d}/readonly/x", "--sequences", "1", "--seed", "1", "--preset", "tiny"],
         EXIT_CANT_CREATE, f"cannot write {d}/readonly/x"),
        (["store", "--root", f"{d}/store", "pin", "seq-0"], EXIT_CANT_CREATE,
         f"cannot write store catalog {d}/store/catalog.sqlite: attempt to write a readonly database (run as "
         "the user that owns the store"),
        (["store", "--root", f"{d}/store", "recover"], EXIT_CANT_CREATE,
         f"cannot open {d}/store/recording.lock: Permission denied (run as the user that owns the store"),
    ]
    results = run_unprivileged(*[argv for argv, _, _ in cases])
    for (argv, code, message), (got, err, _) in zip(cases, results):
        assert got == code and message in err, (argv, got, err)
        assert "Traceback" not in err and err.count("edge-omen: error:") == 1, (argv, err)


def test_a_user_who_may_read_the_store_but_not_write_it_inspects_it(place):
    """The service's group reads the state (0750/0640) but does not own it; SQLite's WAL wants to write
    even to read, so inspection opens the catalog read-only: with no writer (no -wal file) as an
    immutable file, and beside a live writer through its WAL, whose last commit it sees."""
    d = str(place)
    st = ["--set", f"store.root={d}/store", "--set", f"paths.state_dir={d}/readonly"]
    inspect = [["store", "--root", f"{d}/store", "ls", "--json"], ["store", "--root", f"{d}/store", "du", "--json"],
               ["store", "--root", f"{d}/store", "show", "seq-0"], [*st, "jobs", "ls"], [*st, "buffer", "ls"]]
    results = run_unprivileged(*inspect)
    assert [code for code, _, _ in results] == [0] * len(inspect), results
    assert [r["id"] for r in json.loads(results[0][2])] == ["seq-0"] and json.loads(results[1][2])["sequences"] == 1
    assert "seq-0" in results[2][2] and results[3][2] == "(no jobs)\n"
    assert sorted(p.name for p in (place / "store").iterdir()) == \
        ["catalog.sqlite", "labels", "quarantine", "sequences"]  # nothing made
    with Store(place / "store", quota_bytes=10**9) as writer:  # the daemon, recording
        record(writer, "seq-1", index=1, keyframes=2)
        assert (place / "store" / "catalog.sqlite-wal").exists()
        [(code, err, out)] = run_unprivileged(inspect[0])
        assert code == 0 and [r["id"] for r in json.loads(out)] == ["seq-0", "seq-1"], err
        writer.delete("seq-1")


# Opens the store read-only, lists it, waits for a line, lists it again with the same Store.
LONG_READER = """
import sys
from edge_omen.store.store import Store
with Store(sys.argv[1], quota_bytes=10**9, read_only=True) as s:
    print(",".join(r.id for r in s.catalog.sequences()), flush=True)
    sys.stdin.readline()
    print(",".join(r.id for r in s.catalog.sequences()), flush=True)
"""


def test_a_reader_opened_before_a_writer_starts_sees_what_the_writer_commits(place):
    """With no writer the catalog is read as an immutable file, which skips any WAL; a writer that
    starts while the reader is open commits into its WAL, so the reader must switch to reading it."""
    root = place / "store"
    assert not (root / "catalog.sqlite-wal").exists()
    reader = subprocess.Popen([*PREFIX, sys.executable, "-c", LONG_READER, str(root)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline() == "seq-0\n", reader.stderr.read()
        with Store(root, quota_bytes=10**9) as writer:
            record(writer, "seq-2", index=2, keyframes=2)
            assert (root / "catalog.sqlite-wal").exists()
            out, err = reader.communicate("go\n", timeout=120)
            writer.delete("seq-2")
    finally:
        reader.kill()
    assert reader.returncode == 0 and out.splitlines()[-1] == "seq-0,seq-2", err

def test_recording_into_a_folder_it_may_not_write_says_so_once_and_exits_74(place):
    """A read-only mount or a wrong owner: every sequence fails to start. The recorder keeps trying (the
    fault may clear), says it once, and `record` ends with exit 74 and the last error, not 0."""
    d = str(place)
    [(code, err, _)] = run_unprivileged(["--set", f"store.root={d}/recording", "--set", "sim.preset=tiny", "--set",
                                      "sim.speed=8", "record", "--duration", "2"])
    assert code == EXIT_IO, err
    assert err.count("event=sequence_open_failed") == 1 and "Traceback" not in err, err
