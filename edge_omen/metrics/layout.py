"""av2's file layouts for ground truth and predictions: validation and flattening into arrays.

Ground truth (av2 `Sequences`): `{log_id: [frame, ...]}`, frames in time order, one per keyframe (0.5 s
apart). A frame is a dict of parallel arrays over its N boxes, in a world-fixed frame (`map`):

    timestamp_ns        int (or a string of digits)
    track_id            (N,)   ints or strings, unique within the frame
    name                (N,)   av2 category or project class (classes.canonical)
    translation_m       (N, 3) or (N, 2)   box centres
    ego_translation_m   (N, 3) / (N, 2) per box, as av2 writes it, or (3,) / (2,) for the whole frame
    size, yaw, velocity_m_per_s, label      optional, (N, 3), (N,), (N, 2|3), (N,): carried, not used
    ego_frame_translation_m                 optional (3,) / (2,), edge-omen's extension: the ego position
                                            of a frame even when it has no boxes

Predictions (av2 `ForecastSequences`): `{log_id: {timestamp_ns: [agent, ...]}}`, same frame, an agent
being a dict with

    current_translation_m   (2,) or (3,)
    prediction_m            (K, T, 2)  K modes sorted by mode score, descending
    score                   (K,)       mode scores
    detection_score         float
    name                    class
    track_id (or instance_id)   optional, needed only for AMOTA

Arrays may be numpy arrays or (JSON) lists; timestamps integers or strings of digits. Anything else is
rejected with a BadInput naming the log, the frame and the field. Only x and y are used anywhere.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import BadInput, require_file, unreadable
from .classes import AV2_CATEGORIES, canonical

CATEGORY_INDEX: dict[str, int] = {c: i for i, c in enumerate(AV2_CATEGORIES)}

_GT_REQUIRED = ("timestamp_ns", "track_id", "name", "translation_m", "ego_translation_m")
_PRED_REQUIRED = ("current_translation_m", "prediction_m", "score", "detection_score", "name")


@dataclass
class GroundTruth:
    """Every GT box of every frame, flattened. Frames keep the input order (log by log, in time order);
    boxes keep their order within a frame."""

    logs: list[str]
    frame_log: np.ndarray  # (F,) index into logs
    frame_ts: np.ndarray  # (F,) int64 timestamp_ns
    frame_ego: np.ndarray  # (F, 2) ego xy; nan where a frame has neither boxes nor ego_frame_translation_m
    frame_start: np.ndarray  # (F + 1,) boxes of frame f are frame_start[f]:frame_start[f + 1]
    box_frame: np.ndarray  # (B,) frame index
    box_track: np.ndarray  # (B,) int, unique per (log, track_id)
    box_cat: np.ndarray  # (B,) index into AV2_CATEGORIES
    box_xy: np.ndarray  # (B, 2)
    box_ego: np.ndarray  # (B, 2) the box's own ego_translation_m
    track_names: list[tuple[str, str]]  # box_track -> (log, str(track_id))

    @property
    def num_frames(self) -> int:
        return len(self.frame_ts)

    def frame_index(self) -> dict[tuple[str, int], int]:
        return {(self.logs[lg], int(t)): f for f, (lg, t) in enumerate(zip(self.frame_log, self.frame_ts))}

    def successor(self, steps: int) -> np.ndarray:
        """(B,) index of the same track's box `steps` frames later in the same log, or -1."""
        n_tracks = len(self.track_names) + 1
        key = self.box_frame.astype(np.int64) * n_tracks + self.box_track
        order = np.argsort(key, kind="stable")
        sorted_key = key[order]
        target_frame = self.box_frame + steps
        valid = target_frame < self.num_frames
        valid[valid] = self.frame_log[target_frame[valid]] == self.frame_log[self.box_frame[valid]]
        want = target_frame.astype(np.int64) * n_tracks + self.box_track
        pos = np.searchsorted(sorted_key, want)
        pos = np.minimum(pos, len(sorted_key) - 1)
        found = valid & (len(sorted_key) > 0)
        if len(sorted_key):
            found &= sorted_key[pos] == want
        out = np.full(len(key), -1, dtype=np.int64)
        out[found] = order[pos[found]]
        return out


