"""The training loop on tiny models: it runs, logs, splits batches exactly, and (slow) learns."""

import copy

import pytest
import torch

from edge_omen.errors import BadInput
from edge_omen.model.config import preset
from edge_omen.model.losses import LossNorm, total_loss
from edge_omen.train import ClipDataset, TrainConfig, build_model, collate, train
from edge_omen.train.loop import lr_factor, stage_parameters

TINY = preset("tiny")
HW = (TINY.image_height, TINY.image_width)


def _dataset(sample_dir, clip_length=4):
    return ClipDataset(sample_dir, ["car", "pedestrian"], HW, clip_length=clip_length, future_steps=TINY.future_steps)


def test_short_run_logs_and_history(sample_dir):
    ds = _dataset(sample_dir)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    records = []
    cfg = TrainConfig(epochs_stage1=1, epochs_stage2=1, clip_length=4, log_every=2, warmup_steps=2)
    motion_before = copy.deepcopy(model.motion.state_dict())
    history = train(model, ds, cfg, [1], records.append, progress=False)
    assert [r["event"] for r in records][0] == "start" and records[-1]["event"] == "end"
    assert any(r["event"] == "step" for r in records) and history[0]["stage"] == 1
    assert all(torch.equal(v, model.motion.state_dict()[k]) for k, v in motion_before.items())  # stage 1: frozen
    history = train(model, ds, cfg, [2], records.append, progress=False)
    assert "motion_reg" in history[-1]
    assert not all(torch.equal(v, model.motion.state_dict()[k]) for k, v in motion_before.items())


def test_micro_batches_give_the_full_batch_gradient(sample_dir):
    """What gradient accumulation (training issue) needs: per-sample features and a shared normaliser."""
    ds = _dataset(sample_dir)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    clips = [ds.load_clip(*c) for c in ds.clips[:2]]

    def grads(rows_list):
        model.zero_grad(set_to_none=True)
        states = [None] * len(rows_list)
        for f in range(2):
            frame, targets = collate(clips, f)
            norm = LossNorm.of(targets)
            model.zero_grad(set_to_none=True)
            for m, rows in enumerate(rows_list):
                out, states[m] = model(frame.select(rows), states[m])
                loss, _ = total_loss(out, [targets[r] for r in rows], True, norm)
                loss.backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    full, split = grads([[0, 1]]), grads([[0], [1]])
    assert full.keys() == split.keys()
    for n in full:
        assert torch.allclose(full[n], split[n], atol=1e-5, rtol=1e-4), n


def test_schedule_and_stage_parameters(sample_dir):
    assert lr_factor(0.0, 0, 10) == pytest.approx(0.1)
    assert lr_factor(0.0, 100, 10) == pytest.approx(1.0)
    assert lr_factor(1.0, 100, 10) == pytest.approx(1e-3)
    model = build_model(_dataset(sample_dir), TINY)
    assert len(stage_parameters(model, 2)) > len(stage_parameters(model, 1)) > len(stage_parameters(model, 0))
    motion = {id(p) for p in model.motion.parameters()}
    assert {id(p) for p in stage_parameters(model, 3)} == motion
    assert not motion & {id(p) for p in stage_parameters(model, 1)}


def test_stage0_trains_the_encoder_alone_and_lowers_the_dense_loss(sample_dir):
    ds = _dataset(sample_dir)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    before = copy.deepcopy(model.state_dict())
    cfg = TrainConfig(epochs_stage0=6, clip_length=4, lr_stage1=3e-3, warmup_steps=5)
    history = train(model, ds, cfg, [0], lambda r: None, progress=False)
    after = model.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"encoder", "dense"}  # decoder, bank, anchors and motion head untouched
    assert [h["stage"] for h in history] == [0] * 6
    assert set(history[0]) >= {"dense_heat", "dense_depth"} and "cls" not in history[0]
    assert history[-1]["dense_heat"] < 0.6 * history[0]["dense_heat"]
    assert history[-1]["dense_depth"] < history[0]["dense_depth"]


def test_stage0_needs_the_dense_head(sample_dir):
    ds = _dataset(sample_dir)
    model = build_model(ds, TINY)
    with pytest.raises(BadInput, match="stage 0"):
        train(model, ds, TrainConfig(clip_length=4, dense_aux=False), [0, 1], lambda r: None, progress=False)


def test_stage3_trains_the_motion_head_alone_and_lowers_its_loss(sample_dir):
    ds = _dataset(sample_dir)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    train(model, ds, TrainConfig(epochs_stage1=2, clip_length=4, warmup_steps=2), [1], lambda r: None, progress=False)
    before = copy.deepcopy(model.state_dict())
    cfg = TrainConfig(epochs_stage2=8, clip_length=4, lr_stage2=3e-3, warmup_steps=5)
    history = train(model, ds, cfg, [3], lambda r: None, progress=False)
    after = model.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"motion"}  # the detector, bank and dense head are frozen
    assert [h["stage"] for h in history] == [3] * 8
    assert history[-1]["motion_reg"] < 0.8 * history[0]["motion_reg"]
    assert all(p.requires_grad for p in model.parameters())  # frozen for the stage only


def test_stage3_runs_alone(sample_dir):
    ds = _dataset(sample_dir)
    model = build_model(ds, TINY)
    with pytest.raises(BadInput, match="stage 3"):
        train(model, ds, TrainConfig(clip_length=4), [1, 3], lambda r: None, progress=False)


