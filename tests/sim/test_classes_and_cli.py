"""--classes limits what is annotated, --only what exists; bad input gives one line and its exit code."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_CANT_CREATE, EXIT_NO_INPUT, EXIT_USAGE
from edge_omen.sequence.reader import SequenceReader
from edge_omen.sim.generate import DatasetSpec, generate_sequence
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions


def _labels(path):
    annotated, gt = set(), set()
    boxes = []
    for kf in SequenceReader(path).keyframes(with_images=False):
        annotated |= {b.label for b in kf.boxes}
        gt |= {b.label for b in kf.gt_boxes}
        boxes.append(sorted((b.track_id, b.label, b.center) for b in kf.gt_boxes))
    return annotated, gt, boxes


def test_classes_choose_the_annotations_and_leave_the_world_alone(tmp_path):
    options = SceneOptions(density=1.0)
    full = generate_sequence(tmp_path / "all.mcap", DatasetSpec(tmp_path, 1, 31, preset("tiny"), options=options), 0)
    cars = generate_sequence(tmp_path / "cars.mcap", DatasetSpec(tmp_path, 1, 31, preset("tiny"), classes=("car",),
                                                                 options=options), 0)
    a_full, gt_full, boxes_full = _labels(full.path)
    a_cars, gt_cars, boxes_cars = _labels(cars.path)
    assert a_cars == {"car"} and len(gt_cars) > 2 and gt_cars == gt_full == a_full
    assert boxes_cars == boxes_full, "annotating fewer classes must not change the world"
    assert SequenceReader(cars.path).meta.annotated_classes == ("car",)


def test_only_limits_which_classes_appear_at_all(tmp_path):
    spec = DatasetSpec(tmp_path, 1, 32, preset("tiny"), classes=("pedestrian",), only=("car", "pedestrian"),
                       options=SceneOptions(density=1.0))
    s = generate_sequence(tmp_path / "only.mcap", spec, 0)
    annotated, gt, _ = _labels(s.path)
    assert gt == {"car", "pedestrian"} and annotated == {"pedestrian"}


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_generate_preview_and_mix_from_the_command_line(tmp_path, capsys):
    code, out, err = run(capsys, "sim", "generate", "--out", str(tmp_path / "d"), "--sequences", "2", "--seed", "4",
                         "--preset", "tiny", "--keyframes", "3", "--classes", "car,pedestrian", "--json")
    r = json.loads(out)
    assert code == 0 and r["sequences"] == 2 and r["keyframes"] == 6 and r["classes"] == ["car", "pedestrian"]
    assert r["files"] == ["sim-4-00000.mcap", "sim-4-00001.mcap"] and r["bytes_per_keyframe"] > 1000
    png = tmp_path / "p.png"
    code, out, _ = run(capsys, "sim", "preview", str(tmp_path / "d" / r["files"][0]), "--out", str(png),
                       "--keyframe", "2", "--json")
    assert code == 0 and json.loads(out)["png"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, _ = run(capsys, "sim", "mix", str(tmp_path / "d"), "--json")
    mix = json.loads(out)
    assert code == 0 and mix["sequences"] == 2 and mix["keyframes"] == 6
    assert sum(v["share"] for v in mix["classes"].values()) == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("argv, code, message", [
    (["sim", "generate", "--out", "{tmp}/x", "--sequences", "1", "--seed", "1", "--preset", "huge"], EXIT_USAGE,
     "unknown sim preset 'huge'"),
    (["sim", "generate", "--out", "{tmp}/x", "--sequences", "1", "--seed", "1", "--classes", "unicorn"], EXIT_USAGE,
     "--classes: unknown class unicorn"),
    (["sim", "generate", "--out", "{tmp}/x", "--sequences", "1", "--seed", "-3"], EXIT_USAGE,
     "--seed must be a non-negative integer"),
    (["sim", "generate", "--out", "{tmp}/x", "--sequences", "1", "--seed", "1", "--classes", "bus", "--only", "car"],
     EXIT_USAGE, "--classes names bus, which --only leaves out"),
    (["sim", "generate", "--out", "{tmp}/file", "--sequences", "1", "--seed", "1"], EXIT_CANT_CREATE, "{tmp}/file"),
    (["sim", "preview", "{tmp}/none.mcap", "--out", "{tmp}/p.png"], EXIT_NO_INPUT, "sequence file not found"),
    (["sim", "preview", "{tmp}/file", "--out", "{tmp}/p.png"], EXIT_BAD_INPUT, "not an MCAP file"),
    (["sim", "preview", "{seq}", "--out", "{tmp}/p.jpg"], EXIT_USAGE, "--out must name a .png file"),
    (["sim", "preview", "{seq}", "--out", "{tmp}/p.png", "--keyframe", "7"], EXIT_USAGE,
     "--keyframe 7 is not one of them"),
    (["sim", "preview", "{seq}", "--out", "{tmp}/no/dir/p.png"], EXIT_CANT_CREATE, "is not a directory"),
    (["sim", "mix", "{tmp}/empty"], EXIT_BAD_INPUT, "no sequence files (*.mcap) in"),
    (["sim", "mix", "{tmp}/none"], EXIT_NO_INPUT, "not found"),
])
def test_bad_input_gives_one_line_and_the_documented_code(tmp_path, capsys, sim_files, argv, code, message):
    (tmp_path / "file").write_text("not a sequence")
    (tmp_path / "empty").mkdir()
    fill = lambda s: s.replace("{tmp}", str(tmp_path)).replace("{seq}", str(sim_files["parked"]))  # noqa: E731
    got, out, err = run(capsys, *[fill(a) for a in argv])
    assert got == code, err
    assert fill(message) in err and err.count("\n") == 1 and "Traceback" not in err


def test_files_of_another_run_are_kept_unless_overwrite(tmp_path, capsys):
    args = ["sim", "generate", "--out", str(tmp_path), "--sequences", "1", "--seed", "2", "--preset", "tiny",
            "--keyframes", "1"]
    assert run(capsys, *args)[0] == 0
    code, out, _ = run(capsys, *args)  # the same dataset again: already there
    assert code == 0 and "already holds all 1 sequences of this dataset: nothing to write" in out
    code, _, err = run(capsys, *args[:-1], "2")  # other keyframes: another dataset's file under the same name
    assert code == EXIT_CANT_CREATE and "sim-2-00000.mcap already exists" in err and "--overwrite" in err
    code, out, _ = run(capsys, *args[:-1], "2", "--overwrite", "--json")
    assert code == 0 and json.loads(out)["files"] == ["sim-2-00000.mcap"] and json.loads(out)["kept"] == []


def test_a_folder_holds_one_dataset(tmp_path, capsys):
    """Another seed's files would be globbed by train and eval beside the new ones while the manifest
    described only the new: refused, and --overwrite replaces the old dataset instead of mixing them."""
    def generate(seed, sequences, *extra):
        return run(capsys, "sim", "generate", "--out", str(tmp_path), "--sequences", str(sequences), "--seed",
                   str(seed), "--preset", "tiny", "--keyframes", "1", *extra)

    assert generate(2, 2)[0] == 0
    code, _, err = generate(3, 1)
    assert code == EXIT_CANT_CREATE and "holds another dataset: 2 sequence files" in err and "--overwrite" in err
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["sim-2-00000.mcap", "sim-2-00001.mcap"]
    assert generate(3, 1, "--overwrite")[0] == 0
    listed = [s["path"] for s in json.loads((tmp_path / "dataset.json").read_text())["sequences"]]
    assert listed == ["sim-3-00000.mcap"] == [p.name for p in tmp_path.glob("*.mcap")]
    assert generate(3, 2, "--overwrite")[0] == 0  # the same dataset grown: nothing to refuse
    assert generate(3, 1, "--overwrite")[0] == 0 and not (tmp_path / "sim-3-00001.mcap").exists()


def test_the_same_command_continues_a_cut_off_run(tmp_path, capsys, caplog):
    """A cut-off run leaves the manifest naming its finished files ("complete": false) and a torn file;
    running the command again keeps the finished ones and writes the rest, byte for byte what one
    uninterrupted run writes."""
    from edge_omen.sim.generate import current_manifest, generate_dataset, plan_dataset, write_dataset

    out = tmp_path / "cut"
    writing = write_dataset(plan_dataset(DatasetSpec(out, 3, 8, preset("tiny"), keyframes=2)))
    first = next(writing)
    writing.close()  # as if the process stopped here
    doc = json.loads((out / "dataset.json").read_text())
    assert doc["complete"] is False and [s["path"] for s in doc["sequences"]] == [Path(first.path).name]
    assert current_manifest(out) is None  # nothing reuses a folder that is not finished
    from edge_omen.sequence.find import find_sequences

    with caplog.at_level("WARNING", logger="edge_omen.sequence"):
        assert find_sequences(tmp_path) == [Path(first.path)]  # training on it works, and says what it is
    assert "event=dataset_unfinished" in caplog.text and "holds 1 finished sequences" in caplog.text \
        and "run the same command again" in caplog.text
    (out / "sim-8-00001.mcap").write_bytes(b"\x89MCAP0\r\n torn")
    code, text, err = run(capsys, "sim", "generate", "--out", str(out), "--sequences", "3", "--seed", "8",
                          "--preset", "tiny", "--keyframes", "2", "--json")
    r = json.loads(text)
    assert code == 0, err
    assert r["kept"] == ["sim-8-00000.mcap"] and r["files"] == ["sim-8-00001.mcap", "sim-8-00002.mcap"]
    whole = [Path(s.path) for s in generate_dataset(DatasetSpec(tmp_path / "whole", 3, 8, preset("tiny"), keyframes=2))]
    assert [(out / p.name).read_bytes() == p.read_bytes() for p in whole] == [True, True, True]
    assert current_manifest(out)["sequences"] == current_manifest(tmp_path / "whole")["sequences"]
    (out / "sim-8-00002.mcap").write_bytes(b"changed")  # a listed file no longer as written: made again
    code, text, _ = run(capsys, "sim", "generate", "--out", str(out), "--sequences", "3", "--seed", "8",
                        "--preset", "tiny", "--keyframes", "2", "--json")
    assert code == 0 and json.loads(text)["files"] == ["sim-8-00002.mcap"]
    assert (out / "sim-8-00002.mcap").read_bytes() == whole[2].read_bytes()


def test_ctrl_c_says_how_far_it_got_and_how_to_go_on(tmp_path, capsys, monkeypatch):
    from edge_omen.errors import EXIT_INTERRUPTED
    from edge_omen.sim import generate

    real = generate.generate_sequence

    def until_one(path, spec, index):
        if index == 1:
            raise KeyboardInterrupt
        return real(path, spec, index)

    monkeypatch.setattr(generate, "generate_sequence", until_one)
    code, _, err = run(capsys, "sim", "generate", "--out", str(tmp_path), "--sequences", "3", "--seed", "9",
                       "--preset", "tiny", "--keyframes", "1")
    assert code == EXIT_INTERRUPTED == 75 and err.count("\n") == 1
    assert "stopped after 1 of 3 sequences" in err and "run the same command again" in err
    doc = json.loads((tmp_path / "dataset.json").read_text())
    assert doc["complete"] is False and [s["path"] for s in doc["sequences"]] == ["sim-9-00000.mcap"]
