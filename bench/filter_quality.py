"""How well the pseudo-label filter works, against the simulated ground truth. Prints one JSON line.

The old model pseudo-labels a step's sequences (annotated for other classes only); the filter then votes
with (a) the segmenter and (b) the simulator's own instance masks (a perfect segmenter, the upper
bound), on the same proposals. For each: the share of false-positive proposals it zero-weights and the
share of true positives it keeps (edge_omen/continual/quality.py), over all proposals and over those it
tested (first keyframe of each track), and the phase times.

    .venv/bin/python bench/filter_quality.py --model BASE.pt [--segmenter M.onnx] [--data DIR | --sequences 10 --seed 900]
        [--new-class pedestrian] [--theta 0.3] [--work DIR] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--segmenter", type=Path, help="default: the configured (shipped) one")
    p.add_argument("--data", type=Path, help="the step's sequences; default: generate --sequences of them")
    p.add_argument("--sequences", type=int, default=10)
    p.add_argument("--seed", type=int, default=900)
    p.add_argument("--new-class", default="pedestrian")
    p.add_argument("--theta", type=float, default=0.3)
    p.add_argument("--work", type=Path)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    import torch

    from edge_omen.config import SegmentConfig
    from edge_omen.continual.masks import ground_truth_masks
    from edge_omen.continual.quality import filter_quality
    from edge_omen.continual.step import StepSpec, pseudo_label_sets
    from edge_omen.model.checkpoint import read_meta
    from edge_omen.sequence.reader import SequenceReader
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset
    from edge_omen.sequence.find import find_sequences

    torch.set_num_threads(args.threads)
    work = args.work or Path(tempfile.mkdtemp(prefix="filter-quality-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    if args.data is None:
        args.data = work / "data"
        list(generate_dataset(DatasetSpec(args.data, args.sequences, args.seed, preset("surround"),
                                          classes=(args.new_class,)), jobs=1, overwrite=True))
    gen_s = time.monotonic() - t0
    seqs = find_sequences(args.data)
    meta = read_meta(args.model)
    old, max_range = meta.classes, meta.model_config.get("max_range_m", 60.0)  # recall over the cars the model can see
    masks_dir = work / "gt-masks"
    masks_dir.mkdir(exist_ok=True)
    masks = {}
    for s in seqs:
        sid = SequenceReader(s).meta.sequence_id
        masks[sid] = masks_dir / f"{sid}.npz"
        if not masks[sid].exists():
            ground_truth_masks(s, old, masks[sid])
    segmenter = args.segmenter or SegmentConfig().model
    result = {"bench": "filter_quality", "model": str(args.model), "segmenter": str(segmenter), "old_classes": old,
              "new_class": args.new_class, "sequences": len(seqs), "keyframes": 0, "theta": args.theta,
              "data": str(args.data), "generate_s": round(gen_s, 1)}
    for name, kw in (("with_segmenter", {"segmenter": segmenter}), ("with_gt_masks", {"masks": masks})):
        wd = work / name
        first = work / "with_segmenter" / "proposals"
        if name == "with_gt_masks" and first.exists() and not (wd / "proposals").exists():
            shutil.copytree(first, wd / "proposals")  # the same proposals, not computed again
        spec = StepSpec(model=args.model, new=seqs, new_classes=(args.new_class,), replay=[], replay_labels=None,
                        workdir=wd, theta=args.theta, **kw)
        label_sets, stats = pseudo_label_sets(spec)
        by_path = {s: ls for s, ls in zip(seqs, label_sets)}
        state = json.loads((wd / "step.json").read_text())
        result[name] = {"filter_stats": stats, "quality": filter_quality(by_path, range_m=max_range),
                        "seconds": {k: state["seconds"][k] for k in ("pseudo_label", "filter")}}
    result["keyframes"] = sum(len(ls.keyframes) for ls in label_sets)
    result["load_avg_1m"] = round(os.getloadavg()[0], 2)
    result["cpu_count"] = os.cpu_count()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
