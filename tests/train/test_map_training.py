"""The recorded map reaches the motion head in training and inference: clips carry it, `train
--map-context` trains the part that reads it, `predict` feeds it."""

import json

import numpy as np
import pytest
import torch

from edge_omen.cli import main
from edge_omen.model import read_meta
from edge_omen.sequence.map_points import MAP_POINTS
from edge_omen.sequence.sample import write_sample_sequence
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions
from edge_omen.train.data import ClipDataset, collate


@pytest.fixture(scope="module")
def junction(tmp_path_factory):
    out = tmp_path_factory.mktemp("junction")
    spec = DatasetSpec(out, 1, 21, preset("tiny"), keyframes=8,
                       options=SceneOptions(layout="intersection", density=0.9, moving=1.0))
    generate_sequence(out / "j.mcap", spec, 0)
    return out


def test_clips_carry_the_map_in_each_keyframes_ego_frame_and_batches_pad_it(junction, tmp_path):
    ds = ClipDataset(junction, ["car"], (32, 64), clip_length=4, max_range=60.0)
    clip = ds.load_clip(*ds.clips[0])
    assert len(clip.map_points) == 4 and all(p is not None and 0 < len(p) <= MAP_POINTS for p in clip.map_points)
    for f, pts in enumerate(clip.map_points):
        assert (np.hypot(pts[:, 0], pts[:, 1]) <= 60.0 + 1e-4).all()
        assert np.allclose(np.hypot(pts[:, 2], pts[:, 3]), 1.0, atol=1e-5)  # unit tangents
        # back in the map frame, every point is one of the map's own: each keyframe sees the same map
        back = pts[:, :2] @ clip.poses[f][:2, :2].T + clip.poses[f][:2, 3]
        own = ds.index(0).maps[f][:, :2]
        assert np.abs(back[:, None] - own[None]).sum(-1).min(axis=1).max() < 1e-3
    write_sample_sequence(tmp_path / "nomap.mcap", keyframes=4)
    plain = ClipDataset(tmp_path, ["car"], (32, 64), clip_length=4)
    other = plain.load_clip(*plain.clips[0])
    assert other.map_points == [None] * 4
    frame, _ = collate([clip, other], 1)
    assert frame.map_points.shape == (2, len(clip.map_points[1]), 5)
    assert frame.map_valid[0].all() and not frame.map_valid[1].any()
    assert collate([other], 0)[0].map_points is None


def test_train_map_context_trains_the_part_and_predict_feeds_it_the_map(junction, tmp_path, capsys):
    out = tmp_path / "m.pt"
    code = main(["train", "--data", str(junction), "--classes", "car", "--out", str(out), "--model-preset", "tiny",
                 "--epochs", "1,1", "--clip-length", "4", "--map-context", "2", "--json"])
    assert code == 0
    meta = read_meta(out)
    assert meta.model_config["map_context_points"] == 2
    cmd = meta.train["command"]
    assert cmd[cmd.index("--map-context") + 1] == "2"
    weights = torch.load(out, weights_only=True)["state_dict"]
    assert weights["motion.map_context.mlp.2.weight"].abs().sum() > 0  # trained away from its zero start
    capsys.readouterr()
    assert main(["predict", "--model", str(out), "--sequence", str(junction / "j.mcap"), "--out",
                 str(tmp_path / "p.json")]) == 0
    assert json.loads((tmp_path / "p.json").read_text())
