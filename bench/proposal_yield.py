"""How many pseudo-labels each model would give at each threshold, on the same sequences. Prints one JSON line.

Pseudo-labelling keeps old-class detections scoring above a fixed theta (0.3 by default, as in the paper),
so a model whose scores sit lower proposes nothing, however well it ranks. This counts, per model, the
old-class detections above each theta over the sequences, with the score quantiles, so that a step's
models can be compared side by side (e.g. the base model against the model one incremental step made).

    .venv/bin/python bench/proposal_yield.py --models BASE.pt STEP1.pt --data DIR [--limit 10]
        [--thetas 0.05,0.1,0.2,0.3] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, nargs="+", required=True, help="checkpoints; the first is the baseline")
    p.add_argument("--data", type=Path, required=True, help="a folder of sequences")
    p.add_argument("--limit", type=int, default=10, help="the first N sequences by name")
    p.add_argument("--thetas", default="0.05,0.1,0.2,0.3")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    import torch

    from edge_omen.continual.proposals import propose
    from edge_omen.model.checkpoint import load_checkpoint
    from edge_omen.sequence.find import find_sequences

    torch.set_num_threads(max(1, args.threads))
    thetas = [float(t) for t in args.thetas.split(",")]
    sequences = find_sequences(args.data)[:args.limit]
    rows = []
    for path in args.models:
        model = load_checkpoint(path)[0]
        scores: dict[str, list[float]] = {}
        keyframes = 0
        for s in sequences:
            sp = propose(model, s, theta=0.0)  # everything that gets a track id, as pseudo-labelling sees it
            keyframes += len(sp.frames)
            for f in sp.frames:
                for q in f.proposals:
                    scores.setdefault(q.label, []).append(q.score)
        per_class = {}
        for c in model.classes:
            v = np.asarray(scores.get(c, []), dtype=np.float64)
            per_class[c] = {"above": {str(t): int((v > t).sum()) for t in thetas},
                            "quantiles": ({q: round(float(np.quantile(v, float(q))), 4)
                                           for q in ("0.5", "0.9", "0.99", "1.0")} if v.size else None)}
        rows.append({"model": str(path), "classes": list(model.classes), "keyframes": keyframes,
                     "per_class": per_class})
    base = rows[0]["per_class"]
    for r in rows[1:]:  # proposals against the first model's, class by class where both know it
        r["ratio_to_first"] = {c: {t: (round(v["above"][t] / base[c]["above"][t], 4) if base[c]["above"][t] else None)
                                   for t in v["above"]} for c, v in r["per_class"].items() if c in base}
    print(json.dumps({"bench": "proposal_yield", "data": str(args.data), "sequences": len(sequences),
                      "thetas": thetas, "models": rows}))


if __name__ == "__main__":
    from one_line_errors import run_main  # bench/, beside this script

    run_main("proposal_yield", main)
