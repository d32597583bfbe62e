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
