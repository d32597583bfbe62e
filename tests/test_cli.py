"""The CLI turns expected errors into one line and a documented exit code."""

import json
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from edge_omen.cli import main
from edge_omen.errors import (EXIT_BAD_INPUT, EXIT_CANT_CREATE, EXIT_CONFIG, EXIT_IO, EXIT_NO_INPUT, EXIT_RESOURCE,
                              EXIT_USAGE)
from edge_omen.sequence.sample import write_sample_sequence


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_help_groups_commands_by_user(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    assert out.index("Start here:") < out.index("demo ") < out.index("Engineers (vehicle or bench):") < out.index("seq ")


def test_seq_info_json_shape(tmp_path, capsys):
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=4)
    code, out, _ = run(capsys, "seq", "info", str(path), "--json")
    info = json.loads(out)
    assert code == 0
    assert info["keyframes"] == 4 and info["complete"] and info["torn"] is None
    assert info["cameras"] == ["CAM_FRONT", "CAM_BACK"] and info["duration_s"] == pytest.approx(1.99, abs=0.001)
    assert info["classes"] == {"car": {"boxes": 8, "tracks": 2}, "pedestrian": {"boxes": 4, "tracks": 1}}
    assert info["topics"]["/can"] == {"schema": "edge_omen.CanFrame", "messages": 200}



def test_seq_info_of_a_file_torn_before_its_first_chunk_says_nothing_could_be_read(tmp_path, capsys):
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=4)
    with open(path, "rb") as f:
        first = min(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    torn = tmp_path / "t.mcap"
    torn.write_bytes(path.read_bytes()[:first + 50])
    code, out, _ = run(capsys, "seq", "info", str(torn))
    assert code == 0 and "TORN: record at byte" in out and "0 keyframes" in out
    assert "no message could be read" in out and "topic" not in out

def test_seq_recover_json(tmp_path, capsys):
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=8)
    torn = tmp_path / "t.mcap"
    torn.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 5])
    code, out, _ = run(capsys, "seq", "recover", str(torn), "--json")
    r = json.loads(out)
    assert code == 0 and r["output"] == str(tmp_path / "t.recovered.mcap")
    assert r["lost_anything"] and 0 < r["keyframes"] < 8 and r["bytes_lost"] > 0 and r["torn_record"]
    code, out, err = run(capsys, "seq", "recover", str(torn))
    assert code == EXIT_CANT_CREATE and "already exists" in err and "--overwrite" in err
    code, out, _ = run(capsys, "seq", "recover", str(torn), "--overwrite")
    assert f"recovered {r['messages']} messages ({r['keyframes']} keyframes)" in out
    assert "the file ends without its summary" in out


