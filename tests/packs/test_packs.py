"""Every attack and fault a vehicle must refuse, each with its exact reason and nothing changed."""

import io
import shutil
import json
import tarfile
import time
from pathlib import Path

import pytest
import zstandard

from edge_omen import durable
from edge_omen.errors import BadInput, DiskError
from edge_omen.packs.build import PayloadFile, build_pack, push
from edge_omen.packs.ingest import expected_classes, process, recover_interrupted
from edge_omen.packs.keys import TrustStore, load_private
from edge_omen.packs.manifest import NewClass, PackRejected
from edge_omen.packs.quarantine import Quarantine
from edge_omen.packs.verify import Limits
from edge_omen.sequence.records import Box3D
from edge_omen.sequence.writer import SequenceWriter
from edge_omen.sequence.reader import SequenceReader
from edge_omen.store.labels import Label, LabelSet, to_json
from edge_omen.store.reconcile import reconcile
from edge_omen.store.store import Store
from store_helpers import lose_catalog

SCOOTER = (NewClass("scooter", "WHEELED_RIDER", ("vehicle.scooter",)),)


def base_pack(world, out, version=1, **kw):
    files = [PayloadFile(world["model"], "model"), PayloadFile(world["base"][0], "replay"),
             PayloadFile(world["base"][1], "validation")]
    build_pack(out, kind="base", pack_id=kw.pop("pack_id", f"base-v{version}"), version=version,
               key=kw.pop("key", world["key"]), classes=("car",), files=files, **kw)
    return out


def class_pack(world, out, version=2, files=None, **kw):
    files = files or [PayloadFile(world["scooter"][0], "train"), PayloadFile(world["scooter"][1], "train"),
                      PayloadFile(world["scooter"][2], "validation")]
    build_pack(out, kind="class", pack_id=kw.pop("pack_id", f"scooter-v{version}"), version=version,
               key=world["key"], classes=kw.pop("classes", ("car",)), new_classes=kw.pop("new", SCOOTER),
               files=files, training={"epochs_stage1": 2}, **kw)
    return out


@pytest.fixture
def vehicle(tmp_path, world):
    store = Store(tmp_path / "store", quota_bytes=10**10)
    yield {"store": store, "trust": TrustStore(world["trust"]), "quarantine": Quarantine(tmp_path / "quarantine"),
           "inbox": tmp_path / "inbox"}
    store.close()


def snapshot(store):
    rows = sorted((r.id, r.content_sha256) for r in store.catalog.sequences())
    pins = sorted((p.sequence_id, p.reason, p.ref) for p in store.catalog.pins())
    packs = [tuple(r) for r in store.catalog.db.execute("SELECT pack_id, state FROM packs ORDER BY pack_id")]
    files = sorted(str(p.relative_to(store.root)) for p in store.root.rglob("*") if p.is_file()
                   and "catalog" not in p.name)
    return rows, pins, packs, files


def ingest(vehicle, pack, **kw):
    dst = push(pack, vehicle["inbox"])
    return process(dst, vehicle["store"], vehicle["trust"], vehicle["quarantine"], **kw)


def refused(vehicle, pack, code, **kw):
    before = snapshot(vehicle["store"])
    with pytest.raises(PackRejected) as e:
        ingest(vehicle, pack, **kw)
    assert e.value.code == code, e.value
    assert snapshot(vehicle["store"]) == before  # nothing changed in the store
    reason = json.loads((vehicle["quarantine"].folder / (pack.name + ".reason.json")).read_text())
    assert reason["code"] == code and (vehicle["quarantine"].folder / pack.name).exists()
    assert not (vehicle["inbox"] / pack.name).exists()
    return e.value


def provision(vehicle, world, tmp_path):
    return ingest(vehicle, base_pack(world, tmp_path / "base.pack"))


# --- the valid path --------------------------------------------------------------------------------


