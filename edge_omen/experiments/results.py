"""The results of an experiment run: one JSON file per finished (method, step), and the run's own header.

A results folder is meant to be committed, so a run can span sessions: what is in it is done, what is
missing is redone. Layout:

    experiment.json          setting, size, seed, the split, the base model (its SHA-256)
    base/step-0.json         the step-0 model on the validation set (the accuracy matrix's first column)
    <method>/step-<i>.json   the method's model after step i, scored on every class learned so far

Scores are fractions (the tables print percent); a metric without ground truth is null in the file and
nan in memory.
"""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

from .. import durable
from ..errors import BadInput

FORMAT = "edge_omen.cil_result"
EXPERIMENT_FORMAT = "edge_omen.cil_experiment"
VERSION = 1
EXPERIMENT_FILE = "experiment.json"
BASE = "base"  # the method name of the step-0 record


@dataclass(frozen=True)
class StepRecord:
    setting: str
    size: str
    seed: int
    method: str
    step: int
    step_name: str
    new_classes: list[str]
    classes: list[str]  # learned so far, in order; the summary covers these
    summary: dict[str, dict[str, float]]  # class or "All" -> EPA, AP_f_static/linear/non-linear, mAP_f, AP, AMOTA
    phase_seconds: dict[str, float]  # the step's own (continual.step.PHASES), summed over resumed runs
    eval_s: float  # scoring on the validation set
    train_sequences: int  # sequences the step trained on, replay included (joint: the union so far)
    filter_stats: dict[str, dict[str, int]]
    buffer: dict[str, int]  # the replay buffer after the step: sequences per class
    peak_rss_mb: float
    checkpoint: str  # in the work directory, which is not committed
    load_avg_1m: float  # the machine's load when the step finished (2 cores shared with other work inflate times)
    finished_utc: str
    device: str = "cpu"  # where the step and its scoring ran (records written before this field: the CPU)

    def to_json(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["summary"] = {c: {k: _finite_or_none(v) for k, v in row.items()} for c, row in self.summary.items()}
        return {"format": FORMAT, "version": VERSION, **doc}


def _finite_or_none(v: float) -> float | None:
    return None if v is None or math.isnan(v) else float(v)


def record_path(results: Path, method: str, step: int) -> Path:
    return results / method / f"step-{step}.json"


def write_record(results: Path, rec: StepRecord) -> Path:
    path = record_path(results, rec.method, rec.step)
    durable.make_dirs(path.parent)
    durable.atomic_write_json(path, rec.to_json())
    return path


def read_record(path: Path) -> StepRecord:
    """One record, checked; anything malformed names the file and says how to get it made again."""
    redo = "delete it and run the experiment again: that step is redone"
    try:
        doc = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"{path} is not valid JSON ({e})", redo) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BadInput(f"{path} is not an experiment result ({FORMAT})", redo)
    if doc.get("version") != VERSION:
        raise BadInput(f"{path}: result version {doc.get('version')!r} (this build reads {VERSION})", redo)
    names = [f.name for f in fields(StepRecord)]
    missing = [f.name for f in fields(StepRecord) if f.name not in doc and f.default is MISSING]
    if missing:
        raise BadInput(f"{path} lacks {', '.join(missing)}", redo)
    try:
        summary = {str(c): {str(k): float("nan") if v is None else float(v) for k, v in row.items()}
                   for c, row in doc["summary"].items()}
        rec = StepRecord(**{**{n: doc[n] for n in names if n in doc}, "summary": summary})
        for c in [*rec.classes, "All"]:
            if c not in summary or "mAP_f" not in summary[c]:
                raise ValueError(f"no mAP_f for {c}")
        if not isinstance(rec.step, int) or not all(isinstance(v, (int, float)) for v in rec.phase_seconds.values()):
            raise ValueError("the step and its phase seconds must be numbers")
    except (AttributeError, TypeError, ValueError) as e:
        raise BadInput(f"{path} is malformed: {e}", redo) from None
    return rec


def check_experiment(results: Path, header: dict[str, Any]) -> None:
    """Write the run's header, or check that the folder holds this same experiment."""
    path = results / EXPERIMENT_FILE
    doc = json.loads(json.dumps({"format": EXPERIMENT_FORMAT, "version": VERSION, **header}))  # tuples as lists
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError as e:
            raise BadInput(f"{path} is not valid JSON ({e})", "restore it from git, or use a new results folder") from None
        changed = sorted(k for k in doc if old.get(k) != doc[k])
        if changed:
            raise BadInput(f"{results} holds another experiment (it differs in {', '.join(changed)})",
                           "use another --results folder, or the settings that made it")
        return
    durable.make_dirs(results)
    durable.atomic_write_json(path, doc)


def read_experiment(results: Path) -> tuple[dict[str, Any], StepRecord, dict[str, list[StepRecord]]]:
    """-> (header, the step-0 record, {method: its records by step}) of a results folder."""
    path = results / EXPERIMENT_FILE
    if not path.is_file():
        raise BadInput(f"{results} is not an experiment's results folder (no {EXPERIMENT_FILE})",
                       "pass the folder bench/cil.py wrote (--results)")
    try:
        header = json.loads(path.read_text())
    except ValueError as e:
        raise BadInput(f"{path} is not valid JSON ({e})", "restore it from git") from None
    if not isinstance(header, dict) or header.get("format") != EXPERIMENT_FORMAT:
        raise BadInput(f"{path} is not an experiment header ({EXPERIMENT_FORMAT})")
    base_path = record_path(results, BASE, 0)
    if not base_path.is_file():
        raise BadInput(f"{results} has no step-0 result ({base_path})", "run the experiment: it scores step 0 first")
    base = read_record(base_path)
    by_method: dict[str, list[StepRecord]] = {}
    for folder in sorted(p for p in results.iterdir() if p.is_dir() and p.name != BASE):
        recs = sorted((read_record(p) for p in folder.glob("step-*.json")), key=lambda r: r.step)
        if recs:
            by_method[folder.name] = recs
    return header, base, by_method
