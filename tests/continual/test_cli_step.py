"""`edge-omen step` end to end: two chained steps through the files it writes, and one-line errors."""

from __future__ import annotations

import json

import pytest

from edge_omen.cli import main
from edge_omen.continual.buffer import read_manifest
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_CANT_CREATE, EXIT_NO_INPUT, EXIT_USAGE
from edge_omen.model.checkpoint import read_meta
from edge_omen.store.labels import read_label_set


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


FAST = ("--epochs", "1", "--clip-length", "4", "--replay-size", "3", "--threads", "1")


def test_two_chained_steps(world, confident_base, mask_dir, tmp_path, capsys):
    out1 = tmp_path / "s1.pt"
    code, out, err = run(capsys, "step", "--model", confident_base, "--new", world["new"][0].parent, "--classes",
                         "pedestrian", "--replay", world["base"][0].parent, "--out", out1, "--masks", mask_dir, *FAST, "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["classes"] == ["car", "pedestrian"] and read_meta(out1).classes == ["car", "pedestrian"]
    assert "event=step_progress phase=stage2" in err  # no terminal: progress as lines
    assert json.loads((tmp_path / "s1.step.json").read_text())["phase_seconds"] == report["phase_seconds"]
    for sid, path in report["label_sets"].items():
        ls = read_label_set(tmp_path / "labels" / sid / "pseudo.v1.json")
        assert str(tmp_path / "labels" / sid / "pseudo.v1.json") == path and ls.version == 1 and ls.classes == ("car",)
    entries = read_manifest(tmp_path / "s1.buffer.json")
    assert len(entries) == 3 and sorted(e.cls for e in entries) == ["car", "pedestrian", "pedestrian"]
    for e in entries:
        if e.origin == "new":
            assert e.labels is not None and read_label_set(e.labels).sequence_id == e.sequence_id
            assert e.gt_classes == ("pedestrian",)
        else:
            assert e.labels is None and e.gt_classes == ("car",)
        assert e.sequence.is_file()

    out2 = tmp_path / "s2.pt"
    code, out, err = run(capsys, "step", "--model", out1, "--new", *world["later"], "--classes", "truck",
                         "--replay", tmp_path / "s1.buffer.json", "--out", out2, "--masks", mask_dir, *FAST)
    assert code == 0, err
    assert "classes car,pedestrian,truck (omen)" in out and "replay buffer (3 sequences" in out
    meta = read_meta(out2)
    assert meta.classes == ["car", "pedestrian", "truck"] and meta.stages == [1, 2, 1, 2]
    # the spec's base-step rates halved, once, whatever rates the base model itself last trained at (1e-3 here)
    assert meta.train["base_lr"] == [2e-4, 1e-4] and meta.train["lr"] == [1e-4, 5e-5]
    for path in json.loads((tmp_path / "s2.step.json").read_text())["label_sets"].values():
        assert read_label_set(tmp_path / path).classes == ("car", "pedestrian")
    second = read_manifest(tmp_path / "s2.buffer.json")
    assert sorted(e.cls for e in second) == ["car", "pedestrian", "truck"]
    before = {e.sequence_id: e for e in entries}
    for e in second:
        if e.origin == "replay":  # carried over with the labels it came with
            assert (e.labels, e.gt_classes) == (before[e.sequence_id].labels, before[e.sequence_id].gt_classes)
    code, out, err = run(capsys, "step", "--model", out1, "--new", *world["later"], "--classes", "truck",
                         "--replay", tmp_path / "s1.buffer.json", "--out", out2, "--masks", mask_dir, *FAST)
    assert code == 0  # everything done: the work directory answers at once


@pytest.mark.parametrize("argv,code,message", [
    (["--model", "{tmp}/missing.pt"], EXIT_NO_INPUT, "model checkpoint not found"),
    (["--classes", "car"], EXIT_USAGE, "already known"),
    (["--epochs", "x"], EXIT_USAGE, "--epochs 'x'"),
    (["--out", "{tmp}/nowhere/s.pt"], EXIT_CANT_CREATE, "its directory does not exist"),
    (["--masks", "{tmp}/nomasks"], EXIT_NO_INPUT, "masks directory not found"),
    (["--replay", "{tmp}/bad.json"], EXIT_BAD_INPUT, "not a replay buffer manifest"),
    (["--theta", "1.5"], EXIT_USAGE, "theta 1.5"),
    (["--theta", "high"], EXIT_USAGE, "--theta 'high': expected a number in [0, 1) or auto"),
    (["--theta", "auto", "--method", "forgetting"], EXIT_USAGE, "no threshold to calibrate"),
    (["--classes", "bicycle"], EXIT_BAD_INPUT, "no new sequence is annotated for bicycle"),
])
def test_bad_input_is_one_line(world, confident_base, mask_dir, tmp_path, capsys, argv, code, message):
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    base = {"--model": str(confident_base), "--new": str(world["new"][0]), "--classes": "pedestrian",
            "--out": str(tmp_path / "s.pt"), "--masks": str(mask_dir), **dict(zip(FAST[::2], FAST[1::2]))}
    for flag, value in zip(argv[::2], argv[1::2]):
        base[flag] = value.replace("{tmp}", str(tmp_path))
    args = ["step", *[x for kv in base.items() for x in kv]]
    got, out, err = run(capsys, *args)
    assert got == code and message in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("edge-omen: error: ") and "Traceback" not in err


def test_a_second_step_over_the_same_sequences_writes_the_next_label_set_version(tmp_path):
    """Two offline steps over one sequence (another class, another method) each keep their label set."""
    from edge_omen.cli.step import _write_label_set
    from edge_omen.store.labels import LabelSet

    ls = LabelSet("seq-a", "pseudo", ("car",), {"step_classes": ["pedestrian"]}, {})
    folder = tmp_path / "labels" / "seq-a"
    assert _write_label_set(folder, ls) == folder / "pseudo.v1.json"
    assert _write_label_set(folder, ls) == folder / "pseudo.v1.json"  # a rerun: the same labels, not a copy
    other = LabelSet("seq-a", "pseudo", ("car",), {"step_classes": ["truck"]}, {})
    assert _write_label_set(folder, other) == folder / "pseudo.v2.json"
    assert read_label_set(folder / "pseudo.v1.json").producer == {"step_classes": ["pedestrian"]}
    assert read_label_set(folder / "pseudo.v2.json").version == 2
