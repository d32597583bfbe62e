"""Replay-buffer selection (method.md §3): which sequences the next steps keep for each learned class.

Quotas: N_replay split over all learned classes, P = floor(N / |C|) each; the remainder goes to the
latest step's classes (split evenly among them); what is left again goes, one each, to the latest
classes with the fewest labelled objects among the candidates (**ours**: "lowest frequencies" read
within the latest classes). 30 over car, pedestrian, truck, trailer (trailer latest) -> 7 / 7 / 7 / 9.

Within a class's quota, a strategy picks among the candidates that hold that class:
* variance (OMEN): the P highest s_{k,c} = sum_j ||q_j - mean_c||^2 (SS, favours many moving objects);
* std = sqrt(SS / n), mad = (1/n) sum_j ||q_j - mean_c||_1 / D (**ours**; both favour one odd object);
* random: seeded, uniform;
* label-distribution (CL-DETR, per-class form): the sequences at the quantiles of the per-sequence
  object counts of the class, so the buffer keeps the data's distribution of how many objects a
  sequence holds (**ours**);
* diversity (CoDEPS / DINOv3 style): greedily the candidate whose mean Chamfer cosine similarity of
  per-frame image features to the buffer so far is lowest (the first: lowest to all candidates of the
  class) (**ours**: mean over the buffer, the model's encoder instead of DINOv3).
A sequence is chosen at most once (**ours**). Classes choose rarest first (fewest candidate sequences)
so a rare class is not left without any (**ours**); slots a class cannot fill (too few sequences hold
it) go round the latest classes, then the others by ascending object count (**ours**).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Mapping, Sequence

import numpy as np

from ..errors import BadInput
from .queries import SequenceQueries

Strategy = Literal["variance", "std", "mad", "random", "label-distribution", "diversity"]
STRATEGIES: tuple[str, ...] = ("variance", "std", "mad", "random", "label-distribution", "diversity")


@dataclass(frozen=True)
class Choice:
    """One buffer slot: the sequence, the class it was chosen for, and its score under the strategy."""

    sequence: Path
    sequence_id: str
    cls: str
    score: float


def quotas(size: int, classes: Sequence[str], latest: Sequence[str], frequency: Mapping[str, int]) -> dict[str, int]:
    """How many buffer sequences each class gets (see the module docstring)."""
    if size < 0 or not classes:
        raise BadInput(f"cannot split a buffer of {size} sequences over classes {list(classes)}")
    latest = [c for c in classes if c in latest] or [classes[-1]]
    per, rest = divmod(size, len(classes))
    out = {c: per for c in classes}
    share, again = divmod(rest, len(latest))
    for c in latest:
        out[c] += share
    rarest = sorted(latest, key=lambda c: (frequency.get(c, 0), -list(classes).index(c)))
    for c in rarest[:again]:
        out[c] += 1
    return out


def class_means(cands: Sequence[SequenceQueries], classes: Sequence[str]) -> dict[str, np.ndarray | None]:
    """The mean motion query of each class over every labelled object of every candidate."""
    out: dict[str, np.ndarray | None] = {}
    for c in classes:
        q = [s.of(c) for s in cands]
        q = [x for x in q if len(x)]
        out[c] = np.concatenate(q).astype(np.float64).mean(axis=0) if q else None
    return out


def deviation_score(queries: np.ndarray, mean: np.ndarray, kind: str) -> float:
    """SS, STD or MAD of one sequence's queries (n, D) of a class around the class mean (D,); 0 without any
    (a sequence whose objects of the class the model matched none of shows no variety to prefer it for)."""
    n = len(queries)
    if n == 0:
        return 0.0
    diff = queries.astype(np.float64) - mean
    ss = float((diff ** 2).sum())
    if kind == "variance":
        return ss
    if kind == "std":
        return float(np.sqrt(ss / n))
    if kind == "mad":
        return float(np.abs(diff).sum() / (n * diff.shape[1]))
    raise BadInput(f"unknown deviation score {kind!r}")


def chamfer_similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer cosine similarity of two sets of frame features (n, D), (m, D)."""
    an = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    bn = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    s = an @ bn.T  # (n, m)
    return float(0.5 * (s.max(axis=1).mean() + s.max(axis=0).mean()))


