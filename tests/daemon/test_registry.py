import json

import pytest

from edge_omen import durable
from edge_omen.daemon.registry import Registry
from edge_omen.errors import BadInput
from edge_omen.model.checkpoint import read_meta
from tiny_models import tiny_checkpoint


@pytest.fixture
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    return tiny_checkpoint(d / "car.pt"), tiny_checkpoint(d / "car_ped.pt", ("car", "pedestrian"), seed=1)


def test_stage_trial_commit_and_rollback(tmp_path, ckpts):
    reg = Registry(tmp_path / "models")
    a = reg.stage(ckpts[0], source={"pack": "base-1"})
    reg.commit(a.version)
    b = reg.stage(ckpts[1], source={"job": 1}, parent=a.version)
    assert (b.version, b.state, b.classes) == ("v0002", "STAGED", ("car", "pedestrian"))
    reg.mark(b.version, "TRIAL", scores={"gate": {"car_map_f": 0.4}})
    reg.commit(b.version)
    assert reg.active_version() == "v0002" and reg.slot("v0001").state == "SUPERSEDED"
    active = json.loads((tmp_path / "models" / "active.json").read_text())
    assert active["version"] == "v0002" and active["classes"] == ["car", "pedestrian"]
    assert read_meta(active["path"]).classes == ["car", "pedestrian"]
    back = reg.rollback("operator asked")
    assert back.version == "v0001" and reg.slot("v0002").state == "ROLLED_BACK"
    assert reg.slot("v0002").reason == "operator asked" and reg.slot("v0002").scores["gate"]["car_map_f"] == 0.4
    assert [h[0] for h in reg.slot("v0001").history] == ["STAGED", "COMMITTED", "SUPERSEDED", "COMMITTED"]


def test_a_staged_model_that_fails_is_rejected_and_never_active(tmp_path, ckpts):
    reg = Registry(tmp_path / "models")
    reg.commit(reg.stage(ckpts[0], source={}).version)
    b = reg.stage(ckpts[1], source={}, parent="v0001")
    reg.rollback("gate: car mAP_f fell 12 points", b.version)
    assert reg.slot(b.version).state == "REJECTED" and reg.active_version() == "v0001"
    with pytest.raises(BadInput, match="cannot be made active"):
        reg.commit(b.version)


def test_a_pickle_is_refused_at_staging(tmp_path):
    import pickle

    bad = tmp_path / "evil.pt"
    bad.write_bytes(pickle.dumps({"x": object}))
    with pytest.raises(BadInput):
        Registry(tmp_path / "models").stage(bad, source={})
    assert not list((tmp_path / "models").iterdir())


def test_power_cut_anywhere_between_staging_and_commit_leaves_a_loadable_active_model(tmp_path, ckpts):
    def setup(root):
        reg = Registry(root)
        reg.commit(reg.stage(ckpts[0], source={}).version)
        return reg

    def step(reg):
        b = reg.stage(ckpts[1], source={}, parent="v0001")
        reg.mark(b.version, "TRIAL")
        reg.commit(b.version)

    with durable.simulate(durable.Faults()) as probe:
        step(setup(tmp_path / "probe"))
    for cut in range(1, probe.ops + 1):
        root = tmp_path / f"r{cut}"
        reg = setup(root)
        faults = durable.Faults(cut_at_op=cut)
        with pytest.raises(durable.PowerCut), durable.simulate(faults):
            step(reg)
            raise durable.PowerCut("after the end")
        faults.cut()
        reg = Registry(root)
        reg.reconcile()
        v = reg.active_version()
        assert v in ("v0001", "v0002"), cut
        meta = read_meta(reg.model_path(v))  # loadable
        on_disk = json.loads((root / "active.json").read_text())
        assert on_disk["version"] == v and on_disk["classes"] == meta.classes
        assert not [p for p in root.iterdir() if p.name.endswith(durable.TEMP_SUFFIX)]
        assert reg.slot(v).state == "COMMITTED"


