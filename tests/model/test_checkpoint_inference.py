"""Checkpoints load safely and exactly; decoded predictions are well-formed (modes sorted by score)."""

import pickle

import numpy as np
import pytest
import torch

from edge_omen.errors import BadInput, InputMissing
from edge_omen.model import CheckpointMeta, decode, load_checkpoint, read_meta, save_checkpoint


class Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_round_trip_gives_identical_outputs(tiny_model, tiny_cfg, make_frame, tmp_path):
    path = tmp_path / "m.pt"
    meta = CheckpointMeta(classes=[], model_config={}, sim_version="sim-7", stages=[1, 2],
                          history=[{"epoch": 0, "loss": 1.5}], scores={"car": {"AP": 0.5}})
    tiny_model.eval()
    save_checkpoint(path, tiny_model, meta)
    model, meta2, extra = load_checkpoint(path)
    assert meta2.classes == ["car", "pedestrian"] and meta2.sim_version == "sim-7"
    assert meta2.history == [{"epoch": 0, "loss": 1.5}] and meta2.scores == {"car": {"AP": 0.5}}
    assert read_meta(path).model_config == tiny_cfg.to_dict()
    frame = make_frame(tiny_cfg)
    with torch.no_grad():
        a, _ = tiny_model(frame)
        b, _ = model(frame)
    assert torch.equal(a.boxes[-1], b.boxes[-1]) and torch.equal(a.trajectories, b.trajectories)


