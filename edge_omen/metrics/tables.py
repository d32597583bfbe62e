"""Markdown tables shaped like the paper's: Table I (EPA / AP_f per profile / mAP_f for the first class,
the second class and All), Table IV (FPP per split) and the accuracy matrix. Values are fractions in,
percent out (two decimals); nan prints as an en dash.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

from .forecast import nanmean
from .forgetting import AccuracyMatrix

TABLE_ONE_METRICS: tuple[tuple[str, str], ...] = (
    ("EPA", "EPA"), ("AP_f_static", "AP_f static"), ("AP_f_linear", "AP_f linear"),
    ("AP_f_non-linear", "AP_f non-linear"), ("mAP_f", "mAP_f"),
)


def percent(v: float | None, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{100.0 * v:.{digits}f}"


def _row(label: str, cells: Sequence[str]) -> str:
    return f"| {label} | " + " | ".join(cells) + " |"


def table_one(methods: Mapping[str, Mapping[str, Mapping[str, float]]],
              groups: Sequence[tuple[str, Sequence[str]]] | None = None) -> str:
    """Table I. methods: {method: summary} with summary = {class: {EPA, AP_f_static, ..., mAP_f}} and an
    "All" row (EvaluationReport.summary()). groups: column groups (label, classes), default the first
    class "(1)", the second "(2)" and "All"; a group's value is the mean over its classes (Table III's
    (1-4) / (5) / (6-7) groups work the same way)."""
    if groups is None:
        first = next(iter(methods.values()), {})
        classes = [c for c in first if c != "All"]
        groups = [(f"({i + 1})", [c]) for i, c in enumerate(classes[:2])] + [("All", ["All"])]
    header = [f"{name} {g}" for _, name in TABLE_ONE_METRICS for g, _ in groups]
    lines = [_row("Method", header), "|---|" + "---:|" * len(header)]
    for method, summary in methods.items():
        cells = []
        for key, _ in TABLE_ONE_METRICS:
            for _, members in groups:
                cells.append(percent(nanmean(summary[c][key] for c in members if c in summary)))
        lines.append(_row(method, cells))
    return "\n".join(lines) + "\n"


def fpp_table(methods: Mapping[str, Mapping[str, float]]) -> str:
    """Table IV: {method: {split: FPP in percentage points}}."""
    splits: list[str] = []
    for per_split in methods.values():
        splits += [s for s in per_split if s not in splits]
    lines = [_row("Method", list(splits)), "|---|" + "---:|" * len(splits)]
    for method, per_split in methods.items():
        lines.append(_row(method, [percent(per_split.get(s, float("nan")) / 100.0) for s in splits]))
    return "\n".join(lines) + "\n"


def accuracy_matrix_table(m: AccuracyMatrix, base_classes: Sequence[str] | None = None) -> str:
    """The accuracy matrix: a row per class, a column per step, mAP_f in percent; with base classes, an
    FPP line under it."""
    lines = [_row("class", list(m.steps)), "|---|" + "---:|" * len(m.steps)]
    for c, row in zip(m.classes, m.values):
        lines.append(_row(c, [percent(v) for v in row]))
    if base_classes:
        fpp = m.fpp(base_classes)
        lines += ["", f"FPP on {', '.join(base_classes)}: " + (f"{fpp:.2f} percentage points" if fpp == fpp else
                                                               "not measured (a score it needs is missing)")]
    return "\n".join(lines) + "\n"
