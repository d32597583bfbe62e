"""`edge-omen train / predict / eval` end to end on sample sequences with the tiny model preset."""

import json

import pytest
import torch

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_CANT_CREATE, EXIT_USAGE
from edge_omen.model import load_checkpoint, read_meta
from edge_omen.sequence.sample import write_sample_sequence


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def trained(sample_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "new" / "m.pt"  # a directory that does not exist yet is made
    code = main(["train", "--data", str(sample_dir), "--classes", "car,pedestrian", "--out", str(out),
                 "--model-preset", "tiny", "--epochs", "1", "--clip-length", "4", "--json"])
    assert code == 0
    return out


def test_train_writes_a_checkpoint_with_provenance(trained, sample_dir):
    meta = read_meta(trained)
    assert meta.classes == ["car", "pedestrian"] and meta.stages == [1, 2]
    assert meta.sim_version is None  # the sample sequences are not from the simulator
    assert meta.train["command"][:2] == ["edge-omen", "train"] and meta.train["steps"] > 0
    cmd = meta.train["command"]
    assert cmd[cmd.index("--assign-k") + 1] == "1" and cmd[cmd.index("--model-preset") + 1] == "tiny"
    assert meta.train["config"]["assign_k"] == 1
    assert [h["stage"] for h in meta.history] == [1, 2]


def test_train_json_lines(sample_dir, tmp_path, capsys):
    code, out, _ = run(capsys, "train", "--data", sample_dir / "seq0.mcap", sample_dir / "seq1.mcap", "--classes", "car",
                       "--out", tmp_path / "c.pt", "--model-preset", "tiny", "--stage", "1", "--epochs", "1",
                       "--clip-length", "4", "--json", "--log", tmp_path / "log.jsonl", "--threads", "auto")
    assert code == 0
    records = [json.loads(line) for line in out.splitlines()]
    assert records[0]["event"] == "start" and records[-1]["event"] == "done"
    assert records[-1]["stages"] == [1] and records[-1]["classes"] == ["car"]
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == len(records) - 1
    train = read_meta(tmp_path / "c.pt").train
    assert train["config"]["adaptive_threads"] is True
    assert train["command"][train["command"].index("--threads") + 1] == "auto"


def test_stage_all_warms_the_encoder_up_first(sample_dir, tmp_path, capsys):
    code, _, _ = run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "s.pt",
                     "--model-preset", "tiny", "--stage", "all", "--stage0-epochs", "2", "--epochs", "1",
                     "--clip-length", "4", "--json")
    assert code == 0
    meta = read_meta(tmp_path / "s.pt")
    assert meta.stages == [0, 1, 2] and [h["stage"] for h in meta.history] == [0, 0, 1, 2]
    assert "dense_heat" in meta.history[0] and "motion_reg" not in meta.history[0]
    cmd = meta.train["command"]
    assert cmd[cmd.index("--stage0-epochs") + 1] == "2" and meta.train["config"]["epochs_stage0"] == 2
    with pytest.raises(SystemExit) as e:  # argparse's own exit, after one usage line
        run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "t.pt",
            "--stage", "all", "--stage0-share", "1.5")
    assert e.value.code == EXIT_USAGE and "argument --stage0-share: must be at most 1, not 1.5" in capsys.readouterr().err


def test_stage3_trains_the_motion_head_of_the_init_model(trained, sample_dir, tmp_path, capsys):
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "car,pedestrian", "--out", tmp_path / "m.pt",
                       "--stage", "3")
    assert code == EXIT_USAGE and "--init" in err and not (tmp_path / "m.pt").exists()
    code, _, _ = run(capsys, "train", "--data", sample_dir, "--classes", "car,pedestrian", "--init", trained,
                     "--out", tmp_path / "m.pt", "--stage", "3", "--epochs", "1", "--clip-length", "4", "--json")
    assert code == 0
    meta = read_meta(tmp_path / "m.pt")
    assert meta.stages == [1, 2, 3] and [h["stage"] for h in meta.history] == [1, 2, 3]
    before, after = torch.load(trained, weights_only=True), torch.load(tmp_path / "m.pt", weights_only=True)
    changed = {k.split(".")[0] for k in before["state_dict"] if not torch.equal(before["state_dict"][k], after["state_dict"][k])}
    assert changed == {"motion"}


