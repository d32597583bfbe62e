"""Training and inference on a GPU, proven on a CPU-only machine with tests/fake_gpu.py's device (in a
child process each): every tensor the model, the losses and the loop make stays on the model's device,
gradients and predictions equal the CPU's, and a stopped run resumes exactly. And `--device` refuses what
this machine does not have."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from edge_omen.cli import main
from edge_omen.errors import EXIT_INTERRUPTED, EXIT_UNAVAILABLE, Unavailable, UsageError
from edge_omen.model.checkpoint import load_checkpoint, save_checkpoint
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions
from edge_omen.train.device import resolve_device
from edge_omen.train.device_check import make_detect
from train_child import child_env

CHILD = Path(__file__).with_name("fake_gpu_child.py")
ARGS = ["--model-preset", "tiny", "--epochs", "1", "--clip-length", "4", "--log-every", "1", "--lr", "1e-3",
        "--max-steps", "6", "--checkpoint-every", "100", "--device", "fakegpu:0"]


def _train_argv(data: Path, out: Path) -> list[str]:
    return [sys.executable, str(CHILD), "cli", "train", "--data", str(data), "--classes", "car,pedestrian",
            "--out", str(out), "--threads", "1", "--json", *ARGS]


def _records(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_gradients_and_predictions_on_the_device_equal_the_cpus(sample_dir, tmp_path):
    spec = DatasetSpec(tmp_path, 1, 21, preset("tiny"), keyframes=4,  # a junction with its recorded map
                       options=SceneOptions(layout="intersection", density=0.9, moving=1.0))
    generate_sequence(tmp_path / "j.mcap", spec, 0)
    p = subprocess.run([sys.executable, str(CHILD), "compare", str(sample_dir), str(tmp_path)], capture_output=True,
                       text=True, env=child_env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout)
    assert got["mixing_raises"]  # the fake device catches what a GPU would refuse
    assert got["stage2_context"]["map_points"] > 100  # the map reaches the motion head
    for stage, n_params in (("stage1", 192), ("stage2", 230), ("stage2_context", 238)):
        g = got[stage]
        assert g["parameters"] == n_params and g["same_parameters"] and g["devices"] == ["fakegpu:0"], g
        assert g["max_abs_grad"] > 1 and g["relative"] <= 1e-4, g  # composite ops decompose otherwise there
    assert got["stage1"]["wrapped"] and got["stage2"]["wrapped"]
    pred = got["predictions"]
    assert pred["want"] == pred["got"] > 100 and pred["same_tracks"], pred
    assert pred["max_score_diff"] < 1e-5 and pred["max_mode_diff"] < 1e-3, pred


def test_a_run_on_the_device_stopped_and_resumed_ends_where_an_uninterrupted_one_does(sample_dir, tmp_path, capsys):
    whole = tmp_path / "whole.pt"
    p = subprocess.run(_train_argv(sample_dir, whole), capture_output=True, text=True, env=child_env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert _records(p.stdout)[-1]["device"] == "fakegpu:0"

    out = tmp_path / "m.pt"
    child = subprocess.Popen(_train_argv(sample_dir, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=child_env())
    assert child.stdout is not None
    for line in child.stdout:  # stop mid-clip: a bank state in flight goes into the resume file
        r = json.loads(line)
        if r["event"] == "step" and r["stage"] == 1 and r["step"] == 2:
            child.send_signal(signal.SIGTERM)
            break
    _, err = child.communicate(timeout=120)
    assert child.returncode == EXIT_INTERRUPTED, err[-3000:]
    p = subprocess.run(_train_argv(sample_dir, out), capture_output=True, text=True, env=child_env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert _records(p.stdout)[0]["event"] == "resume"

    seq = sorted(sample_dir.glob("*.mcap"))[0]
    model, meta, _ = load_checkpoint(whole)
    save_checkpoint(tmp_path / "detects.pt", make_detect(model), meta)  # six steps detect nothing yet
    predict = ["predict", "--model", str(tmp_path / "detects.pt"), "--sequence", str(seq), "--min-score", "0.1", "--json"]
    p = subprocess.run([sys.executable, str(CHILD), "cli", *predict, "--device", "fakegpu:0",
                        "--out", str(tmp_path / "device.json")], capture_output=True, text=True, env=child_env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert main([*predict, "--device", "cpu", "--out", str(tmp_path / "cpu.json")]) == 0  # the CPU needs no child
    on_device, on_cpu = (json.loads((tmp_path / f).read_text()) for f in ("device.json", "cpu.json"))
    [frames] = on_cpu.values()
    agents = lambda layout: [a for seq in layout.values() for t in sorted(seq) for a in seq[t]]  # noqa: E731
    assert on_device.keys() == on_cpu.keys() and len(frames) == 20 and len(agents(on_cpu)) > 100
    assert [(a["name"], a["track_id"]) for a in agents(on_device)] == [(a["name"], a["track_id"]) for a in agents(on_cpu)]
    for a, b in zip(agents(on_device), agents(on_cpu)):
        assert abs(a["detection_score"] - b["detection_score"]) < 1e-5
        assert torch.allclose(torch.tensor(a["prediction_m"]), torch.tensor(b["prediction_m"]), atol=1e-3)

    a = torch.load(whole, weights_only=True)["state_dict"]  # a checkpoint holds CPU tensors: loads anywhere
    b = torch.load(out, weights_only=True)["state_dict"]
    assert {v.device.type for v in a.values()} == {"cpu"}
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_auto_and_cpu_resolve_to_the_cpu_here(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == resolve_device("CPU") == torch.device("cpu")


@pytest.mark.parametrize("name, error, says", [
    ("cuda", Unavailable, "no CUDA GPU is usable here"),
    ("cuda:1", Unavailable, "no CUDA GPU is usable here"),
    ("tpu", UsageError, "not a device"),
    ("mps", UsageError, "runs its model on the CPU or on CUDA GPUs"),
])
def test_a_device_this_machine_cannot_train_on_is_refused(monkeypatch, name, error, says):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(error, match=says):
        resolve_device(name)


def test_a_gpu_beyond_the_nodes_count_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(Unavailable, match="GPU 2 asked for .LOCAL_RANK 2., but this node has 2"):
        resolve_device("cuda", rank=2)


@pytest.mark.parametrize("command", [
    ["train", "--data", "{d}", "--classes", "car", "--out", "{d}/m.pt"],
    ["eval", "--model", "{d}/m.pt", "--data", "{d}", "--out", "{d}/report.md"],
    ["predict", "--model", "{d}/m.pt", "--sequence", "{d}/s.mcap", "--out", "{d}/p.json"],
])
def test_a_command_on_a_missing_gpu_exits_with_one_line_before_it_reads_anything(monkeypatch, capsys, tmp_path,
                                                                                   command):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    code = main([a.format(d=tmp_path) for a in command] + ["--device", "cuda"])
    err = capsys.readouterr().err
    assert code == EXIT_UNAVAILABLE and "no CUDA GPU is usable here" in err and "--device cpu" in err, err
    assert len(err.strip().splitlines()) == 1 and list(tmp_path.iterdir()) == []
