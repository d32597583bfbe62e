"""One incremental step end to end: pseudo-label -> filter -> stage 1 -> stage 2 -> replay selection.

`run_step(spec)` is what the daemon and `edge-omen step` call. Everything it makes lives in
`spec.workdir`, written atomically, so calling it again with the same spec continues where it stopped:

    step.json               the spec's fingerprint, phases done, seconds per phase (summed over runs)
    proposals/<id>.npz      per new sequence: the old model's proposals (pseudo_label)
    labels/<id>.json        per new sequence: its label set, in the store's format (filter)
    stage1.resume.pt        during stage 1: weights, optimiser, position (trainer.py); stage1.pt after it
    stage2.resume.pt        during stage 2; model.pt after it (the new model)
    buffer.json             the new replay buffer (replay_selection)

Done phases are never redone; the offline passes resume per sequence, training at its last resume
file (written every `checkpoint_every` optimiser steps and on stop), exactly.

Replay selection runs last (**ours**, for the vehicle): it needs the new model, which knows the new
classes, to match their labels; the candidates are the previous buffer and this step's sequences.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from .. import __version__, durable
from ..config import SegmentConfig
from ..errors import BadInput, InputMissing, Interrupted, ResourceLimit, UsageError
from ..model.anchors import kmeans_motion_anchors
from ..model.checkpoint import CheckpointMeta, load_checkpoint, read_meta, save_checkpoint
from ..model.sparse_drive import SparseDrive
from ..sequence.find import find_sequences
from ..sequence.reader import SequenceReader
from ..sequence.records import SequenceMeta
from ..store.labels import LabelSet, read_label_set, to_json
from ..store.store import file_sha256
from ..train.data import DEFAULT_MIN_VISIBILITY, ClipDataset, ExtraLabels, LabelSource, build_index
from ..train.device_memory import cap_device_memory, device_peak_mb
from ..train.loop import TrainConfig, build_model, cache_bytes_for, fit_memory_budget
from ..train.memory import MemoryGuard, peak_rss_mb, release_free_memory, reset_peak_rss
from ..train.sampler import ClipSampler
from ..train.threads import phase_threads
from . import proposals as props
from .buffer import BufferEntry, entry_from_json
from .calibration import calibrate, thresholds
from .labelsets import add_stats, pseudo_label_set
from .masks import MaskSource, find_masks, segmenter_masks
from .methods import Method, resolve
from .mixing import REPLAY_FRACTION, ReplayMixSampler
from .queries import sequence_queries
from .replay import Choice, select
from .trainer import StageConfig, Teacher, train_stage
from .voting import filter_sequence

log = logging.getLogger("edge_omen.step")

MIN_BUDGET_MB = 512  # torch, the model and one micro-batch clip of the default model (peak RSS measured ~0.4-1 GB)
PHASES = ("pseudo_label", "filter", "stage1", "stage2", "replay_selection")
STATE_FILE = "step.json"
Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class StepSpec:
    model: Path  # previous checkpoint (classes C^0..C^{i-1})
    new: list[Path]  # sequences of this step, annotated for the new classes only
    new_classes: tuple[str, ...]
    replay: list[Path]  # the current replay buffer's sequences
    replay_labels: LabelSource | None  # their labels (what they had in their own step); None = annotations
    workdir: Path  # checkpoints and intermediate files; rerunning with the same workdir resumes
    method: str = "omen"  # omen | forgetting | lwf | pl | pl-future | cldetr | joint
    segmenter: Path | None = None  # YOLO-seg ONNX; None: `segment.model` (the shipped one) unless masks
    masks: dict[str, Path] | None = None  # precomputed masks (masks.py layout), by sequence SHA-256 or id
    theta: float = 0.3
    calibrate_theta: bool = False  # θ per old class from the old model on the buffer (calibration.py; ours)
    replay_size: int = 30
    epochs_stage1: int | None = None  # None: TrainConfig's (10)
    epochs_stage2: int | None = None  # None: TrainConfig's (2)
    lr_scale: float = 0.5  # learning rates against the base step's
    memory_budget_mb: int | None = None
    seed: int = 0
    # --- ablation toggles and the shape of training (ours) -------------------------------------
    filter: bool | None = None  # None: the method's own setting
    replay_strategy: str | None = None  # None: the method's own (variance for OMEN)
    replay_fraction: float = REPLAY_FRACTION
    batch_size: int = 2
    clip_length: int = 8
    checkpoint_every: int = 200  # optimiser steps between resume files
    denoising_groups: int = 3  # stage 1 query denoising from ground truth only; 0: off
    segment: SegmentConfig = field(default_factory=SegmentConfig)  # runtime, thresholds, threads
    new_labels: LabelSource | None = None  # new-class labels delivered beside the new sequences (a labels pack)
    adaptive_threads: bool = False  # training follows the cores other processes leave free (train/threads.py)
    # where every phase runs the models (train/device.py resolves it); not in the fingerprint: a step
    # stopped on one device resumes on another (resume files hold CPU tensors), close but not bit-equal
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    device_memory_mb: int = 0  # on a GPU: torch allocates at most this much there (train/device_memory.py); 0: all
    device_memory_setting: str = "--device-memory-mb"  # what sets it, for the messages (the daemon: its config key)


@dataclass
class StepResult:
    checkpoint: Path  # the new model (classes old + new)
    label_sets: list[LabelSet]  # one per new sequence: pseudo-labels of the old classes (+ provenance)
    buffer: list[BufferEntry]  # the new replay buffer (empty for methods without replay)
    filter_stats: dict[str, dict[str, int]]  # per class: proposals, accepted, zero_weighted, skipped, unfiltered
    phase_seconds: dict[str, float]  # pseudo_label, filter, replay_selection, stage1, stage2 (Table XII)
    classes: list[str] = field(default_factory=list)
    method: str = ""
    peak_rss_mb: float = 0.0  # since run_step began (VmHWM restarted there)
    theta: dict[str, float] = field(default_factory=dict)  # the proposal threshold each old class had
    memory: dict[str, Any] = field(default_factory=dict)  # per stage, a memory budget's plan (MemoryPlan.to_json)
    device_peak_mb: float | None = None  # on a GPU: the most torch held allocated there (this process, so far)


# --- the work directory's state -----------------------------------------------------------------

class _State:
    """step.json: which phases are done and how long each took (summed over interrupted runs)."""

    def __init__(self, work: Path, fingerprint: dict[str, Any]) -> None:
        self.path = work / STATE_FILE
        self.doc: dict[str, Any] = {"fingerprint": fingerprint, "done": [], "seconds": dict.fromkeys(PHASES, 0.0),
                                    "info": {}}
        if self.path.exists():
            try:
                old = json.loads(self.path.read_text())
            except ValueError as e:
                raise BadInput(f"{self.path} is not valid JSON: {e}", "remove the work directory to start over") from None
            if old.get("fingerprint") != fingerprint:
                changed = sorted(k for k in fingerprint if old.get("fingerprint", {}).get(k) != fingerprint[k])
                raise BadInput(f"{work} holds another step (differs in {', '.join(changed) or 'its format'})",
                               "use a new work directory, or the original settings to resume")
            self.doc = old

    def done(self, phase: str) -> bool:
        return phase in self.doc["done"]

    def finish(self, phase: str, **info: Any) -> None:
        self.doc["done"].append(phase)
        self.doc["info"][phase] = info
        self.save()

    @contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        t0 = time.monotonic()
        try:
            yield
        finally:
            self.doc["seconds"][phase] = round(self.doc["seconds"][phase] + time.monotonic() - t0, 3)
            self.save()

    def save(self) -> None:
        durable.atomic_write_json(self.path, self.doc)


def _fingerprint(spec: StepSpec, method: Method, model_sha: str) -> dict[str, Any]:
    """What the step's results depend on (not: the work directory, memory budget, resume interval)."""
    return {"model_sha256": model_sha, "new": [str(p) for p in spec.new], "new_classes": list(spec.new_classes),
            "replay": [str(p) for p in spec.replay], "method": method.name, "pseudo_labels": method.pseudo_labels,
            "filter": method.filter, "replay_strategy": method.replay,
            "segmenter": str(spec.segmenter) if spec.segmenter else None,
            "segment": [spec.segment.runtime, spec.segment.score_threshold, spec.segment.nms_iou],
            "masks": sorted(str(v) for v in (spec.masks or {}).values()), "theta": spec.theta,
            "replay_size": spec.replay_size, "epochs": [spec.epochs_stage1, spec.epochs_stage2],
            "lr_scale": spec.lr_scale, "seed": spec.seed, "replay_fraction": spec.replay_fraction,
            "batch_size": spec.batch_size, "clip_length": spec.clip_length, "denoising_groups": spec.denoising_groups,
            **({"calibrate_theta": True} if spec.calibrate_theta else {})}  # absent when off: older work dirs resume