def test_seq_recover_names_a_corrupt_length_as_damage_not_a_tear(tmp_path, capsys):
    path = write_sample_sequence(tmp_path / "s.mcap", keyframes=8)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    offset = chunks[len(chunks) // 2].chunk_start_offset
    data = bytearray(path.read_bytes())
    data[offset + 8] ^= 0x01  # the top byte of the chunk record's 8-byte length
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    code, out, _ = run(capsys, "seq", "recover", str(bad))
    assert code == 0 and "the file ends without its summary" not in out
    assert "though the file was not cut off" in out and f"record at byte {offset} (CHUNK) claims" in out


@pytest.mark.parametrize("argv, code, message", [
    (["seq", "info", "/no/such.mcap"], EXIT_NO_INPUT, "sequence file not found: /no/such.mcap"),
    (["seq", "info", "/etc/hostname"], EXIT_BAD_INPUT, "is not an MCAP file"),
    (["seq", "recover", "/etc/hostname"], EXIT_BAD_INPUT, "is not an MCAP file"),
    (["--set", "sequence.keyframe_hz=-1", "config"], EXIT_CONFIG, "sequence.keyframe_hz = '-1' is invalid"),
    (["--config", "/no/such.toml", "config"], EXIT_CONFIG, "config file not found"),
])
def test_bad_input_gives_one_line_and_the_documented_code(capsys, argv, code, message):
    got, out, err = run(capsys, *argv)
    assert got == code
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("argv, code, message", [
    (["train", "--data", "{tmp}", "--classes", "car", "--out", "{tmp}/m.pt", "--lr", "nan"], EXIT_USAGE,
     "--lr positive, got 10,2 and nan"),
    (["train", "--data", "{tmp}", "--classes", "car", "--out", "{tmp}/m.pt", "--epochs", "0"], EXIT_USAGE,
     "--epochs must be at least 1"),
    (["predict", "--model", "{tmp}/dir", "--sequence", "{tmp}/s.mcap"], EXIT_BAD_INPUT,
     "{tmp}/dir is a directory, not a model checkpoint file"),
    (["predict", "--model", "{tmp}/model.json", "--sequence", "{tmp}/s.mcap"], EXIT_BAD_INPUT,
     "not a torch zip archive"),
    (["--config", "{tmp}/dir", "config"], EXIT_CONFIG, "cannot read config file {tmp}/dir: Is a directory"),
    (["pack", "build", "--kind", "base", "--key", "{tmp}/dir", "--out", "{tmp}/b.pack", "--id", "b", "--version", "1",
      "--classes", "car", "--model", "{tmp}/model.json"], EXIT_BAD_INPUT, "not a signing key file"),
    (["pack", "build", "--kind", "base", "--key", "{tmp}/dir", "--out", "{tmp}/b.pack", "--id", "b", "--version", "1",
      "--classes", "car", "--model", "{tmp}/model.json", "--replay", "{tmp}/dir"], EXIT_USAGE,
     "--replay {tmp}/dir: the folder holds no .mcap sequence file"),
    (["store", "--root", "{tmp}/store", "show", "nope"], EXIT_NO_INPUT, "`edge-omen store ls` lists"),
    (["--set", "store.root={tmp}/store", "jobs", "show", "5"], EXIT_NO_INPUT, "job not found: 5 (`edge-omen jobs ls`"),
    (["--set", "store.root={tmp}/typo", "--set", "paths.state_dir={tmp}/state", "status"], EXIT_NO_INPUT,
     "store not found: {tmp}/typo"),
    (["--set", "store.root={tmp}/typo", "buffer", "ls"], EXIT_NO_INPUT, "store not found: {tmp}/typo"),
    (["--set", "store.root={tmp}/typo", "jobs", "ls"], EXIT_NO_INPUT, "store not found: {tmp}/typo"),
    (["--set", "paths.state_dir={tmp}/typo", "model", "ls"], EXIT_NO_INPUT, "model registry not found: {tmp}/typo/models"),
    # an output that cannot be written is refused before the model is even read
    (["predict", "--model", "{tmp}/model.json", "--sequence", "{tmp}/s.mcap", "--out", "{tmp}/dir"], EXIT_CANT_CREATE,
     "cannot write {tmp}/dir: it is a directory"),
    (["eval", "--model", "{tmp}/model.json", "--data", "{tmp}/s.mcap", "--out", "{tmp}/typo/e.md"], EXIT_CANT_CREATE,
     "cannot write {tmp}/typo/e.md: its directory does not exist"),
    (["--set", "paths.state_dir={tmp}/typo", "model", "rollback"], EXIT_NO_INPUT, "set paths.state_dir"),
    # a device or a pipe would be read without end, or block
    (["segment", "info", "/dev/zero"], EXIT_BAD_INPUT,
     "/dev/zero is not a regular file (a device, pipe or socket), not an ONNX model file"),
    (["metrics", "forgetting", "/dev/zero", "--base", "car"], EXIT_BAD_INPUT, "/dev/zero is not a regular file"),
    (["--set", "store.root={tmp}/store", "jobs", "show", "99999999999999999999"], EXIT_NO_INPUT,
     "job not found: 99999999999999999999"),
    (["store", "--root", "{tmp}/dirstore", "ls"], EXIT_BAD_INPUT, "store catalog {tmp}/dirstore/catalog.sqlite is not a file"),
    (["--set", "store.root={tmp}/rec", "--set", "record.source=sensors", "record", "--duration", "1"], EXIT_CONFIG,
     "record.source = 'sensors' but no [[record.cameras]] are configured"),
    (["import", "nuscenes", "--dataroot", "{tmp}/model.json", "--version", "v1.0-mini", "--out", "{tmp}/imp"],
     EXIT_BAD_INPUT, "nuScenes dataroot {tmp}/model.json is a file, not a folder"),
])
def test_bad_files_and_values_give_one_line_and_the_documented_code(tmp_path, capsys, argv, code, message):
    from edge_omen.store.store import Store

    (tmp_path / "dir").mkdir()
    (tmp_path / "model.json").write_text('{"not": "a checkpoint"}')
    Store(tmp_path / "store", quota_bytes=10**9).close()
    (tmp_path / "dirstore" / "catalog.sqlite").mkdir(parents=True)
    fill = lambda a: a.replace("{tmp}", str(tmp_path))  # noqa: E731
    got, out, err = run(capsys, *map(fill, argv))
    assert got == code, err
    assert fill(message) in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "typo").exists()  # inspecting a mistyped path does not create a store or registry there


