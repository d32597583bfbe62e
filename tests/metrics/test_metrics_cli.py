"""`edge-omen metrics`: files in, numbers out; bad files give one line naming the record and field."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from edge_omen.cli import main
from edge_omen.errors import EXIT_BAD_INPUT, EXIT_NO_INPUT, EXIT_USAGE

from metrics_build import agent, gt_frame, ts

GOLDEN = Path(__file__).parent / "golden"


def _write(tmp_path: Path, gt, pred) -> tuple[str, str]:
    g, p = tmp_path / "gt.json", tmp_path / "pred.json"
    g.write_text(json.dumps(gt))
    p.write_text(json.dumps(pred))
    return str(g), str(p)


def _world():
    frames = [gt_frame(i, [(1, "car", (10 + 3 * i, 0)), (2, "pedestrian", (5, 5))]) for i in range(8)]
    preds = {str(ts(i)): [agent((10 + 3 * i, 0), steps=6, modes=[[[10 + 3 * (i + j), 0] for j in range(1, 7)]] * 6),
                          agent((5, 5), "pedestrian", steps=6)] for i in range(8)}
    return {"log": frames}, {"log": preds}


def test_forecast_json_matches_the_golden_case(tmp_path, capsys):
    case = json.loads((GOLDEN / "17_project_names_string_ids_gaps.json").read_text())
    g, p = _write(tmp_path, case["gt"], case["pred"])
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for c, profiles in case["av2"]["cells"].items():
        for prof, want in profiles.items():
            got = out["cells"][c if c.isupper() else {"car": "REGULAR_VEHICLE", "pedestrian": "PEDESTRIAN",
                                                      "truck": "TRUCK", "e-scooter": "WHEELED_RIDER"}[c]][prof]
            for k in ("mAP_F", "ADE", "FDE"):
                assert (got[k] is None) == (want[k] is None)
                if want[k] is not None:
                    assert got[k] == pytest.approx(want[k], abs=1e-6)
    assert out["av2"]["mAP_F"] == pytest.approx(case["av2"]["mean"]["mAP_F"], abs=1e-6)
    assert out["settings"]["tolerance_scaling"] == "horizon" and "horizon scaling" in out["settings"]["description"]
    assert set(out["paper"]) == {"per_class", "per_profile", "mAP_f"}


def test_forecast_text_and_report(tmp_path, capsys):
    g, p = _write(tmp_path, *_world())
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--top-k", "1"]) == 0
    text = capsys.readouterr().out
    assert "REGULAR_VEHICLE (car)" in text and "paper style" in text and "top-1" in text
    assert main(["metrics", "report", "--gt", g, "--pred", p, "--horizon-steps", "6", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["summary"]["car"]["AP_f_linear"] == pytest.approx(1.0)
    assert rep["summary"]["pedestrian"]["AP_f_static"] == pytest.approx(1.0)
    assert rep["tracking"] is None and "AMOTA not computed" in rep["notes"][0]  # agents without track ids


def test_classes_without_scores_are_explained(tmp_path, capsys):
    _, preds = _world()
    gt = {"log": [gt_frame(i, [(1, "car", (10 + 3 * i, 0)), (2, "pedestrian", (5, 5)), (3, "truck", (80, 0))])
                  for i in range(8)]}  # the truck is annotated, but beyond the 50 m range
    for agents in preds["log"].values():
        agents.append(agent((20, 20), "bicycle", steps=6))  # predicted, never annotated
    g, p = _write(tmp_path, gt, preds)
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cells"]["BICYCLIST"]["linear"]["mAP_F"] is None and out["cells"]["TRUCK"]["linear"]["mAP_F"] is None
    assert out["notes"] == [
        "No ground truth of bicycle in 8 frames: its scores are undefined (–), not zero; "
        "check --classes and that the data is labelled for them.",
        "truck: 8 ground-truth boxes, none within 50 m with a later frame of the same track to forecast: "
        "its AP_f is undefined (–), not zero."]
    assert main(["metrics", "forecast", "--gt", g, "--pred", p]) == 0
    text = capsys.readouterr().out
    assert text.rstrip().endswith("its AP_f is undefined (–), not zero.") and "No ground truth of bicycle" in text
    g, p = _write(tmp_path, *_world())
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["notes"] == []


def test_forgetting_from_step_reports(tmp_path, capsys):
    paths = []
    for i, (car, ped) in enumerate(((0.40, None), (0.35, 0.20), (0.30, 0.25))):
        summary = {"car": {"mAP_f": car}} | ({"pedestrian": {"mAP_f": ped}} if ped is not None else {})
        classes = ["car"] + (["pedestrian"] if ped is not None else [])
        path = tmp_path / f"step{i}.json"
        path.write_text(json.dumps({"classes": classes, "summary": summary | {"All": {"mAP_f": 0}}}))
        paths.append(str(path))
    png = tmp_path / "am.png"
    assert main(["metrics", "forgetting", *paths, "--base", "car", "--plot", str(png), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["FPP"] == pytest.approx(10.0)
    assert out["mAP_f"] == [[0.40, 0.35, 0.30], [None, 0.20, 0.25]]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["metrics", "forgetting", *paths, "--base", "car", "--plot", str(tmp_path / "am.txt")]) == EXIT_USAGE
    assert "--plot must name a .png file" in capsys.readouterr().err and not (tmp_path / "am.txt").exists()


def test_forgetting_says_what_it_cannot_measure_and_writes_strict_json(tmp_path, capsys):
    """A step without the base class's score: FPP is not measured, said in words and as null (Python's bare
    NaN is not JSON: jq and browsers refuse it); a score that is no number is refused."""
    paths = []
    for i, car in enumerate((0.40, None)):
        path = tmp_path / f"step{i}.json"
        path.write_text(json.dumps({"classes": ["car"], "summary": {"car": {"mAP_f": car}}}))
        paths.append(str(path))
    assert main(["metrics", "forgetting", *paths, "--base", "car", "--json"]) == 0
    out = capsys.readouterr().out
    assert "NaN" not in out and json.loads(out)["FPP"] is None
    assert main(["metrics", "forgetting", *paths, "--base", "car"]) == 0
    assert "FPP on car: not measured" in capsys.readouterr().out
    (tmp_path / "step1.json").write_text(json.dumps({"classes": ["car"], "summary": {"car": {"mAP_f": "high"}}}))
    assert main(["metrics", "forgetting", *paths, "--base", "car"]) == 65
    assert "mAP_f of car is 'high', not a number" in capsys.readouterr().err


@pytest.mark.parametrize("mutate, message", [
    (lambda gt, pr: gt["log"][2].pop("translation_m"), "log 'log' frame 2: missing field 'translation_m'"),
    (lambda gt, pr: gt["log"][1]["translation_m"][0].__setitem__(0, float("nan")),
     r"frame 1 \(timestamp_ns \d+\): field 'translation_m' holds a non-finite value at index \(0, 0\)"),
    (lambda gt, pr: gt["log"][0]["name"].__setitem__(1, "unicorn"), "frame 0 .* box 1 field 'name': unknown class 'unicorn'"),
    (lambda gt, pr: gt["log"][3].__setitem__("timestamp_ns", ts(1)), "timestamps must increase within a log"),
    (lambda gt, pr: gt["log"][0]["track_id"].__setitem__(1, 1), "track_id '1' appears twice in one frame"),
    (lambda gt, pr: gt["log"][0].__setitem__("track_id", [1]), "field 'track_id' has 1 entries, translation_m has 2"),
    (lambda gt, pr: pr["log"][str(ts(2))][0].__setitem__("prediction_m", [[[0, 0, 0]] * 6] * 6),
     r"agent 0: field 'prediction_m' has shape \(6, 6, 3\), expected \(K, T, 2\)"),
    (lambda gt, pr: pr["log"][str(ts(2))][1].pop("detection_score"), "agent 1: missing field 'detection_score'"),
    (lambda gt, pr: pr["log"][str(ts(2))][1].__setitem__("detection_score", float("inf")),
     "field 'detection_score' inf is not a finite number"),
    (lambda gt, pr: pr["log"][str(ts(2))][1].__setitem__("score", [0.5] * 5), r"field 'score' has shape \(5,\)"),
    (lambda gt, pr: pr["log"][str(ts(4))][0].update(prediction_m=[[[0, 0]] * 6] * 7, score=[0.1] * 7),
     "has 7 modes; av2's prediction-profile rule .* at most N = 6"),
    (lambda gt, pr: pr["log"][str(ts(4))][0].update(prediction_m=[[[0, 0]] * 6] * 3, score=[0.1] * 3),
     "has 3 modes, top-5 needs at least 5"),
    (lambda gt, pr: pr["log"][str(ts(4))][0].update(prediction_m=[[[0, 0]] * 4] * 6),
     "has 4 steps, the horizon is 6"),
    (lambda gt, pr: pr["log"].__setitem__("12x", []), "key '12x': timestamp_ns '12x' is not an integer"),
    (lambda gt, pr: gt["log"][0].__setitem__("timestamp_ns", 1.5e12), "frame 0: timestamp_ns 1500000000000.0 is not an integer"),
])
def test_bad_input_names_the_record_and_field(tmp_path, capsys, mutate, message):
    gt, pr = _world()
    mutate(gt, pr)
    g = tmp_path / "gt.json"
    g.write_text(json.dumps(gt))  # NaN / Infinity as JSON's common extension
    p = tmp_path / "pred.json"
    p.write_text(json.dumps(pr))
    assert main(["metrics", "forecast", "--gt", str(g), "--pred", str(p)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("edge-omen: error: ") and "Traceback" not in err
    import re

    assert re.search(message, err), err


def test_missing_and_broken_files(tmp_path, capsys):
    g, p = _write(tmp_path, *_world())
    assert main(["metrics", "forecast", "--gt", str(tmp_path / "nope.json"), "--pred", p]) == EXIT_NO_INPUT
    (tmp_path / "bad.json").write_text("{\"log\": [")
    assert main(["metrics", "forecast", "--gt", str(tmp_path / "bad.json"), "--pred", p]) == EXIT_BAD_INPUT
    assert "not valid JSON" in capsys.readouterr().err


def test_empty_inputs_give_nan_or_zero(tmp_path, capsys):
    g, p = _write(tmp_path, {}, {})
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cells"] == {} and out["av2"]["mAP_F"] is None and out["paper"]["mAP_f"] is None
    gt, _ = _world()
    g, p = _write(tmp_path, gt, {})
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cells"]["REGULAR_VEHICLE"]["linear"] == {**out["cells"]["REGULAR_VEHICLE"]["linear"],
                                                          "mAP_F": 0.0, "ADE": 50.0, "FDE": 50.0}
    assert math.isclose(out["av2"]["mAP_F"], 0.0)
    assert np.isfinite(out["av2"]["ADE"])


def test_predictions_of_other_sequences_are_refused_not_scored_zero(tmp_path, capsys):
    gt, pred = _world()
    g, p = _write(tmp_path, gt, {"other-log": pred["log"]})
    for cmd in ("forecast", "report"):
        assert main(["metrics", cmd, "--gt", g, "--pred", p]) == 65
        err = capsys.readouterr().err
        assert "none of its 8 frames is a GT frame (log 'other-log'" in err and "['log']" in err
    g, p = _write(tmp_path, gt, {"log": {**pred["log"], "5": []}})  # one stray frame among matching ones: ignored
    assert main(["metrics", "forecast", "--gt", g, "--pred", p, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["prediction_frames_ignored"] == 1


def test_gt_from_sequences_then_report(tmp_path, capsys):
    from edge_omen.metrics.evaluate import prediction_layout, read_sequence
    from edge_omen.metrics.layout import to_jsonable
    from edge_omen.prediction import Prediction
    from edge_omen.sequence.sample import write_sample_sequence

    seq = write_sample_sequence(tmp_path / "s.mcap", keyframes=14)
    gt_path = tmp_path / "gt.json"
    assert main(["metrics", "gt", str(seq), "--out", str(gt_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 14
    frames = read_sequence(seq)
    # detections only (every mode standing still), with track ids: AP and AMOTA 1, forecasts poor
    preds = {"s": {t: [Prediction(b.track_id, b.label, 0.9, b.center, b.size, b.yaw, b.velocity,
                                  np.tile(np.array(b.center[:2]), (6, 12, 1)), np.linspace(0.5, 0.1, 6))
                       for b in boxes] for t, boxes in zip(frames.timestamps_ns, frames.boxes)}}
    pred_path = tmp_path / "pred.json"
    pred_path.write_text(json.dumps(to_jsonable(prediction_layout([frames], preds, 12))))
    assert main(["metrics", "report", "--gt", str(gt_path), "--pred", str(pred_path), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["summary"]["All"]["AP"] == pytest.approx(1.0) and rep["summary"]["All"]["AMOTA"] == pytest.approx(1.0)
    assert rep["summary"]["car"]["AP_f_linear"] < 0.5
