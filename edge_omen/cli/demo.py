"""`edge-omen demo`: the README's main command (grows with the project).

Today: a small simulated dataset (surround cameras) and a preview picture of it, then what the first
sequence holds.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..sequence.info import sequence_info
from .output import add_json_flag, emit
from .seq import _info_text

NAME = "demo"
AUDIENCE = "start"
HELP = "run the end-to-end demonstration on the simulated world"

DEMO_SEED = 7
DEMO_SEQUENCES = 2
DEMO_KEYFRAMES = 12
PREVIEW_KEYFRAME = 6


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    p.add_argument("--workdir", type=Path, default=Path("demo-out"), help="where the demo writes (default: demo-out)")
    add_json_flag(p)
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from ..sim.generate import DatasetSpec, generate_dataset
    from ..sim.rig import preset
    from ..viz.preview import write_preview

    data = args.workdir / "sim"
    spec = DatasetSpec(out=data, sequences=DEMO_SEQUENCES, seed=DEMO_SEED, preset=preset("surround"),
                       keyframes=DEMO_KEYFRAMES)
    done = list(generate_dataset(spec, overwrite=True))
    png = write_preview(done[0].path, args.workdir / "preview.png", PREVIEW_KEYFRAME)
    result = {"dataset": str(data), "sequences": [s.path for s in done], "preview": str(png),
              "first_sequence": sequence_info(done[0].path)}
    emit(args, result, _text)
    return 0


def _text(r: dict[str, Any]) -> str:
    return "\n".join([
        f"simulated {len(r['sequences'])} sequences into {r['dataset']}; preview of one keyframe: {r['preview']}",
        _info_text(r["first_sequence"]),
        "open a .mcap in Foxglove Studio or Lichtblick to see the cameras and the 3D boxes",
    ])
