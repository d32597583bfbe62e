"""bench/proposal_yield.py: old-class detections above each theta, per model, on the same sequences."""

import json
import subprocess
import sys
from pathlib import Path

from edge_omen.errors import EXIT_BAD_INPUT
from tiny_models import confident_car_checkpoint, tiny_checkpoint

ROOT = Path(__file__).resolve().parents[2]


def test_counts_fall_with_theta_and_a_timid_model_is_compared_with_the_first(tmp_path):
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    list(generate_dataset(DatasetSpec(tmp_path / "data", 1, 5, preset("tiny"), classes=("pedestrian",), keyframes=4)))
    confident = confident_car_checkpoint(tmp_path / "confident.pt")
    timid = tiny_checkpoint(tmp_path / "timid.pt", classes=("car", "pedestrian"))  # untrained: bias -4.6
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "proposal_yield.py"), "--models", str(confident),
                        str(timid), "--data", str(tmp_path / "data"), "--thetas", "0.1,0.3,0.9", "--threads", "1"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["bench"] == "proposal_yield" and r["sequences"] == 1
    first, second = r["models"]
    assert first["keyframes"] == second["keyframes"] == 4
    above = first["per_class"]["car"]["above"]
    assert above["0.1"] >= above["0.3"] > 0 and above["0.9"] <= above["0.3"]
    assert first["per_class"]["car"]["quantiles"]["1.0"] > 0.3
    assert second["per_class"]["car"]["above"] == {"0.1": 0, "0.3": 0, "0.9": 0}
    assert second["ratio_to_first"]["car"]["0.3"] == 0.0
    assert "pedestrian" not in second["ratio_to_first"]  # the first model does not know it


def test_a_folder_without_sequences_is_one_line_and_the_bad_input_exit(tmp_path):
    timid = tiny_checkpoint(tmp_path / "timid.pt")
    (tmp_path / "empty").mkdir()
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "proposal_yield.py"), "--models", str(timid),
                        "--data", str(tmp_path / "empty")], capture_output=True, text=True, timeout=300)
    assert p.returncode == EXIT_BAD_INPUT and "Traceback" not in p.stderr
    assert p.stderr.startswith("proposal_yield: error: no sequence files") and p.stdout == ""
