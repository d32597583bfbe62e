"""A sequence cut anywhere is read up to its last complete chunk and recovered without losing it."""

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader, breakup_chunk

from edge_omen.errors import TruncatedInput
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sequence.recover import recover
from edge_omen.sequence.sample import write_sample_sequence


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    path = write_sample_sequence(tmp_path_factory.mktemp("orig") / "s.mcap", keyframes=12)
    kfs = list(SequenceReader(path).keyframes())
    # (end offset, keyframe markers inside) for every chunk, from the complete file's own index.
    chunks = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        kf_channel = next(c.id for c in summary.channels.values() if c.topic == "/keyframe")
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset)
            chunk = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
            markers = sum(1 for r in breakup_chunk(chunk) if getattr(r, "channel_id", None) == kf_channel)
            chunks.append((ci.chunk_start_offset + ci.chunk_length, markers))
    assert len(chunks) >= 5, "the sample must span several chunks for this test to mean anything"
    return path, kfs, chunks


def _cuts(size, chunks):
    ends = [e for e, _ in chunks]
    return sorted({*range(200, size, max(1, size // 120)), *(e - 1 for e in ends), *ends, *(e + 1 for e in ends),
                   size - 1})


def test_reader_keeps_every_complete_chunk(original, tmp_path):
    path, kfs, chunks = original
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    for cut in _cuts(len(data), chunks):
        torn.write_bytes(data[:cut])
        try:
            reader = SequenceReader(torn)
        except TruncatedInput:
            assert cut < chunks[0][0]  # only a file torn before its metadata has nothing at all
            continue
        got = list(reader.keyframes())
        expected = sum(n for end, n in chunks if end <= cut)
        assert len(got) == expected, cut
        assert not reader.scan_state.complete and reader.scan_state.tail_problem
        for a, b in zip(got, kfs):
            assert (a.timestamp_ns, a.images, a.boxes, a.ego_pose, a.gt_masks) == (
                b.timestamp_ns, b.images, b.boxes, b.ego_pose, b.gt_masks)


def test_recover_rewrites_a_complete_indexed_file(original, tmp_path):
    path, kfs, chunks = original
    data = path.read_bytes()
    torn = tmp_path / "s.mcap.part"
    for cut in _cuts(len(data), chunks)[::7]:
        torn.write_bytes(data[:cut])
        try:
            report = recover(torn, overwrite=True)
        except TruncatedInput:
            continue
        out = tmp_path / "s.mcap"
        assert report.output == str(out) and torn.exists()  # the input is left as it was
        assert report.keyframes == sum(n for end, n in chunks if end <= cut)
        assert 0 <= report.bytes_lost < cut
        assert report.lost_anything and not report.data_end_seen or report.keyframes == len(kfs)
        with open(out, "rb") as f:  # complete: the stock, seeking reader accepts it with CRCs checked
            reader = make_reader(f, validate_crcs=True)
            assert reader.get_summary().statistics.message_count == report.messages
            assert sum(1 for _ in reader.iter_messages()) == report.messages
        fixed = SequenceReader(out)
        again = list(fixed.keyframes())
        assert fixed.scan_state.complete
        assert [(k.timestamp_ns, k.images, k.boxes) for k in again] == [
            (k.timestamp_ns, k.images, k.boxes) for k in kfs[: report.keyframes]]


def test_recover_of_a_complete_file_loses_nothing(original, tmp_path):
    path, kfs, _ = original
    report = recover(path, tmp_path / "copy.mcap")
    assert report.was_complete and not report.lost_anything and report.keyframes == len(kfs)


def test_recover_does_not_replace_an_existing_file_unasked(original, tmp_path, capsys):
    from edge_omen.cli import main

    path, _, _ = original
    torn = tmp_path / "t.mcap.part"
    torn.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    victim = tmp_path / "notes.json"
    victim.write_text("{}")
    assert main(["seq", "recover", str(torn), "--out", str(victim)]) == 73
    assert f"recovery output {victim} already exists" in capsys.readouterr().err and victim.read_text() == "{}"
    assert main(["seq", "recover", str(torn), "--out", str(victim), "--overwrite"]) == 0
    assert victim.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_keyframe_count_agrees_with_the_keyframes_of_whole_and_torn_files(original, tmp_path):
    """A finished file is counted from its summary, a torn one by scanning: both as `keyframes()` gives them."""
    path, kfs, chunks = original
    assert SequenceReader(path).keyframe_count() == len(kfs)
    data = path.read_bytes()
    torn = tmp_path / "t.mcap.part"
    for cut in _cuts(len(data), chunks)[::9]:
        torn.write_bytes(data[:cut])
        try:
            reader = SequenceReader(torn)
        except TruncatedInput:
            continue
        assert reader.keyframe_count() == sum(1 for _ in reader.keyframes(with_images=False, with_gt=False))