def test_mode_context_is_added_to_an_init_model_and_trained_in_stage3(trained, sample_dir, tmp_path, capsys):
    code, _, _ = run(capsys, "train", "--data", sample_dir, "--classes", "car,pedestrian", "--init", trained,
                     "--out", tmp_path / "m.pt", "--stage", "3", "--epochs", "1", "--clip-length", "4", "--json",
                     "--mode-context", "2")
    assert code == 0
    meta = read_meta(tmp_path / "m.pt")
    assert read_meta(trained).model_config["mode_context_points"] == 0 and meta.model_config["mode_context_points"] == 2
    cmd = meta.train["command"]
    assert cmd[cmd.index("--mode-context") + 1] == "2"
    weights = torch.load(tmp_path / "m.pt", weights_only=True)["state_dict"]
    assert weights["motion.context.proj.weight"].abs().sum() > 0  # trained away from its zero start
    model, _, _ = load_checkpoint(tmp_path / "m.pt")
    assert torch.equal(model.motion.context.proj.weight, weights["motion.context.proj.weight"].float())
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "car,pedestrian", "--init", trained,
                       "--out", tmp_path / "n.pt", "--stage", "3", "--epochs", "1", "--clip-length", "4",
                       "--mode-context", "99")
    assert code == EXIT_BAD_INPUT and "mode_context_points must be in [0, future_steps=4], got 99" in err


def test_init_appends_new_classes(trained, sample_dir, tmp_path, capsys):
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "car,pedestrian,truck", "--init", trained,
                       "--out", tmp_path / "x.pt", "--epochs", "1", "--clip-length", "4")
    assert code == EXIT_BAD_INPUT and "no sequence in the data is annotated for truck" in err  # not one truck label
    data = tmp_path / "data"
    data.mkdir()
    write_sample_sequence(data / "trucks.mcap", keyframes=20, seed=7, annotated=("car", "pedestrian", "truck"))
    code, _, _ = run(capsys, "train", "--data", data, "--classes", "car,pedestrian,truck", "--init", trained,
                     "--out", tmp_path / "x.pt", "--stage", "2", "--epochs", "1", "--clip-length", "4", "--json",
                     "--nms-radius", "1.5")
    assert code == 0
    meta = read_meta(tmp_path / "x.pt")
    assert meta.classes == ["car", "pedestrian", "truck"] and meta.stages == [1, 2, 2]
    assert read_meta(trained).model_config["nms_radius_m"] == 0.0 and meta.model_config["nms_radius_m"] == 1.5
    code, out, _ = run(capsys, "eval", "--model", tmp_path / "x.pt", "--data", sample_dir / "seq0.mcap", "--json")
    assert code == 0 and json.loads(out)["nms_radius_m"] == 1.5  # the model's own radius is the default
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "pedestrian", "--init", trained,
                       "--out", tmp_path / "y.pt", "--epochs", "1", "--clip-length", "4")
    assert code == EXIT_BAD_INPUT and "must start with" in err


def test_predict_writes_the_av2_layout(trained, sample_dir, tmp_path, capsys):
    code, out, _ = run(capsys, "predict", "--model", trained, "--sequence", sample_dir / "seq0.mcap",
                       "--out", tmp_path / "p.json", "--min-score", "0.05", "--json")
    assert code == 0 and json.loads(out)["keyframes"] == 20
    layout = json.loads((tmp_path / "p.json").read_text())
    assert list(layout) == ["seq0"] and len(layout["seq0"]) == 20
    for agents in layout["seq0"].values():
        for a in agents:
            assert len(a["prediction_m"][0]) == 4 and len(a["score"]) == 3 and a["name"] in ("car", "pedestrian")


