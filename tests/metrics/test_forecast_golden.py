"""mAP_f, ADE and FDE against av2 0.3.6 itself, on the cases make_av2_golden.py generated."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from edge_omen.metrics.classes import canonical
from edge_omen.metrics.forecast import ForecastSettings, forecast_map
from edge_omen.metrics.layout import load_ground_truth, load_predictions
from edge_omen.metrics.profiles import PROFILES

GOLDEN = sorted((Path(__file__).parent / "golden").glob("*.json"))
TOL = 1e-6  # av2's values are stored unrounded; the issue asks for 1e-3


def test_there_are_enough_cases():
    assert len(GOLDEN) >= 30


@pytest.mark.parametrize("path", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_matches_av2(path: Path):
    case = json.loads(path.read_text())
    st = case["settings"]
    gt = load_ground_truth(case["gt"])
    preds = load_predictions(case["pred"], gt)
    res = forecast_map(gt, preds, ForecastSettings(top_k=st["top_k"], horizon_steps=st["horizon_steps"],
                                                   scaling=st["scaling"], max_range_m=st["max_range_m"]))
    want = case["av2"]["cells"]
    assert sorted(res.cells) == sorted(canonical(c) for c in want)
    for c, profiles in want.items():
        for prof in PROFILES:
            for key in ("mAP_F", "ADE", "FDE"):
                got, exp = getattr(res.cells[c][prof], key), profiles[prof][key]
                if exp is None:
                    assert math.isnan(got), (c, prof, key, got)
                else:
                    assert got == pytest.approx(exp, abs=TOL), (c, prof, key)
    for key, exp in case["av2"]["mean"].items():
        got = res.av2[key]
        assert (math.isnan(got) if exp is None else got == pytest.approx(exp, abs=TOL)), key
