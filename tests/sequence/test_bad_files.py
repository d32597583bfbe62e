"""Corrupt, foreign and future files are refused with a named reason; a killed writer loses at most one flush."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest
from mcap.reader import make_reader

from edge_omen.errors import BadInput, InputMissing, TruncatedInput, UnsupportedVersion
from edge_omen.sequence import format as fmt
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.recover import recover
from edge_omen.sequence.sample import write_sample_sequence


def test_flipped_byte_in_a_chunk_is_reported_and_recover_skips_only_that_chunk(tmp_path):
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=12)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[victim.chunk_start_offset + victim.chunk_length - 20] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInput, match="corrupt"):
        list(SequenceReader(bad).keyframes())
    report = recover(bad, tmp_path / "fixed.mcap")
    assert len(report.lost_chunks) == 1 and report.lost_chunks[0].offset == victim.chunk_start_offset
    assert report.lost_chunks[0].start_ns == victim.message_start_time
    total = len(list(SequenceReader(path).keyframes()))
    fixed = list(SequenceReader(tmp_path / "fixed.mcap").keyframes(with_images=False))
    assert 0 < len(fixed) < total


def test_a_corrupt_record_length_in_a_whole_file_is_damage_not_a_tear(tmp_path):
    """A length that runs past the end of a file that still ends with MCAP's closing magic was not cut
    off: it is named as damage. Before the sequence's own metadata nothing can be recovered; after it,
    recover keeps what comes before the record."""
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=12)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    for where, offset in (("header", 8), ("chunk", chunks[len(chunks) // 2].chunk_start_offset)):
        data = bytearray(path.read_bytes())
        data[offset + 8] ^= 0x01  # the top byte of the record's 8-byte length
        bad = tmp_path / f"{where}.mcap"
        bad.write_bytes(bytes(data))
        if where == "header":
            with pytest.raises(BadInput) as e:
                SequenceReader(bad)
            assert "record at byte 8 (HEADER) claims" in e.value.message and "not cut off" in e.value.message
            assert "before its edge_omen.sequence record" in e.value.message
            assert "nothing in it can be recovered" in e.value.hint
            continue
        with pytest.raises(BadInput) as e:
            list(SequenceReader(bad).keyframes(with_images=False))
        assert not isinstance(e.value, TruncatedInput) and f"record at byte {offset} (CHUNK) claims" in e.value.message
        assert "seq recover" in e.value.hint
        report = recover(bad, tmp_path / "fixed.mcap")
        assert "a corrupt length" in report.tail_problem and report.length_corrupt
        kept = list(SequenceReader(tmp_path / "fixed.mcap").keyframes(with_images=False))
        assert 0 < len(kept) < 12
    cut = tmp_path / "cut.mcap"  # without the closing magic the same record is a tear, as before
    cut.write_bytes(path.read_bytes()[:chunks[len(chunks) // 2].chunk_start_offset + 100])
    reader = SequenceReader(cut)
    assert 0 < len(list(reader.keyframes(with_images=False))) < 12
    assert reader.scan_state is not None and "is cut off by the end of the file" in reader.scan_state.tail_problem
    assert not reader.scan_state.length_corrupt


def test_a_torn_file_read_for_training_or_scoring_is_named_on_the_log(tmp_path, caplog):
    from edge_omen.metrics.evaluate import read_sequence
    from edge_omen.train.data import build_index

    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=12)
    whole = read_sequence(path)
    assert "torn" not in caplog.text
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    caplog.set_level("WARNING", logger="edge_omen.sequence")
    part = read_sequence(cut)
    assert 0 < len(part.timestamps_ns) < len(whole.timestamps_ns)
    assert f"event=torn_sequence path={cut} keyframes={len(part.timestamps_ns)}" in caplog.text
    caplog.clear()
    index = build_index(cut, ["car"])
    assert len(index.timestamps_ns) == len(part.timestamps_ns) and "event=torn_sequence" in caplog.text


def test_missing_and_foreign_files(tmp_path):
    with pytest.raises(InputMissing):
        SequenceReader(tmp_path / "nope.mcap")
    (tmp_path / "text.mcap").write_text("hello")
    with pytest.raises(BadInput, match="not an MCAP file"):
        SequenceReader(tmp_path / "text.mcap")
    from mcap.writer import Writer

    with open(tmp_path / "plain.mcap", "wb") as f:  # a valid MCAP that is not an edge-omen sequence
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(BadInput, match="not an edge-omen sequence"):
        SequenceReader(tmp_path / "plain.mcap")


def test_unknown_major_version_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(fmt, "FORMAT_VERSION", "2.0")
    path = write_sample_sequence(tmp_path / "future.mcap", keyframes=1)
    monkeypatch.undo()
    with pytest.raises(UnsupportedVersion, match="format version 2.0 is not supported"):
        SequenceReader(path)
    monkeypatch.setattr(fmt, "FORMAT_VERSION", "1.7")  # a newer minor version is fine
    path = write_sample_sequence(tmp_path / "minor.mcap", keyframes=1)
    monkeypatch.undo()
    assert SequenceReader(path).meta.format_version == "1.7"


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np, cv2
    from edge_omen.sequence.records import Pose, SequenceMeta
    from edge_omen.sequence.sample import sample_cameras
    from edge_omen.sequence.writer import SequenceWriter
    cams = sample_cameras(32, 24)
    meta = SequenceMeta(sequence_id="k", source="drive", cameras=tuple(c.name for c in cams))
    ok, jpg = cv2.imencode(".jpg", np.zeros((24, 32, 3), np.uint8))
    w = SequenceWriter(sys.argv[1], meta, cams, flush_interval_s=1.0)
    for i in range(10_000):
        t = i * 500_000_000
        for c in cams:
            w.write_image(c.name, t, jpg.tobytes())
        w.write_pose(t, Pose.identity())
        w.write_keyframe(t, {c.name: t for c in cams}, boxes=[])
        print(i, flush=True)
        time.sleep(0.01)
""")


def test_sigkill_of_a_writer_loses_at_most_the_last_flush_interval(tmp_path):
    path = tmp_path / "k.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    written = -1
    while written < 25:
        written = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    part = tmp_path / "k.mcap.part"
    assert part.exists() and not path.exists()
    got = list(SequenceReader(part).keyframes())
    # flush every 1 s of recorded time = every 2 keyframes at 2 Hz; the cut may land anywhere after
    # keyframe `written`, so at most the keyframes of one flush interval (plus the one in flight) are gone.
    assert written - 3 <= len(got) - 1 <= written + 50
    assert [k.index for k in got] == list(range(len(got)))