def _file_id(sequence_id: str) -> str:
    return sequence_id if re.fullmatch(r"[A-Za-z0-9._-]{1,128}", sequence_id) else \
        hashlib.sha256(sequence_id.encode()).hexdigest()[:24]


def _validate(spec: StepSpec) -> None:
    if not spec.new:
        raise UsageError("a step needs new sequences")
    if not spec.new_classes or len(set(spec.new_classes)) != len(spec.new_classes):
        raise UsageError(f"new classes must be distinct and not empty: {list(spec.new_classes)}")
    if not 0.0 <= spec.theta < 1.0:
        raise UsageError(f"theta {spec.theta} must be in [0, 1)")
    if spec.replay_size < 0 or spec.batch_size < 1 or spec.clip_length < 1 or spec.checkpoint_every < 1:
        raise UsageError("replay size, batch size, clip length and checkpoint interval must be positive")
    if not 0.0 <= spec.replay_fraction < 1.0:
        raise UsageError(f"replay fraction {spec.replay_fraction} must be in [0, 1)")
    if spec.lr_scale <= 0:
        raise UsageError(f"lr scale {spec.lr_scale} must be positive")
    for e in (spec.epochs_stage1, spec.epochs_stage2):
        if e is not None and e < 0:
            raise UsageError(f"epochs must not be negative, got {e}")
    if spec.device_memory_mb < 0:
        raise UsageError(f"{spec.device_memory_setting} must not be negative, got {spec.device_memory_mb}")
    if spec.memory_budget_mb is not None and spec.memory_budget_mb < MIN_BUDGET_MB:
        raise ResourceLimit(f"a memory budget of {spec.memory_budget_mb} MB is below what a step needs "
                            f"({MIN_BUDGET_MB} MB: the runtime and one clip)", "raise the budget")


