"""The shipped base car model is what its card says, belongs to today's simulated world, and (slow)
scores what the card says when `edge-omen eval` regenerates the held-out data and scores it again."""

import json

import pytest

from edge_omen.cli import main
from edge_omen.model import read_meta, shipped
from edge_omen.sim import SIM_VERSION
from edge_omen.sim.fingerprint import world_fingerprint
from edge_omen.store.store import file_sha256

CARD = shipped.base_model_card()


def test_the_card_describes_the_file():
    path = shipped.base_model_path()
    assert CARD["bytes"] == path.stat().st_size <= 8 * 1024 ** 2  # "a few MB at most"
    assert CARD["sha256"] == file_sha256(path)
    meta = read_meta(path)
    assert meta.classes == CARD["classes"] == ["car"] and meta.stages == CARD["stages"]
    assert meta.model_config["nms_radius_m"] == CARD["nms_radius_m"]
    assert any(c.startswith("edge-omen train ") for c in CARD["commands"])
    assert 0 <= CARD["scores"]["car"]["AP"] <= 1 and 0 <= CARD["scores"]["car"]["mAP_f"] <= 1


# The one model whose training folders predate the world fingerprint (its card's training_world_note).
TRAINED_BEFORE_FINGERPRINTS = "57d9b4c77d2c2d16c6679a915717a270e6c5e66d5398d90c8e91767a402e323b"


def test_it_belongs_to_the_current_simulated_world():
    """A change to the world (SIM_VERSION) must retrain the model (bench/base_model.py --ship), not drift;
    a retrained model's card names the fingerprint of the world its data came from, and it must be today's."""
    assert read_meta(shipped.base_model_path()).sim_version == CARD["sim_version"] == SIM_VERSION
    if CARD["sha256"] == TRAINED_BEFORE_FINGERPRINTS:
        assert CARD["world_fingerprint"] is None and "training_world_note" in CARD
    else:
        assert CARD["world_fingerprint"] == world_fingerprint()


@pytest.mark.slow
def test_eval_reproduces_the_documented_scores(tmp_path, capsys):
    val = CARD["validation"]["sim_generate"]
    assert main(["sim", "generate", "--out", str(tmp_path / "val"), "--sequences", str(val["sequences"]),
                 "--seed", str(val["seed"]), "--preset", CARD["validation"]["preset"], "--jobs", "2"]) == 0
    capsys.readouterr()
    assert main(["eval", "--model", str(shipped.base_model_path()), "--data", str(tmp_path / "val"),
                 "--classes", "car", "--json"]) == 0
    car = json.loads(capsys.readouterr().out)["summary"]["car"]
    for metric in ("AP", "mAP_f"):
        assert car[metric] == pytest.approx(CARD["scores"]["car"][metric], abs=0.02), metric
