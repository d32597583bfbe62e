"""Replay selection on hand-made motion queries: scores, quotas with the paper's remainder rule, strategies."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from edge_omen.continual.queries import SequenceQueries
from edge_omen.continual.replay import chamfer_similarity, deviation_score, quotas, select
from edge_omen.errors import BadInput


def seq(name: str, per_class: dict[str, np.ndarray], features: np.ndarray | None = None) -> SequenceQueries:
    labels = tuple(c for c, q in per_class.items() for _ in range(len(q)))
    queries = np.concatenate([np.asarray(q, np.float32).reshape(-1, 4) for q in per_class.values()]) \
        if per_class else np.zeros((0, 4), np.float32)
    return SequenceQueries(Path(f"/data/{name}.mcap"), name, labels, queries, features, Counter(labels))


def test_scores_by_hand():
    q, mean = np.array([[1.0, 0.0], [-1.0, 0.0]]), np.zeros(2)
    assert deviation_score(q, mean, "variance") == 2.0  # SS: 1 + 1
    assert deviation_score(q, mean, "std") == 1.0  # sqrt(2 / 2)
    assert deviation_score(q, mean, "mad") == 0.5  # (1 + 1) / (2 objects * 2 dims)
    assert deviation_score(q[:0], mean, "variance") == 0.0  # no matched object: no variety shown


def test_a_sequence_holds_a_class_by_its_labels_even_when_no_query_matched_them():
    """More labels than queries leave some unmatched (which ones depends on the model's outputs); the
    sequence still holds the class, so the quotas do not move with the model's numerics."""
    rng = np.random.default_rng(0)
    crowded = SequenceQueries(Path("/data/crowded.mcap"), "crowded", ("car",) * 3, rng.normal(0, 1, (3, 4)).astype(np.float32),
                              None, {"car": 3, "pedestrian": 2})
    others = [seq("a", {"car": rng.normal(0, 1, (2, 4))}), seq("b", {"car": rng.normal(0, 1, (2, 4)),
                                                                      "pedestrian": rng.normal(0, 1, (1, 4))})]
    assert crowded.count("pedestrian") == 2 and len(crowded.of("pedestrian")) == 0
    for strategy in ("variance", "std", "label-distribution"):
        buffer = select([crowded, *others], ["car", "pedestrian"], ["pedestrian"], 3, strategy)
        assert sorted(b.sequence_id for b in buffer if b.cls == "pedestrian") == ["b", "crowded"], strategy


def _movers_static_single(rng):
    typical = np.zeros(4)
    movers = typical + rng.normal(0, 1.0, (12, 4))  # many moving objects: queries spread around the mean
    static = typical + rng.normal(0, 0.05, (12, 4))  # parked cars: all alike, close to the mean
    single = typical + np.array([[3.0, 0, 0, 0]])  # one odd object alone
    return [seq("movers", {"car": movers}), seq("static", {"car": static}), seq("single", {"car": single})]


def test_ss_ranks_many_movers_above_a_static_sequence_and_std_mad_favour_one_odd_object():
    cands = _movers_static_single(np.random.default_rng(0))
    ranked = [c.sequence_id for c in select(cands, ["car"], ["car"], 3, "variance")]
    assert ranked[0] == "movers" and ranked[-1] == "static"
    assert select(cands, ["car"], ["car"], 1, "variance")[0].sequence_id == "movers"
    assert select(cands, ["car"], ["car"], 1, "std")[0].sequence_id == "single"
    assert select(cands, ["car"], ["car"], 1, "mad")[0].sequence_id == "single"


def test_remainder_rule_gives_7_7_7_9_for_30_over_four_classes_latest_last_without_duplicates():
    classes = ["car", "pedestrian", "truck", "trailer"]
    assert quotas(30, classes, ["trailer"], {}) == {"car": 7, "pedestrian": 7, "truck": 7, "trailer": 9}
    rng = np.random.default_rng(1)
    cands = [seq(f"s{i:02d}", {c: rng.normal(0, 1, (int(rng.integers(1, 5)), 4)) for c in classes}) for i in range(40)]
    buffer = select(cands, classes, ["trailer"], 30, "variance")
    assert len(buffer) == 30 and len({b.sequence_id for b in buffer}) == 30
    assert {c: sum(b.cls == c for b in buffer) for c in classes} == {"car": 7, "pedestrian": 7, "truck": 7, "trailer": 9}


def test_a_second_remainder_goes_to_the_rarest_latest_classes():
    classes = ["car", "pedestrian", "truck", "bus", "trailer", "bicycle", "scooter"]  # the last three came together
    q = quotas(30, classes, ["trailer", "bicycle", "scooter"], {"trailer": 50, "bicycle": 9, "scooter": 20})
    assert q == {"car": 4, "pedestrian": 4, "truck": 4, "bus": 4, "trailer": 4, "bicycle": 5, "scooter": 5}
    with pytest.raises(BadInput):
        quotas(-1, classes, [], {})


def test_slots_a_class_cannot_fill_go_to_the_latest_class():
    cands = [seq(f"car{i}", {"car": np.ones((2, 4)) * i}) for i in range(8)] + \
            [seq("ped0", {"pedestrian": np.ones((1, 4))})]
    buffer = select(cands, ["car", "pedestrian"], ["pedestrian"], 6, "variance")
    assert sum(b.cls == "pedestrian" for b in buffer) == 1  # only one sequence holds a pedestrian
    assert sum(b.cls == "car" for b in buffer) == 5 and len({b.sequence_id for b in buffer}) == 6


def test_label_distribution_keeps_the_quantiles_of_object_counts():
    cands = [seq(f"s{n:02d}", {"car": np.zeros((n, 4))}) for n in range(1, 11)]  # 1..10 cars
    picked = sorted(int(b.score) for b in select(cands, ["car"], ["car"], 2, "label-distribution"))
    assert picked == [3, 8]  # the 25 % and 75 % quantiles of 1..10


def test_diversity_picks_the_sequence_unlike_the_others():
    same = np.tile(np.array([[1.0, 0, 0]]), (5, 1))
    odd = np.tile(np.array([[0.0, 1, 0]]), (5, 1))
    cands = [seq("a", {"car": np.zeros((1, 4))}, same), seq("b", {"car": np.zeros((1, 4))}, same * 2),
             seq("c", {"car": np.zeros((1, 4))}, odd)]
    assert chamfer_similarity(same, same * 2) == pytest.approx(1.0) and chamfer_similarity(same, odd) == pytest.approx(0.0)
    picked = [b.sequence_id for b in select(cands, ["car"], ["car"], 2, "diversity")]
    assert picked[0] == "c" and picked[1] in ("a", "b")
    with pytest.raises(BadInput, match="image features"):
        select([seq("x", {"car": np.zeros((1, 4))})], ["car"], ["car"], 1, "diversity")


def test_random_is_seeded_and_independent_of_the_candidates_order():
    cands = [seq(f"s{i}", {"car": np.zeros((1, 4))}) for i in range(10)]
    a = [b.sequence_id for b in select(cands, ["car"], ["car"], 4, "random", seed=3)]
    b = [b.sequence_id for b in select(cands[::-1], ["car"], ["car"], 4, "random", seed=3)]
    c = [b.sequence_id for b in select(cands, ["car"], ["car"], 4, "random", seed=4)]
    assert a == b and a != c and len(set(a)) == 4
    with pytest.raises(BadInput, match="unknown replay strategy"):
        select(cands, ["car"], ["car"], 4, "best")