def _base_lrs(meta: CheckpointMeta) -> tuple[float, float]:
    """The base step's learning rates, which a step scales: the ones the checkpoint records (an earlier
    step, or whoever built the base, wrote `train.base_lr`), else the spec's base step (2e-4 / 1e-4).

    Not the rates of the base model's last training run: a base continued with annealed restarts (the
    shipped one's last run trained at 6.25e-5 / 3.125e-5) would make every step crawl, and the step's
    behaviour would change with each retraining of the base (docs/continual.md, "The step from run 6")."""
    t = meta.train or {}
    if "base_lr" in t:
        return float(t["base_lr"][0]), float(t["base_lr"][1])
    d = TrainConfig()
    return d.lr_stage1, d.lr_stage2


# --- the step ---------------------------------------------------------------------------------------

@dataclass
class _Step:
    """A step being run: the spec resolved against the files, and the work directory's state."""

    spec: StepSpec
    method: Method
    prev_meta: CheckpointMeta
    old: tuple[str, ...]
    classes: list[str]
    new: list[Path]
    replay: list[Path]
    metas: dict[Path, SequenceMeta]
    keyframes: dict[Path, int]  # per new sequence
    work: Path
    model_sha: str
    state: _State
    report: Progress
    stop: threading.Event | None

    between: Callable[[], None] = lambda: None  # the running phase's thread count follows the load
    earlier_peak_mb: float = 0.0  # VmHWM before a memory probe restarted it (the step's peak is the larger)
    trained: bool = False  # a stage trained in this process (torch's first-step allocations are made)

    def peak_mb(self) -> float:
        return round(max(self.earlier_peak_mb, peak_rss_mb()), 1)

    def restart_peak(self) -> None:
        """Before a stage's memory probe: VmHWM from the current RSS, since what earlier phases and stage 1
        left in the high-water mark says nothing of what this stage needs (and would hide what one sample
        adds). The step still reports its overall peak."""
        self.earlier_peak_mb = self.peak_mb()
        release_free_memory()
        reset_peak_rss()

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """An inference phase: timed into the state, with its own thread tuner (train/threads.py)."""
        with self.state.timed(name), phase_threads(self.spec.adaptive_threads, name) as between:
            self.between = between
            try:
                yield
            finally:
                self.between = lambda: None

    def between_keyframes(self, phase: str) -> None:
        """Where an inference phase may change its thread count, and stops when told."""
        self.between()
        if self.stop is not None and self.stop.is_set():
            raise Interrupted(f"stopped during {phase}; finished work is kept in {self.work}",
                              "run the same step again to continue")


