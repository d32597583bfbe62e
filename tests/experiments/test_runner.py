"""The tiny experiment end to end: every method row and step scored and saved, resumed per step, reported."""

import importlib.util
import json
import math
import shutil
import sys
import threading
from pathlib import Path

import cv2
import pytest

from edge_omen.continual.methods import METHODS
from edge_omen.errors import BadInput, InputMissing, Interrupted, UsageError
from edge_omen.experiments import report as rep
from edge_omen.experiments.results import read_record, record_path
from edge_omen.experiments.rows import Row, parse_row, parse_rows
from edge_omen.experiments.runner import RunConfig, run_experiment
from edge_omen.model.checkpoint import read_meta
from edge_omen.experiments.sizes import size

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("bench_cil", ROOT / "bench" / "cil.py")
cil = importlib.util.module_from_spec(spec)
sys.modules["bench_cil"] = cil
spec.loader.exec_module(cil)

TINY = size("tiny")
ROWS = (*METHODS, "omen:filter=off:buffer=2")


def _cfg(root: Path, results: Path | None = None, methods=ROWS) -> RunConfig:
    return RunConfig("per-class", TINY, 0, methods, root / "work", results or root / "results")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cil")
    return root, run_experiment(_cfg(root), say=lambda line: None)


def test_every_method_row_and_step_is_saved_with_finite_scores(tiny_run):
    root, report = tiny_run
    assert report.ran == [("base", 0)] + [(m, i) for m in ROWS for i in (1, 2)] and report.kept == []
    base = read_record(record_path(root / "results", "base", 0))
    assert base.classes == ["car"] and base.phase_seconds == {}
    for m in METHODS:
        for i, classes in ((1, ["car", "pedestrian"]), (2, ["car", "pedestrian", "truck"])):
            r = read_record(record_path(root / "results", m, i))
            assert (r.method, r.step, r.classes, r.new_classes) == (m, i, classes, classes[-1:])
            assert set(r.summary) == {*classes, "All"} and math.isfinite(r.summary["All"]["mAP_f"])
            assert all(math.isfinite(r.summary[c]["mAP_f"]) for c in ("car", "pedestrian"))
            assert r.phase_seconds["stage1"] > 0 and r.phase_seconds["stage2"] > 0
            assert (r.phase_seconds["pseudo_label"] > 0) == (METHODS[m].pseudo_labels != "none")
            assert (r.phase_seconds["replay_selection"] > 0) == (METHODS[m].replay is not None)
            # joint: the union so far; replay methods: N_S + N_replay; the rest: N_S
            assert r.train_sequences == {"joint": 2 * (i + 1), "cldetr": 3, "omen": 3}.get(m, 2)
            assert sum(r.buffer.values()) == (1 if METHODS[m].replay else 0)
            assert Path(r.checkpoint) == root / "work" / m / f"step-{i}" / "model.pt"
    omen = read_record(record_path(root / "results", "omen", 2))
    assert set(omen.filter_stats) == {"car", "pedestrian"}  # step 2 pseudo-labels both older classes
    ablation = read_record(record_path(root / "results", "omen:filter=off:buffer=2", 2))
    assert sum(ablation.buffer.values()) == 2 and ablation.train_sequences == 4
    trained = read_meta(Path(ablation.checkpoint)).train
    assert (trained["method"], trained["filter"], trained["replay_size"]) == ("omen", False, 2)
    assert read_meta(Path(omen.checkpoint)).train["filter"] is True


def test_rows_and_their_toggles_are_checked():
    assert parse_row("omen:theta=0.2:replay=random") == Row("omen:theta=0.2:replay=random", "omen", None, "random", 0.2)
    assert parse_row("pl:theta=auto") == Row("pl:theta=auto", "pl", calibrate_theta=True)
    for bad, why in (("sgd", "unknown method 'sgd'"), ("omen:filter=maybe", "filter='maybe' is not valid"),
                     ("omen:lr=1", "bad toggle 'lr=1'"), ("forgetting:filter=on", "no pseudo-labels to filter"),
                     ("joint:replay=random", "it has no replay buffer"), ("omen:replay=best", "unknown replay strategy"),
                     ("lwf:theta=auto", "no θ to calibrate")):
        with pytest.raises(UsageError, match=why):
            parse_row(bad)
    with pytest.raises(UsageError, match="distinct"):
        parse_rows(["omen", "omen"])