def test_eval_reports_every_metric(trained, sample_dir, tmp_path, capsys):
    code, out, _ = run(capsys, "eval", "--model", trained, "--data", sample_dir, "--classes", "car", "--json",
                       "--out", tmp_path / "r.md")
    assert code == 0
    rep = json.loads(out)
    assert set(rep["summary"]["car"]) >= {"mAP_f", "AP", "EPA", "AMOTA"}
    assert "| car |" in (tmp_path / "r.md").read_text()
    torn = tmp_path / "torn.mcap"  # cut inside its first chunk: no keyframe survives
    torn.write_bytes((sample_dir / "seq0.mcap").read_bytes()[:3000])
    code, _, err = run(capsys, "eval", "--model", trained, "--data", torn, "--classes", "car")
    assert code == EXIT_BAD_INPUT and "no keyframe to evaluate in" in err and "torn.mcap" in err


def test_outputs_that_cannot_be_written_are_refused_before_the_work(trained, sample_dir, tmp_path, capsys, monkeypatch):
    import edge_omen.cli.eval as eval_cli

    def no_inference(*a, **k):
        raise AssertionError("the model ran before the outputs were checked")

    monkeypatch.setattr(eval_cli, "predict_sequences", no_inference)
    monkeypatch.setattr(eval_cli, "_curve", no_inference)
    (tmp_path / "a_file").write_text("")
    code, _, err = run(capsys, "eval", "--model", trained, "--data", sample_dir, "--pictures", tmp_path / "a_file")
    assert code == EXIT_CANT_CREATE and "a_file is a file, not a folder" in err
    code, _, err = run(capsys, "eval", "--snapshots", tmp_path, "--data", sample_dir, "--curve", tmp_path / "curve.txt")
    assert code == EXIT_USAGE and "--curve must name a .png file, got" in err
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "m.pt",
                       "--model-preset", "tiny", "--log", tmp_path / "no" / "log.jsonl")
    assert code == EXIT_CANT_CREATE and "log.jsonl: its directory does not exist" in err and not (tmp_path / "m.pt").exists()


def test_pickled_checkpoint_is_refused_by_the_cli(trained, sample_dir, tmp_path, capsys):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    obj = torch.load(trained, weights_only=True)
    obj["extra"] = {"x": Evil()}
    torch.save(obj, tmp_path / "evil.pt")
    code, out, err = run(capsys, "predict", "--model", tmp_path / "evil.pt", "--sequence", sample_dir / "seq0.mcap")
    assert code == EXIT_BAD_INPUT and "pickled" in err and "pwned" not in out