def _open(spec: StepSpec, progress: Progress | None, stop: threading.Event | None) -> _Step:
    _validate(spec)
    method = resolve(spec.method, spec.filter, spec.replay_strategy)
    if spec.calibrate_theta and method.pseudo_labels == "none":
        raise UsageError(f"method {method.name} makes no pseudo-labels: there is no threshold to calibrate")
    if not Path(spec.model).is_file():
        raise InputMissing(spec.model, "previous model checkpoint")
    prev_meta = read_meta(spec.model)
    old = tuple(prev_meta.classes)
    clash = [c for c in spec.new_classes if c in old]
    if clash:
        raise UsageError(f"classes {clash} are already known to {spec.model}", "a step adds new classes only")
    if method.filter and spec.masks is None:
        _check_segmenter(Path(spec.segmenter or spec.segment.model), old)
    new = find_sequences(spec.new)
    replay = find_sequences(spec.replay) if spec.replay else []
    both = {p.resolve() for p in new} & {p.resolve() for p in replay}
    if both:
        raise BadInput(f"sequences are both new and in the replay buffer: {sorted(map(str, both))[:3]}")
    metas = {p: SequenceReader(p).meta for p in new}
    ids = [m.sequence_id for m in metas.values()]
    if len(set(ids)) != len(ids):
        raise BadInput("two new sequences share a sequence id", "each sequence needs its own id")
    if spec.new_labels is None:  # a labels pack brings the new classes' labels beside the sequences
        annotated = {c for m in metas.values() for c in m.annotated_classes}
        missing = [c for c in spec.new_classes if c not in annotated]
        if missing:
            raise BadInput(f"no new sequence is annotated for {', '.join(missing)}: the step would learn "
                           f"{'it' if len(missing) == 1 else 'them'} from no label at all",
                           "pass sequences labelled for the new classes (`edge-omen seq info` shows what a "
                           "sequence is annotated for)")
    keyframes = {p: SequenceReader(p).keyframe_count() for p in new}
    if max(keyframes.values()) < spec.clip_length:  # stage 1 trains on them alone: refuse before pseudo-labels
        raise BadInput(f"no new sequence holds a clip of {spec.clip_length} keyframes: stage 1 would have nothing "
                       "to train on", "use longer sequences, or a shorter clip length")
    work = durable.make_dirs(spec.workdir)
    model_sha = file_sha256(Path(spec.model))
    state = _State(work, _fingerprint(spec, method, model_sha))
    return _Step(spec, method, prev_meta, old, [*old, *spec.new_classes], new, replay, metas, keyframes, work,
                 model_sha, state, progress or (lambda phase, fraction: None), stop)


def _check_segmenter(model: Path, old: tuple[str, ...]) -> None:
    """Before any phase runs (pseudo-labelling takes minutes): the filter's model is there, reads as a
    YOLO-seg graph, and knows every old class."""
    from ..segment.segmenter import UnknownClasses
    from ..segment.yolo import read_yolo_seg

    if not model.is_file():
        raise InputMissing(model, "segmenter model", "pass a segmenter ONNX file or precomputed masks")
    names = read_yolo_seg(model).names
    unknown = [c for c in old if c not in names]
    if unknown:
        raise UnknownClasses(unknown, names, str(model))


def run_step(spec: StepSpec, *, progress: Progress | None = None, stop: threading.Event | None = None) -> StepResult:
    """Run (or resume) one incremental step; see the module docstring."""
    reset_peak_rss()  # StepResult.peak_rss_mb is this step's, not the largest of earlier work in this process
    st = _open(spec, progress, stop)
    if capped := cap_device_memory(spec.device, spec.device_memory_mb, spec.device_memory_setting):
        _log_event(capped)
    label_sets, stats = _labels(st)
    _train(st, label_sets, stats)
    buffer = _buffer(st, label_sets)
    return StepResult(st.work / "model.pt", [label_sets[p.resolve()] for p in st.new if p.resolve() in label_sets],
                      buffer, stats, {k: float(st.state.doc["seconds"][k]) for k in PHASES}, st.classes, st.method.name,
                      st.peak_mb(), dict(st.state.doc.get("theta") or {}), dict(st.state.doc.get("memory") or {}),
                      device_peak_mb(spec.device))


def pseudo_label_sets(spec: StepSpec, *, progress: Progress | None = None, stop: threading.Event | None = None
                      ) -> tuple[list[LabelSet], dict[str, dict[str, int]]]:
    """Only the first two phases (pseudo-labels, filter) of the step `spec`, in its work directory: the label
    sets and the filter's counts (e.g. to measure the filter; run_step later reuses them)."""
    st = _open(spec, progress, stop)
    label_sets, stats = _labels(st)
    return [label_sets[p.resolve()] for p in st.new if p.resolve() in label_sets], stats


