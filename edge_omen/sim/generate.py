"""Writing simulated sequences: world → renderer → SequenceWriter, deterministic from (seed, index).

Sequence i of a dataset depends only on (seed, i, SIM_VERSION), never on how many sequences are made or
how many processes make them, and nothing reads a clock: the start time is derived from the seed.
Per keyframe the file gets, in order: CAN frames and ego poses since the last keyframe (poses at
every 20 Hz tick), one JPEG per camera, then annotations (`--classes` only), every object's ground
truth and the instance masks, then the keyframe marker.
"""

from __future__ import annotations

import itertools
import json
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .. import durable
from ..errors import OutputError, UsageError
from ..sequence.records import Box3D, Pose, SequenceMeta
from ..sequence.writer import SequenceWriter
from . import SIM_VERSION
from .classes import CLASS_NAMES
from .ego import CENTRE_AHEAD_M, EgoState
from .fingerprint import world_fingerprint
from .render import Frame, Renderer
from .rig import Preset
from .roads import lane_map
from .scene import SceneOptions, sample_world
from .vehicle_can import VehicleCan
from .world import WorldState

TICK_NS = 50_000_000  # world step: 20 Hz
GT_RANGE_M = 80.0  # objects within this distance of the ego get boxes (and mask ids)
START_EPOCH_NS = 1_735_689_600 * 10**9  # 2025-01-01T00:00:00Z
SEED_DOMAIN = 0x0E0E  # separates these seeds from any other use of the same numbers
MANIFEST = "dataset.json"


@dataclass(frozen=True)
class SequenceSummary:
    path: str
    sequence_id: str
    index: int
    keyframes: int
    bytes: int
    layout: str
    time_of_day: str
    weather: str
    ego_plan: str
    objects: int  # distinct tracks with ground truth
    annotated_boxes: int


@dataclass(frozen=True)
class DatasetSpec:
    out: Path
    sequences: int
    seed: int
    preset: Preset
    classes: tuple[str, ...] = CLASS_NAMES  # annotated
    only: tuple[str, ...] = CLASS_NAMES  # present at all
    keyframes: int | None = None  # None: the preset's
    options: SceneOptions = field(default_factory=SceneOptions)
    jpeg_quality: int | None = None


def sequence_id(seed: int, index: int) -> str:
    return f"sim-{seed}-{index:05d}"


def start_ns(seed: int, index: int) -> int:
    """A start time from the seed: whole seconds within a year after 2025-01-01, 20 s apart per index."""
    return START_EPOCH_NS + ((seed * 7919 + index * 20) % (365 * 86400)) * 10**9


def rngs(seed: int, index: int, n: int = 3) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence([SEED_DOMAIN, seed, index]).spawn(n)]


def validate(spec: DatasetSpec) -> None:
    if spec.sequences < 1:
        raise UsageError(f"--sequences must be at least 1, got {spec.sequences}")
    if spec.seed < 0:
        raise UsageError(f"--seed must be a non-negative integer, got {spec.seed}")
    if spec.keyframes is not None and spec.keyframes < 1:
        raise UsageError(f"--keyframes must be at least 1, got {spec.keyframes}")
    missing = set(spec.classes) - set(spec.only)
    if missing:
        raise UsageError(f"--classes names {', '.join(sorted(missing))}, which --only leaves out of the world",
                         "annotated classes must be among the classes that appear")