@pytest.mark.parametrize("argv, message", [
    (["train", "--data", "x", "--classes", "car,car", "--out", "m.pt"], "argument --classes: names car more than once"),
    (["sim", "preview", "x.mcap", "--out", "p.png", "--scale", "1e9"], "--scale: must be at most 16"),
    (["sim", "gallery", "--out", "g.png", "--seed", "-5"], "--seed: must be at least 0"),
    (["export", "nuscenes", "--sequences", "s.mcap", "--out", "exp", "--version", "../../x"],
     "--version: must be a folder name"),
    (["step", "--model", "m.pt", "--new", "x", "--classes", ",", "--out", "s.pt"], "argument --classes: names no class"),
    (["seq", "frobnicate"], "invalid choice"),
])
def test_usage_errors_exit_2(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == EXIT_USAGE
    err = capsys.readouterr().err
    assert "usage error" in err and message in err


def test_console_script_runs_as_a_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "edge_omen", "seq", "info", str(tmp_path / "x.mcap")],
                          capture_output=True, text=True)
    assert proc.returncode == EXIT_NO_INPUT and proc.stderr.startswith("edge-omen: error: sequence file not found")


def _quota(capsys, *argv):
    code, out, err = run(capsys, *argv)
    assert code == 0, err
    return json.loads(out)["store"]["quota_bytes"]


def test_config_and_set_work_after_the_command_name(tmp_path, capsys):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text("[store]\nquota_bytes = 111\n")
    b.write_text("[store]\nquota_bytes = 222\n")
    assert _quota(capsys, "config", "--set", "store.quota_bytes=12345", "--json") == 12345
    assert _quota(capsys, "--config", str(a), "config", "--json") == 111
    assert _quota(capsys, "config", "--config", str(a), "--json") == 111
    assert _quota(capsys, "--config", str(a), "config", "--config", str(b), "--json") == 222  # the nearer one wins
    # --set before and after the name add up, in command-line order
    code, out, err = run(capsys, "--set", "store.quota_bytes=1", "--set", "log.level=debug", "config",
                         "--set", "store.quota_bytes=2", "--json")
    assert code == 0, err
    cfg = json.loads(out)
    assert (cfg["store"]["quota_bytes"], cfg["log"]["level"]) == (2, "debug")


def test_config_after_a_nested_command_is_read(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("this is [not toml\n")
    code, _, err = run(capsys, "store", "--root", str(tmp_path / "s"), "ls", "--config", str(bad))
    assert code == EXIT_CONFIG and f"{bad} is not valid TOML" in err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv, message", [
    (["sim", "generate", "--out", "x", "--sequences", "0", "--seed", "1"], "argument --sequences: must be at least 1, not 0"),
    (["predict", "--model", "m.pt", "--sequence", "s.mcap", "--min-score", "nan"],
     "argument --min-score: must be a finite number, not nan"),
    (["predict", "--model", "m.pt", "--sequence", "s.mcap", "--max-detections", "-1"],
     "argument --max-detections: must be at least 1, not -1"),
    (["eval", "--model", "m.pt", "--data", "d", "--threads", "0"], "argument --threads: must be at least 1, not 0"),
    (["metrics", "report", "--gt", "g", "--pred", "p", "--epa-score-threshold", "nan"],
     "argument --epa-score-threshold: must be a finite number, not nan"),
    (["metrics", "report", "--gt", "g", "--pred", "p", "--detection-range", "-1"],
     "argument --detection-range: must be greater than 0, not -1"),
    (["pack", "build", "--kind", "base", "--key", "k", "--out", "o", "--id", "b", "--version", "1", "--valid-days", "1e300"],
     "argument --valid-days: must be at most 36500, not 1e300"),
    (["pack", "build", "--kind", "base", "--key", "k", "--out", "o", "--id", "b", "--version", "1", "--valid-days", "inf"],
     "argument --valid-days: must be a finite number, not inf"),
    (["step", "--model", "m", "--new", "d", "--classes", "bus", "--out", "o.pt", "--replay-fraction", "1.5"],
     "argument --replay-fraction: must be at most 1, not 1.5"),
])
def test_numeric_flags_refuse_nan_infinity_and_out_of_range_values_before_any_work(argv, message, capsys):
    """NaN passes every `<` check, so a NaN score threshold used to score everything 0 with exit 0."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == EXIT_USAGE and message in err and "Traceback" not in err


def test_a_full_disk_or_an_io_error_on_the_catalog_is_named_not_a_traceback():
    import sqlite3

    from edge_omen.cli import _catalog_error
    from edge_omen.errors import DiskError

    for name, text in (("SQLITE_FULL", "disk full while writing the store catalog"),
                       ("SQLITE_IOERR_WRITE", "I/O error on the store catalog")):
        e = sqlite3.OperationalError("database or disk is full")
        e.sqlite_errorname = name
        err = _catalog_error(e)
        assert isinstance(err, DiskError) and err.exit_code == EXIT_IO and text in str(err)


def test_a_gpu_out_of_memory_where_nothing_can_shrink_is_one_line_not_a_traceback(tmp_path, capsys, monkeypatch):
    """predict, eval, or a gate on a GPU the driving stack fills: torch's first line and exit 79."""
    import torch

    import edge_omen.cli.predict as predict

    def run(args):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has a total capacity of "
                                     "7.60 GiB\nOf the allocated memory ...")

    monkeypatch.setattr(predict, "cmd_predict", run)
    code = main(["predict", "--model", "m.pt", "--sequence", "s.mcap"])
    err = capsys.readouterr().err
    assert code == EXIT_RESOURCE and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("edge-omen: error: out of memory: CUDA out of memory. Tried to allocate 2.00 GiB") and \
        "--device-memory-mb" in err


