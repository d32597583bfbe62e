"""A results folder -> Markdown in the paper's shapes, and the accuracy-matrix pictures.

Tables: forecasting after the last step (Table I: EPA, AP_f static / linear / non-linear, mAP_f for the
first class, the second class and All), detection and tracking (mAP, AMOTA), forgetting of the step-0
classes (Table IV's FPP), the accuracy matrices of OMEN and forgetting, and the cost of each step
(t_train, t_pseudo, t_replay; Table XII) against joint retraining at the same step. Rows follow the
paper's order; a method that has not finished every step is listed as such, not scored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from ..continual.methods import METHODS
from ..metrics.forgetting import AccuracyMatrix
from ..metrics.tables import accuracy_matrix_table, fpp_table, percent, table_one
from .results import StepRecord, read_experiment

TITLES = {"joint": "Joint training", "forgetting": "Forgetting", "lwf": "LwF", "pl": "Pseudo-labeling",
          "pl-future": "Pseudo-labeling†", "cldetr": "CL-DETR†", "omen": "OMEN"}
MATRIX_METHODS = ("omen", "forgetting")


@dataclass(frozen=True)
class Experiment:
    folder: Path
    header: dict[str, Any]
    base: StepRecord
    methods: dict[str, list[StepRecord]]  # in the paper's row order

    @property
    def last_step(self) -> int:
        return len(self.header["split"]["steps"]) - 1

    @property
    def label(self) -> str:
        h = self.header
        return f"{h['setting']}, size {h['size']['name']}, seed {h['seed']}"

    def finished(self) -> dict[str, StepRecord]:
        """Each method's record after the last step, for the methods that reached it."""
        return {m: recs[-1] for m, recs in self.methods.items() if recs[-1].step == self.last_step}


def title(row: str) -> str:
    """"omen:filter=off" -> "OMEN (filter=off)"."""
    method, *toggles = row.split(":")
    return TITLES.get(method, method) + (f" ({', '.join(toggles)})" if toggles else "")


def load(folder: Path) -> Experiment:
    header, base, by_method = read_experiment(folder)
    rank = {m: i for i, m in enumerate(METHODS)}
    order = sorted(by_method, key=lambda r: (rank.get(r.split(":")[0], len(rank)), r))
    return Experiment(folder, header, base, {m: by_method[m] for m in order})


def accuracy_matrix(exp: Experiment, method: str) -> AccuracyMatrix:
    recs = [exp.base, *exp.methods[method]]
    return AccuracyMatrix.from_steps([{c: r.summary[c]["mAP_f"] for c in r.classes} for r in recs],
                                     [f"step {r.step}" for r in recs], [r.classes for r in recs])


def fpp(exp: Experiment, method: str) -> float:
    return accuracy_matrix(exp, method).fpp(exp.base.classes)


NOTES = "notes.md"  # optional, in a results folder: the findings, written by whoever ran it


def render(folders: Sequence[Path], out: Path) -> tuple[str, list[Path]]:
    """-> (the Markdown, the pictures written beside `out`)."""
    from ..viz.accuracy_matrix import write_accuracy_matrix

    parts, pictures = [], []
    exps = [load(folder) for folder in folders]
    labels = [e.label for e in exps]
    for folder, exp in zip(folders, exps):
        twin = labels.count(exp.label) > 1  # two runs of one setting (another base model): named by folder
        label = f"{exp.label} ({Path(folder).name})" if twin else exp.label
        section = _section(exp, label)
        notes = Path(folder) / NOTES
        if notes.is_file():  # what a person found in these numbers, after the section's heading
            head, _, rest = section.partition("\n")
            section = f"{head}\n\n{notes.read_text().strip()}\n{rest}"
        parts.append(section)
        h = exp.header
        for method in MATRIX_METHODS:
            if method in exp.finished():
                run = Path(folder).name if twin else f"{h['setting']}-{h['size']['name']}-seed{h['seed']}"
                png = out.with_name(f"{out.stem}-{run}-{method}.png")
                write_accuracy_matrix(accuracy_matrix(exp, method), png, exp.base.classes,
                                      f"{TITLES[method]}: mAP_f (%) after each step ({label})")
                pictures.append(png)
                parts.append(f"![{TITLES[method]} accuracy matrix]({png.name})\n")
    return "\n".join(parts), pictures