def generate_sequence(path: str | os.PathLike[str], spec: DatasetSpec, index: int) -> SequenceSummary:
    """Write sequence `index` of the dataset `spec` to `path`."""
    preset = spec.preset
    keyframes = spec.keyframes or preset.keyframes
    world_rng, render_rng, can_rng = rngs(spec.seed, index)
    kf_ns = int(round(1e9 / preset.keyframe_hz))
    ticks_per_kf = kf_ns // TICK_NS
    if ticks_per_kf * TICK_NS != kf_ns:
        raise UsageError(f"keyframe rate {preset.keyframe_hz} Hz is not a whole number of {TICK_NS / 1e6:g} ms ticks")
    duration = keyframes / preset.keyframe_hz
    options = replace(spec.options, only=spec.only, duration_s=duration)
    world = sample_world(world_rng, options)
    cams = preset.calibrations()
    renderer = Renderer(world.scene, cams, render_rng)
    can = VehicleCan(can_rng)
    tick_s = TICK_NS / 1e9
    while world.t < options.warmup_s - 1e-9:
        world.step(tick_s)
    t0 = start_ns(spec.seed, index)
    quality = spec.jpeg_quality or preset.jpeg_quality
    look = world.scene.look
    ego_plan = world.ego.plan.kind
    meta = SequenceMeta(
        sequence_id=sequence_id(spec.seed, index), source="sim", cameras=tuple(c.name for c in cams),
        keyframe_hz=preset.keyframe_hz, annotated_classes=spec.classes, sim_version=SIM_VERSION,
        pose_source="sim", start_ns=t0,
        extra={"seed": str(spec.seed), "index": str(index), "preset": preset.name,
               "layout": world.scene.roadmap.layout, "time_of_day": look.time_of_day, "weather": look.weather,
               "ego_plan": ego_plan, "only": ",".join(spec.only)},
    )
    tracks: set[int] = set()
    annotated = 0
    with SequenceWriter(path, meta, cams, keep_torn=False) as w:
        now_ns = t0
        prev = world.ego.snapshot(world.t)
        w.write_pose(now_ns, _pose(prev))
        w.write_map(now_ns, lane_map(world.scene.roadmap))
        for k in range(keyframes):
            if k:
                for _ in range(ticks_per_kf):
                    world.step(tick_s)
                    cur = world.ego.snapshot(world.t)
                    for frame in can.frames(now_ns, now_ns + TICK_NS, prev, cur):
                        w.write_can(frame)
                    now_ns += TICK_NS
                    w.write_pose(now_ns, _pose(cur))
                    prev = cur
            state = world.state()
            gt_ids = _in_range(state)
            frame = renderer.render(state, mask_ids=gt_ids)
            times = {}
            for cam in cams:
                ok, jpg = cv2.imencode(".jpg", frame.images[cam.name], [cv2.IMWRITE_JPEG_QUALITY, quality])
                if not ok:
                    raise OutputError(f"could not encode the {cam.name} image as JPEG")
                w.write_image(cam.name, now_ns, jpg.tobytes())
                times[cam.name] = now_ns
            gt = ground_truth(state, frame, gt_ids)
            labelled = [b for b in gt if b.label in spec.classes]
            tracks.update(b.track_id for b in gt)
            annotated += len(labelled)
            w.write_keyframe(now_ns, times, boxes=labelled, gt_boxes=gt, gt_masks=frame.masks)
    size = Path(path).stat().st_size
    return SequenceSummary(str(path), meta.sequence_id, index, keyframes, size, world.scene.roadmap.layout,
                           look.time_of_day, look.weather, ego_plan, len(tracks), annotated)


def _pose(s: EgoState) -> Pose:
    return Pose.from_xy_yaw(s.x, s.y, s.yaw)


def _in_range(state: WorldState) -> set[int]:
    ego = state.ego
    cx, cy = ego.x + CENTRE_AHEAD_M * math.cos(ego.yaw), ego.y + CENTRE_AHEAD_M * math.sin(ego.yaw)
    return {o.track_id for o in state.objects if math.hypot(o.x - cx, o.y - cy) < GT_RANGE_M}


def ground_truth(state: WorldState, frame: Frame, ids: set[int]) -> list[Box3D]:
    """Boxes of the objects in `ids`, in the ego frame (base_link) of the state."""
    ego = state.ego
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    out = []
    for o in state.objects:
        if o.track_id not in ids:
            continue
        dx, dy = o.x - ego.x, o.y - ego.y
        yaw = (o.yaw - ego.yaw + math.pi) % (2 * math.pi) - math.pi
        out.append(Box3D(
            track_id=o.track_id, label=o.label,
            center=(c * dx + s * dy, -s * dx + c * dy, o.size[2] / 2),
            size=o.size, yaw=yaw, velocity=(c * o.vx + s * o.vy, -s * o.vx + c * o.vy),
            visibility=round(frame.visibility.get(o.track_id, 0.0), 4),
        ))
    return out


# --- datasets -------------------------------------------------------------------------------------


