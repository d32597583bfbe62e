"""SIM_VERSION must change when the world does: the world's fingerprint is pinned per version.

If this fails after you changed the world, its sampling or its rendering: bump SIM_VERSION
(edge_omen/sim/__init__.py, policy in docs/sim.md) and pin the new fingerprint here. If it fails and
you changed nothing, this platform's numerics differ from the one that pinned it: say so in an issue.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile

import pytest

from edge_omen.errors import EdgeOmenError
from edge_omen.sim import SIM_VERSION
from edge_omen.sim.fingerprint import sequence_fingerprint, world_fingerprint
from edge_omen.sim.generate import MANIFEST, DatasetSpec, current_manifest, generate_dataset, generate_sequence
from edge_omen.sim.rig import preset

FINGERPRINTS = {
    "1.0": "b545922b968143e8",
    "1.1": "f3dee37c8f5fbad4",  # planned stops end; walkers leave the pavement's end; parked bodies passed
}


def test_the_world_of_this_version_is_the_one_pinned():
    got = world_fingerprint()
    assert SIM_VERSION in FINGERPRINTS, f"pin SIM_VERSION {SIM_VERSION}'s fingerprint: {got}"
    assert got == FINGERPRINTS[SIM_VERSION], (
        f"the simulated world changed (fingerprint {got}, pinned {FINGERPRINTS[SIM_VERSION]}) but SIM_VERSION is "
        f"still {SIM_VERSION}: bump it and pin the new fingerprint")


def test_the_fingerprint_sees_a_different_sequence(tmp_path):
    spec = DatasetSpec(tmp_path, 1, 99, preset("tiny"), keyframes=4)
    same = generate_sequence(tmp_path / "same.mcap", spec, 0)
    other = generate_sequence(tmp_path / "other.mcap", spec, 1)
    assert sequence_fingerprint(same.path) == world_fingerprint() != sequence_fingerprint(other.path)


def test_only_a_folder_written_by_todays_world_is_reused(tmp_path):
    out = tmp_path / "d"
    list(generate_dataset(DatasetSpec(out, 1, 5, preset("tiny"), keyframes=2)))
    doc = current_manifest(out)
    assert doc is not None and doc["world_fingerprint"] == world_fingerprint() and len(doc["sequences"]) == 1
    old = json.loads((out / MANIFEST).read_text())
    for stale in ({**old, "world_fingerprint": "0123456789abcdef"}, {k: v for k, v in old.items()
                                                                       if k != "world_fingerprint"},
                  {**old, "sim_version": "0.9"}):
        (out / MANIFEST).write_text(json.dumps(stale))
        assert current_manifest(out) is None
    (out / MANIFEST).write_text("{ truncated")
    assert current_manifest(out) is None
    assert current_manifest(tmp_path / "missing") is None


def test_parallel_generation_after_the_parent_rendered_finishes(tmp_path):
    """The fingerprint renders in the parent before a pool starts; children forked from it used to hang
    forever on OpenCV's thread pool (an experiment stopped at its first folder)."""
    code = ("import sys; from pathlib import Path; from edge_omen.sim.fingerprint import world_fingerprint; "
            "from edge_omen.sim.generate import DatasetSpec, generate_dataset; from edge_omen.sim.rig import preset; "
            "world_fingerprint(); "
            "print(len(list(generate_dataset(DatasetSpec(Path(sys.argv[1]), 2, 3, preset('tiny'), keyframes=2), "
            "jobs=2))))")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["2"] and current_manifest(tmp_path) is not None


def test_an_unwritable_temporary_directory_is_named(tmp_path, monkeypatch):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    monkeypatch.setattr(tempfile, "tempdir", str(not_a_dir))
    with pytest.raises(EdgeOmenError, match="edge-omen-fingerprint"):
        world_fingerprint.__wrapped__()  # the cached value would not touch the disk