class _Picker:
    """Ranks the candidates holding one class under one strategy; picks from what is still available."""

    def __init__(self, cands: Sequence[SequenceQueries], classes: Sequence[str], strategy: str, seed: int) -> None:
        if strategy not in STRATEGIES:
            raise BadInput(f"unknown replay strategy {strategy!r}", "one of " + ", ".join(STRATEGIES))
        self.cands, self.strategy = cands, strategy
        self.scores: dict[str, np.ndarray] = {}
        if strategy in ("variance", "std", "mad"):
            means = class_means(cands, classes)
            for c in classes:
                m = means[c]
                self.scores[c] = np.array([deviation_score(s.of(c), m, strategy) if m is not None else 0.0
                                           for s in cands])
        elif strategy == "random":
            for i, c in enumerate(classes):
                draw = np.random.default_rng([seed, i]).random(len(cands))
                by_id = np.argsort([s.sequence_id for s in cands], kind="stable")
                score = np.empty(len(cands))
                score[by_id] = draw  # the same sequence gets the same draw whatever the input order
                self.scores[c] = np.where([s.count(c) > 0 for s in cands], score, np.nan)
        elif strategy == "label-distribution":
            for c in classes:
                self.scores[c] = np.array([float(s.count(c)) if s.count(c) else np.nan for s in cands])
        else:
            missing = [s.sequence_id for s in cands if s.features is None]
            if missing:
                raise BadInput(f"the diversity strategy needs image features; missing for {missing[:3]}")
            k = len(cands)
            self.sim = np.eye(k)
            for i in range(k):
                for j in range(i + 1, k):
                    self.sim[i, j] = self.sim[j, i] = chamfer_similarity(cands[i].features, cands[j].features)  # type: ignore[arg-type]

    def holders(self, c: str, available: set[int]) -> list[int]:
        return sorted((k for k in available if self.cands[k].count(c) > 0), key=lambda k: self.cands[k].sequence_id)

    def pick(self, c: str, n: int, available: set[int], chosen: list[int]) -> list[tuple[int, float]]:
        pool = self.holders(c, available)
        n = min(n, len(pool))
        if n <= 0:
            return []
        if self.strategy == "label-distribution":
            ranked = sorted(pool, key=lambda k: (self.scores[c][k], self.cands[k].sequence_id))
            idx = [int((i + 0.5) * len(ranked) / n) for i in range(n)]  # quantiles: distinct since n <= len
            return [(ranked[i], float(self.scores[c][ranked[i]])) for i in idx]
        if self.strategy == "diversity":
            out: list[tuple[int, float]] = []
            taken = list(chosen)
            everyone = self.holders(c, set(range(len(self.cands))))
            for _ in range(n):
                left = [k for k in pool if k not in {o for o, _ in out}]
                ref = taken or everyone
                sims = [float(np.mean([self.sim[k, r] for r in ref if r != k] or [0.0])) for k in left]
                best = int(np.argmin(sims))
                out.append((left[best], 1.0 - sims[best]))
                taken.append(left[best])
            return out
        ranked = sorted(pool, key=lambda k: -self.scores[c][k])  # stable: ties by sequence id
        return [(k, float(self.scores[c][k])) for k in ranked[:n]]


def select(cands: Sequence[SequenceQueries], classes: Sequence[str], latest: Sequence[str], size: int,
           strategy: str = "variance", seed: int = 0) -> list[Choice]:
    """The new buffer: at most `size` distinct sequences, each chosen for one class."""
    classes = list(classes)
    freq = {c: sum(s.count(c) for s in cands) for c in classes}
    quota = quotas(size, classes, latest, freq)
    picker = _Picker(cands, classes, strategy, seed)
    available = set(range(len(cands)))
    chosen: list[tuple[int, str, float]] = []
    everyone = set(range(len(cands)))
    order = sorted(classes, key=lambda c: (len(picker.holders(c, everyone)), classes.index(c)))
    unfilled = 0
    for c in order:
        got = picker.pick(c, quota[c], available, [k for k, _, _ in chosen])
        chosen += [(k, c, s) for k, s in got]
        available -= {k for k, _ in got}
        unfilled += quota[c] - len(got)
    refill = [c for c in classes if c in latest] + sorted((c for c in classes if c not in latest),
                                                         key=lambda c: (freq[c], classes.index(c)))
    while unfilled > 0:
        progressed = False
        for c in refill:
            if unfilled <= 0:
                break
            got = picker.pick(c, 1, available, [k for k, _, _ in chosen])
            if got:
                chosen += [(got[0][0], c, got[0][1])]
                available.discard(got[0][0])
                unfilled -= 1
                progressed = True
        if not progressed:
            break  # fewer candidate sequences hold any class than the buffer has slots
    return [Choice(cands[k].path, cands[k].sequence_id, c, s) for k, c, s in chosen]