def test_a_minimum_score_below_the_models_track_threshold_is_a_usage_error(tmp_path, capsys):
    from edge_omen.sequence.sample import write_sample_sequence
    from tiny_models import tiny_checkpoint

    model = tiny_checkpoint(tmp_path / "m.pt")
    seq = write_sample_sequence(tmp_path / "s.mcap", keyframes=2)
    got, _, err = run(capsys, "predict", "--model", str(model), "--sequence", str(seq), "--min-score", "0.01")
    assert got == EXIT_USAGE and "a minimum score of 0.01 is below the model's track threshold 0.05" in err
    assert "Traceback" not in err and err.count("\n") == 1


def test_a_dangling_active_pointer_is_named_with_the_way_back(tmp_path, capsys):
    import os

    from edge_omen.daemon.registry import Registry
    from tiny_models import tiny_checkpoint

    reg = Registry(tmp_path / "state" / "models")
    reg.commit(reg.stage(tiny_checkpoint(tmp_path / "m.pt"), source={}).version)
    os.remove(tmp_path / "state" / "models" / "active")
    os.symlink("v0042", tmp_path / "state" / "models" / "active")
    state = ["--set", f"paths.state_dir={tmp_path}/state"]
    got, _, err = run(capsys, *state, "model", "rollback")
    assert got == EXIT_BAD_INPUT and "the active pointer" in err and "names v0042, which is not in the registry" in err
    assert "model promote VERSION" in err and "Traceback" not in err
    assert run(capsys, *state, "model", "promote", "v0001")[0] == 0  # the way back it names
    assert reg.active_version() == "v0001" and reg.active().state == "COMMITTED"


@pytest.mark.parametrize("report, message", [
    ({"summary": {"car": {"mAP_f": float("nan")}}, "classes": ["car"]}, "mAP_f of car is nan, not a number in [0, 1]"),
    ({"summary": {"car": {"mAP_f": 5.0}}, "classes": ["car"]}, "mAP_f of car is 5.0, not a number in [0, 1]"),
    ({"summary": {"car": {"mAP_f": 0.3}}, "classes": "car"}, "classes is 'car', not a list of class names"),
])
def test_forgetting_refuses_reports_that_no_evaluation_writes(tmp_path, capsys, report, message):
    path = tmp_path / "step0.json"
    path.write_text(json.dumps(report))
    got, _, err = run(capsys, "metrics", "forgetting", str(path), "--base", "car")
    assert got == EXIT_BAD_INPUT and message in err and err.count("\n") == 1


def test_a_snapshot_folder_that_is_not_there_is_not_found(tmp_path, capsys):
    from edge_omen.sequence.sample import write_sample_sequence

    seq = write_sample_sequence(tmp_path / "s.mcap", keyframes=2)
    got, _, err = run(capsys, "eval", "--snapshots", str(tmp_path / "nosnaps"), "--data", str(seq))
    assert got == EXIT_NO_INPUT and f"snapshot directory not found: {tmp_path / 'nosnaps'}" in err
