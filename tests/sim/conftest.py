"""Small simulated sequences shared by the sim tests (generated once per test session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions

CASES = {
    # name: (preset, keyframes, seed, options)
    "tiny": ("tiny", None, 11, SceneOptions(layout="curve", ego_plan="drive")),
    "night_fog_junction": ("tiny", None, 12, SceneOptions(layout="intersection", time_of_day="night", weather="fog",
                                                          density=0.9)),
    "pull_out": ("tiny", 10, 13, SceneOptions(layout="straight", ego_plan="park_then_drive")),
    "parked": ("tiny", 4, 14, SceneOptions(layout="straight", ego_plan="parked")),
    "surround": ("surround", 3, 15, SceneOptions(layout="intersection", density=1.0, moving=1.0)),
}


@pytest.fixture(scope="session")
def sim_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("sim")
    files = {}
    for name, (rig, keyframes, seed, options) in CASES.items():
        spec = DatasetSpec(out, 1, seed, preset(rig), keyframes=keyframes, options=options)
        files[name] = Path(generate_sequence(out / f"{name}.mcap", spec, 0).path)
    return files
