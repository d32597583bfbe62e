"""A tiny two-step scenario through every method: checkpoint classes, buffer, label-set provenance, resume."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import torch

from edge_omen.continual.masks import masks_directory
from edge_omen.continual.methods import METHODS
from edge_omen.continual.step import PHASES, StepSpec, run_step
from edge_omen.errors import BadInput, InputMissing, Interrupted, ResourceLimit, UsageError
from edge_omen.model.checkpoint import load_checkpoint, read_meta
from edge_omen.segment.segmenter import UnknownClasses
from edge_omen.sequence.reader import SequenceReader
from edge_omen.store.store import file_sha256


@pytest.fixture(scope="module")
def masks(mask_dir):
    return masks_directory(mask_dir)


def _spec(world, base, masks, work: Path, method: str, **kw) -> StepSpec:
    return StepSpec(model=base, new=world["new"], new_classes=("pedestrian",), replay=world["base"], replay_labels=None,
                    workdir=work, method=method, masks=masks, epochs_stage1=1, epochs_stage2=1, clip_length=4,
                    replay_size=3, **kw)


@pytest.fixture(scope="module")
def first_step(world, confident_base, masks, tmp_path_factory):
    root = tmp_path_factory.mktemp("steps")
    return {m: run_step(_spec(world, confident_base, masks, root / m, m)) for m in METHODS}


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_gives_a_consistent_step(first_step, world, confident_base, method):
    r = first_step[method]
    m = METHODS[method]
    meta = read_meta(r.checkpoint)
    assert meta.classes == r.classes == ["car", "pedestrian"] and meta.train["method"] == method
    assert meta.train["lr"] == ([2e-4, 1e-4] if m.fresh else [1e-4, 5e-5])  # the spec's, halved in a step
    assert set(r.phase_seconds) == set(PHASES) and r.phase_seconds["stage1"] > 0 and r.phase_seconds["stage2"] > 0
    new_ids = [SequenceReader(p).meta.sequence_id for p in world["new"]]
    if m.pseudo_labels == "none":
        assert r.label_sets == [] and r.filter_stats == {} and r.phase_seconds["pseudo_label"] == 0
    else:
        assert [ls.sequence_id for ls in r.label_sets] == new_ids
        for ls in r.label_sets:
            assert ls.classes == ("car",) and ls.name == "pseudo"
            p = ls.producer
            assert (p["method"], p["theta"], p["model"]) == (method, {"car": 0.3}, str(confident_base))
            assert p["model_sha256"] == file_sha256(confident_base) and p["model_classes"] == ["car"]
            assert p["future"] == ("forecasts" if method == "pl" else "detections")
            assert p["filter"] == ("masks" if m.filter else "none") and (p["masks"] is not None) == m.filter
            weights = [lab.box.weight for labs in ls.keyframes.values() for lab in labs]
            assert len(weights) == p["filter_stats"]["car"]["proposals"] > 0
            assert all(lab.score > 0.3 for labs in ls.keyframes.values() for lab in labs)
            zero = p["filter_stats"]["car"]["zero_weighted"]
            assert weights.count(0.0) == zero and (zero > 0) == m.filter
        s = r.filter_stats["car"]
        if m.filter:
            assert s["proposals"] == s["accepted"] + s["zero_weighted"] + s["skipped"] and s["unfiltered"] == 0
        else:
            assert s["proposals"] == s["unfiltered"] and s["accepted"] == s["zero_weighted"] == 0
    if m.replay:
        assert len(r.buffer) == 3 and len({b.sequence_id for b in r.buffer}) == 3
        by_class = {c: [b for b in r.buffer if b.cls == c] for c in ("car", "pedestrian")}
        assert len(by_class["car"]) == 1 and len(by_class["pedestrian"]) == 2  # 3 // 2 each, the rest to the latest
        assert all(b.origin == "new" and b.gt_classes == ("pedestrian",) for b in by_class["pedestrian"])
        allowed = {p.resolve() for p in world["base"] + world["new"]}
        assert all(b.sequence.resolve() in allowed for b in r.buffer) and r.phase_seconds["replay_selection"] > 0
    else:
        assert r.buffer == [] and r.phase_seconds["replay_selection"] == 0


def test_old_outputs_start_from_the_old_model_and_joint_from_scratch(first_step, confident_base):
    base = load_checkpoint(confident_base)[1]
    for method in ("omen", "forgetting"):
        meta = read_meta(first_step[method].checkpoint)
        assert meta.stages == base.stages + [1, 2] and meta.train["init_sha256"] == file_sha256(confident_base)
    assert read_meta(first_step["joint"].checkpoint).stages == []


def test_stopped_in_every_phase_and_resumed_it_ends_where_an_uninterrupted_run_does(first_step, world,
                                                                                   confident_base, masks, tmp_path):
    stop = threading.Event()
    seen: list[str] = []

    def progress(phase: str, fraction: float) -> None:
        if 0 < fraction < 1 and phase not in seen:
            seen.append(phase)
            stop.set()

    spec = _spec(world, confident_base, masks, tmp_path / "w", "omen")
    stops = 0
    while True:
        stop.clear()
        try:
            result = run_step(spec, progress=progress, stop=stop)
            break
        except Interrupted:
            stops += 1
    assert seen == ["pseudo_label", "filter", "stage1", "stage2", "replay_selection"] and stops == 5
    whole = first_step["omen"]
    a, b = load_checkpoint(whole.checkpoint)[0].state_dict(), load_checkpoint(result.checkpoint)[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [(e.sequence_id, e.cls) for e in result.buffer] == [(e.sequence_id, e.cls) for e in whole.buffer]
    assert result.filter_stats == whole.filter_stats
    with pytest.raises(BadInput, match="holds another step"):
        run_step(_spec(world, confident_base, masks, tmp_path / "w", "omen", theta=0.5))


def test_bad_specs_are_refused(world, confident_base, masks, tmp_path):
    with pytest.raises(UsageError, match="already known"):
        run_step(StepSpec(confident_base, world["new"], ("car",), [], None, tmp_path / "a"))
    with pytest.raises(UsageError, match="unknown method"):
        run_step(_spec(world, confident_base, masks, tmp_path / "b", "magic"))
    with pytest.raises(BadInput, match="both new and in the replay"):
        run_step(StepSpec(confident_base, world["new"], ("pedestrian",), world["new"][:1], None, tmp_path / "c"))
    with pytest.raises(BadInput, match="no precomputed masks"):
        run_step(_spec(world, confident_base, {}, tmp_path / "d", "omen"))
    with pytest.raises(ResourceLimit, match="below what a step needs"):
        run_step(_spec(world, confident_base, masks, tmp_path / "e", "omen", memory_budget_mb=100))
    with pytest.raises(BadInput, match="no new sequence holds a clip of 1000 keyframes"):
        run_step(StepSpec(confident_base, world["new"], ("pedestrian",), [], None, tmp_path / "f", masks=masks,
                          clip_length=1000))
    assert not (tmp_path / "f" / "proposals").exists()  # refused before pseudo-labelling


def test_an_unusable_segmenter_is_refused_before_any_phase(world, confident_base, tmp_path):
    """Pseudo-labelling takes minutes on the vehicle: a segmenter that cannot serve the filter fails first."""
    selftest = Path(__file__).resolve().parents[2] / "edge_omen" / "segment" / "selftest" / "v8.onnx"  # alpha, beta, gamma
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(selftest.read_bytes()[:4000])
    cases = [(tmp_path / "missing.onnx", InputMissing, "segmenter model not found"),
             (cut, BadInput, "not a valid ONNX model"),
             (selftest, UnknownClasses, "does not know class.es. car")]
    for i, (model, kind, match) in enumerate(cases):
        work = tmp_path / f"w{i}"
        with pytest.raises(kind, match=match):
            run_step(_spec(world, confident_base, None, work, "omen", segmenter=model))
        assert not (work / "proposals").exists()
