"""Run every method row through the incremental steps of a split, scoring each model as it finishes.

Each row (a method, maybe with ablation toggles: rows.py) chains its own models and replay buffers: step i starts from the method's model and buffer
after step i-1 (joint training instead retrains from nothing on the union of every step so far, with
every class labelled). The first buffer is chosen from D^0 with the step-0 model, the way the fleet
chooses the one it ships with the base model, by each method's own strategy.

After every step the model is scored on the validation set for every class learned so far, and the
(row, step) is saved as its checkpoint (work directory) and one JSON file (results folder). A rerun
skips what has its JSON and resumes the rest: `run_step` continues a step from its work directory, so
a step whose JSON is missing but whose training finished is only scored again.

Work directory:
    data/           the split (splits.py)            base/        the step-0 model, the first buffers
    masks/step-i/   old-class masks for OMEN's filter (size.filter == "masks")
    <row>/step-i/   run_step's work directory: checkpoints, pseudo-labels, buffer (+ buffer-labels/)
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import torch

from .. import durable
from ..continual.buffer import BufferEntry, buffer_label_source, read_manifest, write_manifest
from ..errors import InputMissing
from ..model.shipped import base_model_path, untrained_tiny_car
from ..store.labels import to_json
from . import results as res
from .rows import Row, parse_rows
from .sizes import Size
from .splits import Split, SplitFiles, make_split, write_split

Say = Callable[[str], None]


@dataclass(frozen=True)
class RunConfig:
    setting: str
    size: Size
    seed: int
    methods: tuple[str, ...]  # table rows: a method, with ablation toggles if any (rows.py)
    workdir: Path  # checkpoints and data: large, not committed
    results: Path  # the JSON files: small, committed
    base_model: Path | None = None  # None: the size's (the shipped car model, or an untrained tiny one)
    jobs: int = 1  # simulator processes
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))  # where the steps and scoring run


@dataclass
class RunReport:
    ran: list[tuple[str, int]] = field(default_factory=list)  # (row, step) scored in this run
    kept: list[tuple[str, int]] = field(default_factory=list)  # (row, step) whose JSON was already there
    wall_s: float = 0.0


def run_experiment(cfg: RunConfig, stop: threading.Event | None = None, say: Say | None = None) -> RunReport:
    """Run (or resume) the experiment `cfg`; see the module docstring."""
    t0 = time.monotonic()
    rows = parse_rows(cfg.methods)
    split = make_split(cfg.setting, cfg.seed, cfg.size)
    base = _base_model(cfg)
    work = durable.make_dirs(cfg.workdir)
    res.check_experiment(cfg.results, {"setting": cfg.setting, "size": cfg.size.to_dict(), "seed": cfg.seed,
                                       "split": split.to_dict(), "base_model": _identity(cfg, base)})
    report = RunReport()
    wanted = [(res.BASE, 0)] + [(r.name, i) for r in rows for i in range(1, len(split.steps))]
    if all(res.record_path(cfg.results, m, i).is_file() for m, i in wanted):  # nothing to do: no data, no base step
        for m, i in wanted:
            res.read_record(res.record_path(cfg.results, m, i))
        report.kept, report.wall_s = wanted, round(time.monotonic() - t0, 1)
        return report
    with _Progress(say, len(wanted)) as bar:
        files = write_split(split, work / "data", joint=any(r.resolved().fresh for r in rows), jobs=cfg.jobs,
                            progress=bar.note)
        runs = _Runs(cfg, split, files, work, bar, stop, report)
        step0 = runs.step0(base)
        for row in rows:
            runs.row(row, step0)
    report.wall_s = round(time.monotonic() - t0, 1)
    return report


def _base_model(cfg: RunConfig) -> Path:
    if cfg.base_model is not None:
        if not Path(cfg.base_model).is_file():
            raise InputMissing(cfg.base_model, "base model")
        return Path(cfg.base_model)
    if cfg.size.base == "tiny":
        path = cfg.workdir / "base" / "tiny-car.pt"
        return path if path.is_file() else untrained_tiny_car(path)
    return base_model_path()


def _identity(cfg: RunConfig, base: Path) -> str:
    """What the results depend on: a given or shipped model's SHA-256; the untrained tiny one is made again in a
    new work directory (same weights, not the same bytes), so it is named instead."""
    from ..store.store import file_sha256

    return "untrained tiny car model, seed 0" if cfg.base_model is None and cfg.size.base == "tiny" else \
        f"sha256:{file_sha256(base)}"


@dataclass
class _Runs:
    cfg: RunConfig
    split: Split
    files: SplitFiles
    work: Path
    bar: _Progress
    stop: threading.Event | None
    report: RunReport

    def step0(self, base: Path) -> Path:
        """The step-0 model (the base; in the group setting the vehicles model trained from it), scored."""
        classes = self.split.learned(0)
        model, seconds = base, {}
        extra = [c for c in classes if c not in _classes_of(base)]
        if extra:  # group: vehicles at once from the car model's config, as joint training does
            from ..continual.step import StepSpec, run_step

            e1, e2 = self.cfg.size.group_base_epochs
            self.bar.start(res.BASE, 0)
            spec = StepSpec(model=base, new=self.files.steps[0], new_classes=tuple(extra), replay=[],
                            replay_labels=None, workdir=self.work / res.BASE / "step-0", method="joint",
                            epochs_stage1=e1, epochs_stage2=e2, clip_length=self.cfg.size.clip_length,
                            seed=self.cfg.seed, device=self.cfg.device)
            result = run_step(spec, progress=self.bar.phase, stop=self.stop)
            model, seconds = result.checkpoint, result.phase_seconds
        if not res.record_path(self.cfg.results, res.BASE, 0).is_file():
            self.bar.start(res.BASE, 0)
            self._score(res.BASE, 0, model, seconds, [], len(self.files.steps[0]))
        else:
            self.report.kept.append((res.BASE, 0))
        self.bar.done()
        return model

    def row(self, row: Row, step0: Path) -> None:
        name = row.name
        steps = range(1, len(self.split.steps))
        have = {i for i in steps if res.record_path(self.cfg.results, name, i).is_file()}
        for i in sorted(have):
            res.read_record(res.record_path(self.cfg.results, name, i))  # a damaged file stops the run here
        if have == set(steps):
            self.report.kept += [(name, i) for i in steps]
            self.bar.skip(len(steps))
            return
        model, entries = step0, self._first_buffer(row, step0)
        for i in steps:
            self.bar.start(name, i)
            model, entries, result = self._step(row, i, model, step0, entries)
            if i in have:
                self.report.kept.append((name, i))
            else:
                self._score(name, i, model, result.phase_seconds, result.buffer, result.train_sequences,
                            result.filter_stats, result.peak_rss_mb)
            self.bar.done()

    def _first_buffer(self, row: Row, step0: Path) -> list[BufferEntry]:
        strategy = row.resolved().replay
        if strategy is None:
            return []
        n = self._buffer_size(row)
        path = self.work / res.BASE / f"buffer-{strategy}-{n}.json"
        if not path.is_file():
            from ..continual.step import choose_buffer

            classes = self.split.learned(0)
            self.bar.note(f"choosing the first replay buffer ({strategy}, {n} of {len(self.files.steps[0])} step-0 "
                          "sequences)")
            picks = choose_buffer(step0, self.files.steps[0], None, classes, classes, n, strategy, self.cfg.seed,
                                  device=self.cfg.device)
            durable.make_dirs(path.parent)
            write_manifest(path, [BufferEntry(p.sequence, p.sequence_id, p.cls, p.score, tuple(classes)) for p in picks],
                           classes=classes, size=n, model=str(step0), strategy=strategy)
        return read_manifest(path)

    def _buffer_size(self, row: Row) -> int:
        return self.cfg.size.replay if row.replay_size is None else row.replay_size

    def _step(self, row: Row, i: int, model: Path, step0: Path, entries: list[BufferEntry]
              ) -> tuple[Path, list[BufferEntry], _Done]:
        from ..continual.step import StepSpec, run_step

        sz, split, method = self.cfg.size, self.split, row.resolved()
        classes = split.learned(i)
        work = self.work / row.name / f"step-{i}"
        if method.fresh:  # joint: from nothing, on every step so far with every class labelled
            assert self.files.joint is not None
            new = [p for s in self.files.joint[:i + 1] for p in s]
            init, new_classes, replay = step0, tuple(c for c in classes if c not in split.learned(0)), []
        else:
            new, init, new_classes, replay = self.files.steps[i], model, split.steps[i].classes, entries
        spec = StepSpec(model=init, new=new, new_classes=new_classes, replay=[e.sequence for e in replay],
                        replay_labels=buffer_label_source(replay, classes) if replay else None, workdir=work,
                        method=row.method, masks=self._masks(i) if method.filter else None,
                        theta=StepSpec.theta if row.theta is None else row.theta, calibrate_theta=row.calibrate_theta,
                        replay_size=self._buffer_size(row),
                        epochs_stage1=sz.epochs[0], epochs_stage2=sz.epochs[1], clip_length=sz.clip_length,
                        seed=self.cfg.seed, filter=row.filter, replay_strategy=row.replay_strategy,
                        device=self.cfg.device)
        result = run_step(spec, progress=self.bar.phase, stop=self.stop)
        buffer = _next_buffer(result.buffer, result.label_sets, replay, work / "buffer-labels")
        uses_replay = bool(method.replay) and bool(replay)
        done = _Done(result.phase_seconds, result.buffer, len(new) + (len(replay) if uses_replay else 0),
                     result.filter_stats, result.peak_rss_mb)
        return result.checkpoint, buffer, done

    def _masks(self, i: int) -> dict[str, Path] | None:
        """The simulator's own old-class masks for step i's sequences, when the size filters with them."""
        if self.cfg.size.filter != "masks":
            return None
        from ..continual.masks import ground_truth_masks, masks_directory
        from ..sequence.reader import SequenceReader

        folder = durable.make_dirs(self.work / "masks" / f"step-{i}")
        for p in self.files.steps[i]:
            out = folder / f"{SequenceReader(p).meta.sequence_id}.npz"
            if not out.is_file():
                ground_truth_masks(p, self.split.learned(i - 1), out)
        return masks_directory(folder)

    def _score(self, method: str, i: int, checkpoint: Path, phase_seconds: dict[str, float],
               buffer: list[BufferEntry], train_sequences: int, filter_stats: dict[str, dict[str, int]] | None = None,
               peak_rss_mb: float = 0.0) -> None:
        from ..model.checkpoint import load_checkpoint
        from ..train.evaluation import evaluate_model

        self.bar.phase("evaluate", 0.0)
        t0 = time.monotonic()
        classes = self.split.learned(i)
        model = load_checkpoint(checkpoint)[0].to(self.cfg.device)
        summary = evaluate_model(model, self.files.validation, classes=classes).summary()
        counts: dict[str, int] = {}
        for e in buffer:
            counts[e.cls] = counts.get(e.cls, 0) + 1
        sz = self.cfg.size
        rec = res.StepRecord(self.cfg.setting, sz.name, self.cfg.seed, method, i, self.split.steps[i].name,
                             list(self.split.steps[i].classes), classes, summary, dict(phase_seconds),
                             round(time.monotonic() - t0, 2), train_sequences, filter_stats or {}, counts,
                             peak_rss_mb, str(checkpoint), round(os.getloadavg()[0], 2),
                             datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), str(self.cfg.device))
        res.write_record(self.cfg.results, rec)
        self.report.ran.append((method, i))
        self.bar.phase("evaluate", 1.0)


@dataclass(frozen=True)
class _Done:
    phase_seconds: dict[str, float]
    buffer: list[BufferEntry]
    train_sequences: int
    filter_stats: dict[str, dict[str, int]]
    peak_rss_mb: float


def _classes_of(model: Path) -> list[str]:
    from ..model.checkpoint import read_meta

    return list(read_meta(model).classes)


def _next_buffer(chosen: list[BufferEntry], label_sets: list[Any], before: list[BufferEntry], folder: Path
                 ) -> list[BufferEntry]:
    """The step's buffer with what each sequence trains with next time: a sequence of this step carries its
    pseudo-labels (written beside the step), an older one the labels it came with."""
    by_id = {ls.sequence_id: ls for ls in label_sets}
    prior = {e.sequence_id: e for e in before}
    out = []
    for e in chosen:
        if e.origin == "new":
            labels = None
            if e.sequence_id in by_id:
                labels = folder / f"{e.sequence_id}.json"
                if not labels.is_file():
                    durable.make_dirs(folder)
                    durable.atomic_write_json(labels, to_json(by_id[e.sequence_id]))
            out.append(BufferEntry(e.sequence, e.sequence_id, e.cls, e.score, e.gt_classes, labels, "new"))
        else:
            p = prior.get(e.sequence_id)
            out.append(BufferEntry(e.sequence, e.sequence_id, e.cls, e.score, p.gt_classes if p else e.gt_classes,
                                   p.labels if p else None))
    return out


class _Progress:
    """One rich bar for the whole run and one for the phase in flight (stderr, a terminal); else a line per
    (method, step) and per note."""

    def __init__(self, say: Say | None, total: int) -> None:
        from rich.console import Console

        self.total = total
        self.console = Console(stderr=True)
        self.say = say or (lambda s: self.console.print(s, highlight=False))
        self.rich = self.console.is_terminal
        self.current = ""
        self.t0 = time.monotonic()

    def __enter__(self) -> _Progress:
        if self.rich:
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("{task.description:<34}"), BarColumn(), TaskProgressColumn(),
                                TimeElapsedColumn(), console=self.console)
            self.bar.__enter__()
            self.overall = self.bar.add_task("experiment", total=self.total)
            self.phase_task = self.bar.add_task("", total=1.0)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.rich:
            self.bar.__exit__(*exc)  # type: ignore[arg-type]

    def note(self, line: str) -> None:
        if self.rich:
            self.bar.console.print(line, highlight=False)
        else:
            self.say(line)

    def start(self, method: str, step: int) -> None:
        self.current = f"{method} step {step}"
        self.t0 = time.monotonic()
        if self.rich:
            self.bar.update(self.overall, description=self.current)
        else:
            self.say(f"event=cil_step_start method={method} step={step}")

    def phase(self, phase: str, fraction: float) -> None:
        if self.rich:
            self.bar.update(self.phase_task, description=f"  {phase}", completed=fraction)

    def done(self) -> None:
        if self.rich:
            self.bar.advance(self.overall)
        else:
            self.say(f"event=cil_step_done what={self.current.replace(' ', '_')} s={time.monotonic() - self.t0:.1f}")

    def skip(self, n: int) -> None:
        if self.rich:
            self.bar.advance(self.overall, n)
