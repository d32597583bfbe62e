"""The demo's tiny size, end to end through the real parts (daemon, trainer, packs, registry)."""

import json
from pathlib import Path

from edge_omen.demo import SIZES, run_demo, table_markdown


def test_tiny_demo_commits_a_two_class_model_and_reports_the_contrast(tmp_path):
    said = []
    r = run_demo(tmp_path / "demo", SIZES["tiny"], say=said.append)
    assert r["model"] == {"version": "v0002", "state": "COMMITTED", "classes": ["car", "pedestrian"]}
    assert r["buffer"] == {"size": SIZES["tiny"].buffer, "target": SIZES["tiny"].buffer}
    assert r["gate"]["passed"] and set(r["gate"]["old"]) == {"car"} and set(r["gate"]["new"]) == {"pedestrian"}
    assert r["trial"]["passed"] and r["trial"]["keyframes"] > 0
    assert [row["model"] for row in r["table"]] == ["before (base model)", "OMEN (committed on the vehicle)",
                                                  "plain fine-tuning"]
    assert r["contrast"]["model"] == "plain fine-tuning" and "FPP_car" in r["contrast"]
    assert all(Path(p).exists() for p in r["pictures"])
    assert json.loads((tmp_path / "demo" / "result.json").read_text())["model"]["version"] == "v0002"
    assert (tmp_path / "demo" / "table.md").read_text() == table_markdown(r["table"])
    assert any("[5/5]" in s for s in said)
    assert r["inspect"][0].endswith("vehicle.toml status")
