"""The class mix and motion-profile mix of a set of sequences, with the metrics' profile rule.

For every ground-truth box within the evaluation range (50 m, strict) that has at least one future
keyframe, its future is the same track's centre in the following keyframes while it stays present,
cut at N steps; its profile (static / linear / non-linear) is `edge_omen.metrics.profiles.classify`
with the class speed of the class's av2 category, for N = 6 (3 s, av2) and N = 12 (6 s, the paper).
Counts are per (box, keyframe), as mAP_f counts ground truth.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from ..metrics.classes import canonical, class_speed
from ..metrics.profiles import PROFILES, Scaling, classify, scalar_at
from ..sequence.reader import SequenceReader

EVAL_RANGE_M = 50.0
HORIZONS = (6, 12)


@dataclass
class Mix:
    sequences: int = 0
    keyframes: int = 0
    boxes: Counter[str] = field(default_factory=Counter)  # per class, within range
    tracks: Counter[str] = field(default_factory=Counter)
    profiles: dict[int, dict[str, Counter[str]]] = field(default_factory=dict)  # horizon -> class -> profile
    layouts: Counter[str] = field(default_factory=Counter)
    looks: Counter[str] = field(default_factory=Counter)
    ego_plans: Counter[str] = field(default_factory=Counter)

    def to_dict(self) -> dict[str, object]:
        total = sum(self.boxes.values())
        out: dict[str, object] = {
            "sequences": self.sequences, "keyframes": self.keyframes, "boxes_within_50m": total,
            "classes": {c: {"boxes": n, "share": round(n / total, 4) if total else 0.0, "tracks": self.tracks[c]}
                        for c, n in self.boxes.most_common()},
            "layouts": dict(self.layouts), "looks": dict(self.looks), "ego_plans": dict(self.ego_plans),
        }
        for n, per_class in self.profiles.items():
            table = {}
            for c in (c for c, _ in self.boxes.most_common()):
                counts = per_class.get(c, Counter())
                seen = sum(counts.values())
                table[c] = {p: round(counts[p] / seen, 4) if seen else 0.0 for p in PROFILES} | {"boxes": seen}
            everything = sum((per_class.get(c, Counter()) for c in per_class), Counter())
            seen = sum(everything.values())
            table["all"] = {p: round(everything[p] / seen, 4) if seen else 0.0 for p in PROFILES} | {"boxes": seen}
            out[f"profiles_{n}_steps"] = table
        return out


def dataset_mix(paths: Iterable[str | os.PathLike[str]], horizons: tuple[int, ...] = HORIZONS,
                scaling: Scaling = "horizon") -> Mix:
    mix = Mix(profiles={n: {} for n in horizons})
    for path in paths:
        reader = SequenceReader(path)
        extra = reader.meta.extra
        mix.sequences += 1
        mix.layouts[extra.get("layout", "?")] += 1
        mix.looks[f"{extra.get('time_of_day', '?')}/{extra.get('weather', '?')}"] += 1
        mix.ego_plans[extra.get("ego_plan", "?")] += 1
        frames = []
        for kf in reader.keyframes(with_images=False, with_gt=True):
            boxes = kf.gt_boxes if kf.gt_boxes is not None else (kf.boxes or ())
            pose = kf.ego_pose.matrix()
            frames.append({b.track_id: (b.label, (pose @ np.array([*b.center, 1.0]))[:2],
                                        float(np.hypot(b.center[0], b.center[1]))) for b in boxes})
        mix.keyframes += len(frames)
        _count(mix, frames, horizons, scaling)
    return mix


def _count(mix: Mix, frames: list[dict[int, tuple[str, np.ndarray, float]]], horizons: tuple[int, ...],
           scaling: Scaling) -> None:
    seen_tracks: set[int] = set()
    for i, frame in enumerate(frames):
        for tid, (label, xy, dist) in frame.items():
            if not dist < EVAL_RANGE_M:
                continue
            mix.boxes[label] += 1
            if tid not in seen_tracks:
                seen_tracks.add(tid)
                mix.tracks[label] += 1
            future = []
            for j in range(i + 1, min(i + 1 + max(horizons), len(frames))):
                if tid not in frames[j]:
                    break
                future.append(frames[j][tid][1])
            if not future:
                continue
            speed = class_speed(canonical(label))
            for n in horizons:
                f = np.array(future[:n])
                steps = np.array([len(f)])
                thr = 1.0 + scalar_at(steps, n, scaling) * speed
                p = int(classify(xy[None], f[:1], f[-1:], steps, thr)[0])
                mix.profiles[n].setdefault(label, Counter())[PROFILES[p]] += 1


def markdown(mix: Mix) -> str:
    """The mix as the tables docs/sim.md shows."""
    d = mix.to_dict()
    lines = [f"{d['sequences']} sequences, {d['keyframes']} keyframes, {d['boxes_within_50m']} boxes within 50 m.", "",
             "| class | boxes | share | tracks |", "|---|---:|---:|---:|"]
    for c, v in d["classes"].items():  # type: ignore[union-attr]
        lines.append(f"| {c} | {v['boxes']} | {100 * v['share']:.1f} % | {v['tracks']} |")
    for n in HORIZONS:
        key = f"profiles_{n}_steps"
        if key not in d:
            continue
        lines += ["", f"Motion profiles, {n} steps ({n / 2:g} s), share of boxes with a future:", "",
                  "| class | static | linear | non-linear | boxes |", "|---|---:|---:|---:|---:|"]
        for c, v in d[key].items():  # type: ignore[union-attr]
            lines.append(f"| {c} | {100 * v['static']:.1f} % | {100 * v['linear']:.1f} % | "
                         f"{100 * v['non-linear']:.1f} % | {v['boxes']} |")
    return "\n".join(lines)
