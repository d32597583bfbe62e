"""The step's training stage: stopped mid-clip and resumed, it reaches the very same weights; LwF terms."""

from __future__ import annotations

import copy
import threading
from dataclasses import replace

import pytest
import torch

from edge_omen.continual.distill import distill_loss, with_teacher_labels
from edge_omen.continual.trainer import StageConfig, Teacher, train_stage
from edge_omen.errors import BadInput, Interrupted
from edge_omen.model.checkpoint import load_checkpoint
from edge_omen.model.losses import Targets
from edge_omen.train.data import ClipDataset, collate
from edge_omen.train.sampler import ClipSampler


@pytest.fixture(scope="module")
def setup(confident_base, new_sequences):
    teacher = load_checkpoint(confident_base)[0]
    student = copy.deepcopy(teacher)
    student.expand_classes(["pedestrian"])
    cfg = student.cfg
    data = ClipDataset(new_sequences, student.classes, (cfg.image_height, cfg.image_width), clip_length=4,
                       future_steps=cfg.future_steps)
    return teacher, student, data


@pytest.mark.parametrize("stage", [1, 2])
def test_stop_mid_clip_and_resume_gives_the_same_weights(setup, tmp_path, stage):
    teacher, student, data = setup
    cfg = StageConfig(stage, epochs=1, lr=1e-3, batch_size=2, clip_length=4, checkpoint_every=3)
    plan = ClipSampler(data.clips, 2, seed=0).batches
    whole = copy.deepcopy(student)
    hist = train_stage(whole, data, cfg, plan, tmp_path / "a.pt", teacher=Teacher(teacher, 0.3))
    assert [h["epoch"] for h in hist] == [0] and hist[-1]["steps"] == 8 and "lwf_box" in hist[-1]

    stop = threading.Event()
    steps = []

    def progress(fraction: float) -> None:
        steps.append(fraction)
        if len(steps) == 5:  # the second batch's second keyframe: a bank state is in flight
            stop.set()

    parted = copy.deepcopy(student)
    with pytest.raises(Interrupted, match="resume state"):
        train_stage(parted, data, cfg, plan, tmp_path / "b.pt", teacher=Teacher(teacher, 0.3), stop=stop, progress=progress)
    assert (tmp_path / "b.pt").exists()
    fresh = copy.deepcopy(student)  # a new process: nothing but the resume file
    hist_b = train_stage(fresh, data, cfg, plan, tmp_path / "b.pt", teacher=Teacher(teacher, 0.3))
    for (name, a), b in zip(whole.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name
    assert [h["steps"] for h in hist_b] == [h["steps"] for h in hist]
    if stage == 1:
        for (name, a), b in zip(student.motion.state_dict().items(), fresh.motion.state_dict().values()):
            assert torch.equal(a, b), f"stage 1 changed the motion head: {name}"
    with pytest.raises(BadInput, match="another training plan"):
        train_stage(copy.deepcopy(student), data, StageConfig(stage, 3, 1e-3, clip_length=4), plan, tmp_path / "b.pt")


def test_micro_batches_of_one_clip_give_the_same_training(setup, tmp_path):
    """What the memory budget switches on: one-clip micro-batches with the whole batch's normalisers (LwF's
    too), so the same steps. AdamW turns float noise on parameters whose true gradient is zero (attention key
    biases) into +-lr moves, so those may differ by up to lr per step; everything else agrees to 1e-5."""
    teacher, student, data = setup
    one_batch = lambda epoch: ClipSampler(data.clips, 2, seed=0).batches(0)[:1]  # noqa: E731
    whole, split = copy.deepcopy(student), copy.deepcopy(student)
    cfg = StageConfig(2, 1, 1e-3, clip_length=4, warmup_steps=1)
    train_stage(whole, data, cfg, one_batch, tmp_path / "a.pt", teacher=Teacher(teacher, 0.3))
    train_stage(split, data, replace(cfg, micro_batch_size=1), one_batch, tmp_path / "b.pt", teacher=Teacher(teacher, 0.3))
    diffs = torch.cat([(a - b).abs().flatten() for a, b in zip(whole.state_dict().values(), split.state_dict().values())
                       if a.is_floating_point()])
    assert float(diffs.max()) <= 4 * 1e-3 and float((diffs > 1e-5).float().mean()) < 0.01


def test_lwf_distils_only_on_predictions_matched_to_the_teacher(setup):
    teacher, student, data = setup
    clips = [data.load_clip(*c) for c in data.clips[:2]]
    frame, targets = collate(clips, 0)
    with torch.no_grad():
        t_out, _ = teacher(frame, None)
    aug, rows = with_teacher_labels(targets, t_out, 0.3)
    for t, a, r in zip(targets, aug, rows):
        n = len(t.labels)
        assert r.first == n and len(a.labels) == n + len(r.teacher_index) and len(r.teacher_index) > 0
        assert (a.weights[n:] == 0).all() and (a.labels[n:] == 0).all()  # old class car, weight 0
    twin = copy.deepcopy(student)  # the teacher with a new class appended: old outputs identical
    s_out, _ = twin(frame, None)
    pairs = float(sum(len(r.teacher_index) for r in rows))
    _, parts = distill_loss(s_out, t_out, aug, rows, [0, 1], True, pairs)
    assert parts["lwf_box"] == pytest.approx(0.0, abs=1e-6) and parts["lwf_motion_reg"] == pytest.approx(0.0, abs=1e-6)
    assert parts["lwf_motion_cls"] == pytest.approx(0.0, abs=1e-6) and parts["lwf_cls"] > 0
    with torch.no_grad():
        for layer in twin.layers:
            layer.refine.reg[-1].bias.add_(0.5)
    moved, _ = twin(frame, None)
    _, parts = distill_loss(moved, t_out, aug, rows, [0, 1], True, pairs)
    assert parts["lwf_box"] > 0.01
    empty = [Targets.empty(t.future.shape[1]) for t in targets]
    aug0, rows0 = with_teacher_labels(empty, t_out, 0.999)
    assert all(len(r.teacher_index) == 0 for r in rows0)
    loss, parts = distill_loss(moved, t_out, aug0, rows0, [0, 1], True, 0.0)
    assert float(loss) == 0.0
