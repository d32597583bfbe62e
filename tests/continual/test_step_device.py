"""A step on a GPU, proven on tests/fake_gpu.py's device (in a child process): every phase that runs a
model (pseudo-labelling, stage 1 and 2, LwF's teacher, replay selection) keeps its tensors on the
model's device, the step ends with the labels, buffer and weights of the same step on the CPU, also
when its keyframes run out of the device's memory share, and one stopped on the device resumes there
exactly."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from edge_omen.cli import main
from edge_omen.errors import EXIT_INTERRUPTED, EXIT_UNAVAILABLE
from edge_omen.model.checkpoint import load_checkpoint, save_checkpoint
from edge_omen.store.labels import read_label_set
from child_env import ROOT, child_env

CHILD = ROOT / "tests" / "train" / "fake_gpu_child.py"


def _argv(world, base, masks, method: str, out: Path) -> list[str]:
    return [str(a) for a in ("step", "--model", base, "--new", world["new"][0], "--classes", "pedestrian",
                             "--replay", world["base"][0].parent, "--masks", masks, "--method", method, "--out", out,
                             "--epochs", "1", "--clip-length", "4", "--replay-size", "3", "--threads", "1", "--json")]


def _labels(report: dict) -> dict[str, list[tuple[int, str, list[float]]]]:
    """Per sequence, every pseudo-label as (track id, class, box centre)."""
    out = {}
    for sid, path in report["label_sets"].items():
        ls = read_label_set(Path(path))
        out[sid] = [(lab.box.track_id, lab.box.label, list(lab.box.center)) for t in sorted(ls.keyframes)
                    for lab in ls.keyframes[t]]
    return out


def _spread(a: dict, b: dict, base: dict) -> tuple[float, float]:
    """-> median and largest over the weight tensors the step trained of |a - b| / |a - base|."""
    r = sorted(float((a[k] - b[k]).norm() / (a[k] - base[k]).norm()) for k in a
               if a[k].is_floating_point() and k in base and base[k].shape == a[k].shape and (a[k] - base[k]).any())
    return r[len(r) // 2], r[-1]


@pytest.mark.parametrize("method", ["omen", "lwf"])
def test_a_step_on_the_device_ends_where_the_same_step_on_the_cpu_does(world, confident_base, mask_dir, tmp_path,
                                                                      capsys, method):
    """A few optimiser steps of AdamW carry rounding far (an update's size does not follow its gradient's),
    so the device's weights are held against the CPU's own spread: the same step from the base weights
    moved by 1e-6 of themselves, the size of the device's gradient differences (tests/train/test_device.py)."""
    for d in ("cpu", "dev", "nudged"):
        (tmp_path / d).mkdir()
    model, meta, _ = load_checkpoint(confident_base)
    base = {k: v.clone() for k, v in model.state_dict().items()}
    torch.manual_seed(0)
    with torch.no_grad():
        for w in model.parameters():
            w.mul_(1 + 1e-6 * torch.randn_like(w))
    save_checkpoint(tmp_path / "nudged.pt", model, meta)
    reports = {}
    for model, out in ((confident_base, "cpu"), (tmp_path / "nudged.pt", "nudged")):
        assert main(_argv(world, model, mask_dir, method, tmp_path / out / "s.pt")) == 0
        reports[out] = json.loads(capsys.readouterr().out)
    env = {**child_env(), "FAKE_GPU_SCALE": "4"}  # tests/fake_gpu.py: each byte counts 4 times
    # OMEN's step on the device within 9 MB of it, where its batch of 2 peaks at 10.1 MB and a batch of 1 at
    # 7.0: the first keyframe of each stage that runs out trains again one clip at a time, and so do the
    # rest (the same gradient); LwF's on the whole device
    cap = ["--device-memory-mb", "9"] if method == "omen" else []
    p = subprocess.run([sys.executable, str(CHILD), "cli", *_argv(world, confident_base, mask_dir, method,
                                                                  tmp_path / "dev" / "s.pt"), "--device", "fakegpu:0",
                        *cap], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    on_cpu, on_device = reports["cpu"], json.loads(p.stdout)
    assert (on_cpu["device"], on_device["device"]) == ("cpu", "fakegpu:0")
    adapted = [line for line in p.stderr.splitlines() if "event=device_memory_adapt" in line]
    if cap:
        assert 0 < on_device["device_peak_mb"] <= 9 and len(adapted) == 2, p.stderr[-3000:]  # once in each stage
        assert all("micro_batch_size=1" in line for line in adapted)
    else:
        assert on_device["device_peak_mb"] > 9 and not adapted
    assert on_device["filter_stats"] == on_cpu["filter_stats"]
    a, b = _labels(on_cpu), _labels(on_device)
    assert a.keys() == b.keys() and (sum(map(len, a.values())) > 20 if method == "omen" else not a)
    for sid in a:
        assert [(t, c) for t, c, _ in a[sid]] == [(t, c) for t, c, _ in b[sid]]
        assert torch.allclose(torch.tensor([x for *_, x in a[sid]]), torch.tensor([x for *_, x in b[sid]]), atol=1e-4)
    assert [(e["sequence_id"], e["class"]) for e in on_device["buffer"]] == \
        [(e["sequence_id"], e["class"]) for e in on_cpu["buffer"]]

    want, got, near = (torch.load(tmp_path / d / "s.pt", weights_only=True)["state_dict"] for d in ("cpu", "dev", "nudged"))
    assert want.keys() == got.keys() and {v.device.type for v in got.values()} == {"cpu"}
    device, own = _spread(want, got, base), _spread(want, near, base)
    assert 0 < own[0] and device[0] <= 3 * own[0] and device[1] <= 3 * own[1], (device, own)
    if method != "lwf":
        return
    # stopped mid-clip in stage 1 (the student's and the teacher's banks in flight) and resumed on the
    # device: the weights of the uninterrupted run on the device, bit for bit
    (tmp_path / "resumed").mkdir()
    argv = [sys.executable, str(CHILD), "cli", *_argv(world, confident_base, mask_dir, method,
                                                     tmp_path / "resumed" / "s.pt"), "--device", "fakegpu:0"]
    child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    assert child.stderr is not None
    for line in child.stderr:
        if "phase=stage1 fraction=0.25" in line:
            child.send_signal(signal.SIGTERM)
            break
    _, err = child.communicate(timeout=300)
    assert child.returncode == EXIT_INTERRUPTED, err[-3000:]
    assert subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600).returncode == 0
    again = torch.load(tmp_path / "resumed" / "s.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(again[k], got[k]) for k in got)


def test_a_step_on_a_missing_gpu_exits_with_one_line_before_it_reads_anything(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    code = main(["step", "--model", str(tmp_path / "m.pt"), "--new", str(tmp_path), "--classes", "truck",
                 "--out", str(tmp_path / "s.pt"), "--device", "cuda"])
    err = capsys.readouterr().err
    assert code == EXIT_UNAVAILABLE and "no CUDA GPU is usable here" in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []
