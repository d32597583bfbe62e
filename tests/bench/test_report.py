"""bench/report.py: runs benches in child processes and renders what they printed."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("bench_report", ROOT / "bench" / "report.py")
report = importlib.util.module_from_spec(spec)
sys.modules["bench_report"] = report  # dataclasses look their module up
spec.loader.exec_module(report)


def test_a_quick_report_of_one_bench_holds_its_figures(tmp_path):
    md, js = tmp_path / "perf.md", tmp_path / "perf.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "report.py"), "--only", "metrics", "--quick",
                        "--out", str(md), "--json", str(js)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    doc = json.loads(js.read_text())
    (row,) = doc["benches"]
    assert row["status"] == "ok" and row["result"]["bench"] == "metrics" and doc["quick"] is True
    text = md.read_text()
    assert "## metrics" in text and "| metrics |" in text and "**Quick sizes**" in text
    # every scalar the bench printed is a row of its table
    for key, _ in report.flatten(row["result"]):
        if key != "bench":
            assert f"| {key} |" in text
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"bench": "report", "benches": {"metrics": "ok"},
                                                             "wall_s": doc["wall_s"], "out": str(md)}


def test_missing_failed_and_model_less_benches_are_reported_not_raised(tmp_path):
    assert report.run_bench(report.Bench("no_such_bench", "x"), False, None)["status"] == "missing"
    needs = report.Bench("filter_quality", "x", needs_model=True)
    assert report.run_bench(needs, False, None) == {"bench": "filter_quality", "status": "skipped",
                                                    "reason": "needs a trained model: pass --model"}
    bad = report.run_bench(report.Bench("metrics", "x", args=("--logs", "many")), False, None)
    assert bad["status"] == "failed" and bad["reason"].startswith("exit 2: ") and "invalid int value" in bad["reason"]


def test_flatten_and_last_json_line():
    assert report.flatten({"a": {"b": 1, "c": [1, 2]}, "d": [{"e": 3}]}) == [("a.b", 1), ("a.c", "1, 2"), ("d[0].e", 3)]
    assert report.last_json_line('noise\n{"x": 1}\n{"y": 2}\ntrailing') == {"y": 2}
    assert report.last_json_line("no json here") is None


def test_merge_replaces_the_rerun_rows_and_says_when_and_where():
    machine = {"cpu": "AMD EPYC", "cores": 2, "memory_gib": 23.5, "python": "3.11.7", "torch": "2.13.0+cpu"}
    old = {"command": "bench/report.py", "date": "2026-12-13 22:03 UTC", "wall_s": 130.0, "quick": False,
           "machine": machine, "benches": [{"bench": "metrics", "status": "ok", "command": "m", "result": {"x": 1}},
                                           {"bench": "train_memory", "status": "failed", "reason": "exit 1: ..."}]}
    new = {"command": "bench/report.py --only train_memory --merge", "date": "2026-12-18 07:40 UTC", "wall_s": 60.0,
           "quick": False, "machine": {**machine, "cpu": "Intel Xeon"},
           "benches": [{"bench": "train_memory", "status": "ok", "command": "t", "result": {"peak_ratio": 0.8}}]}
    doc = report.merged(old, new)
    assert [r["bench"] for r in doc["benches"]] == ["metrics", "train_memory"]
    assert doc["benches"][0] == old["benches"][0] and doc["machine"] == machine and doc["date"] == old["date"]
    tm = doc["benches"][1]
    assert tm["status"] == "ok" and tm["rerun"] == "2026-12-18 07:40 UTC" and tm["machine"]["cpu"] == "Intel Xeon"
    assert "| train_memory |  | ok (rerun 2026-12-18 07:40 UTC on Intel Xeon) |" in report.markdown(doc).replace(
        "training with and without a memory budget: peak RSS and step time", "")
    same = report.merged(old, {**new, "machine": machine})
    assert "machine" not in same["benches"][1] and "on AMD" not in report.markdown(same)
    assert doc["command"] == "bench/report.py; then bench/report.py --only train_memory --merge"
    again = report.merged(doc, {**new, "date": "2026-12-19 08:00 UTC"})  # the same rerun once more: said once
    assert again["command"] == doc["command"] and again["benches"][1]["rerun"] == "2026-12-19 08:00 UTC"
