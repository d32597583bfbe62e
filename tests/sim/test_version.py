"""SIM_VERSION must change when the world does: a fingerprint of a tiny sequence is pinned per version.

If this fails after you changed the world, its sampling or its rendering: bump SIM_VERSION
(edge_omen/sim/__init__.py, policy in docs/sim.md) and pin the new fingerprint here. If it fails and
you changed nothing, this platform's numerics differ from the one that pinned it: say so in an issue.
"""

from __future__ import annotations

import hashlib

import numpy as np

from edge_omen.sequence.reader import SequenceReader
from edge_omen.sim import SIM_VERSION
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset

FINGERPRINTS = {
    "1.0": "b545922b968143e8",
}


def fingerprint(path) -> str:
    """Boxes to 1 cm, visibility to 0.1, mask pixel counts per id, image levels to 1 grey level."""
    h = hashlib.sha256()
    for kf in SequenceReader(path).keyframes():
        for b in sorted(kf.gt_boxes, key=lambda b: b.track_id):
            h.update(f"{b.track_id} {b.label} {b.center[0]:.2f} {b.center[1]:.2f} {b.size[0]:.2f} {b.yaw:.2f} "
                     f"{b.velocity[0]:.2f} {b.visibility:.1f};".encode())
        for cam in sorted(kf.cameras):
            ids, counts = np.unique(kf.mask(cam), return_counts=True)
            h.update(f"{cam} {ids.tolist()} {counts.tolist()} {kf.image(cam).mean():.0f};".encode())
    return h.hexdigest()[:16]


def test_the_world_of_this_version_is_the_one_pinned(tmp_path):
    s = generate_sequence(tmp_path / "v.mcap", DatasetSpec(tmp_path, 1, 99, preset("tiny"), keyframes=4), 0)
    got = fingerprint(s.path)
    assert SIM_VERSION in FINGERPRINTS, f"pin SIM_VERSION {SIM_VERSION}'s fingerprint: {got}"
    assert got == FINGERPRINTS[SIM_VERSION], (
        f"the simulated world changed (fingerprint {got}, pinned {FINGERPRINTS[SIM_VERSION]}) but SIM_VERSION is "
        f"still {SIM_VERSION}: bump it and pin the new fingerprint")
