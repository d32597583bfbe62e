"""The demo's tiny size, end to end through the real parts (daemon, trainer, packs, registry), as a user runs it."""

import itertools
import json
import time
from pathlib import Path

import pytest

from edge_omen.cli import main
from edge_omen.demo import SIZES, _wait, table_markdown
from edge_omen.errors import Unavailable


def test_tiny_demo_commits_a_two_class_model_and_reports_the_contrast(tmp_path, capsys):
    workdir = tmp_path / "demo"
    assert main(["demo", "--tiny", "--json", "--workdir", str(workdir)]) == 0
    out = capsys.readouterr()
    r = json.loads(out.out)  # stdout is the JSON document alone; the story goes to stderr
    assert r["size"] == "tiny"
    assert r["model"] == {"version": "v0002", "state": "COMMITTED", "classes": ["car", "pedestrian"]}
    assert r["buffer"] == {"size": SIZES["tiny"].buffer, "target": SIZES["tiny"].buffer}
    assert r["gate"]["passed"] and set(r["gate"]["old"]) == {"car"} and set(r["gate"]["new"]) == {"pedestrian"}
    assert r["trial"]["passed"] and r["trial"]["keyframes"] > 0
    assert [row["model"] for row in r["table"]] == ["before (base model)", "OMEN (committed on the vehicle)",
                                                  "plain fine-tuning"]
    assert r["contrast"]["model"] == "plain fine-tuning" and "FPP_car" in r["contrast"]
    assert r["table"][0]["FPP_car"] == 0.0
    assert all(Path(p).exists() and Path(p).stat().st_size > 1000 for p in r["pictures"])
    assert json.loads((workdir / "result.json").read_text())["model"]["version"] == "v0002"
    assert (workdir / "table.md").read_text() == table_markdown(r["table"])
    assert "[5/5]" in out.err and "[1/5]" in out.err
    assert r["inspect"][0].endswith("vehicle.toml status")
    # the vehicle's own record agrees: its config file opens the registry the demo committed into
    assert main(["--config", str(workdir / "vehicle.toml"), "model", "ls", "--json"]) == 0
    models = {m["version"]: m for m in json.loads(capsys.readouterr().out)}
    assert models["v0002"]["state"] == "COMMITTED" and models["v0002"]["active"]


def test_the_real_sizes_stop_before_any_work_when_the_base_model_is_missing(tmp_path, monkeypatch, capsys):
    from edge_omen.model import shipped

    monkeypatch.setattr(shipped, "BASE_MODEL", tmp_path / "weights" / "base_car.pt")
    for flags in (["--quick"], []):
        assert main(["demo", *flags, "--workdir", str(tmp_path / "demo")]) == 66
        err = capsys.readouterr().err
        assert "the shipped base model not found" in err and "demo --tiny" in err and "Traceback" not in err
    assert not (tmp_path / "demo").exists()


def test_sigterm_shuts_the_simulated_vehicle_down_and_leaves_the_step_resumable(tmp_path, capsys):
    import os
    import signal
    import subprocess
    import sys
    import time

    workdir = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "edge_omen", "demo", "--tiny", "--workdir", str(workdir)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})
    deadline = time.monotonic() + 300
    for line in proc.stdout:  # the story, line by line
        if "step: running" in line or time.monotonic() > deadline:
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 75, err
    assert "stopped by SIGTERM" in err and "Traceback" not in err
    assert main(["--config", str(workdir / "vehicle.toml"), "jobs", "ls", "--json"]) == 0
    (job,) = json.loads(capsys.readouterr().out)
    assert job["state"] == "preempted" and job["pid"] is None  # checkpointed by its trainer, which has exited
    left = subprocess.run(["pgrep", "-f", str(workdir)], capture_output=True, text=True).stdout.split()
    assert left == [], f"processes of the demo still running: {left}"


def test_a_model_the_gate_refuses_is_reported_and_scored_and_the_vehicle_keeps_its_model(tmp_path, monkeypatch,
                                                                                          capsys):
    import dataclasses

    from edge_omen import demo

    # the real gate (pedestrian mAP_f >= 0.05) against an untrained tiny model: refused
    monkeypatch.setitem(demo.SIZES, "tiny", dataclasses.replace(SIZES["tiny"], relaxed_gate=False))
    assert main(["demo", "--tiny", "--workdir", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    r = json.loads((tmp_path / "demo" / "result.json").read_text())
    assert not r["committed"] and r["active"] == "v0001" and r["model"]["version"] == "v0002"
    assert r["model"]["state"] == "REJECTED" and "needs 0.05" in r["refused_because"]
    assert not r["gate"]["passed"] and r["trial"] is None
    assert [row["model"] for row in r["table"]] == ["before (base model)", "OMEN (refused by the vehicle)",
                                                  "plain fine-tuning"]
    assert "the vehicle refused model v0002 and drives on v0001" in out and "trial: not run" in out


def test_the_step_is_waited_for_while_it_moves_and_given_up_when_it_stalls():
    """A fixed timeout failed the full demo on a slower CPU with its step a third into stage 2."""
    t0 = time.monotonic()
    calls = itertools.count()
    _wait("a slow step", lambda: time.monotonic() - t0 > 0.5, 0.1, progress=lambda: next(calls), interval_s=0.01)
    assert time.monotonic() - t0 > 0.5  # five times the timeout, and still waited for: it kept moving
    with pytest.raises(Unavailable, match=r"gave up on a stuck step: no progress for 0.1 s \(last: stage2 35%\)"):
        _wait("a stuck step", lambda: False, 0.1, progress=lambda: "stage2 35%", interval_s=0.01)
    with pytest.raises(Unavailable, match="timed out waiting for provisioning"):
        _wait("provisioning", lambda: False, 0.05, interval_s=0.01)


def test_a_step_the_next_drive_preempted_ends_the_wait_with_what_to_do(tmp_path):
    """The demo's vehicle parks once: waiting on a preempted step would only end at stall_s, unexplained."""
    from edge_omen.daemon.jobs import Job
    from edge_omen.demo import drove_off

    job = Job(3, "pedestrian-1", "running", "stage1", 0.4, 1, 123, "", None, 0, 0, None)
    assert drove_off(job, SIZES["full"], tmp_path) is None
    why = drove_off(Job(**{**job.__dict__, "state": "preempted", "pid": None}), SIZES["full"], tmp_path)
    assert why.startswith("the vehicle drove off after its 600-minute parked spell with the step still at stage1 40%")
    assert why.endswith(f"`edge-omen --config {tmp_path / 'vehicle.toml'} jobs show 3`")
