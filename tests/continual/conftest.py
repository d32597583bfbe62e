"""Fixtures of the continual tests (hand-made geometry helpers are in continual_geometry.py)."""

from pathlib import Path

import pytest

from continual_geometry import camera


@pytest.fixture
def cam():
    return camera()


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """Tiny simulated sequences (2 cameras, 48 x 128, 8 keyframes): the base data annotated for cars, the
    first step's for pedestrians, the second step's for trucks (other classes appear, unlabelled)."""
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    root = tmp_path_factory.mktemp("world")
    out = {}
    for name, seed, classes in (("base", 101, ("car",)), ("new", 202, ("pedestrian",)), ("later", 303, ("truck",))):
        spec = DatasetSpec(root / name, 2, seed, preset("tiny"), classes=classes, keyframes=8)
        out[name] = sorted(Path(s.path) for s in generate_dataset(spec))
    return out


@pytest.fixture(scope="session")
def new_sequences(world):
    return world["new"]


@pytest.fixture(scope="session")
def confident_base(tmp_path_factory):
    """A tiny car model that calls every anchor a confident car: proposals everywhere, so the filter decides."""
    from tiny_models import confident_car_checkpoint

    return confident_car_checkpoint(tmp_path_factory.mktemp("base") / "base.pt")


@pytest.fixture(scope="session")
def mask_dir(world, tmp_path_factory):
    """Perfect old-class masks (the simulator's own) for every sequence of both steps: <sequence id>.npz."""
    from edge_omen.continual.masks import ground_truth_masks
    from edge_omen.sequence.reader import SequenceReader

    folder = tmp_path_factory.mktemp("masks")
    for p in world["new"] + world["later"]:
        sid = SequenceReader(p).meta.sequence_id
        ground_truth_masks(p, ["car", "pedestrian"], folder / f"{sid}.npz")
    return folder
