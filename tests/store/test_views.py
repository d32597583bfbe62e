from edge_omen.sequence.records import Box3D
from edge_omen.store.labels import Label, LabelSet
from edge_omen.store.views import label_source, select
from edge_omen.train.data import build_index

from store_helpers import record


def test_views_filter_and_attach_label_sets(store):
    for i in range(4):
        record(store, f"s{i}", i, keyframes=3, annotated=("car",) if i % 2 else ("pedestrian",))
    store.pin("s1", "replay", "buffer-1")
    store.pin("s2", "replay", "buffer-2")
    t = store.get("s3").start_ns
    store.write_label_set(LabelSet("s3", "pseudo", ("pedestrian",), {"kind": "pseudo"},
                                   {t: (Label(Box3D(99, "pedestrian", (6.0, 0.0, 0.9), (0.6, 0.6, 1.8), 0.0,
                                                   weight=0.0)),)}))
    assert [i.sequence.id for i in select(store, annotated="car")] == ["s1", "s3"]
    assert [i.sequence.id for i in select(store, pinned="replay", pin_ref="buffer-1")] == ["s1"]
    assert [i.sequence.id for i in select(store, since_ns=store.get("s2").start_ns)] == ["s2", "s3"]
    view = select(store, annotated="car", label_set="pseudo")
    assert [(i.sequence.id, i.label_set and i.label_set.version) for i in view] == [("s1", None), ("s3", 1)]
    assert [i.sequence.id for i in select(store, label_set="pseudo", require_label_set=True)] == ["s3"]


def test_the_models_dataset_merges_the_label_set(store):
    record(store, "s0", 0, keyframes=3, annotated=("car",))
    t = store.get("s0").start_ns
    ped = Box3D(99, "pedestrian", (6.0, 0.0, 0.9), (0.6, 0.6, 1.8), 0.0, weight=0.0)
    store.write_label_set(LabelSet("s0", "pseudo", ("pedestrian",), {"kind": "pseudo"}, {t: (Label(ped),)}))
    view = select(store, label_set="pseudo")
    index = build_index(view[0].path, ["car", "pedestrian"], label_source(store, view))
    first = sorted((lab.box.label, lab.box.track_id, lab.box.weight) for lab in index.labels[0])
    assert first == [("car", 1, 1.0), ("car", 2, 1.0), ("pedestrian", 99, 0.0)]  # annotations + the label set
    assert all(lab.box.label == "car" for lab in index.labels[1])  # the set labels only the first keyframe