def _labels(st: _Step) -> tuple[dict[Path, LabelSet], dict[str, dict[str, int]]]:
    """Phases 1 and 2: the old model over every new sequence, then the filter -> label set per sequence."""
    if st.method.pseudo_labels == "none":
        return {}, {}
    label_files = {p: st.work / "labels" / f"{_file_id(st.metas[p].sequence_id)}.json" for p in st.new}
    prop_files = {p: st.work / "proposals" / f"{_file_id(st.metas[p].sequence_id)}.npz" for p in st.new}
    if not st.state.done("pseudo_label"):
        _pseudo_label(st, prop_files)
    if not st.state.done("filter"):
        _filter(st, prop_files, label_files)
    label_sets = {p.resolve(): read_label_set(label_files[p]) for p in st.new}
    stats: dict[str, dict[str, int]] = {}
    for ls in label_sets.values():
        stats = add_stats(stats, ls.producer.get("filter_stats", {}))
    return label_sets, stats


def _label_source(st: _Step, label_sets: dict[Path, LabelSet]) -> LabelSource:
    """What training sees: new sequences = their new-class labels + pseudo-labels (old-class annotations
    dropped, except for joint training); buffer sequences = what `replay_labels` says."""
    spec = st.spec
    new_abs = {p.resolve() for p in st.new}
    drop_old = () if st.method.fresh else st.old

    def labels_of(path: Path, meta: SequenceMeta) -> ExtraLabels | None:
        if Path(path).resolve() in new_abs:
            ls = label_sets.get(Path(path).resolve())
            pseudo = ls.keyframes if ls else {}
            given = spec.new_labels(path, meta) if spec.new_labels else None
            if given is None:
                return ExtraLabels(keyframes=pseudo, replace_classes=drop_old)
            return ExtraLabels(keyframes=_merge(given.keyframes, pseudo),
                               replace_classes=tuple(dict.fromkeys((*drop_old, *given.replace_classes))))
        return spec.replay_labels(path, meta) if spec.replay_labels else None

    return labels_of