def test_the_report_has_every_table_and_its_numbers(tiny_run, tmp_path):
    root, _ = tiny_run
    text, pictures = rep.render([root / "results"], tmp_path / "results.md")
    for title in ("Forecasting after step 2 (Table I)", "Detection and tracking after step 2",
                  "Forgetting of the step-0 classes (Table IV)", "Accuracy matrix: OMEN", "Accuracy matrix: Forgetting",
                  "Cost of each step (Table XII)"):
        assert f"### {title}" in text
    exp = rep.load(root / "results")
    assert list(exp.finished()) == list(ROWS)
    for m in METHODS:
        assert text.count(f"| {rep.TITLES[m]} |") == 5  # Table I, detection, FPP, and one time row per step
    assert text.count("| OMEN (filter=off, buffer=2) |") == 5
    base_car = exp.base.summary["car"]["mAP_f"]
    for m in METHODS:
        assert rep.fpp(exp, m) == pytest.approx(100 * (base_car - exp.methods[m][-1].summary["car"]["mAP_f"]))
    joint_total = sum(exp.methods["joint"][0].phase_seconds.values())
    omen_total = sum(exp.methods["omen"][0].phase_seconds.values())
    assert "| 1 | OMEN | 3 | " in text and f"| {omen_total / joint_total:.2f} |" in text
    assert [p.name for p in pictures] == ["results-per-class-tiny-seed0-omen.png", "results-per-class-tiny-seed0-forgetting.png"]
    assert all(cv2.imread(str(p)).shape[0] > 200 for p in pictures)


def test_a_results_folders_notes_open_its_section(tiny_run, tmp_path):
    root, _ = tiny_run
    results = tmp_path / "results"
    shutil.copytree(root / "results", results)
    (results / "notes.md").write_text("OMEN forgot least here.\n")
    text, _ = rep.render([results], tmp_path / "results.md")
    heading, blank, notes = text.split("\n")[:3]
    assert heading.startswith("## per-class, size tiny") and blank == "" and notes == "OMEN forgot least here."
    assert text.count("OMEN forgot least here.") == 1 and "### Forecasting after step 2 (Table I)" in text



def test_a_record_says_where_its_step_ran_and_an_older_one_reads_as_the_cpu(tiny_run, tmp_path):
    root, _ = tiny_run
    results = tmp_path / "results"
    shutil.copytree(root / "results", results)
    older, on_gpu = record_path(results, "omen", 1), record_path(results, "lwf", 2)
    assert read_record(older).device == "cpu"
    doc = json.loads(older.read_text())
    del doc["device"]  # as records were written before it
    older.write_text(json.dumps(doc))
    assert read_record(older).device == "cpu"
    doc = json.loads(on_gpu.read_text())
    on_gpu.write_text(json.dumps({**doc, "device": "cuda:0"}))
    text, _ = rep.render([results], tmp_path / "results.md")
    assert "(see each JSON's load_avg_1m); the steps ran on cpu, cuda:0 (each JSON's device).\n" in text
    plain, _ = rep.render([root / "results"], tmp_path / "plain.md")
    assert "(see each JSON's load_avg_1m).\n" in plain and "the steps ran on" not in plain


def test_two_runs_of_one_setting_get_sections_and_pictures_of_their_own(tiny_run, tmp_path, monkeypatch):
    """A rerun on another base model sits beside the first in one report: same label, so each is
    named by its folder, in its heading and its pictures' titles, and neither's pictures overwrite the other's."""
    root, _ = tiny_run
    for name in ("run-a", "run-b"):
        shutil.copytree(root / "results", tmp_path / name)
    import edge_omen.viz.accuracy_matrix as picture

    titles = []
    draw = picture.write_accuracy_matrix
    monkeypatch.setattr(picture, "write_accuracy_matrix", lambda *a: (titles.append(a[-1]), draw(*a))[1])
    text, pictures = rep.render([tmp_path / "run-a", tmp_path / "run-b"], tmp_path / "results.md")
    assert [t.split("step ", 1)[1] for t in titles] == ["(per-class, size tiny, seed 0 (run-a))"] * 2 + \
        ["(per-class, size tiny, seed 0 (run-b))"] * 2
    assert "## per-class, size tiny, seed 0 (run-a)\n" in text and "## per-class, size tiny, seed 0 (run-b)\n" in text
    assert [p.name for p in pictures] == ["results-run-a-omen.png", "results-run-a-forgetting.png",
                                          "results-run-b-omen.png", "results-run-b-forgetting.png"]

def test_a_rerun_redoes_only_the_step_whose_json_is_gone(tiny_run, tmp_path):
    root, _ = tiny_run
    results = tmp_path / "results"
    shutil.copytree(root / "results", results)
    gone = record_path(results, "omen", 1)
    before = read_record(gone)
    gone.unlink()
    others = {p: p.stat().st_mtime_ns for p in results.rglob("step-*.json")}
    models = {p: p.stat().st_mtime_ns for p in (root / "work").rglob("model.pt")}
    report = run_experiment(_cfg(root, results), say=lambda line: None)
    assert report.ran == [("omen", 1)] and len(report.kept) == 1 + 2 * len(ROWS) - 1
    assert {p: p.stat().st_mtime_ns for p in others} == others  # the other results untouched
    assert {p: p.stat().st_mtime_ns for p in models} == models  # no model trained again: the step was done
    assert run_experiment(_cfg(tmp_path / "fresh", results), say=lambda line: None).ran == []  # all done: no work
    assert not (tmp_path / "fresh" / "work" / "data").exists()
    again = read_record(gone)
    assert again.to_json()["summary"] == before.to_json()["summary"] and again.phase_seconds == before.phase_seconds