def test_snapshots_for_learning_curves(sample_dir, tmp_path, capsys):
    code, out, _ = run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "m.pt",
                       "--model-preset", "tiny", "--stage", "1", "--epochs", "1", "--clip-length", "4",
                       "--max-steps", "3", "--snapshot-every", "0.0001", "--json")  # a snapshot every step
    assert code == 0
    snaps = sorted((tmp_path / "m.pt.snapshots").glob("t*min-stage*.pt"))
    assert snaps and read_meta(snaps[-1]).train["cpu_minutes"] >= 0
    assert [json.loads(x)["event"] for x in out.splitlines()].count("snapshot") == len(snaps)
    # the finished checkpoint beside its snapshots ends the curve (it records train_minutes, not minutes)
    import shutil

    shutil.copy(tmp_path / "m.pt", tmp_path / "m.pt.snapshots" / "t999.00min-stage1-final.pt")
    code, out, _ = run(capsys, "eval", "--snapshots", tmp_path / "m.pt.snapshots", "--data", sample_dir,
                       "--classes", "car", "--curve", tmp_path / "curve.png", "--json")
    assert code == 0 and (tmp_path / "curve.png").stat().st_size > 1000
    rows = json.loads(out)["rows"]
    final = read_meta(tmp_path / "m.pt")
    assert len(rows) == len(snaps) + 1 and rows[-1]["checkpoint"].endswith("final.pt")
    assert [r["minutes"] for r in rows] == sorted(r["minutes"] for r in rows)
    assert rows[-1]["minutes"] == final.train["train_minutes"] and rows[-1]["step"] == final.train["steps"]
    # a run continued from this one (train --init): its minutes follow on, each row names its run
    code, out, _ = run(capsys, "eval", "--snapshots", tmp_path / "m.pt.snapshots", tmp_path / "m.pt.snapshots",
                       "--data", sample_dir / "seq0.mcap", "--classes", "car", "--json", "--out", tmp_path / "c.md")
    both = json.loads(out)["rows"]
    assert code == 0 and [r["run"] for r in both] == [1] * len(rows) + [2] * len(rows)
    end = both[len(rows) - 1]
    assert [r["minutes"] for r in both[len(rows):]] == pytest.approx([end["minutes"] + r["minutes"] for r in rows])
    assert (tmp_path / "c.md").read_text().startswith("| run | minutes |")
    torn = tmp_path / "torn.mcap"  # no keyframe survives: refused before any snapshot is scored
    torn.write_bytes((sample_dir / "seq0.mcap").read_bytes()[:3000])
    code, _, err = run(capsys, "eval", "--snapshots", tmp_path / "m.pt.snapshots", "--data", torn, "--classes", "car",
                       "--out", tmp_path / "torn.md")
    assert code == EXIT_BAD_INPUT and "no keyframe to evaluate in" in err and not (tmp_path / "torn.md").exists()


def test_bad_flags(sample_dir, tmp_path, capsys):
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "m.pt",
                       "--epochs", "a,b")
    assert code == EXIT_USAGE
    for flag, bad, why in (("--nms-radius", "-1", "must be at least 0, not -1"),
                           ("--max-steps", "-5", "must be at least 0, not -5"),
                           ("--max-minutes", "nan", "must be a finite number, not nan"),
                           ("--batch-size", "0", "must be at least 1, not 0")):
        with pytest.raises(SystemExit) as e:
            run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "m.pt", flag, bad)
        assert e.value.code == EXIT_USAGE and f"argument {flag}: {why}" in capsys.readouterr().err
    for bad, why in (("many", "'many' is neither a thread count nor 'auto'"), ("-2", "give a positive count, or 'auto'")):
        with pytest.raises(SystemExit) as e:  # argparse's own exit, after one usage line
            run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "m.pt", "--threads", bad)
        assert e.value.code == EXIT_USAGE and why in capsys.readouterr().err


@pytest.mark.parametrize("fields, why", [
    ([1], "a model config is a JSON object of fields, not list"),
    ({"embed_dim": "x"}, "model config field embed_dim is 'x': it must be an integer"),
    ({"dropout": float("nan")}, "model config field dropout is nan: it must be a finite number"),
    ({"num_heads": -2}, "model config num_heads must be at least 1, got -2"),
    ({"encoder_channels": 5}, "model config field encoder_channels is 5: it must be a list of integers"),
    ({"dense_aux": 1}, "model config field dense_aux is 1: it must be true or false"),
    ({"track_threshold": 2.0}, "model config track_threshold must be in [0, 1], got 2.0"),
])
def test_a_model_config_file_is_checked_field_by_field(sample_dir, tmp_path, capsys, fields, why):
    """Wrong types and values were tracebacks from deep inside torch (or a TypeError in the CLI)."""
    f = tmp_path / "model.json"
    f.write_text(json.dumps(fields))
    code, _, err = run(capsys, "train", "--data", sample_dir, "--classes", "car", "--out", tmp_path / "m.pt",
                       "--model-preset", "tiny", "--model-config", f)
    assert code == EXIT_BAD_INPUT and why in err and "Traceback" not in err
    assert not (tmp_path / "m.pt").exists()