def _train(st: _Step, label_sets: dict[Path, LabelSet], stats: dict[str, dict[str, int]]) -> None:
    """Phases 3 and 4: stage 1 on the new data, stage 2 on new + replay -> model.pt."""
    spec, method, state, work, report = st.spec, st.method, st.state, st.work, st.report
    labels_of = _label_source(st, label_sets)
    defaults = TrainConfig()
    e1 = defaults.epochs_stage1 if spec.epochs_stage1 is None else spec.epochs_stage1
    e2 = defaults.epochs_stage2 if spec.epochs_stage2 is None else spec.epochs_stage2
    base_lr = _base_lrs(st.prev_meta)
    scale = 1.0 if method.fresh else spec.lr_scale
    lr = (base_lr[0] * scale, base_lr[1] * scale)

    def dataset(paths: list[Path]) -> ClipDataset:
        cfg = st.prev_meta.model_config
        return ClipDataset(paths, st.classes, (cfg["image_height"], cfg["image_width"]), spec.clip_length,
                           cfg["future_steps"], cfg["max_range_m"], labels_of, cache_bytes=256 * 1024 ** 2)

    def budgeted(stage: int, model: SparseDrive, data: ClipDataset) -> tuple[int, MemoryGuard | None]:
        """The micro-batch (0: the whole batch) and the guard of a memory budget: the training loop's plan,
        measured with its one-sample probe on this stage's model and data (train/memory.py)."""
        if spec.memory_budget_mb is None:
            return 0, None
        cfg = TrainConfig(batch_size=spec.batch_size, clip_length=spec.clip_length, seed=spec.seed,
                          denoising_groups=spec.denoising_groups, memory_budget_mb=spec.memory_budget_mb)
        st.restart_peak()
        plan = fit_memory_budget(model, data, cfg, [stage], warm=st.trained)  # type: ignore[list-item]
        state.doc.setdefault("memory", {})[f"stage{stage}"] = planned = plan.to_json()
        _log_event({"event": "memory_plan", "stage": stage, **planned})
        state.save()
        return plan.micro_batch_size, MemoryGuard(plan, lambda mb: data.set_cache_bytes(cache_bytes_for(mb)), _log_event)

    def stage_cfg(stage: int, epochs: int, micro: int) -> StageConfig:
        return StageConfig(stage, epochs, lr[stage - 1], spec.batch_size, micro, spec.clip_length,  # type: ignore[arg-type]
                           checkpoint_every=spec.checkpoint_every, denoising_groups=spec.denoising_groups,
                           seed=spec.seed, adaptive_threads=spec.adaptive_threads,
                           device_memory_mb=spec.device_memory_mb, device_memory_setting=spec.device_memory_setting)

    teacher = None
    if method.distill:
        teacher_model = _load(spec.model, spec.device)
        teacher_model.requires_grad_(False)
        teacher = Teacher(teacher_model, spec.theta)
    new_abs = {p.resolve() for p in st.new}
    if not state.done("stage1"):
        with state.timed("stage1"):
            data = dataset(st.new + st.replay if method.fresh else st.new)
            model = _initial_model(spec, method, data)
            report("stage1", 0.0)
            sampler = ClipSampler(data.clips, spec.batch_size, spec.seed)
            hist = []
            if e1:
                micro, guard = budgeted(1, model, data)
                hist = train_stage(model, data, stage_cfg(1, e1, micro), sampler.batches, work / "stage1.resume.pt",
                                   teacher=teacher, stop=st.stop, progress=lambda f: report("stage1", f), guard=guard,
                                   log=_log_event)
                st.trained = True
            save_checkpoint(work / "stage1.pt", model, CheckpointMeta([], {}, data.sim_version, history=hist))
        (work / "stage1.resume.pt").unlink(missing_ok=True)
        state.finish("stage1", history=hist)
    if state.done("stage2"):
        return
    with state.timed("stage2"):
        uses_replay = bool(method.replay or method.fresh) and bool(st.replay)
        data = dataset(st.new + st.replay if uses_replay else st.new)
        model = _load(work / "stage1.pt", spec.device)
        report("stage2", 0.0)
        if uses_replay and not method.fresh:
            is_new = [p.resolve() in new_abs for p in data.sequences]
            plan = ReplayMixSampler([c for c in data.clips if is_new[c[0]]], [c for c in data.clips if not is_new[c[0]]],
                                    spec.batch_size, spec.replay_fraction, spec.seed).batches
        else:
            plan = ClipSampler(data.clips, spec.batch_size, spec.seed).batches
        hist = []
        if e2:
            micro, guard = budgeted(2, model, data)
            hist = train_stage(model, data, stage_cfg(2, e2, micro), plan, work / "stage2.resume.pt", teacher=teacher,
                               stop=st.stop, progress=lambda f: report("stage2", f), guard=guard,
                               log=_log_event)
        train_info = {"kind": "step", "method": method.name, "init": str(spec.model), "init_sha256": st.model_sha,
                      "new_classes": list(spec.new_classes), "classes": st.classes,
                      "theta": state.doc.get("theta") or spec.theta,
                      "replay_size": spec.replay_size, "replay_strategy": method.replay,
                      "replay_fraction": spec.replay_fraction, "filter": method.filter,
                      "base_lr": list(base_lr), "lr": list(lr), "epochs": [e1, e2], "batch_size": spec.batch_size,
                      "clip_length": spec.clip_length, "seed": spec.seed, "new": [str(p) for p in st.new],
                      "replay": [str(p) for p in st.replay], "filter_stats": stats, "edge_omen": __version__,
                      "phase_seconds": dict(state.doc["seconds"]), "peak_rss_mb": st.peak_mb(),
                      "device": str(spec.device), **_device_memory(st)}
        stages = [] if method.fresh else list(st.prev_meta.stages) + [1, 2]
        history = ([] if method.fresh else list(st.prev_meta.history)) + state.doc["info"]["stage1"]["history"] + hist
        save_checkpoint(work / "model.pt", model, CheckpointMeta([], {}, data.sim_version, stages, history, {}, train_info))
    (work / "stage2.resume.pt").unlink(missing_ok=True)
    state.finish("stage2", history=hist)


def _buffer(st: _Step, label_sets: dict[Path, LabelSet]) -> list[BufferEntry]:
    """Phase 5: the next replay buffer, chosen with the new model from the previous buffer + the new data."""
    if not st.method.replay:
        return []
    path = st.work / "buffer.json"
    if not st.state.done("replay_selection"):
        with st.phase("replay_selection"):
            choices = choose_buffer(st.work / "model.pt", st.replay + st.new, _label_source(st, label_sets), st.classes,
                                    st.spec.new_classes, st.spec.replay_size, st.method.replay, st.spec.seed,
                                    lambda f: st.report("replay_selection", f), lambda: st.between_keyframes("replay selection"),
                                    st.spec.device)
            new_set = {p.resolve() for p in st.new}
            entries = [BufferEntry(Path(c.sequence), c.sequence_id, c.cls, c.score,
                                   tuple(st.spec.new_classes) if Path(c.sequence).resolve() in new_set else (), None,
                                   "new" if Path(c.sequence).resolve() in new_set else "replay") for c in choices]
        durable.atomic_write_json(path, [e.to_json() for e in entries])
        st.state.finish("replay_selection", size=len(entries))
    return [entry_from_json(d, None) for d in json.loads(path.read_text())]


