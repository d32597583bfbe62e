import pytest
import torch

from edge_omen.model.checkpoint import CheckpointMeta, save_checkpoint
from edge_omen.model.config import preset as model_preset
from edge_omen.model.sparse_drive import SparseDrive
from edge_omen.packs import keys
from edge_omen.sim.generate import DatasetSpec, generate_dataset
from edge_omen.sim.rig import preset as sim_preset


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """Simulated data for packs: car-annotated base sequences and scooter-annotated class sequences."""
    root = tmp_path_factory.mktemp("world")
    tiny = sim_preset("tiny")
    list(generate_dataset(DatasetSpec(root / "base", 3, 11, tiny, classes=("car",), keyframes=4)))
    list(generate_dataset(DatasetSpec(root / "scooter", 3, 12, tiny, classes=("scooter",), keyframes=4)))
    torch.manual_seed(0)
    model = SparseDrive(model_preset("tiny"), ["car"])
    save_checkpoint(root / "base_car.pt", model, CheckpointMeta(classes=["car"], model_config={}))
    fleet = keys.generate(root / "fleet-keys")
    other = keys.generate(root / "other-keys")
    trust = root / "trust"
    trust.mkdir()
    (trust / fleet.public_path.name).write_bytes(fleet.public_path.read_bytes())
    return {"root": root, "base": sorted((root / "base").glob("*.mcap")),
            "scooter": sorted((root / "scooter").glob("*.mcap")), "model": root / "base_car.pt",
            "key": fleet.private_path, "other_key": other.private_path, "trust": trust, "key_id": fleet.key_id}