def _section(exp: Experiment, heading: str) -> str:
    h, sz = exp.header, exp.header["size"]
    steps = h["split"]["steps"]
    order = " → ".join(f"{s['name']}" + (f" ({', '.join(s['classes'])})" if len(s["classes"]) > 1 else "")
                       for s in steps)
    lines = [f"## {heading}", "",
             f"Steps: {order}. Step 0 is the base model; each later step has N_S = {sz['sequences']} sequences of "
             f"{sz['keyframes']} keyframes labelled for its classes only, N_replay = {sz['replay']}, epochs "
             f"{sz['epochs'][0]} + {sz['epochs'][1]} (stage 1 + stage 2) for every row, scored on "
             f"{sz['validation']} held-out sequences with every class labelled. Results: `{exp.folder}`.", ""]
    done = exp.finished()
    unfinished = [f"{title(m)} ({recs[-1].step} of {exp.last_step} steps)"
                  for m, recs in exp.methods.items() if m not in done]
    if unfinished:
        lines += ["Not finished yet, left out of the tables: " + ", ".join(unfinished) + ".", ""]
    if not done:
        return "\n".join(lines) + "\n"
    last = list(done.values())[0].classes
    first, second = exp.base.classes, steps[1]["classes"]
    lines += [f"### Forecasting after step {exp.last_step} (Table I)", "",
              f"(1) = {', '.join(first)}, (2) = {', '.join(second)}, All = the mean over {', '.join(last)}; percent.",
              "", table_one({title(m): r.summary for m, r in done.items()},
                            [("(1)", first), ("(2)", second), ("All", ["All"])]),
              f"### Detection and tracking after step {exp.last_step}", "", _detection(done, last),
              "### Forgetting of the step-0 classes (Table IV)", "",
              f"FPP = mAP_f({', '.join(first)}) after step 0 − after step {exp.last_step}, in percentage points; "
              "lower is better, negative = improved.", "",
              fpp_table({title(m): {h["setting"]: fpp(exp, m)} for m in done}), ]
    for method in MATRIX_METHODS:
        if method in done:
            lines += [f"### Accuracy matrix: {TITLES[method]} (mAP_f, percent)", "",
                      accuracy_matrix_table(accuracy_matrix(exp, method), first)]
    lines += ["### Cost of each step (Table XII)", "", _times(exp), ""]
    return "\n".join(lines)


def _detection(done: dict[str, StepRecord], classes: list[str]) -> str:
    head = ["mAP", "AMOTA"] + [f"AP {c}" for c in classes] + [f"AMOTA {c}" for c in classes]
    rows = ["| Method | " + " | ".join(head) + " |", "|---|" + "---:|" * len(head)]
    for m, r in done.items():
        cells = [percent(r.summary["All"]["AP"]), percent(r.summary["All"]["AMOTA"])]
        cells += [percent(r.summary[c]["AP"]) for c in classes] + [percent(r.summary[c]["AMOTA"]) for c in classes]
        rows.append(f"| {title(m)} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def _times(exp: Experiment) -> str:
    """Minutes per phase and step; the last column is the step's total against joint training's at that step."""
    rows = ["| step | Method | trained on (sequences) | t_train | t_pseudo | t_replay | total | / joint |",
            "|---:|---|---:|---:|---:|---:|---:|---:|"]
    joint = {r.step: _total(r) for r in exp.methods.get("joint", [])}
    for step in range(1, exp.last_step + 1):
        for m, recs in exp.methods.items():
            r = next((x for x in recs if x.step == step), None)
            if r is None:
                continue
            s = r.phase_seconds
            ratio = _total(r) / joint[step] if joint.get(step) else float("nan")
            rows.append(f"| {step} | {title(m)} | {r.train_sequences} | {_min(s['stage1'] + s['stage2'])} | "
                        f"{_min(s['pseudo_label'] + s['filter'])} | {_min(s['replay_selection'])} | {_min(_total(r))} | "
                        f"{'–' if math.isnan(ratio) else f'{ratio:.2f}'} |")
    devices = sorted({r.device for recs in exp.methods.values() for r in recs})
    where = "" if devices == ["cpu"] else f"; the steps ran on {', '.join(devices)} (each JSON's device)"
    return "\n".join(rows) + ("\n\nMinutes of wall time on the machine that ran the step (see each JSON's "
                              f"load_avg_1m){where}.\n")


def _total(r: StepRecord) -> float:
    return float(sum(r.phase_seconds.values()))


def _min(seconds: float) -> str:
    return f"{seconds / 60:.2f}"