def choose_buffer(model_path: Path, candidates: list[Path], labels_of: LabelSource | None, classes: list[str],
                  latest: tuple[str, ...] | list[str], size: int, strategy: str = "variance", seed: int = 0,
                  progress: Callable[[float], None] | None = None, tick: Callable[[], None] | None = None,
                  device: torch.device | None = None) -> list[Choice]:
    """A replay buffer from candidate sequences and their labels, with a model that knows `classes` (also
    the fleet's first buffer from D^0 and the base model)."""
    model = _load(model_path, device)
    if list(model.classes) != list(classes):
        raise BadInput(f"{model_path} knows {model.classes}, the buffer is for {classes}")
    queries = []
    for n, p in enumerate(candidates):
        index = build_index(p, classes, labels_of, DEFAULT_MIN_VISIBILITY)
        queries.append(sequence_queries(model, index, with_features=strategy == "diversity", on_keyframe=tick))
        if progress:
            progress((n + 1) / (len(candidates) + 1))
    choices = select(queries, classes, latest, size, strategy, seed)
    if progress:
        progress(1.0)
    return choices


PSEUDO_TRACK_OFFSET = 10_000_000  # pseudo-label track ids beside delivered labels: two sources, one id space


def _merge(given: Any, pseudo: Any) -> dict[int, tuple[Any, ...]]:
    """Delivered labels and pseudo-labels of one sequence in one label source; the pseudo-labels' track ids
    are moved out of the way, since the dataset joins a label-set track's keyframes by id."""
    out = {t: tuple(v) for t, v in given.items()}
    for t, labels in pseudo.items():
        moved = tuple(replace(lab, box=replace(lab.box, track_id=lab.box.track_id + PSEUDO_TRACK_OFFSET))
                      for lab in labels)
        out[t] = out.get(t, ()) + moved
    return out


def _device_memory(st: _Step) -> dict[str, Any]:
    """On a GPU: its cap and the most torch held there, for the checkpoint's record."""
    if (peak := device_peak_mb(st.spec.device)) is None:
        return {}
    return {"device_peak_mb": peak, "device_memory_mb": st.spec.device_memory_mb}


def _log_event(record: dict[str, Any]) -> None:
    """A record of the step's training (memory plans and adaptations, the GPU share) as one log line."""
    if record.get("event") == "warning":
        log.warning(record["message"])
    else:
        log.info(" ".join(f"{k}={v}" for k, v in record.items()))


def _load(path: Path, device: torch.device | None) -> SparseDrive:
    return load_checkpoint(path)[0].to(device)  # None: where the checkpoint's tensors are, the CPU


# --- the phases ---------------------------------------------------------------------------------

def _pseudo_label(st: _Step, files: dict[Path, Path]) -> None:
    model = _load(st.spec.model, st.spec.device)
    with st.phase("pseudo_label"):
        calibrating = st.spec.calibrate_theta and "theta" not in st.state.doc
        sizes = st.keyframes | ({p: SequenceReader(p).keyframe_count() for p in st.replay} if calibrating else {})
        done, total = 0, max(1, sum(sizes.values()))

        def tick() -> None:
            nonlocal done
            done += 1
            st.report("pseudo_label", min(done / total, 1.0))
            st.between_keyframes("pseudo-labelling")

        thetas = _thresholds(st, model, tick)
        for p in st.new:
            if files[p].exists():
                done += sizes[p]
                continue
            sp = props.propose(model, p, thetas, tick)
            durable.make_dirs(files[p].parent)
            props.save(sp, files[p], model.cfg.num_points, model.cfg.future_steps)
    st.state.finish("pseudo_label")


