"""The accuracy matrix, FPP, the paper-shaped tables and the accuracy-matrix picture."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge_omen.errors import BadInput
from edge_omen.metrics.forgetting import AccuracyMatrix
from edge_omen.metrics.tables import accuracy_matrix_table, fpp_table, percent, table_one
from edge_omen.viz.accuracy_matrix import render_accuracy_matrix, write_accuracy_matrix

STEPS = [{"car": 0.3275}, {"car": 0.30, "pedestrian": 0.25}, {"car": 0.3378, "pedestrian": 0.2, "truck": 0.1}]


def test_fpp_is_first_minus_last_on_the_base_classes():
    m = AccuracyMatrix.from_steps(STEPS, ["base", "s1", "s2"])
    assert m.classes == ["car", "pedestrian", "truck"]
    assert math.isnan(m.values[1, 0]) and m.values[2, 2] == 0.1
    assert m.fpp(["car"]) == pytest.approx(-1.03)  # improved: negative, like OMEN's nuScenes 7-step row
    m2 = AccuracyMatrix.from_steps([{"car": 0.4, "pedestrian": 0.2}, {"car": 0.3, "pedestrian": 0.2}])
    assert m2.fpp(["car", "pedestrian"]) == pytest.approx(5.0)
    with pytest.raises(BadInput, match="base class 'bus'"):
        m.fpp(["bus"])


def test_unlearned_cells_are_blank():
    m = AccuracyMatrix.from_steps([{"car": 0.3, "pedestrian": 0.0}, {"car": 0.3, "pedestrian": 0.1}],
                                  learned=[["car"], ["car", "pedestrian"]])
    assert math.isnan(m.values[1, 0]) and m.values[1, 1] == 0.1


def test_table_one_shape_and_values():
    summary = {"car": {"EPA": 0.3934, "AP_f_static": 0.4795, "AP_f_linear": 0.2886, "AP_f_non-linear": 0.1304,
                       "mAP_f": 0.2995},
               "pedestrian": {"EPA": 0.2080, "AP_f_static": 0.1986, "AP_f_linear": 0.1950,
                              "AP_f_non-linear": 0.0810, "mAP_f": 0.1582},
               "All": {"EPA": 0.2195, "AP_f_static": 0.2601, "AP_f_linear": 0.1624, "AP_f_non-linear": 0.0457,
                       "mAP_f": 0.1560}}
    md = table_one({"Ours": summary, "Forgetting": {k: {m: float("nan") for m in v} for k, v in summary.items()}})
    lines = md.strip().splitlines()
    assert lines[0].startswith("| Method | EPA (1) | EPA (2) | EPA All | AP_f static (1)")
    assert lines[0].count("|") == 17  # method + 15 columns, as in the paper
    assert lines[2] == ("| Ours | 39.34 | 20.80 | 21.95 | 47.95 | 19.86 | 26.01 | 28.86 | 19.50 | 16.24 | 13.04 | "
                        "8.10 | 4.57 | 29.95 | 15.82 | 15.60 |")
    assert lines[3].startswith("| Forgetting | – | –")
    grouped = table_one({"Ours": summary}, groups=[("(1-2)", ["car", "pedestrian"]), ("All", ["All"])])
    assert "| Ours | 30.07 |" in grouped  # mean of the two classes' EPA


def test_fpp_and_matrix_tables():
    md = fpp_table({"Forgetting": {"nuScenes 7 steps": 28.92, "Argoverse 2": 32.93}, "Ours": {"nuScenes 7 steps": -1.03}})
    assert md.splitlines()[0] == "| Method | nuScenes 7 steps | Argoverse 2 |"
    assert "| Ours | -1.03 | – |" in md
    m = AccuracyMatrix.from_steps(STEPS, ["base", "s1", "s2"])
    t = accuracy_matrix_table(m, ["car"])
    assert "| car | 32.75 | 30.00 | 33.78 |" in t and "| truck | – | – | 10.00 |" in t
    assert "FPP on car: -1.03 percentage points" in t
    assert percent(float("nan")) == "–" and percent(0.12345) == "12.35"


def test_accuracy_matrix_picture(tmp_path):
    m = AccuracyMatrix.from_steps(STEPS, ["base", "s1", "s2"])
    img = render_accuracy_matrix(m, ["car"])
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[1] > 400
    path = write_accuracy_matrix(m, tmp_path / "am.png", ["car"])
    back = cv2.imread(str(path))
    assert back.shape == img.shape
    # the car's first cell is coloured by its value, the pedestrian's first cell is the grey "n/a"
    assert not np.array_equal(back[80, 160], back[110, 160])


def test_trajectory_profile_for_one_track():
    from edge_omen.metrics.profiles import trajectory_profile

    still = np.zeros((6, 2)) + 0.3
    assert trajectory_profile((0, 0), still, "car") == "static"
    straight = np.cumsum(np.tile([5.0, 0.0], (6, 1)), axis=0)  # 10 m/s along x
    assert trajectory_profile((0, 0), straight, "car") == "linear"
    turn = straight.copy()
    turn[3:, 1] += [4.0, 8.0, 12.0]
    assert trajectory_profile((0, 0), turn, "REGULAR_VEHICLE") == "non-linear"
    # one future step is never non-linear: its linear extrapolation is the step itself
    assert trajectory_profile((0, 0), [[3.0, 4.0]], 0.0) == "linear"


def test_class_names_project_first_unless_written_as_av2():
    from edge_omen.metrics.classes import canonical, project_name

    assert canonical("bicycle") == "BICYCLIST" and canonical("BICYCLE") == "BICYCLE"
    assert canonical("Motorcycle") == "MOTORCYCLIST" and canonical("MOTORCYCLE") == "MOTORCYCLE"
    assert canonical("e-scooter") == canonical("scooter") == "WHEELED_RIDER"
    assert canonical("regular_vehicle") == "REGULAR_VEHICLE" and canonical("car") == "REGULAR_VEHICLE"
    assert project_name("BICYCLIST") == "bicycle" and project_name("DOG") == "DOG"
    with pytest.raises(BadInput, match="unknown class 'unicorn'"):
        canonical("unicorn", "here")
