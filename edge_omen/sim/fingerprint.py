"""A short hash of one fixed tiny sequence: the witness that SIM_VERSION names the world that runs.

SIM_VERSION alone cannot tell data written before a world change from data written after it when the
version was not bumped in between (it happened once: the first base model was trained on folders
generated while the 1.0 world was still changing). So every dataset manifest records the fingerprint
of the world that wrote it, tests/sim/test_version.py pins one per version, and code that reuses a
folder (experiments, bench/base_model.py) reuses it only when the fingerprint is today's.
"""

from __future__ import annotations

import functools
import hashlib
import tempfile
from pathlib import Path

import numpy as np

from ..durable import os_error
from ..sequence.reader import SequenceReader


def sequence_fingerprint(path: Path) -> str:
    """Boxes to 1 cm, visibility to 0.1, mask pixel counts per id, image levels to 1 grey level: coarse
    enough to survive a different JPEG build, fine enough to see a change to the scenes, the objects'
    motion or the cameras."""
    h = hashlib.sha256()
    for kf in SequenceReader(path).keyframes():
        for b in sorted(kf.gt_boxes, key=lambda b: b.track_id):
            h.update(f"{b.track_id} {b.label} {b.center[0]:.2f} {b.center[1]:.2f} {b.size[0]:.2f} {b.yaw:.2f} "
                     f"{b.velocity[0]:.2f} {b.visibility:.1f};".encode())
        for cam in sorted(kf.cameras):
            ids, counts = np.unique(kf.mask(cam), return_counts=True)
            h.update(f"{cam} {ids.tolist()} {counts.tolist()} {kf.image(cam).mean():.0f};".encode())
    return h.hexdigest()[:16]


@functools.cache
def world_fingerprint() -> str:
    """The fingerprint of sequence 0 of seed 99, tiny preset, 4 keyframes, as this code generates it (~0.1 s)."""
    from .generate import DatasetSpec, generate_sequence  # generate writes this into its manifests
    from .rig import preset

    try:
        with tempfile.TemporaryDirectory(prefix="edge-omen-fingerprint-") as tmp:
            out = Path(tmp)
            spec = DatasetSpec(out, 1, 99, preset("tiny"), keyframes=4)
            summary = generate_sequence(out / "witness.mcap", spec, 0)
            return sequence_fingerprint(Path(summary.path))
    except OSError as e:  # a full or read-only temporary directory: say where, before any dataset is written
        raise os_error(e, Path(tempfile.gettempdir()) / "edge-omen-fingerprint-*") from e