def _thresholds(st: _Step, model: SparseDrive, tick: Callable[[], None]) -> dict[str, float]:
    """Each old class's proposal θ: the fixed one, or calibrated on the replay buffer once and kept in
    step.json, so that a resumed step proposes with the thresholds it started with."""
    if "theta" not in st.state.doc:
        if st.spec.calibrate_theta:
            choices = calibrate(model, st.replay, st.spec.replay_labels, st.old, st.spec.theta, tick)
            st.state.doc["calibration"] = {c: t.to_json() for c, t in choices.items()}
            st.state.doc["theta"] = thresholds(choices)
        else:
            st.state.doc["theta"] = props.class_thresholds(st.spec.theta, st.old)
        st.state.save()
    return dict(st.state.doc["theta"])


def _mask_source(spec: StepSpec, path: Path, sequence_id: str, old: tuple[str, ...],
                 cache: dict[str, Any]) -> tuple[MaskSource, bool, dict[str, Any]]:
    """-> (source, needs images, provenance) for one sequence."""
    if spec.masks is not None:
        pm = find_masks(spec.masks, path, sequence_id, file_sha256)
        missing = [c for c in old if c not in pm.classes]
        if missing:
            raise BadInput(f"{pm.path} has no masks of class(es) {missing}", "masks must cover every old class")
        return pm, False, {"filter": "masks", "masks": str(pm.path), "segmenter": None}
    if "segmenter" not in cache:
        from ..segment.segmenter import OnnxSegmenter

        model = Path(spec.segmenter or spec.segment.model)
        seg = spec.segment
        cache["segmenter"] = (OnnxSegmenter(model, seg.runtime, seg.score_threshold, seg.nms_iou, seg.threads),
                              {"filter": "segmenter", "segmenter": str(model), "segmenter_sha256": file_sha256(model),
                               "masks": None})
    segmenter, info = cache["segmenter"]
    return segmenter_masks(segmenter, old), True, info


def _filter(st: _Step, prop_files: dict[Path, Path], label_files: dict[Path, Path]) -> None:
    spec, method = st.spec, st.method
    cache: dict[str, Any] = {}
    with st.phase("filter"):
        for n, p in enumerate(st.new):
            if label_files[p].exists():
                continue
            sp = props.load(prop_files[p])
            producer: dict[str, Any] = {
                "kind": "pseudo", "method": method.name, "model": str(spec.model), "model_sha256": st.model_sha,
                "model_classes": list(sp.classes), "theta": sp.theta,
                "future": "forecasts" if method.pseudo_labels == "forecasts" else "detections",
                "step_classes": list(spec.new_classes), "created_by": f"edge-omen {__version__} step",
                "filter": "none", "segmenter": None, "masks": None}
            votes = None
            if method.filter:
                source, images, info = _mask_source(spec, p, st.metas[p].sequence_id, sp.classes, cache)
                producer.update(info)
                frames = SequenceReader(p).keyframes(with_images=images, with_gt=False)

                def stream() -> Iterator[tuple[Any, Any, Any]]:
                    for k, (fp, kf) in enumerate(zip(sp.frames, frames)):
                        if kf.timestamp_ns != fp.timestamp_ns:
                            raise BadInput(f"{p}: keyframe {kf.index} is not the one pseudo-labelled",
                                           "rerun in a new work directory")
                        yield fp.proposals, source(kf) if fp.proposals else {}, kf.cameras  # no proposal: no masks needed
                        st.report("filter", min((n + (k + 1) / len(sp.frames)) / len(st.new), 1.0))
                        st.between_keyframes("filtering")

                votes = list(filter_sequence(stream()))
                if len(votes) != len(sp.frames):
                    raise BadInput(f"{p} has {len(votes)} keyframes, {len(sp.frames)} were pseudo-labelled")
            ls = pseudo_label_set(sp, votes, producer["future"], producer)
            durable.make_dirs(label_files[p].parent)
            durable.atomic_write_json(label_files[p], to_json(ls))
            st.report("filter", (n + 1) / len(st.new))
    st.state.finish("filter")


def _initial_model(spec: StepSpec, method: Method, data: ClipDataset) -> SparseDrive:
    """The model stage 1 starts from: the old one with the new classes appended, or a fresh one (joint)."""
    prev = load_checkpoint(spec.model)[0]
    if method.fresh:
        return build_model(data, prev.cfg, spec.seed).to(spec.device)
    stats = data.statistics()  # new classes' motion anchors: k-means over their ground-truth futures
    anchors = np.stack([kmeans_motion_anchors(stats[c]["futures"], prev.cfg.num_modes, prev.cfg.future_steps, spec.seed)
                        for c in spec.new_classes])
    prev.expand_classes(list(spec.new_classes), motion_anchors=anchors)  # on the CPU, then moved whole
    return prev.to(spec.device)