def test_time_shares_of_the_stages():
    cfg = TrainConfig(stage0_time_share=0.2, stage1_time_share=0.75)
    assert cfg.time_shares([1, 2]) == {1: 0.75, 2: 0.25}  # as before stage 0 existed
    assert cfg.time_shares([0, 1, 2]) == pytest.approx({0: 0.2, 1: 0.6, 2: 0.2})
    assert cfg.time_shares([0, 2]) == pytest.approx({0: 0.2, 2: 0.8})
    assert cfg.time_shares([0]) == {0: 1.0} and cfg.time_shares([2]) == {2: 1.0}


def test_a_stage_that_ends_early_hands_its_time_on():
    cfg = TrainConfig(max_minutes=10, stage0_time_share=0.2, stage1_time_share=0.75)
    assert cfg.stage_seconds([0, 1, 2], 0, 0.0) == pytest.approx(120)
    assert cfg.stage_seconds([0, 1, 2], 1, 120.0) == pytest.approx(360)  # on plan: as time_shares says
    assert cfg.stage_seconds([0, 1, 2], 1, 30.0) == pytest.approx(570 * 0.75)  # stage 0 stopped at 30 s
    assert cfg.stage_seconds([0, 1, 2], 2, 30.0 + 570 * 0.75) == pytest.approx(570 * 0.25)
    assert cfg.stage_seconds([1, 2], 1, 700.0) == 0.0  # nothing left: the stage ends at once
    assert TrainConfig().stage_seconds([1, 2], 0, 0.0) == 0.0  # no time budget: the epochs decide


def test_a_step_budget_is_split_like_time():
    cfg = TrainConfig(max_steps=100, stage0_time_share=0.2, stage1_time_share=0.75)
    assert cfg.stage_steps([1, 2], {1: 500, 2: 500}) == {1: 75, 2: 25}
    assert cfg.stage_steps([1, 2], {1: 40, 2: 500}) == {1: 40, 2: 60}  # the epochs cap stage 1: the rest moves on
    assert cfg.stage_steps([0, 1, 2], {0: 500, 1: 500, 2: 500}) == {0: 20, 1: 60, 2: 20}
    assert cfg.stage_steps([2], {2: 30}) == {2: 30}
    assert TrainConfig().stage_steps([1, 2], {1: 7, 2: 3}) == {1: 7, 2: 3}  # no budget: the epochs decide


def test_a_step_budget_stops_each_stage_on_its_share(sample_dir):
    ds = _dataset(sample_dir)
    records = []
    cfg = TrainConfig(epochs_stage1=1000, epochs_stage2=1000, clip_length=4, max_steps=8, log_every=1, warmup_steps=1)
    train(build_model(ds, TINY), ds, cfg, [1, 2], records.append, progress=False)
    steps = [(r["stage"], r["step"]) for r in records if r["event"] == "step"]
    assert steps == [(1, i) for i in range(1, 7)] + [(2, 1), (2, 2)]
    lrs = [r["lr"] for r in records if r["event"] == "step" and r["stage"] == 1]
    assert lrs == sorted(lrs, reverse=True) and lrs[-1] < 0.3 * cfg.lr_stage1  # the cosine ran over the 6 steps


def test_stage1_gets_what_stage0_leaves_at_its_epoch_cap(sample_dir):
    ds = _dataset(sample_dir)
    model = build_model(ds, TINY)
    records = []
    cfg = TrainConfig(epochs_stage0=1, epochs_stage1=1, clip_length=4, max_minutes=4, stage0_time_share=0.5,
                      clock="cpu")  # CPU time: a loaded machine does not stretch it
    train(model, ds, cfg, [0, 1], records.append, progress=False)
    stage0_end = next(r for r in records if r["event"] == "epoch" and r["stage"] == 0)["minutes"]
    budget = {r["stage"]: r["budget_minutes"] for r in records if r["event"] == "stage"}
    assert stage0_end < 1  # one epoch of the sample is far under stage 0's half of the 4 minutes
    assert budget[0] == pytest.approx(2, abs=0.05)  # less the set-up before the first step
    assert budget[1] == pytest.approx(4 - stage0_end, abs=2e-3)


def test_a_stage_with_no_time_left_takes_no_step(sample_dir):
    ds = _dataset(sample_dir)
    model = build_model(ds, TINY)
    records = []
    cfg = TrainConfig(epochs_stage1=1, epochs_stage2=1, clip_length=4, max_minutes=1e-6, log_every=1)
    train(model, ds, cfg, [1, 2], records.append, progress=False)
    budget = {r["stage"]: r["budget_minutes"] for r in records if r["event"] == "stage"}
    assert budget[2] == 0.0 and not [r for r in records if r["event"] == "step" and r["stage"] == 2]


def test_time_budget_stops_training(sample_dir):
    ds = _dataset(sample_dir)
    model = build_model(ds, TINY)
    records = []
    cfg = TrainConfig(epochs_stage1=1000, clip_length=4, max_minutes=0.05)
    train(model, ds, cfg, [1], records.append, progress=False)
    assert records[-1]["minutes"] < 0.5


@pytest.mark.slow
def test_a_short_training_lowers_the_loss(sample_dir):
    ds = _dataset(sample_dir)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    records = []
    cfg = TrainConfig(epochs_stage1=8, epochs_stage2=3, clip_length=4, lr_stage1=2e-3, lr_stage2=1e-3,
                      warmup_steps=10, log_every=1)
    history = train(model, ds, cfg, [1, 2], records.append, progress=False)
    s1 = [h for h in history if h["stage"] == 1]
    s2 = [h for h in history if h["stage"] == 2]
    assert s1[-1]["loss"] < 0.7 * s1[0]["loss"]
    assert s2[-1]["motion_reg"] < s2[0]["motion_reg"]
