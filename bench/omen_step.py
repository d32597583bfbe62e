"""One real incremental step on the simulated world: the base model + a new class, with OMEN and with plain
fine-tuning (and any other method), the same epochs each; mAP_f of every class before and after, the
filter's counts and every phase's time. Prints one JSON line.

The step's data D^1 is annotated for the new class only (other classes appear, unlabelled); the held-out
validation sequences are annotated for every class. The first replay buffer is chosen the way the fleet
would choose it from the base data D^0 (variance of motion queries, with the base model), from
`--buffer-candidates` sequences of `--base-data`.

    .venv/bin/python bench/omen_step.py --model BASE.pt --base-data D0/ --new D1/ --val VAL/ [--segmenter M.onnx]
        [--new-class pedestrian] [--methods omen,forgetting] [--epochs 4,1] [--replay-size 30] [--replay-fraction 0.25] [--work DIR]
        [--oracle D1_ALL/] [--lr-scale 0.5]

A method may carry its own pseudo-label threshold, `omen@0.1` (default θ = 0.3, method.md): the paper's
θ ablation, one row per threshold, each in its own work folder; `omen@auto` calibrates θ per old class on
the replay buffer (edge_omen/continual/calibration.py).

`--oracle` adds a diagnostic row: plain fine-tuning (no replay) on the same scenes with the old classes'
*ground truth* standing in for the pseudo-labels, i.e. pseudo-labels of perfect recall and precision. The
folder holds the same worlds as --new (same simulator seed) annotated for every class. The gap between it
and plain fine-tuning is what the old-class labels on D^1 can save; OMEN's pseudo-labels reach it only as
far as the old model detects (bench/filter_quality.py: recall).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _scores(report: dict, classes: list[str]) -> dict:
    s = report["summary"]
    return {c: {k: (None if s[c][k] is None else round(100 * s[c][k], 2)) for k in ("mAP_f", "AP", "EPA", "AMOTA")}
            for c in classes if c in s}


def _ground_truth_of(classes: list[str]):
    """A label source that hands a sequence's own annotations of `classes` back as extra labels: the step
    drops the old classes' annotations of new data, and this puts them back, as a perfect pseudo-labeller."""
    from edge_omen.sequence.reader import SequenceReader
    from edge_omen.train.data import ExtraLabels

    def source(path, meta):
        kfs = SequenceReader(path).keyframes(with_images=False)
        return ExtraLabels({kf.timestamp_ns: [b for b in (kf.boxes or ()) if b.label in classes] for kf in kfs})

    return source


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--base-data", type=Path, required=True, help="D^0, where the first buffer comes from")
    p.add_argument("--new", type=Path, required=True, help="D^1, annotated for the new class only")
    p.add_argument("--val", type=Path, required=True, help="held-out sequences annotated for every class")
    p.add_argument("--segmenter", type=Path)
    p.add_argument("--masks", type=Path, help="precomputed masks folder instead of the segmenter")
    p.add_argument("--new-class", default="pedestrian")
    p.add_argument("--methods", default="omen,forgetting")
    p.add_argument("--epochs", default="4,1")
    p.add_argument("--replay-size", type=int, default=30)
    p.add_argument("--buffer-candidates", type=int, default=60)
    p.add_argument("--replay-fraction", type=float, default=0.25, help="replay's share of each stage-2 batch")
    p.add_argument("--clip-length", type=int, default=8)
    p.add_argument("--lr-scale", type=float, default=0.5,
                   help="the steps' learning rates against the base step's (edge-omen step --lr-scale)")
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--oracle", type=Path, help="--new's worlds annotated for every class: adds the oracle row")
    args = p.parse_args()

    import torch

    from edge_omen.continual.buffer import BufferEntry, buffer_label_source, read_manifest, write_manifest
    from edge_omen.continual.masks import masks_directory
    from edge_omen.continual.step import StepSpec, choose_buffer, run_step
    from edge_omen.model.checkpoint import load_checkpoint, read_meta
    from edge_omen.sequence.find import find_sequences
    from edge_omen.sequence.reader import SequenceReader
    from edge_omen.train.data import ExtraLabels
    from edge_omen.train.evaluation import evaluate_model

    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    old = read_meta(args.model).classes
    classes = [*old, args.new_class]
    val = find_sequences(args.val)
    e1, e2 = (int(v) for v in args.epochs.split(","))
    out: dict = {"bench": "omen_step", "model": str(args.model), "old_classes": old, "new_class": args.new_class,
                 "epochs": [e1, e2], "replay_fraction": args.replay_fraction, "clip_length": args.clip_length, "val_sequences": len(val), "new_sequences": len(find_sequences(args.new))}

    t0 = time.monotonic()
    before_file = args.work / "base_eval.json"
    if not before_file.exists():
        base_model = load_checkpoint(args.model)[0]
        before_file.write_text(json.dumps(evaluate_model(base_model, val, old).to_dict(), default=str))
    out["before"] = _scores(json.loads(before_file.read_text()), old)
    out["before_eval_s"] = round(time.monotonic() - t0, 1)

    manifest = args.work / "buffer0.json"  # the fleet's first buffer, from D^0 with the base model
    if not manifest.exists():
        t0 = time.monotonic()
        cands = find_sequences(args.base_data)[:args.buffer_candidates]
        gt_only = lambda path, meta: ExtraLabels({}, replace_classes=tuple(  # noqa: E731
            c for c in meta.annotated_classes if c not in old))
        picks = choose_buffer(args.model, cands, gt_only, old, old, args.replay_size)
        write_manifest(manifest, [BufferEntry(Path(c.sequence), c.sequence_id, c.cls, c.score, tuple(old)) for c in picks],
                       classes=old, size=args.replay_size, model=str(args.model), strategy="variance")
        out["buffer0_s"] = round(time.monotonic() - t0, 1)
    entries = read_manifest(manifest)

    rows = args.methods.split(",") + (["oracle"] if args.oracle else [])
    for row in rows:
        method, _, theta = row.partition("@")
        t0 = time.monotonic()
        if method == "oracle":
            spec = StepSpec(model=args.model, new=[args.oracle], new_classes=(args.new_class,), replay=[],
                            replay_labels=None, new_labels=_ground_truth_of(old), workdir=args.work / method,
                            method="forgetting", epochs_stage1=e1, epochs_stage2=e2, clip_length=args.clip_length,
                            lr_scale=args.lr_scale)
        else:
            spec = StepSpec(model=args.model, new=[args.new], new_classes=(args.new_class,),
                            replay=[e.sequence for e in entries], replay_labels=buffer_label_source(entries, classes),
                            workdir=args.work / row, method=method, segmenter=args.segmenter,
                            masks=masks_directory(args.masks) if args.masks else None, epochs_stage1=e1,
                            theta=float(theta) if theta not in ("", "auto") else StepSpec.theta,
                            calibrate_theta=theta == "auto",
                            epochs_stage2=e2, replay_size=args.replay_size, clip_length=args.clip_length,
                            lr_scale=args.lr_scale, replay_fraction=args.replay_fraction)
        result = run_step(spec)
        step_s = time.monotonic() - t0
        eval_file = args.work / f"{row}_eval.json"
        if not eval_file.exists():
            eval_file.write_text(json.dumps(evaluate_model(load_checkpoint(result.checkpoint)[0], val, classes).to_dict(),
                                            default=str))
        after = _scores(json.loads(eval_file.read_text()), classes)
        drops = {c: None if after[c]["mAP_f"] is None or out["before"][c]["mAP_f"] is None
                 else round(out["before"][c]["mAP_f"] - after[c]["mAP_f"], 2) for c in old}
        out[row] = {"after": after, "theta": result.theta or spec.theta, "mAP_f_drop": drops, "phase_seconds": result.phase_seconds,
                       "filter_stats": result.filter_stats, "step_wall_s": round(step_s, 1),
                       "buffer": {c: sum(b.cls == c for b in result.buffer) for c in classes},
                       "peak_rss_mb": result.peak_rss_mb, "lr": read_meta(result.checkpoint).train["lr"]}
    out["load_avg_1m"] = round(os.getloadavg()[0], 2)
    out["sequence_ids_new"] = [SequenceReader(s).meta.sequence_id for s in find_sequences(args.new)][:3]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
