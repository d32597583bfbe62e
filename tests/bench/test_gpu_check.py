"""bench/gpu_check.py, the script a session lent a GPU runs there, kept working here: on the CPU it
compares the CPU with itself (exactly equal), and a GPU this machine lacks is reported, not raised."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "gpu_check.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


def test_on_the_cpu_it_measures_every_part_and_finds_no_difference():
    p = _run("--device", "cpu", "--preset", "tiny", "--steps", "1", "--keyframes", "4")
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    for stage in ("grads_stage1", "grads_stage2"):
        g = out[stage]
        assert g["same_parameters"] and g["parameters"] > 100 and g["devices"] == ["cpu"] and g["max_abs_grad"] > 1
        assert g["max_abs_diff"] == 0.0
    pred = out["predictions"]
    assert pred["want"] == pred["got"] > 10 and pred["same_tracks"] and pred["max_score_diff"] == 0.0
    assert out["train_steps_per_s"]["cpu"] > 0 and out["inference_ms_per_keyframe"]["device"] > 0
    assert out["command"] == {**out["command"], "rc": 0, "steps": 1, "device": "cpu", "checkpoint_devices": ["cpu"]}
    assert "device_peak_mb" not in out["command"] and "share" not in out  # the CPU has no GPU memory to share
    step = out["step"]
    assert step["rc"] == 0 and step["device"] == "cpu" and step["same_filter_stats"] and step["same_buffer"], step
    assert step["weights_relative"] == {"median": 0.0, "max": 0.0} and step["seconds"]["device"] > 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_without_a_gpu_it_says_so_in_its_json_line():
    p = _run("--device", "cuda")
    assert p.returncode == 69
    assert "no CUDA GPU is usable here" in json.loads(p.stdout)["skipped"]
