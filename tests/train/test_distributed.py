"""Data-parallel training (gloo, CPU): two ranks keep identical weights and train as one process with
their global batch (world 2 x batch 1 == world 1 x batch 2); `edge-omen train` under torchrun."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as tdist
import torch.multiprocessing as mp

from edge_omen.model.config import preset
from edge_omen.train import ClipDataset, TrainConfig, build_model, train
from edge_omen.train.distributed import Dist
from train_child import child_env, run_train, train_argv, weights

TINY = preset("tiny")
CFG = TrainConfig(epochs_stage1=1, epochs_stage2=1, clip_length=2, warmup_steps=2, lr_stage1=1e-3, lr_stage2=1e-3)


def _dataset(files: list[str]) -> ClipDataset:
    return ClipDataset(files, ["car", "pedestrian"], (TINY.image_height, TINY.image_width), clip_length=2,
                       future_steps=TINY.future_steps)


def _rank(rank: int, world: int, init_file: str, files: list[str], out_dir: str) -> None:
    torch.set_num_threads(1)
    tdist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        ds = _dataset(files)
        model = build_model(ds, TINY)
        train(model, ds, CFG.__class__(**{**CFG.__dict__, "batch_size": 1}), [1, 2], lambda r: None, progress=False,
              dist=Dist(rank, world))
        torch.save(model.state_dict(), Path(out_dir) / f"rank{rank}.pt")
    finally:
        tdist.destroy_process_group()


def _close(a: dict, b: dict, atol: float) -> list[str]:
    return [k for k in a if not torch.allclose(a[k].float(), b[k].float(), rtol=0, atol=atol)]


def test_two_ranks_stay_identical_and_equal_one_process_with_their_global_batch(sample_dir, tmp_path):
    files = [str(sample_dir / "seq0.mcap"), str(sample_dir / "seq1.mcap")]
    mp.spawn(_rank, args=(2, str(tmp_path / "init"), files, str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert all(torch.equal(r0[k], r1[k]) for k in r0)

    ds = _dataset(files)
    model = build_model(ds, TINY)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the ranks: another thread count sums in another order, and AdamW magnifies that
    try:
        train(model, ds, CFG.__class__(**{**CFG.__dict__, "batch_size": 2, "micro_batch_size": 1}), [1, 2],
              lambda r: None, progress=False)
    finally:
        torch.set_num_threads(threads)
    one = model.state_dict()
    assert _close(before, one, 1e-3)  # it trained
    assert not _close(r0, one, 1e-6)


def test_train_under_torchrun_writes_once_from_rank_0(sample_dir, tmp_path):
    files = [sample_dir / "seq0.mcap", sample_dir / "seq1.mcap"]
    args = ["--model-preset", "tiny", "--epochs", "1", "--clip-length", "2", "--lr", "1e-3,1e-3", "--batch-size", "1"]
    argv = train_argv(files, tmp_path / "ddp.pt", *args)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *argv[1:]]
    (tmp_path / "tmp").mkdir()
    env = {**child_env(), "TMPDIR": str(tmp_path / "tmp")}  # torchrun leaves a torchelastic_* folder in TMPDIR
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [x for x in p.stdout.splitlines() if x.startswith("{")]
    assert sum('"event": "done"' in x for x in lines) == 1 and '"world_size": 2' in lines[0]
    assert not (tmp_path / "ddp.pt.resume.pt").exists()
    # --plan-memory under torchrun plans one rank of two (a gradient buffer more than alone), reported once
    plan = subprocess.run([*cmd, "--plan-memory"], capture_output=True, text=True, env=env, timeout=300)
    assert plan.returncode == 0, plan.stderr[-2000:]
    plans = [json.loads(x) for x in plan.stdout.splitlines() if '"memory_plan"' in x]
    code, records, err = run_train(files, tmp_path / "alone.pt", *args, "--plan-memory")
    alone = next(r for r in records if r.get("event") == "memory_plan")
    assert len(plans) == 1 and plans[0]["world_size"] == 2 and alone["world_size"] == 1
    assert plans[0]["state_mb"] == pytest.approx(alone["state_mb"] * 1.5, abs=0.1)  # rounded to 0.1 MB
    assert not (tmp_path / "alone.pt").exists()
    code, records, err = run_train(files, tmp_path / "one.pt", *args[:-1], "2", "--micro-batch-size", "1")
    assert code == 0, err
    assert records[-1]["steps"] == 40
    assert not _close(weights(tmp_path / "ddp.pt"), weights(tmp_path / "one.pt"), 1e-6)
