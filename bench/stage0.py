"""Stage 0 or not: the same from-scratch car run with and without the image encoder trained alone first.

Both runs train on the base model's data (bench/base_model.py's folders: 200 sequences of seed 1, 12
held-out of seed 2) for the same CPU minutes with the base recipe's settings; "stage0" spends `--share`
of them in stage 0 (`edge-omen train --stage all`), "baseline" none (`--stage both`). Every snapshot
and each run's end are scored held out with the base model's decode-time NMS. Runs that finished are not
trained again. Prints ONE JSON line: both curves and, per snapshot, stage0 / baseline ratios.

    .venv/bin/python bench/stage0.py --workdir DIR [--minutes 30] [--share 0.2]   # ~75 min here (2 cores)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from base_model import NMS_RADIUS_M, TRAIN_DATA, VAL_DATA, edge_omen, generate  # noqa: E402

SETTINGS = ["--classes", "car", "--epochs", "30,30", "--lr", "1e-3,5e-4", "--batch-size", "2", "--clip-length", "8",
            "--clock", "cpu", "--seed", "0", "--threads", "2", "--cache-mb", "2048"]


def run(w: Path, name: str, minutes: float, stage_argv: list[str]) -> list[dict]:
    out = w / name / "model.pt"
    out.parent.mkdir(parents=True, exist_ok=True)
    if not out.is_file():
        edge_omen("train", "--data", str(w / "train"), "--out", str(out), *SETTINGS, *stage_argv,
                  "--max-minutes", f"{minutes:g}", "--snapshot-every", f"{minutes / 3:g}")
    snaps = Path(str(out) + ".snapshots")
    shutil.copyfile(out, snaps / "tendmin-stage2.pt")  # the end is scored beside the snapshots
    report = json.loads(edge_omen("eval", "--snapshots", str(snaps), "--data", str(w / "val"), "--classes", "car",
                                  "--nms-radius", NMS_RADIUS_M, "--json", "--out", str(w / name / "curve.md"),
                                  "--curve", str(w / name / "curve.png")))
    keep = ("cpu_minutes", "stage", "step", "car_AP", "car_mAP_f")
    return [{k: round(r[k], 4) if isinstance(r[k], float) else r[k] for k in keep} for r in report["rows"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, required=True, help="data, both runs and their curves go here")
    ap.add_argument("--minutes", type=float, default=30.0, help="CPU minutes of each run")
    ap.add_argument("--share", type=float, default=0.2, help="of the minutes, what stage 0 gets")
    args = ap.parse_args()
    w = args.workdir.resolve()
    generate(w / "train", **TRAIN_DATA)
    generate(w / "val", **VAL_DATA)
    base = run(w, "baseline", args.minutes, ["--stage", "both"])
    warm = run(w, "stage0", args.minutes, ["--stage", "all", "--stage0-epochs", "30", "--stage0-share", f"{args.share:g}"])
    ratios = [{"cpu_minutes": b["cpu_minutes"], **{m: round(s[m] / b[m], 3) if b[m] else None for m in ("car_AP", "car_mAP_f")}}
              for b, s in zip(base, warm)]
    print(json.dumps({"bench": "stage0", "minutes": args.minutes, "stage0_share": args.share, "nms_radius_m": float(NMS_RADIUS_M),
                      "baseline": base, "stage0": warm, "stage0_over_baseline": ratios}))


if __name__ == "__main__":
    main()