def test_a_base_and_a_scooter_pack_verify_and_ingest(vehicle, world, tmp_path):
    a = provision(vehicle, world, tmp_path)
    store = vehicle["store"]
    assert a.kind == "base" and a.classes == ("car",) and len(a.sequences) == 2
    assert {(p.reason, p.ref) for p in store.catalog.pins()} == {("replay", "base-v1"), ("validation", "base-v1")}
    assert (store.root / "packs" / "base-v1" / "base_car.pt").exists()
    b = ingest(vehicle, class_pack(world, tmp_path / "scooter.pack"))
    assert b.classes == ("car", "scooter") and expected_classes(store) == ("car", "scooter")
    assert sorted(r.source for r in store.catalog.sequences()) == ["pack"] * 5
    queue = [tuple(r) for r in store.catalog.db.execute("SELECT pack_id FROM packs WHERE state = 'queued' "
                                                         "ORDER BY queued_ns")]
    assert queue == [("base-v1",), ("scooter-v2",)]


def test_a_full_disk_while_building_leaves_no_pack_and_no_temp_file(world, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with durable.simulate(durable.Faults(enospc_after_bytes=20_000)):
        with pytest.raises(DiskError, match=f"disk full while writing {out / 'b.pack'}"):
            base_pack(world, out / "b.pack")
    assert list(out.iterdir()) == []


def test_uncompressed_packs_are_fine_too(vehicle, world, tmp_path):
    assert ingest(vehicle, base_pack(world, tmp_path / "b.pack", compress=False)).kind == "base"


def test_labels_pack_labels_sequences_the_vehicle_has(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    store = vehicle["store"]
    row = store.get(SequenceReader(world["base"][0]).meta.sequence_id)
    t = row.start_ns
    ls = LabelSet("fleet-id", "scooter-labels", ("scooter",), {"labeller": "fleet"},
                  {t: (Label(Box3D(5, "scooter", (8.0, 1.0, 0.7), (1.2, 0.5, 1.4), 0.0)),)})
    lf = tmp_path / "labels.json"
    lf.write_text(json.dumps(to_json(ls)))
    pack = tmp_path / "labels.pack"
    build_pack(pack, kind="labels", pack_id="labels-1", version=2, key=world["key"], classes=("car",),
               new_classes=SCOOTER, files=[PayloadFile(lf, "labels", sequence_sha256=row.content_sha256)])
    acc = ingest(vehicle, pack)
    assert acc.label_sets == [f"labels/{row.id}/pack-labels-1.v1.json"]
    assert store.read_label_set(store.label_sets(row.id)[0]).keyframes == ls.keyframes
    # the labelled drive is pinned for the pack: retention, oldest first, would take it before its step
    assert ("pack", "labels-1") in {(p.reason, p.ref) for p in store.catalog.pins(row.id)}


def test_a_labelled_drive_is_kept_for_its_step_under_a_tiny_quota(vehicle, world, tmp_path):
    """Retention evicts the oldest unpinned drive first, and a labels pack labels old drives: without
    the pack's pin the step would find its data gone."""
    from edge_omen.store.retention import enforce
    from store_helpers import record

    provision(vehicle, world, tmp_path)
    store = vehicle["store"]
    for i in range(3):
        record(store, f"drive-{i}", i, keyframes=2)
    row = store.get("drive-0")
    ls = LabelSet("drive-0", "scooter-labels", ("scooter",), {"labeller": "fleet"},
                  {row.start_ns: (Label(Box3D(5, "scooter", (8.0, 1.0, 0.7), (1.2, 0.5, 1.4), 0.0)),)})
    (tmp_path / "labels.json").write_text(json.dumps(to_json(ls)))
    build_pack(tmp_path / "labels.pack", kind="labels", pack_id="labels-2", version=2, key=world["key"],
               classes=("car",), new_classes=SCOOTER,
               files=[PayloadFile(tmp_path / "labels.json", "labels", sequence_sha256=row.content_sha256)])
    ingest(vehicle, tmp_path / "labels.pack")
    store.quota_bytes = store.catalog.pinned_bytes()  # room for the pinned data alone
    assert enforce(store).evicted == ["drive-1", "drive-2"]
    assert store.get("drive-0").state == "complete" and store.label_sets("drive-0")


# --- signatures and keys ---------------------------------------------------------------------------


def _rewrite(pack, out, edit_members=None, extra=(), manifest_edit=None, sign_with=None, drop_sig=False):
    """Re-pack `pack` with changes, optionally re-signing the (edited) manifest."""
    raw = zstandard.ZstdDecompressor().stream_reader(open(pack, "rb")).read() if open(pack, "rb").read(4) == \
        b"\x28\xb5\x2f\xfd" else open(pack, "rb").read()
    src = tarfile.open(fileobj=io.BytesIO(raw), mode="r:")
    members = [(m, src.extractfile(m).read() if m.isreg() else b"") for m in src.getmembers()]
    if manifest_edit is not None:
        d = json.loads(members[0][1])
        manifest_edit(d)
        members[0] = (members[0][0], json.dumps(d).encode())
        if sign_with is not None:
            members[1] = (members[1][0], load_private(sign_with).sign(members[0][1]))
    if drop_sig:
        members.pop(1)
    if edit_members:
        members = edit_members(members)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:") as tar:
        for m, data in list(members) + list(extra):
            m = tarfile.TarInfo(m.name) if isinstance(m, tarfile.TarInfo) is False else m
            m.size = len(data) if m.isreg() else 0
            tar.addfile(m, io.BytesIO(data) if m.isreg() else None)
    out.write_bytes(buf.getvalue())
    return out


def test_unsigned(vehicle, world, tmp_path):
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack", drop_sig=True), "unsigned")


def test_unknown_key(vehicle, world, tmp_path):
    refused(vehicle, base_pack(world, tmp_path / "x.pack", key=world["other_key"]), "unknown_key")


def test_a_damaged_trust_entry_is_skipped_not_fatal(vehicle, world, tmp_path, caplog):
    trust = tmp_path / "trust"
    shutil.copytree(world["trust"], trust)
    (trust / "zz.pub").write_text("not a key\n")
    (trust / "dir.pub").mkdir()  # not even a file: skipped the same way, not an IsADirectoryError
    store = TrustStore(trust)
    assert set(store.keys) == set(vehicle["trust"].keys) and list(store.unreadable) == [trust / "dir.pub", trust / "zz.pub"]
    assert "Is a directory" in store.unreadable[trust / "dir.pub"]
    assert "event=trust_key_unreadable" in caplog.text and "cryptography.io" not in caplog.text
    vehicle["trust"] = store
    assert provision(vehicle, world, tmp_path).kind == "base"  # packs by the readable keys still go in


def test_tampered_manifest(vehicle, world, tmp_path):
    def more_epochs(d):
        d["version"] = 99
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack", manifest_edit=more_epochs),
            "bad_signature")


def test_tampered_payload_byte(vehicle, world, tmp_path):
    def flip(members):
        m, data = members[3]
        members[3] = (m, data[:100] + bytes([data[100] ^ 1]) + data[101:])
        return members
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack", edit_members=flip), "tampered")


def test_extra_member(vehicle, world, tmp_path):
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack",
                              extra=[(tarfile.TarInfo("payload/replay/evil.mcap"), b"x" * 10)]), "extra_member")


