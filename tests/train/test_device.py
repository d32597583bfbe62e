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
from edge_omen.errors import EXIT_INTERRUPTED, EXIT_RESOURCE, EXIT_UNAVAILABLE, Unavailable, UsageError
from edge_omen.model.checkpoint import load_checkpoint, save_checkpoint
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions
from edge_omen.train.device import resolve_device
from edge_omen.train.device_check import make_detect
from train_child import child_env

CHILD = Path(__file__).with_name("fake_gpu_child.py")
SCALE = 8  # tests/fake_gpu.py counts each device byte this many times: the tiny model's shares are whole MB
ARGS = ["--model-preset", "tiny", "--epochs", "1", "--clip-length", "4", "--log-every", "1", "--lr", "1e-3",
        "--max-steps", "6", "--checkpoint-every", "100", "--device", "fakegpu:0"]


def _train_argv(data: Path, out: Path) -> list[str]:
    return [sys.executable, str(CHILD), "cli", "train", "--data", str(data), "--classes", "car,pedestrian",
            "--out", str(out), "--threads", "1", "--json", *ARGS]


def _records(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def _train(data: Path, out: Path, *more: str) -> subprocess.CompletedProcess:
    return subprocess.run(_train_argv(data, out) + list(more), capture_output=True, text=True,
                          env={**child_env(), "FAKE_GPU_SCALE": str(SCALE)}, timeout=300)


@pytest.fixture(scope="module")
def whole(sample_dir, tmp_path_factory) -> tuple[Path, list[dict]]:
    """Six steps on the device, uninterrupted and on all of its memory: the checkpoint and the log."""
    out = tmp_path_factory.mktemp("whole") / "whole.pt"
    p = _train(sample_dir, out)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, _records(p.stdout)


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


def test_a_run_on_the_device_stopped_and_resumed_ends_where_an_uninterrupted_one_does(sample_dir, tmp_path, whole):
    whole, records = whole
    assert records[-1]["device"] == "fakegpu:0"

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
    p = _train(sample_dir, out)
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


def test_a_keyframe_past_the_gpu_share_trains_again_at_half_the_micro_batch_and_below_one_clip_stops(
        sample_dir, tmp_path, whole):
    """Measured on the fake device (its allocator counts as CUDA's, tests/fake_gpu.py): the batch of 2 peaks
    at 21.4 MB there, micro-batch 1 at 16.2."""
    whole, records = whole
    assert records[-1]["device_peak_mb"] > 19
    p = _train(sample_dir, tmp_path / "capped.pt", "--device-memory-mb", "19")
    assert p.returncode == 0, p.stderr[-3000:]
    records = _records(p.stdout)
    cap = records[0]  # set with the model on the device already (its weights, 0.34 MB counted 8 times)
    assert (cap["event"], cap["device_memory_mb"], cap["device_total_mb"]) == ("device_memory", 19, 2048)
    assert 2040 < cap["device_free_mb"] < 2048
    # the first step fits; the second, with AdamW's moments now there too, does not, and trains again at
    # one clip, as does the rest
    [adapt] = [r for r in records if r["event"] == "device_memory_adapt"]
    assert (adapt["stage"], adapt["step"], adapt["micro_batch_size"]) == (1, 1, 1)
    assert [r["micro_batch_size"] for r in records if r["event"] == "step"] == [2, 1, 1, 1, 1, 1]
    assert records[-1]["steps"] == 6 and records[-1]["device_peak_mb"] <= 19
    a, b = (load_checkpoint(f)[0].state_dict() for f in (whole, tmp_path / "capped.pt"))
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-3  # the whole batch's gradient, in two halves

    p = _train(sample_dir, tmp_path / "small.pt", "--device-memory-mb", "8")  # below one clip: nothing to halve
    err = p.stderr.strip().splitlines()
    assert p.returncode == EXIT_RESOURCE and len(err) == 1, p.stderr[-3000:]
    assert "fakegpu:0 ran out of memory at micro-batch 1" in err[0] and "raise --device-memory-mb" in err[0]
    assert not (tmp_path / "small.pt").exists()
    _, _, resume = load_checkpoint(tmp_path / "small.pt.resume.pt")  # the same command continues from it
    position = json.loads(resume["position"])
    assert (position["stage_index"], position["epoch"], position["batch"], position["frame"], position["step"]) == \
        (0, 0, 0, 0, 0)  # the keyframe it could not train


def test_a_gpu_share_asked_of_a_run_on_the_cpu_is_said_to_do_nothing(sample_dir, tmp_path, capsys):
    code = main(["train", "--data", str(sample_dir), "--classes", "car", "--out", str(tmp_path / "m.pt"),
                 "--model-preset", "tiny", "--epochs", "1", "--clip-length", "2", "--max-steps", "1",
                 "--threads", "1", "--device-memory-mb", "100"])
    err = capsys.readouterr().err
    assert code == 0 and "edge-omen: warning: --device-memory-mb caps a GPU's memory; on the CPU the memory " \
        "budget bounds the process (--memory-budget-mb" in err, err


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
