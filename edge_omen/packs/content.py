"""What a pack's payload must satisfy on its own, wherever it is checked.

The fleet runs these checks on the source files before it signs (build), so a pack every vehicle
would refuse is never made; the vehicle runs them again on the staged files after verifying the
signature (ingest, and `pack verify`), because it trusts no builder. Checks that need the vehicle's
state (its classes, the sequences it holds) stay in ingest.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from ..errors import BadInput
from ..metrics.classes import AV2_CATEGORIES
from ..sequence.reader import SequenceReader
from ..store.labels import from_json as label_set_from_json
from .manifest import Manifest, PackRejected


def check_content(m: Manifest, files: Mapping[str, Path]) -> None:
    """Raise PackRejected for the first problem in manifest `m` with payload path -> file `files`."""
    if m.kind == "base":
        if m.new_classes:
            raise PackRejected("malformed_manifest", "a base pack declares its classes in `classes`, not new_classes")
        _check_model(m, files)
        allowed = set(m.classes)
    else:
        if m.kind == "class" and not m.new_classes:
            raise PackRejected("malformed_manifest", "a class pack declares no new classes")
        for c in m.new_classes:
            if c.name in m.classes:
                raise PackRejected("unknown_class", f"new class {c.name!r} is already one of the vehicle's")
            if c.av2 not in AV2_CATEGORIES:
                raise PackRejected("unknown_class", f"new class {c.name!r} maps to {c.av2!r}, not an av2 category",
                                   "name its av2 category: --new-class NAME=AV2_CATEGORY")
        allowed = {c.name for c in m.new_classes}
    for f in m.files:
        if f.role in ("train", "replay", "validation"):
            _check_sequence(files[f.path], f.path, allowed)
        elif f.role == "labels":
            _check_labels(files[f.path], f.path, allowed)
        elif f.role == "masks" and f.sequence_sha256 is None:
            raise PackRejected("malformed_manifest", f"{f.path}: masks must name their sequence's SHA-256")
        elif f.role == "segmenter":
            _check_segmenter(files[f.path], f.path)


def _check_model(m: Manifest, files: Mapping[str, Path]) -> None:
    from ..model.checkpoint import read_meta

    models = m.files_with("model")
    if len(models) != 1:
        raise PackRejected("malformed_manifest", f"a base pack holds exactly one model, not {len(models)}")
    try:
        meta = read_meta(files[models[0].path])
    except BadInput as e:
        raise PackRejected("bad_model", f"{models[0].path}: {e}") from None
    if tuple(meta.classes) != m.classes:
        raise PackRejected("wrong_taxonomy", f"the model's classes {meta.classes} differ from the manifest's "
                           f"{list(m.classes)}")


def _check_segmenter(path: Path, name: str) -> None:
    """A YOLO-seg ONNX export the vehicle's runtime can load (graph, names, input size, layout): a file
    that is not would first fail in a training step, long after the pack was taken in."""
    from ..segment.onnx_meta import parse_onnx
    from ..segment.yolo import yolo_seg_info

    try:
        yolo_seg_info(parse_onnx(path.read_bytes(), where=name), Path(name))
    except OSError as e:
        raise PackRejected("bad_segmenter", f"cannot read {name}: {e.strerror}") from None
    except BadInput as e:
        raise PackRejected("bad_segmenter", e.message, e.hint) from None


def _check_sequence(path: Path, name: str, allowed: set[str]) -> None:
    """Complete and readable, annotations finite with positive sizes, annotated for `allowed` classes only."""
    try:
        reader = SequenceReader(path)
        labelled = set(reader.meta.annotated_classes)
        if not labelled <= allowed:
            raise PackRejected("unknown_class", f"{name} is annotated for {sorted(labelled - allowed)}, which the "
                               f"manifest does not declare")
        for kf in reader.keyframes(with_images=False, with_gt=False):
            for b in kf.boxes or ():
                problems = b.problems()
                if problems:
                    raise PackRejected("bad_annotation", f"{name} keyframe {kf.index}, track {b.track_id}: "
                                       + "; ".join(problems))
                if b.label not in labelled:
                    raise PackRejected("unknown_class", f"{name} keyframe {kf.index} has a {b.label!r} box, not among "
                                       f"its annotated classes {sorted(labelled)}")
        state = reader.scan_state
    except PackRejected:
        raise
    except BadInput as e:
        raise PackRejected("unreadable_sequence", f"{name}: {e}") from None
    if state is None or not state.complete:
        raise PackRejected("unreadable_sequence", f"{name} is torn ({state.tail_problem if state else 'unread'})",
                           "salvage it with `edge-omen seq recover` and pack the recovered file")


def _check_labels(path: Path, name: str, allowed: set[str]) -> None:
    try:
        ls = label_set_from_json(json.loads(path.read_text()), name)
    except (ValueError, UnicodeDecodeError) as e:
        raise PackRejected("bad_annotation", f"{name} is not JSON: {e}") from None
    except BadInput as e:
        raise PackRejected("bad_annotation", str(e)) from None
    if not set(ls.classes) <= allowed:
        raise PackRejected("unknown_class", f"{name} labels {sorted(set(ls.classes) - allowed)}, "
                           f"not declared as new classes")