def test_a_flipped_bit_in_a_weight_is_refused(tiny_model, tmp_path):
    """torch's zip reader checks no CRC, so without the checkpoint's own SHA-256 this loads silently."""
    import zipfile

    path = tmp_path / "m.pt"
    save_checkpoint(path, tiny_model, CheckpointMeta([], {}))
    with zipfile.ZipFile(path) as z:
        biggest = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    name_len, extra_len = int.from_bytes(data[biggest.header_offset + 26:biggest.header_offset + 28], "little"), \
        int.from_bytes(data[biggest.header_offset + 28:biggest.header_offset + 30], "little")
    start = biggest.header_offset + 30 + name_len + extra_len
    data[start + biggest.file_size // 2] ^= 0x04
    (tmp_path / "flipped.pt").write_bytes(bytes(data))
    with pytest.raises(BadInput) as e:
        load_checkpoint(tmp_path / "flipped.pt")
    assert "is damaged" in e.value.message and "SHA-256" in e.value.message
    obj = torch.load(tmp_path / "flipped.pt", weights_only=True)  # a file from before the digest: unchecked
    obj.pop("sha256")
    torch.save(obj, tmp_path / "old.pt")
    model, _, _ = load_checkpoint(tmp_path / "old.pt")
    changed = [k for k, v in tiny_model.state_dict().items() if not torch.equal(v, model.state_dict()[k])]
    assert len(changed) == 1  # ... and the flipped weight is in the model


def test_half_precision_checkpoint_is_smaller_and_close(tiny_model, tiny_cfg, make_frame, tmp_path):
    tiny_model.eval()
    save_checkpoint(tmp_path / "f.pt", tiny_model, CheckpointMeta([], {}))
    save_checkpoint(tmp_path / "h.pt", tiny_model, CheckpointMeta([], {}), half=True)
    assert (tmp_path / "h.pt").stat().st_size < 0.7 * (tmp_path / "f.pt").stat().st_size
    model, _, _ = load_checkpoint(tmp_path / "h.pt")
    frame = make_frame(tiny_cfg)
    with torch.no_grad():
        a, _ = tiny_model(frame)
        b, _ = model(frame)
    assert torch.allclose(a.boxes[-1], b.boxes[-1], atol=0.05, rtol=0.01)


def test_checkpoint_with_a_pickled_object_is_refused(tiny_model, tmp_path, capsys):
    path = tmp_path / "evil.pt"
    save_checkpoint(path, tiny_model, CheckpointMeta([], {}))
    obj = torch.load(path, weights_only=True)
    obj["extra"] = {"payload": Evil()}
    torch.save(obj, path)
    with pytest.raises(BadInput, match="pickled Python object"):
        load_checkpoint(path)
    with pytest.raises(BadInput, match="pickled Python object"):
        read_meta(path)
    assert "pwned" not in capsys.readouterr().out


def test_a_plain_pickle_is_refused_unread(tmp_path, capsys):
    path = tmp_path / "p.pt"
    path.write_bytes(pickle.dumps({"state_dict": Evil()}))
    with pytest.raises(BadInput, match="not a torch zip archive"):
        load_checkpoint(path)
    assert "pwned" not in capsys.readouterr().out


def test_a_truncated_checkpoint_names_the_problem(tiny_model, tmp_path):
    path = tmp_path / "cut.pt"
    save_checkpoint(path, tiny_model, CheckpointMeta([], {}))
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(BadInput, match=r"not a readable checkpoint: .*\(it is truncated or corrupt") as e:
        read_meta(path)
    assert "If you are seeing this error" not in str(e.value)  # torch's paragraphs of advice are cut


def test_garbage_and_foreign_files_are_refused(tmp_path):
    (tmp_path / "g.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(BadInput):
        load_checkpoint(tmp_path / "g.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(BadInput, match="not an edge-omen-model checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(InputMissing):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(BadInput, match="is a directory, not a model checkpoint file"):
        read_meta(tmp_path)


def test_decoded_modes_are_sorted_by_score(tiny_model, tiny_cfg, make_frame):
    model = tiny_model.eval()
    with torch.no_grad():
        for layer in model.layers:
            layer.refine.cls[-1].bias.fill_(3.0)  # every slot confident
        torch.nn.init.normal_(model.motion.cls[-1].weight, std=1.0)  # distinct mode scores
        out, _ = model(make_frame(tiny_cfg, batch=1))
    preds = decode(out, model.classes, min_score=0.05, max_detections=10)
    assert len(preds) == 10
    assert [p.score for p in preds] == sorted((p.score for p in preds), reverse=True)
    for p in preds:
        assert p.modes.shape == (tiny_cfg.num_modes, tiny_cfg.future_steps, 2)
        assert np.all(np.diff(p.mode_scores) <= 0) and p.mode_scores.sum() == pytest.approx(1.0, abs=1e-5)
        assert p.keypoints.shape == (tiny_cfg.num_points, 3) and p.motion_query.shape == (tiny_cfg.embed_dim,)
        assert p.track_id >= 1 and p.label in model.classes
    # modes are absolute positions: the centre plus the relative trajectory of the same mode
    i = int(torch.argsort(out.score[0], descending=True)[0])
    probs = out.mode_logits[0, i].softmax(-1)
    best = int(torch.argmax(probs))
    rel = out.trajectories[0, i, best].numpy()
    assert np.allclose(preds[0].modes[0], rel + np.asarray(preds[0].center[:2]), atol=1e-5)


def test_circle_nms_drops_lower_scored_duplicates_of_the_same_class_only():
    import numpy as np

    from edge_omen.model.inference import circle_nms

    centres = np.array([[0, 0], [0.5, 0], [5, 0], [0.2, 0], [6.0, 0], [10, 0]], dtype=float)  # best first
    labels = np.array([0, 0, 0, 1, 0, 0])
    assert circle_nms(centres, labels, 1.0).tolist() == [True, False, True, True, False, True]
    assert circle_nms(centres, labels, 0.99).tolist() == [True, False, True, True, True, True]
    assert circle_nms(centres, labels, 0.0).tolist() == [True, True, True, True, True, True]


def test_the_model_config_carries_the_decode_nms_radius(tiny_model, tiny_cfg, tmp_path):
    import dataclasses

    from edge_omen.model.inference import Tracker

    assert Tracker(tiny_model, ("cam",)).nms_radius_m == 0.0
    tiny_model.cfg = dataclasses.replace(tiny_cfg, nms_radius_m=2.0)
    save_checkpoint(tmp_path / "n.pt", tiny_model, CheckpointMeta([], {}))
    model, _, _ = load_checkpoint(tmp_path / "n.pt")
    assert Tracker(model, ("cam",)).nms_radius_m == 2.0 and Tracker(model, ("cam",), nms_radius_m=0.0).nms_radius_m == 0
    with pytest.raises(BadInput, match="nms_radius_m"):
        dataclasses.replace(tiny_cfg, nms_radius_m=-1.0).validate()
