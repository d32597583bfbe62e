"""Simulated sequences and their nuScenes export, shared by the dataset tests (made once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge_omen.datasets.nuscenes.devkit import ENV_VAR, devkit_python
from edge_omen.datasets.nuscenes.exporter import ExportSpec, export_nuscenes
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions
from nuscenes_helpers import SPLIT, VERSION

CASES = {
    # name: (preset, keyframes, seed, options): a six-camera rig for the calibration checks, and two
    # longer two-camera drives with many movers for tracks and velocities
    "surround": ("surround", 3, 21, SceneOptions(layout="intersection", density=1.0, moving=1.0)),
    "street": ("tiny", 10, 22, SceneOptions(layout="straight", density=1.0, moving=0.8)),
    "junction": ("tiny", 10, 23, SceneOptions(layout="intersection", density=1.0, ego_plan="drive")),
}


@pytest.fixture(scope="session")
def sim_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("nuscenes-sim")
    files = []
    for name, (rig, keyframes, seed, options) in CASES.items():
        spec = DatasetSpec(out, 1, seed, preset(rig), keyframes=keyframes, options=options)
        files.append(Path(generate_sequence(out / f"{name}.mcap", spec, 0).path))
    return files


@pytest.fixture(scope="session")
def exported(sim_files: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("nuscenes-export")
    export_nuscenes(ExportSpec(tuple(sim_files), root, VERSION, SPLIT))
    return root


@pytest.fixture(scope="session")
def devkit() -> Path:
    """The devkit environment's Python. `make test` creates it (`make nuscenes-env`); a missing one fails
    the tests that need it, saying how to make it: a skipped comparison would prove nothing."""
    py = devkit_python()
    if py is None:
        pytest.fail(f"nuScenes devkit environment missing: run `make nuscenes-env` (creates .venv-nuscenes) "
                    f"or set {ENV_VAR}")
    return py