def _target(spec: DatasetSpec, index: int) -> Path:
    return spec.out / f"{sequence_id(spec.seed, index)}.mcap"


def _one(args: tuple[DatasetSpec, int]) -> SequenceSummary:
    spec, index = args
    cv2.setNumThreads(1)
    return generate_sequence(_target(spec, index), spec, index)


@dataclass(frozen=True)
class DatasetPlan:
    """What generating `spec` into its folder will do, decided before anything is written."""

    spec: DatasetSpec
    kept: list[SequenceSummary]  # intact sequences of this very dataset already there (an earlier, cut-off run)
    todo: list[int]  # indices still to write
    stale: list[Path]  # another dataset's files, deleted first (--overwrite)
    manifest_current: bool = False  # the folder's manifest already says exactly this, finished: left alone


def generate_dataset(spec: DatasetSpec, jobs: int = 1, overwrite: bool = False) -> Iterator[SequenceSummary]:
    """Every sequence of `spec`: those an interrupted run of the same dataset left intact, then the rest
    as each is written. Bad arguments and unusable output directories raise here, before any write."""
    plan = plan_dataset(spec, jobs, overwrite)
    return itertools.chain(plan.kept, write_dataset(plan, jobs))


def plan_dataset(spec: DatasetSpec, jobs: int = 1, overwrite: bool = False) -> DatasetPlan:
    """Check everything and decide what to write. Without `overwrite`, a folder whose manifest describes
    this same dataset (today's world, same seed, preset, classes, keyframes, options) keeps the sequences
    it lists intact, so running the same command again after an interruption continues it; any other
    existing file is refused. With `overwrite`, everything is written again."""
    validate(spec)
    if jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {jobs}")
    if spec.out.exists() and not spec.out.is_dir():
        raise OutputError(f"{spec.out} exists and is not a directory", "pass a directory to --out")
    try:
        spec.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise durable.os_error(e, spec.out) from e
    world_fingerprint()  # the manifest needs it: fail on an unwritable temporary directory now, not at the end
    doc = _read_manifest(spec.out)
    same = not overwrite and doc is not None and _key(doc) == dataset_key(spec)
    kept = _intact(spec, doc) if same and doc is not None else []
    done = {s.index for s in kept}
    if not same:  # an earlier run of this dataset may leave torn files of its own behind; nothing else may
        existing = [p for p in (_target(spec, i) for i in range(spec.sequences)) if p.exists()]
        if existing and not overwrite:
            raise OutputError(f"{existing[0]} already exists ({len(existing)} of the {spec.sequences} files do) "
                              f"and {spec.out / MANIFEST} does not describe this dataset",
                              "use another --out or pass --overwrite")
    stale = _left_out(spec, doc)
    if stale and not overwrite:
        raise OutputError(f"{spec.out} holds another dataset: {len(stale)} sequence files its {MANIFEST} lists "
                          f"({stale[0].name}, ...) are not part of this one and would be trained on with it",
                          "use another --out (train and eval take several folders), or pass --overwrite to "
                          "replace that dataset (its files are deleted)")
    todo = [i for i in range(spec.sequences) if i not in done]
    return DatasetPlan(spec, kept, todo, stale, manifest_current=same and not todo and not stale and _finished(doc))


def own_dataset(spec: DatasetSpec, jobs: int = 1) -> DatasetPlan:
    """The plan for a folder the caller owns (experiments, benches): this dataset, finished or cut off,
    is reused or continued; anything else there is replaced."""
    try:
        return plan_dataset(spec, jobs)
    except OutputError:
        return plan_dataset(spec, jobs, overwrite=True)


def dataset_key(spec: DatasetSpec) -> dict[str, Any]:
    """What makes two runs the same dataset: with equal keys, sequence i is the same file."""
    return json.loads(json.dumps({
        "sim_version": SIM_VERSION, "world_fingerprint": world_fingerprint(), "seed": spec.seed,
        "preset": spec.preset.name, "keyframes": spec.keyframes or spec.preset.keyframes,
        "classes": list(spec.classes), "only": list(spec.only), "options": asdict(spec.options),
        "jpeg_quality": spec.jpeg_quality}))


def _key(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: doc.get(k) for k in ("sim_version", "world_fingerprint", "seed", "preset", "keyframes", "classes",
                                    "only", "options", "jpeg_quality")}