def test_a_model_file_that_is_not_what_was_staged_is_never_made_active(tmp_path, ckpts, capsys):
    """The driving stack loads whatever `active` points at: a promote (no gate) still checks the bytes,
    and a daemon start finds a damaged active model and goes back to the last good one."""
    from edge_omen.cli import main
    from edge_omen.errors import VerificationError

    reg = Registry(tmp_path / "state" / "models")
    reg.commit(reg.stage(ckpts[0], source={}).version)
    b = reg.stage(ckpts[1], source={}, parent="v0001")
    path = reg.model_path(b.version)
    path.write_bytes(path.read_bytes()[:5000])  # a torn copy
    with pytest.raises(VerificationError, match="v0002 cannot be made active: .* is not the file staged as v0002"):
        reg.commit(b.version)
    assert reg.active_version() == "v0001" and reg.slot(b.version).state == "STAGED"
    assert main(["--set", f"paths.state_dir={tmp_path / 'state'}", "model", "promote", b.version]) == 77
    assert "is not the file staged as v0002" in capsys.readouterr().err
    assert main(["--set", f"paths.state_dir={tmp_path / 'state'}", "model", "show", b.version, "--json"]) == 0
    assert "is not the file staged as v0002" in json.loads(capsys.readouterr().out)["file"]
    assert main(["--set", f"paths.state_dir={tmp_path / 'state'}", "model", "show", "v0001", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["file"] == "the file staged (SHA-256 matches)"
    path.unlink()
    assert reg.problem(b.version) == f"{path} is missing"
    # the active one damaged on disk: the start-up repair goes back to the last good model
    reg.commit(reg.stage(ckpts[1], source={}, parent="v0001").version)
    assert reg.active_version() == "v0003"
    with open(reg.model_path("v0003"), "r+b") as f:
        f.seek(100)
        f.write(b"\x00" * 8)
    notes = reg.reconcile()
    assert reg.active_version() == "v0001" and any(n.startswith("active v0003: ") and n.endswith("back to v0001")
                                                  for n in notes)
    assert json.loads((tmp_path / "state" / "models" / "active.json").read_text())["version"] == "v0001"


@pytest.mark.parametrize("meta, problem", [
    ("[1, 2]", "a JSON object is needed, not list"),
    ({"drop": "classes"}, "field 'classes' is missing"),
    ({"classes": 5}, "field 'classes' is 5"),
    ({"state": "HAPPY"}, "state 'HAPPY' is none of STAGED"),
    ({"history": [["STAGED"]]}, "its classes or history"),
    ({"extra": 1}, None),  # a newer edge-omen's field: ignored
])
def test_a_malformed_version_file_is_named_not_a_traceback(tmp_path, ckpts, meta, problem):
    reg = Registry(tmp_path / "models")
    v = reg.stage(ckpts[0], source={}).version
    f = tmp_path / "models" / v / "meta.json"
    if isinstance(meta, str):
        f.write_text(meta)
    else:
        d = json.loads(f.read_text())
        d.pop(meta.pop("drop", None), None)
        f.write_text(json.dumps({**d, **meta}))
    if problem is None:
        assert reg.slot(v).classes == ("car",)
        return
    with pytest.raises(BadInput, match=f"{f} is malformed: {problem}"):
        reg.slot(v)
    f.unlink()
    f.mkdir()
    with pytest.raises(BadInput, match="cannot be read: Is a directory"):
        reg.slot(v)


def _history(reg, ckpts):
    """v1 v2 committed, v3 refused at the gate, v4 committed, v5 refused, v6 active, v7 a crashed trainer's
    leftover, v8 a preempted job's staged model."""
    parent = None
    for n in range(1, 9):
        s = reg.stage(ckpts[n % 2], source={}, parent=parent)
        if n in (3, 5):
            reg.rollback("gate: no", s.version)
        elif n <= 6:
            reg.commit(s.version)
            parent = s.version
    return reg


def test_prune_keeps_the_active_the_rollback_targets_the_last_refusal_and_a_jobs_model(tmp_path, ckpts):
    reg = _history(Registry(tmp_path / "models"), ckpts)
    assert reg.prune(keep=2, in_use={"v0008"}) == ["v0001", "v0003", "v0007"]
    assert [s.version for s in reg.slots()] == ["v0002", "v0004", "v0005", "v0006", "v0008"]
    assert sorted(p.name for p in (tmp_path / "models").iterdir() if p.name.startswith(("v", "."))) == \
        ["v0002", "v0004", "v0005", "v0006", "v0008"]
    assert reg.rollback("operator asked").version == "v0004"
    assert reg.stage(ckpts[0], source={}).version == "v0009"  # numbers go on from the newest kept


def test_prune_with_keep_zero_leaves_no_rollback_target_but_the_newest(tmp_path, ckpts):
    reg = _history(Registry(tmp_path / "models"), ckpts)
    assert reg.prune(keep=0) == ["v0001", "v0002", "v0003", "v0004", "v0007"]
    assert [s.version for s in reg.slots()] == ["v0005", "v0006", "v0008"]
    with pytest.raises(BadInput, match="no earlier committed model"):
        reg.rollback("operator asked")


def test_a_power_cut_during_a_prune_leaves_each_version_whole_or_gone(tmp_path, ckpts):
    probe_reg = _history(Registry(tmp_path / "probe"), ckpts)
    with durable.simulate(durable.Faults()) as probe:
        probe_reg.prune(keep=1)
    after = [s.version for s in probe_reg.slots()]
    for cut in range(1, probe.ops + 1):
        reg = _history(Registry(tmp_path / f"r{cut}"), ckpts)
        faults = durable.Faults(cut_at_op=cut)
        with pytest.raises(durable.PowerCut), durable.simulate(faults):
            reg.prune(keep=1)
            raise durable.PowerCut("after the end")
        faults.cut()
        reg = Registry(tmp_path / f"r{cut}")
        reg.reconcile()
        assert not [p for p in reg.root.iterdir() if p.name.endswith(durable.TEMP_SUFFIX)], cut
        assert reg.active_version() == "v0006" and all(reg.problem(s.version) is None for s in reg.slots())
        reg.prune(keep=1)
        assert [s.version for s in reg.slots()] == after, cut
