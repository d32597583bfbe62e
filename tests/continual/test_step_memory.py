"""`step --memory-budget-mb`: the training loop's plan and guard (train/memory.py) in both stages, so the
step's peak RSS stays under the budget; a budget below what a stage needs stops the step before that
stage trains, with one error line that says what to do (exit 79), and the phases before it are kept."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from edge_omen.errors import EXIT_RESOURCE
from edge_omen.model.checkpoint import CheckpointMeta, save_checkpoint
from edge_omen.model.config import preset
from edge_omen.model.sparse_drive import SparseDrive
from edge_omen.train.device_check import make_detect
from child_env import child_env



@pytest.fixture(scope="module")
def default_car(tmp_path_factory) -> Path:
    """The default model's size (its activations are what a budget must hold), confident about cars."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("default") / "car.pt"
    save_checkpoint(path, make_detect(SparseDrive(preset("default"), ["car"])), CheckpointMeta(["car"], {}))
    return path


def _step(world, model: Path, masks: Path, out: Path, *extra: object) -> subprocess.CompletedProcess:
    """In a child process: its VmHWM is the step's own."""
    argv = [sys.executable, "-m", "edge_omen", "step", "--model", model, "--new", world["new"][0], "--classes",
            "pedestrian", "--masks", masks, "--out", out, "--epochs", "1", "--clip-length", "2", "--batch-size", "4",
            "--replay-size", "2", "--threads", "1", "--json", *extra]
    env = child_env()
    return subprocess.run([str(a) for a in argv], capture_output=True, text=True, env=env, timeout=600)


def test_a_budget_below_the_steps_peak_switches_to_accumulation_and_holds(world, default_car, mask_dir, tmp_path):
    free = _step(world, default_car, mask_dir, tmp_path / "free.pt")
    assert free.returncode == 0, free.stderr[-3000:]
    peak = json.loads(free.stdout)["peak_rss_mb"]
    budget = int(peak - 40)
    held = _step(world, default_car, mask_dir, tmp_path / "held.pt", "--memory-budget-mb", budget)
    assert held.returncode == 0, held.stderr[-3000:]
    report = json.loads(held.stdout)
    plans = report["memory_plan"]
    assert sorted(plans) == ["stage1", "stage2"] and all(p["budget_mb"] == budget for p in plans.values())
    assert min(p["micro_batch_size"] for p in plans.values()) < 4 and all(p["floor_mb"] < budget for p in plans.values())
    assert report["peak_rss_mb"] <= budget < peak, (report["peak_rss_mb"], budget, peak)
    assert report["filter_stats"] == json.loads(free.stdout)["filter_stats"]


def test_a_budget_below_a_stages_floor_stops_the_step_in_one_line_and_keeps_what_is_done(world, default_car, mask_dir,
                                                                                        tmp_path):
    p = _step(world, default_car, mask_dir, tmp_path / "s.pt", "--memory-budget-mb", 512)
    assert p.returncode == EXIT_RESOURCE == 79, p.stderr[-3000:]
    errors = [line for line in p.stderr.splitlines() if line.startswith("edge-omen: error:")]
    assert len(errors) == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
    assert "memory budget 512 MB is below the measured floor" in errors[0] and "--memory-budget-mb to at least" in errors[0]
    done = json.loads((tmp_path / "s.pt.work" / "step.json").read_text())["done"]  # stage 1's floor is near 512 MB
    assert done in (["pseudo_label", "filter"], ["pseudo_label", "filter", "stage1"]) and not (tmp_path / "s.pt").exists()