def test_missing_member(vehicle, world, tmp_path):
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack",
                              edit_members=lambda ms: ms[:-1]), "missing_member")


def test_path_traversal(vehicle, world, tmp_path):
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack",
                              extra=[(tarfile.TarInfo("payload/../../etc/cron.d/x"), b"x")]), "unsafe_path")


def test_absolute_path(vehicle, world, tmp_path):
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack",
                              extra=[(tarfile.TarInfo("/etc/passwd"), b"x")]), "unsafe_path")


def test_symlink(vehicle, world, tmp_path):
    link = tarfile.TarInfo("payload/replay/link.mcap")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/shadow"
    refused(vehicle, _rewrite(base_pack(world, tmp_path / "b"), tmp_path / "x.pack", extra=[(link, b"")]),
            "link_member")


def test_oversize_member(vehicle, world, tmp_path):
    refused(vehicle, base_pack(world, tmp_path / "x.pack"), "oversize", limits=Limits(max_member_bytes=10_000))


def test_decompression_bomb(vehicle, world, tmp_path):
    pack = base_pack(world, tmp_path / "x.pack")
    assert pack.stat().st_size < 2_000_000
    refused(vehicle, pack, "bomb", limits=Limits(max_unpacked_bytes=50_000))


def test_replayed_pack_same_version(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    refused(vehicle, base_pack(world, tmp_path / "again.pack", pack_id="base-again"), "replayed")


def test_rollback_older_version(vehicle, world, tmp_path):
    ingest(vehicle, base_pack(world, tmp_path / "b5.pack", version=5))
    refused(vehicle, class_pack(world, tmp_path / "old.pack", version=3), "rollback")


def test_rollback_is_still_refused_after_the_catalog_is_lost(vehicle, world, tmp_path):
    """The issuer's last version is mirrored beside the catalog (store/mirror.py), so a rebuilt catalog
    still refuses an old pack, and the pack's pins come back with it; the sequences it delivered are
    still the pack's (the files say 'sim'), so a trial does not take them for recent drives."""
    ingest(vehicle, base_pack(world, tmp_path / "b5.pack", version=5))
    store = vehicle["store"]
    had = sorted((p.sequence_id, p.reason, p.ref) for p in store.catalog.pins())
    sources = {r.id: r.source for r in store.catalog.sequences()}
    assert set(sources.values()) == {"pack"}
    store.close()
    lose_catalog(store.root)
    vehicle["store"] = store = Store(store.root, quota_bytes=10**10)
    assert reconcile(store).pins_restored == len(had) > 0
    assert sorted((p.sequence_id, p.reason, p.ref) for p in store.catalog.pins()) == had
    assert {r.id: r.source for r in store.catalog.sequences()} == sources
    refused(vehicle, class_pack(world, tmp_path / "old.pack", version=3), "rollback")
    assert expected_classes(store) == ("car",)  # still provisioned: a new class pack is taken, not 'not_provisioned'
    assert ingest(vehicle, class_pack(world, tmp_path / "new.pack", version=6)).classes == ("car", "scooter")


def test_expired(vehicle, world, tmp_path):
    refused(vehicle, base_pack(world, tmp_path / "x.pack", valid_days=1, created_ns=time.time_ns() - 2 * 86400 * 10**9),
            "expired")


def test_expiry_uses_the_latest_trusted_time_not_a_clock_set_back(vehicle, world, tmp_path):
    now = time.time_ns()
    ingest(vehicle, base_pack(world, tmp_path / "b.pack", created_ns=now))
    stale = class_pack(world, tmp_path / "c.pack", valid_days=1, created_ns=now - 10 * 86400 * 10**9)
    refused(vehicle, stale, "expired", now_ns=now - 20 * 86400 * 10**9)  # the vehicle's clock went back


def test_wrong_taxonomy(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    refused(vehicle, class_pack(world, tmp_path / "x.pack", classes=("car", "pedestrian")), "wrong_taxonomy")


def hostile_class_pack(world, out, code, **kw):
    """A class pack our builder refuses to sign (naming `code`), made anyway as a faulty builder would."""
    with pytest.raises(BadInput, match=rf"every vehicle would refuse it \({code}\)"):
        class_pack(world, out, **kw)
    assert not out.exists()
    return class_pack(world, out, check=False, **kw)


def test_unknown_class(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    bus = (NewClass("bus", "BUS"),)  # declares bus, but the sequences are annotated for scooter
    refused(vehicle, hostile_class_pack(world, tmp_path / "x.pack", "unknown_class", new=bus), "unknown_class")


def test_a_new_class_the_vehicle_has_or_without_an_av2_category(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    again = (NewClass("car", "REGULAR_VEHICLE"),)
    err = refused(vehicle, hostile_class_pack(world, tmp_path / "car.pack", "unknown_class", new=again),
                  "unknown_class")
    assert "'car' is already one of the vehicle's" in str(err)
    odd = (NewClass("scooter", "SCOOTER"),)
    err = refused(vehicle, hostile_class_pack(world, tmp_path / "odd.pack", "unknown_class", new=odd),
                  "unknown_class")
    assert "'SCOOTER', not an av2 category" in str(err)


def test_nan_box(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    src = SequenceReader(world["scooter"][0])
    bad = tmp_path / "nan" / "sim-nan.mcap"
    bad.parent.mkdir()
    meta = src.meta
    kfs = list(src.keyframes())
    with SequenceWriter(bad, meta, list(kfs[0].cameras.values())) as w:
        for kf in kfs:
            for c, data in kf.images.items():
                w.write_image(c, kf.timestamp_ns, data)
            w.write_pose(kf.timestamp_ns, kf.ego_pose)
            # the writer refuses NaN, so an attacker's file is crafted below the writer's checks
            nan_box = ('{"timestamp_ns":%d,"frame_id":"base_link","boxes":[{"track_id":1,"label":"scooter",'
                       '"center":[NaN,2.0,0.5],"size":[1.0,0.5,1.2],"yaw":0.0,"velocity":[0.0,0.0],'
                       '"visibility":1.0,"weight":1.0}]}') % kf.timestamp_ns
            w._add("/annotations", kf.timestamp_ns, nan_box.encode())
            w.write_keyframe(kf.timestamp_ns, kf.image_times_ns)
    err = refused(vehicle, hostile_class_pack(world, tmp_path / "x.pack", "bad_annotation",
                                              files=[PayloadFile(bad, "train")]), "bad_annotation")
    assert "sim-nan" in str(err) and "non-finite" in str(err)


def test_truncated_mcap_inside(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    cut = tmp_path / "cut" / world["scooter"][0].name
    cut.parent.mkdir()
    cut.write_bytes(world["scooter"][0].read_bytes()[:-500])
    refused(vehicle, hostile_class_pack(world, tmp_path / "x.pack", "unreadable_sequence",
                                        files=[PayloadFile(cut, "train")]), "unreadable_sequence")


def test_truncated_pack_file(vehicle, world, tmp_path):
    pack = base_pack(world, tmp_path / "x.pack")
    pack.write_bytes(pack.read_bytes()[: pack.stat().st_size // 2])
    refused(vehicle, pack, "truncated_pack")


def test_labels_pack_referencing_a_missing_sequence(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    lf = tmp_path / "labels.json"
    lf.write_text(json.dumps(to_json(LabelSet("x", "s", ("scooter",), {}, {}))))
    pack = tmp_path / "x.pack"
    build_pack(pack, kind="labels", pack_id="labels-x", version=2, key=world["key"], classes=("car",),
               new_classes=SCOOTER, files=[PayloadFile(lf, "labels", sequence_sha256="ab" * 32)])
    refused(vehicle, pack, "missing_sequence")


def test_class_pack_before_provisioning(vehicle, world, tmp_path):
    refused(vehicle, class_pack(world, tmp_path / "x.pack"), "not_provisioned")


def test_crash_in_the_middle_of_ingest_leaves_nothing_half_ingested(vehicle, world, tmp_path):
    provision(vehicle, world, tmp_path)
    pack = class_pack(world, tmp_path / "scooter.pack")
    store = vehicle["store"]
    before = snapshot(store)
    dst = push(pack, vehicle["inbox"])
    with durable.simulate(durable.Faults()) as probe:
        process(dst, store, vehicle["trust"], vehicle["quarantine"])
    total = probe.ops
    # undo that ingest the hard way (a fresh vehicle each time), then cut power at every point of it
    for cut in range(1, total + 1, max(1, total // 25)):
        v = Store(tmp_path / f"s{cut}", quota_bytes=10**10)
        inbox = tmp_path / f"inbox{cut}"
        process(push(base_pack(world, tmp_path / f"b{cut}.pack"), inbox), v, vehicle["trust"], Quarantine(tmp_path / "q"))
        clean = snapshot(v)
        dst = push(pack, inbox)
        faults = durable.Faults(cut_at_op=cut)
        with pytest.raises(durable.PowerCut), durable.simulate(faults):
            process(dst, v, vehicle["trust"], Quarantine(tmp_path / "q"))
            raise durable.PowerCut("after the end")
        faults.cut()
        v.close()
        v = Store(tmp_path / f"s{cut}", quota_bytes=10**10)
        reconcile(v)
        recover_interrupted(v)
        state = snapshot(v)
        queued = [p for p, s in state[2] if s == "queued"]
        if "scooter-v2" in queued:  # it got through: complete
            assert len([r for r in state[0]]) == 5
        else:  # rolled back: exactly as before, and the pack is still in the inbox to try again
            assert state == clean, cut
            assert (inbox / pack.name).exists()
            process(inbox / pack.name, v, vehicle["trust"], Quarantine(tmp_path / "q"))
            assert expected_classes(v) == ("car", "scooter")
        v.close()
    assert snapshot(store) != before


def test_manifest_schema_matches_the_code():
    import dataclasses
    from pathlib import Path

    from edge_omen.packs.manifest import FileEntry, Manifest
    schema = json.loads((Path(__file__).parents[2] / "storage" / "pack-manifest.schema.json").read_text())
    assert set(schema["properties"]) == {f.name for f in dataclasses.fields(Manifest)}
    assert set(schema["properties"]["files"]["items"]["properties"]) == {f.name for f in dataclasses.fields(FileEntry)}


def test_a_sequence_id_held_with_other_content_is_a_conflict(vehicle, world, tmp_path):
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    provision(vehicle, world, tmp_path)
    held = SequenceReader(world["base"][0]).meta.sequence_id  # the base pack's replay sequence, on the vehicle
    seed = int(held.split("-")[1])
    # the same world, labelled for another class: the same sequence id, other content
    twin = next(iter(generate_dataset(DatasetSpec(tmp_path / "twin", 1, seed, preset("tiny"), classes=("scooter",),
                                                  keyframes=4))))
    assert SequenceReader(twin.path).meta.sequence_id == held
    refused(vehicle, class_pack(world, tmp_path / "x.pack", files=[PayloadFile(Path(twin.path), "train")]), "conflict")


def test_a_signing_key_that_is_no_key_is_named_without_the_library_s_faq_link(tmp_path):
    bad = tmp_path / "rand.key"
    bad.write_bytes(bytes(range(256)) * 4)
    bad.chmod(0o600)
    with pytest.raises(BadInput) as e:
        load_private(bad)
    assert str(e.value) == (f"{bad} is not an unencrypted PEM private key: Unable to load PEM file "
                            "(use the .key that `edge-omen keygen` wrote)")


# --- found by probing: each refused with its code, never a crash ------------------------------------

SHIPPED_SEGMENTER = Path(__file__).parents[2] / "edge_omen" / "segment" / "models" / "sim_segmenter.onnx"


def _pack_cli(capsys, *argv):
    from edge_omen.cli import main

    try:
        code = main(["pack", *argv])
    except SystemExit as e:  # argparse: a usage error
        code = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_a_version_beyond_64_bits_is_refused_at_build_verify_and_ingest(vehicle, world, tmp_path, capsys):
    """The catalog keeps versions as SQLite INTEGERs: 10**26 used to verify OK and crash ingest (OverflowError)."""
    from edge_omen.packs.manifest import INT_MAX

    with pytest.raises(BadInput, match=r"\(malformed_manifest\): version must be an integer in "
                                       r"1\.\.9223372036854775807, got 9223372036854775808"):
        base_pack(world, tmp_path / "b.pack", version=INT_MAX + 1)
    assert not (tmp_path / "b.pack").exists()

    def huge(d):
        d["version"] = 10**26
    pack = _rewrite(base_pack(world, tmp_path / "b.pack"), tmp_path / "x.pack", manifest_edit=huge,
                    sign_with=world["key"])
    code, err = _pack_cli(capsys, "verify", str(pack), "--trust", str(world["trust"]))
    assert code == 77 and "pack rejected (malformed_manifest): version must be an integer in 1..9223372036854775807, " \
                          "got 100000000000000000000000000" in err
    err = refused(vehicle, pack, "malformed_manifest")
    assert "version must be an integer in 1..9223372036854775807" in str(err)
    assert ingest(vehicle, base_pack(world, tmp_path / "max.pack", version=INT_MAX)).version == INT_MAX

    code, err = _pack_cli(capsys, "build", "--kind", "class", "--key", str(world["key"]), "--out",
                          str(tmp_path / "c.pack"), "--id", "c", "--version", "99999999999999999999999999",
                          "--classes", "car", "--new-class", "scooter", "--train", str(world["scooter"][0]))
    assert code == 2 and "argument --version: must be at most 9223372036854775807, not 999999" in err
    assert not (tmp_path / "c.pack").exists()
    schema = json.loads((Path(__file__).parents[2] / "storage" / "pack-manifest.schema.json").read_text())
    assert {k: schema["properties"][k].get("maximum") for k in ("version", "created_ns", "expires_ns")} == \
        dict.fromkeys(("version", "created_ns", "expires_ns"), INT_MAX)


def test_a_segmenter_must_be_a_yolo_seg_onnx_export(vehicle, world, tmp_path, capsys):
    """Random bytes as the segmenter used to build, verify and ingest; the step would have failed on it later."""
    provision(vehicle, world, tmp_path)
    scooter = [PayloadFile(world["scooter"][0], "train"), PayloadFile(world["scooter"][2], "validation")]
    noise = tmp_path / "random.onnx"
    noise.write_bytes(bytes(range(256)) * 16)
    err = refused(vehicle, hostile_class_pack(world, tmp_path / "x.pack", "bad_segmenter",
                                              files=[*scooter, PayloadFile(noise, "segmenter")]), "bad_segmenter")
    assert "payload/segmenter/random.onnx is not a valid ONNX model" in str(err)
    code, err = _pack_cli(capsys, "verify", str(vehicle["quarantine"].folder / "x.pack"), "--trust",
                          str(world["trust"]))
    assert code == 77 and "(bad_segmenter): payload/segmenter/random.onnx is not a valid ONNX model" in err
    bare = tmp_path / "bare" / "bare.onnx"  # well-formed ONNX (ir_version 8, an empty graph), no YOLO metadata
    bare.parent.mkdir()
    bare.write_bytes(bytes([0x08, 8, 0x3A, 0]))
    err = refused(vehicle, hostile_class_pack(world, tmp_path / "y.pack", "bad_segmenter",
                                              files=[*scooter, PayloadFile(bare, "segmenter")]), "bad_segmenter")
    assert "payload/segmenter/bare.onnx has no 'names' metadata: not an Ultralytics YOLO export" in str(err)
    good = [*scooter, PayloadFile(SHIPPED_SEGMENTER, "segmenter")]
    acc = ingest(vehicle, class_pack(world, tmp_path / "ok.pack", files=good))
    assert (vehicle["store"].root / "packs" / acc.pack_id / SHIPPED_SEGMENTER.name).read_bytes() == \
        SHIPPED_SEGMENTER.read_bytes()


@pytest.mark.parametrize("item, message", [
    ("noequals", "'noequals' is not SEQ_SHA256=FILE"),
    ("ab" * 32 + "=", f"'{'ab' * 32}=' is not SEQ_SHA256=FILE"),
    ("nothex=labels.json", "'nothex=labels.json': 'nothex' is not a SHA-256 (64 hex digits) in SEQ_SHA256=FILE"),
])
def test_labels_that_are_not_sha_equals_file_are_a_usage_error(world, tmp_path, capsys, item, message):
    """`--labels noequals` used to say that `.` is a directory, not a labels file."""
    code, err = _pack_cli(capsys, "build", "--kind", "labels", "--key", str(world["key"]), "--out",
                          str(tmp_path / "l.pack"), "--id", "l", "--version", "2", "--classes", "car",
                          "--new-class", "scooter", "--labels", item)
    assert code == 2 and f"argument --labels: {message}" in err and "directory" not in err


def test_random_bytes_are_not_a_pack_and_a_pack_cut_short_is_called_cut_off(vehicle, world, tmp_path):
    import random

    noise = random.Random(0).randbytes(5000)
    assert noise[:4] != b"\x28\xb5\x2f\xfd"
    (tmp_path / "noise.pack").write_bytes(noise)
    err = refused(vehicle, tmp_path / "noise.pack", "not_a_pack")
    assert "is neither a tar nor a zstd-compressed tar" in str(err)
    (tmp_path / "znoise.pack").write_bytes(zstandard.ZstdCompressor().compress(noise))
    err = refused(vehicle, tmp_path / "znoise.pack", "not_a_pack")
    assert "is zstd-compressed, but not a tar inside" in str(err)

    lf = tmp_path / "labels.json"
    lf.write_text(json.dumps(to_json(LabelSet("x", "s", ("scooter",), {}, {}))))
    small = tmp_path / "small.pack"
    build_pack(small, kind="labels", pack_id="labels-x", version=2, key=world["key"], classes=("car",),
               new_classes=SCOOTER, files=[PayloadFile(lf, "labels", sequence_sha256="ab" * 32)])
    assert small.stat().st_size < 128 * 1024  # one zstd block: cut, it unpacks to nothing at all
    small.write_bytes(small.read_bytes()[:-1])
    err = refused(vehicle, small, "truncated_pack")
    assert "is cut off: its zstd stream ends inside its first block" in str(err) and "first record" not in str(err)
    big = base_pack(world, tmp_path / "big.pack")
    big.write_bytes(big.read_bytes()[:-1])
    err = refused(vehicle, big, "truncated_pack")
    assert "is cut off: it ends after" in str(err) and "inside a member (unexpected end of data)" in str(err)
    (tmp_path / "empty.pack").write_bytes(b"")
    assert "pack file (0 bytes) is empty" in str(refused(vehicle, tmp_path / "empty.pack", "truncated_pack"))
