"""Learning curves: score every snapshot of a training run, then draw metric against training minutes.

Snapshots are the checkpoints `edge-omen train --snapshot-every M` writes beside its output; each records
its training minutes (wall and CPU) in its metadata.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from ..errors import BadInput, InputMissing
from ..model.checkpoint import load_checkpoint, read_meta
from ..viz.picture import write_picture
from .evaluation import evaluate_model

METRICS = ("AP", "mAP_f")


def snapshot_paths(directory: str | os.PathLike[str]) -> list[Path]:
    if not Path(directory).is_dir():
        raise InputMissing(directory, "snapshot directory", "pass the OUT.snapshots folder of a run trained with "
                           "--snapshot-every")
    paths = sorted(Path(directory).glob("t*min-stage*.pt"))
    if not paths:
        raise BadInput(f"no snapshots (t*min-stage*.pt) in {directory}", "train with --snapshot-every MINUTES")
    return sorted(paths, key=lambda p: _minutes(read_meta(p).train))


def _minutes(train: dict) -> float:
    """A snapshot records `minutes`; a finished run's checkpoint `train_minutes` (both on its clock)."""
    return float(train.get("minutes", train.get("train_minutes", 0.0)))


def score_snapshots(paths: Sequence[Path], data: list[Path], classes: list[str],
                    on_done: Callable[[dict[str, float]], None] | None = None, nms_radius_m: float | None = None,
                    device: torch.device | None = None) -> list[dict[str, float]]:
    """One row per checkpoint: its minutes (as trained, wall, CPU), stage, step, and per-class AP / mAP_f."""
    rows = []
    for path in paths:
        model, meta, _ = load_checkpoint(path)
        model.to(device)
        summary = evaluate_model(model, data, classes, nms_radius_m=nms_radius_m).summary()
        row: dict[str, float] = {k: meta.train[k] for k in ("wall_minutes", "cpu_minutes", "stage", "step")
                                 if k in meta.train}
        row["minutes"] = _minutes(meta.train)
        row.setdefault("stage", meta.stages[-1] if meta.stages else 0)
        row.setdefault("step", sum(h.get("steps", 0) for h in meta.history if h.get("stage") == row["stage"]))
        row["checkpoint"] = str(path)  # type: ignore[assignment]
        for c in classes:
            for m in METRICS:
                row[f"{c}_{m}"] = summary[c][m]
        rows.append(row)
        if on_done:
            on_done(row)
    return rows


def continued(runs: list[list[dict[str, float]]]) -> list[dict[str, float]]:
    """Rows of runs that each started from the one before (train --init): every run's minutes continue from
    the previous run's last row, and each row says its run (1, 2, ...) once there is more than one."""
    if len(runs) == 1:
        return runs[0]
    out: list[dict[str, float]] = []
    offset = {k: 0.0 for k in ("minutes", "cpu_minutes", "wall_minutes")}
    for i, rows in enumerate(runs, 1):
        for r in rows:
            out.append({**r, "run": i, **{k: r[k] + offset[k] for k in offset if k in r}})
        if rows:
            offset = {k: offset[k] + rows[-1].get(k, 0.0) for k in offset}
    return out


def markdown_table(rows: list[dict[str, float]], classes: list[str]) -> str:
    cols = [f"{c}_{m}" for c in classes for m in METRICS]
    runs = any("run" in r for r in rows)
    lines = ["| " + ("run | " if runs else "") + "minutes | CPU minutes | stage | step | " + " | ".join(cols) + " |",
             "|" + ("---:|" if runs else "") + "---:|---:|---:|---:|" + "---:|" * len(cols)]
    for r in rows:
        cells = [str(int(r["run"]))] if runs else []
        cells += [f"{r.get('minutes', float('nan')):.1f}", f"{r.get('cpu_minutes', float('nan')):.1f}",
                  str(int(r.get("stage", 0))), str(int(r.get("step", 0)))]
        cells += [f"{r[c]:.3f}" if not math.isnan(r[c]) else "-" for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, float]], classes: list[str], path: str | os.PathLike[str], x: str = "minutes",
         title: str = "learning curve", size: tuple[int, int] = (640, 400)) -> None:
    """Metric (0..1) against `x` minutes, one line per class x metric, OpenCV only."""
    w, h = size
    left, right, top, bottom = 56, 150, 34, 44
    img = np.full((h, w, 3), 255, np.uint8)
    xs = [float(r[x]) for r in rows]
    x_max = max(xs + [1.0])
    def px(xv: float, yv: float) -> tuple[int, int]:
        return (int(left + (w - left - right) * xv / x_max), int(h - bottom - (h - top - bottom) * yv))
    grey, black = (200, 200, 200), (40, 40, 40)
    for v in np.linspace(0, 1, 6):
        cv2.line(img, px(0, v), px(x_max, v), grey, 1)
        cv2.putText(img, f"{v:.1f}", (8, px(0, v)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, black, 1, cv2.LINE_AA)
    step = 10 if x_max > 30 else 5 if x_max > 10 else 1
    for t in np.arange(0, x_max + 1e-9, step):
        cv2.putText(img, f"{t:g}", (px(t, 0)[0] - 6, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, px(0, 0), px(x_max, 1), black, 1)
    cv2.putText(img, f"training {x.replace('_', ' ')}", (w // 2 - 90, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, black, 1,
                cv2.LINE_AA)
    cv2.putText(img, title, (left, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, black, 1, cv2.LINE_AA)
    colours = [(200, 90, 30), (40, 140, 240), (60, 170, 60), (150, 60, 160), (30, 30, 200), (120, 120, 0)]
    k = 0
    for c in classes:
        for m in METRICS:
            col = colours[k % len(colours)]
            pts = [px(float(r[x]), float(r[f"{c}_{m}"])) for r in rows if not math.isnan(r[f"{c}_{m}"])]
            for a, b in zip(pts, pts[1:]):
                cv2.line(img, a, b, col, 2, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, p, 3, col, -1, cv2.LINE_AA)
            y = top + 18 * k + 10
            cv2.line(img, (w - right + 10, y), (w - right + 30, y), col, 2)
            cv2.putText(img, f"{c} {m}", (w - right + 36, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.42, black, 1, cv2.LINE_AA)
            k += 1
    write_picture(path, img, flag="--curve")
