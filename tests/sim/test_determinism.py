"""Same seed and version: byte-identical files, whoever generates them and however many at once."""

from __future__ import annotations

import hashlib
import json

from edge_omen.sequence.reader import SequenceReader
from edge_omen.sim import SIM_VERSION
from edge_omen.sim.generate import MANIFEST, DatasetSpec, generate_dataset, generate_sequence, start_ns
from edge_omen.sim.rig import preset


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_same_seed_gives_identical_files_and_another_seed_does_not(tmp_path):
    spec = DatasetSpec(tmp_path, 2, 21, preset("tiny"), keyframes=3)
    a = list(generate_dataset(spec))
    again = DatasetSpec(tmp_path / "again", 2, 21, preset("tiny"), keyframes=3)
    b = list(generate_dataset(again, jobs=2))
    for x, y in zip(a, b):
        assert _sha(tmp_path / f"{x.sequence_id}.mcap") == _sha(tmp_path / "again" / f"{y.sequence_id}.mcap")
    other = generate_sequence(tmp_path / "other.mcap", DatasetSpec(tmp_path, 1, 22, preset("tiny"), keyframes=3), 0)
    assert _sha(tmp_path / "other.mcap") != _sha(tmp_path / f"{a[0].sequence_id}.mcap")
    generate_sequence(tmp_path / "alone.mcap", spec, 1)
    assert _sha(tmp_path / "alone.mcap") == _sha(tmp_path / f"{a[1].sequence_id}.mcap"), \
        "sequence i must not depend on how many sequences are generated"
    assert other.sequence_id == "sim-22-00000"


def test_metadata_records_version_seed_and_a_start_time_derived_from_the_seed(tmp_path):
    spec = DatasetSpec(tmp_path, 1, 5, preset("tiny"), keyframes=2)
    (summary,) = generate_dataset(spec)
    meta = SequenceReader(summary.path).meta
    assert meta.sim_version == SIM_VERSION and meta.source == "sim" and meta.pose_source == "sim"
    assert meta.start_ns == start_ns(5, 0) and meta.extra["seed"] == "5" and meta.extra["preset"] == "tiny"
    first = next(SequenceReader(summary.path).keyframes(with_images=False))
    assert first.timestamp_ns == meta.start_ns
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    assert manifest["sim_version"] == SIM_VERSION and manifest["sequences"][0]["path"] == "sim-5-00000.mcap"
    assert start_ns(5, 0) != start_ns(6, 0) and start_ns(5, 1) - start_ns(5, 0) == 20 * 10**9
