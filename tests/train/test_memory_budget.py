"""`--memory-budget-mb`: accumulation when the batch does not fit, a one-line exit 79 when nothing does,
and micro-batches that give the batch's gradient."""

from __future__ import annotations

import subprocess
import sys

import torch

from edge_omen.cli import main
from edge_omen.errors import EXIT_RESOURCE
from edge_omen.model.config import preset
from edge_omen.model.losses import LossNorm
from edge_omen.train import ClipDataset, build_model, collate
from edge_omen.train.loop import forward_backward, row_noise
from edge_omen.train.memory import MemoryGuard, plan_memory

from train_child import run_train

TINY = preset("tiny")


def test_a_budget_below_the_batch_peak_switches_to_accumulation_and_holds(sample_dir, tmp_path):
    """The default model at batch 4 on one sequence (4 steps), measured in child processes."""
    args = ["--model-preset", "default", "--batch-size", "4", "--stage", "1", "--epochs", "1", "--clip-length", "2"]
    code, free, err = run_train(sample_dir / "seq0.mcap", tmp_path / "a.pt", *args)
    assert code == 0, err
    peak = free[-1]["peak_rss_mb"]
    budget = int(peak - 40)
    code, held, err = run_train(sample_dir / "seq0.mcap", tmp_path / "b.pt", *args, "--memory-budget-mb", budget)
    assert code == 0, err
    plan = next(r for r in held if r["event"] == "memory_plan")
    assert plan["micro_batch_size"] < 4 and plan["floor_mb"] < budget
    assert held[-1]["event"] == "done" and held[-1]["steps"] == free[-1]["steps"] == 4
    assert held[-1]["peak_rss_mb"] <= budget < peak
    # --plan-memory says beforehand what that run chose, and trains and writes nothing
    code, planned, err = run_train(sample_dir / "seq0.mcap", tmp_path / "c.pt", *args, "--memory-budget-mb", budget,
                                   "--plan-memory")
    assert code == 0, err
    assert [r["event"] for r in planned] == ["memory_plan"] and not (tmp_path / "c.pt").exists()
    assert planned[0]["micro_batch_size"] == plan["micro_batch_size"] and planned[0]["budget_mb"] == budget
    assert abs(planned[0]["floor_mb"] - plan["floor_mb"]) < 0.25 * plan["floor_mb"]


def test_a_budget_below_the_floor_exits_79_in_one_line(sample_dir, tmp_path, capsys):
    code = main(["train", "--data", str(sample_dir / "seq0.mcap"), "--classes", "car", "--out", str(tmp_path / "m.pt"),
                 "--model-preset", "tiny", "--epochs", "1", "--clip-length", "2", "--memory-budget-mb", "150",
                 "--threads", "1"])
    out, err = capsys.readouterr()
    assert code == EXIT_RESOURCE == 79
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert "memory budget 150 MB is below the measured floor" in lines[0] and "--memory-budget-mb to at least" in lines[0]
    assert not (tmp_path / "m.pt").exists()


def test_plan_picks_the_largest_micro_batch_that_fits_then_the_cache():
    plan = plan_memory(1000, batch_size=4, requested_cache_mb=256, probe_mb=500, per_sample_mb=100, clip_mb=2, state_mb=10)
    # m=4 needs 500 + 300 + 6 + 10 = 816 <= 950; the cache then gets what is left (950 - 816 + 2)
    assert plan.micro_batch_size == 4 and abs(plan.cache_mb - 136) < 1e-6 and plan.floor_mb == 516
    plan = plan_memory(700, batch_size=4, requested_cache_mb=256, probe_mb=500, per_sample_mb=100, clip_mb=2, state_mb=10)
    assert plan.micro_batch_size == 2 and plan.predicted_mb(2, plan.cache_mb) <= 700 * 0.95


def test_guard_halves_the_micro_batch_when_the_peak_grows_into_the_budget(monkeypatch):
    import edge_omen.train.memory as memory

    peaks = iter([400.0, 420.0, 990.0, 990.0, 995.0, 996.0])
    monkeypatch.setattr(memory, "peak_rss_mb", lambda: next(peaks))
    plan = plan_memory(1000, 4, 256, 500, 100, 2, 10)
    caches, records = [], []
    guard = MemoryGuard(plan, caches.append, records.append)  # reads 400
    assert guard.check(4) == 4  # 420: far from the budget
    assert guard.check(4) == 2  # 990 > 950 and grew
    assert guard.check(2) == 2  # 990 again: did not grow
    assert guard.check(2) == 1  # 995
    assert guard.check(1) == 1 and caches == [2]  # 996 at micro-batch 1: the cache shrinks to one clip
    assert [r["event"] for r in records] == ["memory_adapt"] * 3


def test_one_step_with_and_without_accumulation_has_the_same_gradient(sample_dir):
    """Stage 1 with denoising and the dense head (padding and noise per row), stage 2 with the motion head;
    two keyframes, so the second runs on the bank state the first left."""
    ds = ClipDataset(sample_dir, ["car", "pedestrian"], (TINY.image_height, TINY.image_width), clip_length=2,
                     future_steps=TINY.future_steps)
    torch.manual_seed(0)
    model = build_model(ds, TINY)
    model.train()
    clips = [ds.load_clip(*c) for c in (ds.clips[0], ds.clips[11], ds.clips[25])]
    for stage in (1, 2):
        dn_groups = 3 if stage == 1 else 0

        def grads(rows):
            states = [None] * len(rows)
            model.zero_grad(set_to_none=True)
            for f in range(2):
                frame, targets = collate(clips, f)
                finite, _ = forward_backward(model, frame, targets, rows, states, LossNorm.of(targets, dn_groups),
                                             with_motion=stage == 2, dn_groups=dn_groups, dense=stage == 1,
                                             noise=row_noise(0, (stage, 0, 0, f), 0, 3))
                assert finite
            return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

        whole, split = grads([[0, 1, 2]]), grads([[0], [1, 2]])
        assert whole.keys() == split.keys() and len(whole) > 50
        for n in whole:  # float32 sums in another order: relative error ~1e-6
            assert float((whole[n] - split[n]).norm()) <= 1e-4 * float(whole[n].norm()) + 1e-7, (stage, n)


def test_reset_peak_rss_restarts_the_high_water_mark_from_the_current_rss():
    # in a child: the reset must not disturb this process's own VmHWM, which other tests read
    code = (
        "from edge_omen.train.memory import peak_rss_mb, reset_peak_rss\n"
        "b = bytearray(300 * 2**20)\n"
        "b[::4096] = b'x' * len(b[::4096])\n"
        "del b\n"
        "before = peak_rss_mb()\n"
        "ok = reset_peak_rss()\n"
        "print(before, peak_rss_mb(), ok)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    before, after, ok = float(out[0]), float(out[1]), out[2] == "True"
    assert ok
    assert before - after > 250  # the freed 300 MB no longer counts