@dataclass
class Predictions:
    """Every predicted agent at a GT frame, flattened in (GT frame order, list order): av2's order."""

    frame: np.ndarray  # (P,) GT frame index
    cat: np.ndarray  # (P,) index into AV2_CATEGORIES
    score: np.ndarray  # (P,) detection score
    xy: np.ndarray  # (P, 2) current position
    modes: list[np.ndarray]  # P arrays (K, T, 2)
    mode_scores: list[np.ndarray]  # P arrays (K,)
    track: np.ndarray  # (P,) int track code (per log), -1 when the agent has no track id
    index_in_frame: np.ndarray  # (P,) position in its frame's list (for messages)
    has_tracks: bool  # every agent carries a track id
    dropped_frames: int  # prediction frames with no GT frame (av2 ignores them)
    source: str = "predictions"  # for messages

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, keep: np.ndarray) -> Predictions:
        idx = np.flatnonzero(keep) if keep.dtype == bool else keep
        return Predictions(self.frame[idx], self.cat[idx], self.score[idx], self.xy[idx],
                           [self.modes[i] for i in idx], [self.mode_scores[i] for i in idx], self.track[idx],
                           self.index_in_frame[idx], self.has_tracks, self.dropped_frames, self.source)

    def where(self, i: int, gt: GroundTruth) -> str:
        """Names prediction i for an error message."""
        f = int(self.frame[i])
        return (f"{self.source}: log {gt.logs[int(gt.frame_log[f])]!r} timestamp_ns {int(gt.frame_ts[f])} "
                f"agent {int(self.index_in_frame[i])}")

    def stacked_modes(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(P, K_max, steps, 2) mode points (nan-padded) and (P, K_max) mode scores (-inf-padded)."""
        k_max = max((m.shape[0] for m in self.modes), default=1)
        out = np.full((len(self.modes), k_max, steps, 2), np.nan)
        sc = np.full((len(self.modes), k_max), -np.inf)
        for i, (m, s) in enumerate(zip(self.modes, self.mode_scores)):
            out[i, : m.shape[0]] = m[:, :steps]
            sc[i, : m.shape[0]] = s
        return out, sc


def to_jsonable(x: Any) -> Any:
    """A layout (numpy arrays, numpy scalars, int keys) as plain JSON-ready Python values."""
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def load_json(path: str | os.PathLike[str], what: str) -> Any:
    p = Path(path)
    require_file(p, what)  # not a device or a FIFO, which would be read without end
    try:
        with open(p, "rb") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise BadInput(f"{p}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except OSError as e:
        raise unreadable(e, p, what) from None
    except UnicodeDecodeError as e:
        raise BadInput(f"cannot read {what} {p}: {e}") from None


def _require(record: object, where: str, fields: tuple[str, ...], what: str) -> None:
    if not isinstance(record, Mapping):
        raise BadInput(f"{where} is not an object")
    missing = [k for k in fields if k not in record]
    if missing:
        raise BadInput(f"{where}: missing field {missing[0]!r}", f"{what} needs " + ", ".join(fields))


def _timestamp(v: object, where: str) -> int:
    if isinstance(v, (bool, np.bool_)):
        raise BadInput(f"{where}: timestamp_ns {v!r} is not an integer")
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, str) and v.strip().lstrip("-").isdigit():
        return int(v.strip())
    raise BadInput(f"{where}: timestamp_ns {v!r} is not an integer")


def _array(v: object, where: str, field: str, shape: tuple[int | None, ...], alt: tuple[int | None, ...] = (),
           shape_text: str = "") -> np.ndarray:
    """A finite float array of `shape` (None = any size; `alt` = another accepted shape)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInput(f"{where}: field {field!r} is not an array of numbers") from None
    for want in (shape, alt):
        if want and a.ndim == len(want) and all(w is None or w == s for w, s in zip(want, a.shape)):
            break
    else:
        wanted = shape_text or " or ".join("(" + ", ".join("N" if w is None else str(w) for w in s) + ")"
                                           for s in (shape, alt) if s)
        raise BadInput(f"{where}: field {field!r} has shape {a.shape}, expected {wanted}")
    if a.size and not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise BadInput(f"{where}: field {field!r} holds a non-finite value at index {tuple(int(i) for i in bad)}")
    return a


def _ego(v: object, where: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """ego_translation_m: (N, 2|3) per box (av2) or (2|3,) for the frame -> (N, 2) per box and the
    frame's (2,) (nan when the frame has no boxes and gives no frame-level position)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInput(f"{where}: field 'ego_translation_m' is not an array of numbers") from None
    if not np.isfinite(a).all():
        raise BadInput(f"{where}: field 'ego_translation_m' holds a non-finite value")
    if a.ndim == 1 and a.shape[0] in (2, 3):
        return np.broadcast_to(a[:2], (n, 2)), a[:2].copy()
    if a.ndim == 2 and a.shape[0] == n and a.shape[1] in (2, 3):
        return a[:, :2], (a[0, :2].copy() if n else np.full(2, np.nan))
    if a.size == 0 and n == 0:
        return np.zeros((0, 2)), np.full(2, np.nan)
    raise BadInput(f"{where}: field 'ego_translation_m' has shape {a.shape}, expected ({n}, 3) or (3,)")


def _column(v: object, where: str, field: str, n: int) -> list[Any]:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)):
        raise BadInput(f"{where}: field {field!r} is not a list")
    if len(v) != n:
        raise BadInput(f"{where}: field {field!r} has {len(v)} entries, translation_m has {n}")
    return list(v)


def _track_key(v: object, where: str) -> str:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer, str)):
        raise BadInput(f"{where}: track id {v!r} is not an integer or a string")
    return str(v)


def load_ground_truth(obj: object, source: str = "ground truth") -> GroundTruth:
    """Validate av2-layout ground truth and flatten it (see the module docstring)."""
    if not isinstance(obj, Mapping):
        raise BadInput(f"{source}: expected an object {{log_id: [frame, ...]}}, got {type(obj).__name__}")
    logs: list[str] = []
    frame_log, frame_ts, frame_ego, frame_start = [], [], [], [0]
    box_track, box_cat, box_xy, box_ego = [], [], [], []
    tracks: dict[tuple[str, str], int] = {}
    for log, frames in obj.items():
        log = str(log)
        if not isinstance(frames, (list, tuple)):
            raise BadInput(f"{source}: log {log!r} is not a list of frames")
        li = len(logs)
        logs.append(log)
        last_ts: int | None = None
        for fi, fr in enumerate(frames):
            where = f"{source}: log {log!r} frame {fi}"
            _require(fr, where, _GT_REQUIRED, "a GT frame")
            ts = _timestamp(fr["timestamp_ns"], where)
            where = f"{source}: log {log!r} frame {fi} (timestamp_ns {ts})"
            if last_ts is not None and ts <= last_ts:
                raise BadInput(f"{where}: timestamps must increase within a log (previous frame: {last_ts})")
            last_ts = ts
            raw = fr["translation_m"]
            if isinstance(raw, (list, tuple)) and len(raw) == 0:
                xy = np.zeros((0, 2))
            else:
                xy = _array(raw, where, "translation_m", (None, 3), (None, 2))
            n = len(xy)
            ids = _column(fr["track_id"], where, "track_id", n)
            names = _column(fr["name"], where, "name", n)
            ego, fego = _ego(fr["ego_translation_m"], where, n)
            for opt, shape, alt in (("size", (n, 3), ()), ("yaw", (n,), ()), ("velocity_m_per_s", (n, 3), (n, 2)),
                                    ("label", (n,), ())):
                if opt in fr and fr[opt] is not None:
                    _array(fr[opt], where, opt, shape if n else (None,), alt if n else (None, 3))
            if fr.get("ego_frame_translation_m") is not None:
                fego = _array(fr["ego_frame_translation_m"], where, "ego_frame_translation_m", (3,), (2,))[:2]
            seen: set[str] = set()
            for j in range(n):
                tk = _track_key(ids[j], f"{where} box {j}")
                if tk in seen:
                    raise BadInput(f"{where}: track_id {tk!r} appears twice in one frame")
                seen.add(tk)
                box_track.append(tracks.setdefault((log, tk), len(tracks)))
                box_cat.append(CATEGORY_INDEX[canonical(names[j], f"{where} box {j} field 'name'")])
            box_xy.append(xy[:, :2])
            box_ego.append(np.asarray(ego)[:, :2])
            frame_log.append(li)
            frame_ts.append(ts)
            frame_ego.append(fego)
            frame_start.append(frame_start[-1] + n)
    starts = np.asarray(frame_start, dtype=np.int64)
    counts = np.diff(starts)
    return GroundTruth(
        logs=logs,
        frame_log=np.asarray(frame_log, dtype=np.int64),
        frame_ts=np.asarray(frame_ts, dtype=np.int64),
        frame_ego=np.asarray(frame_ego, dtype=np.float64).reshape(-1, 2),
        frame_start=starts,
        box_frame=np.repeat(np.arange(len(counts)), counts).astype(np.int64),
        box_track=np.asarray(box_track, dtype=np.int64),
        box_cat=np.asarray(box_cat, dtype=np.int64),
        box_xy=np.concatenate(box_xy).reshape(-1, 2) if box_xy else np.zeros((0, 2)),
        box_ego=np.concatenate(box_ego).reshape(-1, 2) if box_ego else np.zeros((0, 2)),
        track_names=[k for k, _ in sorted(tracks.items(), key=lambda kv: kv[1])],
    )


def load_predictions(obj: object, gt: GroundTruth, source: str = "predictions") -> Predictions:
    """Validate av2-layout predictions and flatten those at GT frames, in av2's order (GT frame order,
    then list order). Predictions at timestamps (or logs) the GT does not have are counted and dropped."""
    if not isinstance(obj, Mapping):
        raise BadInput(f"{source}: expected an object {{log_id: {{timestamp_ns: [agent, ...]}}}}, "
                       f"got {type(obj).__name__}")
    by_frame: dict[int, tuple[str, list[Any]]] = {}
    index = gt.frame_index()
    dropped = 0
    for log, frames in obj.items():
        log = str(log)
        if not isinstance(frames, Mapping):
            raise BadInput(f"{source}: log {log!r} is not an object {{timestamp_ns: [agent, ...]}}")
        for ts_key, agents in frames.items():
            ts = _timestamp(ts_key, f"{source}: log {log!r} key {ts_key!r}")
            where = f"{source}: log {log!r} timestamp_ns {ts}"
            if not isinstance(agents, (list, tuple)):
                raise BadInput(f"{where} is not a list of agents")
            f = index.get((log, ts))
            if f is None:
                dropped += 1
                continue
            if f in by_frame:
                raise BadInput(f"{where} appears twice")
            by_frame[f] = (where, list(agents))
    if dropped and not by_frame:  # scored, this would be a silent 0: wrong files, not a bad model
        some = next(iter(obj))
        raise BadInput(f"{source}: none of its {dropped} frames is a GT frame (log {str(some)!r} and its "
                       f"timestamps are not in the ground truth, whose logs are {gt.logs[:3]})",
                       "give the predictions of the same sequences the ground truth was made from")
    frame, cat, score, xy, modes, mscores, track, pos = [], [], [], [], [], [], [], []
    tracks: dict[tuple[int, str], int] = {}
    all_tracked = True
    for f in sorted(by_frame):
        where_f, agents = by_frame[f]
        seen: set[str] = set()
        for ai, a in enumerate(agents):
            where = f"{where_f} agent {ai}"
            _require(a, where, _PRED_REQUIRED, "a predicted agent")
            cur = _array(a["current_translation_m"], where, "current_translation_m", (2,), (3,))
            m = _array(a["prediction_m"], where, "prediction_m", (None, None, 2), shape_text="(K, T, 2)")
            if m.shape[0] < 1 or m.shape[1] < 1:
                raise BadInput(f"{where}: field 'prediction_m' has shape {m.shape}: needs at least one mode "
                               "and one step")
            s = _array(a["score"], where, "score", (m.shape[0],))
            ds = a["detection_score"]
            if isinstance(ds, (bool, np.bool_)) or not isinstance(ds, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(float(ds)):
                raise BadInput(f"{where}: field 'detection_score' {ds!r} is not a finite number")
            tid = a.get("track_id", a.get("instance_id"))
            if tid is None:
                all_tracked = False
                track.append(-1)
            else:
                tk = _track_key(tid, where)
                if tk in seen:
                    raise BadInput(f"{where}: track_id {tk!r} appears twice in one frame")
                seen.add(tk)
                track.append(tracks.setdefault((int(gt.frame_log[f]), tk), len(tracks)))
            cat.append(CATEGORY_INDEX[canonical(a["name"], f"{where} field 'name'")])
            frame.append(f)
            pos.append(ai)
            score.append(float(ds))
            xy.append(cur[:2])
            modes.append(m)
            mscores.append(s)
    return Predictions(
        frame=np.asarray(frame, dtype=np.int64),
        cat=np.asarray(cat, dtype=np.int64),
        score=np.asarray(score, dtype=np.float64),
        xy=np.asarray(xy, dtype=np.float64).reshape(-1, 2),
        modes=modes,
        mode_scores=mscores,
        track=np.asarray(track, dtype=np.int64),
        index_in_frame=np.asarray(pos, dtype=np.int64),
        has_tracks=all_tracked,
        dropped_frames=dropped,
        source=source,
    )