def _finished(doc: dict[str, Any] | None) -> bool:
    """Whether a manifest was written at the end of its run (one from before "complete" existed was)."""
    return doc is not None and doc.get("complete", True) is True


def _read_manifest(out: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _intact(spec: DatasetSpec, doc: dict[str, Any]) -> list[SequenceSummary]:
    """The manifest's sequences of `spec` whose files are still there at the size written."""
    out: dict[int, SequenceSummary] = {}
    try:
        for entry in doc["sequences"]:
            s = SequenceSummary(**{**entry, "path": str(spec.out / Path(str(entry["path"])).name)})
            path = Path(s.path)
            if s.index < spec.sequences and path == _target(spec, s.index) and path.is_file() \
                    and path.stat().st_size == s.bytes:
                out.setdefault(s.index, s)
    except (KeyError, TypeError):
        return []  # a manifest this build did not write: nothing in it is trusted
    return [out[i] for i in sorted(out)]


def _left_out(spec: DatasetSpec, doc: dict[str, Any] | None) -> list[Path]:
    """Sequence files the folder's manifest lists that `spec` does not write.

    A folder holds one dataset: every reader globs it, so another seed's files left beside this one would
    be trained and scored on as part of it while the manifest no longer describes them."""
    try:
        listed = {spec.out / Path(str(s["path"])).name for s in doc["sequences"]} if doc else set()
    except (KeyError, TypeError):
        return []  # a manifest nothing can be learnt from: it is simply replaced
    ours = {_target(spec, i) for i in range(spec.sequences)}
    return sorted(p for p in listed - ours if p.suffix == ".mcap" and p.exists())


def write_dataset(plan: DatasetPlan, jobs: int = 1) -> Iterator[SequenceSummary]:
    """Write the plan's sequences, yielding each as it is done. The manifest is rewritten after every
    sequence ("complete": false until the last), so a cut-off run leaves a manifest that names exactly
    the finished files, and the same command continues from them."""
    spec = plan.spec
    for path in plan.stale:  # first: after a crash the old manifest still names them, so a rerun finishes the job
        path.unlink(missing_ok=True)
    done = list(plan.kept)
    if not plan.manifest_current:
        durable.atomic_write_json(spec.out / MANIFEST, manifest(spec, done, complete=not plan.todo))
    work = [(spec, i) for i in plan.todo]
    if jobs == 1 or len(work) <= 1:
        results: Iterator[SequenceSummary] = map(_one, work)
        pool = None
    else:
        # forkserver, not fork: a child forked from a parent whose OpenCV thread pool has run (the world
        # fingerprint renders; so may the caller) waits forever on that pool's locks.
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("forkserver"))
        results = pool.map(_one, work)
    try:
        for summary in results:
            done.append(summary)
            durable.atomic_write_json(spec.out / MANIFEST, manifest(spec, done, complete=len(done) == spec.sequences))
            yield summary
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)


def manifest(spec: DatasetSpec, done: list[SequenceSummary], complete: bool = True) -> dict[str, object]:
    return dataset_key(spec) | {
        "complete": complete,
        "sequences": [asdict(s) | {"path": Path(s.path).name} for s in sorted(done, key=lambda s: s.index)],
    }


def unfinished(folder: Path) -> str | None:
    """Why `folder` holds only part of a generated dataset (its manifest says the run was cut off), or None."""
    doc = _read_manifest(folder)
    if doc is None or _finished(doc):
        return None
    listed = doc.get("sequences")
    return (f"{folder} holds {len(listed) if isinstance(listed, list) else 'some'} finished sequences of a sim "
            f"generate run that was cut off (seed {doc.get('seed')}): run the same command again to finish it")


def current_manifest(out: Path) -> dict[str, Any] | None:
    """`out`'s manifest when today's world wrote it (same SIM_VERSION and world fingerprint) and the run
    finished, else None: data from an older world, a cut-off run or an unreadable manifest is not
    trained or scored on as if it were today's whole dataset."""
    doc = _read_manifest(out)
    if doc is None or not _finished(doc):
        return None
    if doc.get("sim_version") != SIM_VERSION or doc.get("world_fingerprint") != world_fingerprint():
        return None
    return doc
