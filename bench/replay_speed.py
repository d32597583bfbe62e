"""Replay-selection throughput: choosing a buffer (motion queries of every labelled object, per keyframe)
against plain inference over the same keyframes, side by side in one run. Prints one JSON line.

Selection runs the model over each candidate sequence in time order, as inference does, and adds the
Hungarian matching of the labels and the query read-out; the `diversity` strategy also keeps per-frame
encoder features. The ratios say what selection costs on top of a pass the vehicle makes anyway.

    .venv/bin/python bench/replay_speed.py --model BASE.pt [--sequences 4] [--keyframes 20] [--size 2] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--keyframes", type=int, default=20)
    p.add_argument("--size", type=int, default=2, help="buffer size to choose")
    p.add_argument("--seed", type=int, default=950)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    import torch

    from edge_omen.continual.step import choose_buffer
    from edge_omen.model.checkpoint import load_checkpoint
    from edge_omen.model.inference import predict_sequence
    from edge_omen.sim.generate import DatasetSpec, generate_dataset
    from edge_omen.sim.rig import preset

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="replay-speed-") as tmp:
        model = load_checkpoint(args.model)[0]
        classes = list(model.classes)
        seqs = sorted(Path(s.path) for s in generate_dataset(
            DatasetSpec(Path(tmp), args.sequences, args.seed, preset("surround"), classes=tuple(classes),
                        keyframes=args.keyframes), jobs=1, overwrite=True))
        keyframes = args.sequences * args.keyframes
        for _ in predict_sequence(model, seqs[0]):  # warm-up: the first calls allocate
            pass
        t0 = time.monotonic()
        for s in seqs:
            for _ in predict_sequence(model, s):
                pass
        infer_s = time.monotonic() - t0
        out: dict = {"bench": "replay_speed", "model": str(args.model), "sequences": args.sequences,
                     "keyframes": keyframes, "buffer": args.size,
                     "inference_ms_per_keyframe": round(1000 * infer_s / keyframes, 1)}
        for strategy in ("variance", "diversity"):
            t0 = time.monotonic()
            picks = choose_buffer(args.model, seqs, None, classes, classes, args.size, strategy=strategy)
            took = time.monotonic() - t0
            out[strategy] = {"ms_per_keyframe": round(1000 * took / keyframes, 1),
                             "keyframes_per_s": round(keyframes / took, 1),
                             "ratio_to_inference": round(took / infer_s, 2), "chosen": len(picks)}
    out["load_avg_1m"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