def test_a_given_base_model_starts_a_fresh_work_directory(tiny_run, tmp_path):
    root, _ = tiny_run
    base = tmp_path / "elsewhere" / "car.pt"
    base.parent.mkdir()
    shutil.copy(root / "work" / "base" / "tiny-car.pt", base)
    cfg = RunConfig("per-class", TINY, 0, ("omen",), tmp_path / "work", tmp_path / "results", base)
    assert run_experiment(cfg, say=lambda line: None).ran == [("base", 0), ("omen", 1), ("omen", 2)]
    assert read_record(record_path(tmp_path / "results", "omen", 2)).to_json()["summary"] == \
        read_record(record_path(root / "results", "omen", 2)).to_json()["summary"]  # the same run, elsewhere
    with pytest.raises(InputMissing, match="base model not found"):
        run_experiment(RunConfig("per-class", TINY, 0, ("omen",), tmp_path / "w2", tmp_path / "r2", tmp_path / "no.pt"))


class _StopAfter(threading.Event):
    """A stop request that arrives at the n-th time the work asks (the step checks at every safe point)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.left = n

    def is_set(self) -> bool:
        self.left -= 1
        return self.left < 0


def test_a_stopped_run_resumes_to_the_same_results(tiny_run, tmp_path):
    root, _ = tiny_run
    base = tmp_path / "car.pt"
    shutil.copy(root / "work" / "base" / "tiny-car.pt", base)
    cfg = RunConfig("per-class", TINY, 0, ("omen",), tmp_path / "work", tmp_path / "results", base)
    with pytest.raises(Interrupted, match="stopped during"):
        run_experiment(cfg, stop=_StopAfter(12), say=lambda line: None)
    first = sorted(p.relative_to(tmp_path / "results") for p in (tmp_path / "results").rglob("step-*.json"))
    assert first in ([Path("base/step-0.json")], [Path("base/step-0.json"), Path("omen/step-1.json")])
    report = run_experiment(cfg, say=lambda line: None)
    assert [r for r in report.ran if r[0] == "omen"][-1] == ("omen", 2)
    for i in (1, 2):
        assert read_record(record_path(tmp_path / "results", "omen", i)).to_json()["summary"] == \
            read_record(record_path(root / "results", "omen", i)).to_json()["summary"]


def test_bad_input_is_named(tiny_run, tmp_path):
    root, _ = tiny_run
    with pytest.raises(UsageError, match="unknown method 'sgd'"):
        run_experiment(_cfg(tmp_path, methods=("omen", "sgd")))
    assert not (tmp_path / "work").exists()  # refused before any work
    results = tmp_path / "results"
    shutil.copytree(root / "results", results)
    record_path(results, "lwf", 2).write_text('{"format": "edge_omen.cil_result", "version": 1, "step": ')
    with pytest.raises(BadInput, match=r"lwf/step-2.json is not valid JSON .*delete it and run the experiment again"):
        run_experiment(_cfg(root, results), say=lambda line: None)
    with pytest.raises(BadInput, match="lwf/step-2.json is not valid JSON"):
        rep.load(results)
    doc = json.loads(record_path(results, "pl", 1).read_text())
    del doc["summary"]["All"]
    record_path(results, "pl", 1).write_text(json.dumps(doc))
    with pytest.raises(BadInput, match="pl/step-1.json is malformed: no mAP_f for All"):
        read_record(record_path(results, "pl", 1))
    other = tmp_path / "other"
    shutil.copytree(root / "results", other)
    with pytest.raises(BadInput, match="holds another experiment .*differs in seed"):
        run_experiment(RunConfig("per-class", TINY, 4, ("omen",), root / "work", other))


def test_the_command_maps_errors_to_exit_codes(tiny_run, tmp_path, capsys):
    root, _ = tiny_run
    work = ["--workdir", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    assert cil.main(["--setting", "per-step", "--size", "tiny", *work]) == 2
    assert "cil: error: unknown setting 'per-step' (one of per-class, group)" in capsys.readouterr().err
    assert cil.main(["--setting", "group", "--size", "huge", *work]) == 2
    assert "unknown size 'huge'" in capsys.readouterr().err
    assert cil.main(["--setting", "group", "--size", "tiny", "--methods", "omen,sgd", *work]) == 2
    assert "unknown method 'sgd'" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(root / "results", bad)
    record_path(bad, "omen", 2).write_text("[]")
    assert cil.main(["report", "--results", str(bad), "--out", str(tmp_path / "r.md")]) == 65
    assert "is not an experiment result" in capsys.readouterr().err
    assert cil.main(["report", "--results", str(root / "results"), "--out", str(tmp_path / "r.md")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["out"] == str(tmp_path / "r.md") and len(out["pictures"]) == 2
    assert "| OMEN |" in (tmp_path / "r.md").read_text()
