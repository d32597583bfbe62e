"""Exact resume: a run stopped by SIGTERM (or killed after a periodic resume file) and run again ends with
the weights of a run never stopped."""

from __future__ import annotations

import json
import signal
import subprocess

import pytest
import torch

from edge_omen.errors import EXIT_INTERRUPTED
from train_child import child_env, run_train, train_argv, weights

ARGS = ["--model-preset", "tiny", "--epochs", "1", "--clip-length", "4", "--log-every", "1", "--lr", "1e-3",
        "--checkpoint-every", "3"]  # 20 steps per stage, stages 1 and 2


def _stop_at(argv: list[str], step: int, sig: signal.Signals) -> tuple[int, str, list[dict]]:
    """Run the child and send `sig` once it has logged optimiser step `step` of stage 1."""
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
    records = []
    assert p.stdout is not None
    for line in p.stdout:
        r = json.loads(line)
        records.append(r)
        if r["event"] == "step" and r["stage"] == 1 and r["step"] == step:
            p.send_signal(sig)
            break
    out, err = p.communicate(timeout=120)
    records += [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    return p.returncode, err, records


@pytest.fixture(scope="module")
def uninterrupted(sample_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "m.pt"
    code, records, err = run_train(sample_dir, out, *ARGS)
    assert code == 0, err
    assert not out.with_name("m.pt.resume.pt").exists()
    return out, records[-1]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_stopped_and_resumed_ends_with_the_weights_of_an_uninterrupted_run(uninterrupted, sample_dir, tmp_path, sig):
    whole, done = uninterrupted
    out = tmp_path / "m.pt"
    code, err, records = _stop_at(train_argv(sample_dir, out, *ARGS), 6, sig)  # mid-clip: a bank state in flight
    resume = tmp_path / "m.pt.resume.pt"
    assert resume.exists() and not out.exists()
    if sig == signal.SIGTERM:
        assert code == EXIT_INTERRUPTED == 75
        assert "stopped after optimiser step" in err and f"resume state in {resume}" in err
        at = json.loads(torch.load(resume, weights_only=True)["extra"]["position"])
        assert at["stage_index"] == 0 and at["step"] >= 6 and at["frame"] == at["step"] % 4  # the next keyframe
    else:
        assert code == -signal.SIGKILL  # killed: the periodic resume file (every 3 steps) is what is left
    code, again, err = run_train(sample_dir, out, *ARGS)
    assert code == 0, err
    assert again[0]["event"] == "resume" and again[0]["stage"] == 1 and again[0]["step"] >= 6 - 3 * (sig == signal.SIGKILL)
    assert again[-1]["steps"] == done["steps"] == 40
    assert not resume.exists()
    a, b = weights(whole), weights(out)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=0, atol=1e-6), k
    first = [r for r in records if r["event"] == "step"]
    later = [r for r in again if r["event"] == "step"]
    assert first[0]["step"] == 1 and later[-1]["step"] == 20


def test_a_resume_file_of_another_run_is_refused(uninterrupted, sample_dir, tmp_path):
    out = tmp_path / "m.pt"
    code, _, _ = _stop_at(train_argv(sample_dir, out, *ARGS), 2, signal.SIGTERM)
    assert code == EXIT_INTERRUPTED
    code, _, err = run_train(sample_dir, out, *ARGS, "--seed", "1")
    assert code == 65 and "was written by another training run" in err and len(err.strip().splitlines()) == 1
