"""The class-incremental experiments of the paper on the simulated world (docs/experiments.md).

Run (or resume) one experiment: every method row through the steps of a split, each (method, step) saved
as a checkpoint in --workdir and a JSON file in --results; prints ONE JSON line at the end.

    .venv/bin/python bench/cil.py --setting per-class --size default --workdir DIR [--methods omen,forgetting]
        [--seed S] [--results bench/results/cil-per-class-default]

Render the tables and accuracy-matrix pictures of one or more results folders:

    .venv/bin/python bench/cil.py report --results bench/results/cil-per-class-default --out docs/results.md

Errors print one line and exit with edge-omen's codes (edge_omen/errors.py); a stop (Ctrl-C, SIGTERM)
saves the step in flight and exits 75: run the same command again to continue.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from edge_omen.errors import EXIT_USAGE, EdgeOmenError  # noqa: E402


def results_folder(setting: str, size: str, seed: int) -> Path:
    return ROOT / "bench" / "results" / (f"cil-{setting}-{size}" + ("" if seed == 0 else f"-seed{seed}"))


def run(argv: list[str]) -> dict:
    from edge_omen.cli.signals import stop_on_signals
    from edge_omen.continual.methods import METHODS
    from edge_omen.experiments.runner import RunConfig, run_experiment
    from edge_omen.experiments.sizes import SIZES, size
    from edge_omen.experiments.splits import SETTINGS

    p = argparse.ArgumentParser(prog="bench/cil.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--setting", required=True, help="one of " + ", ".join(SETTINGS))
    p.add_argument("--size", required=True, help="one of " + ", ".join(SIZES))
    p.add_argument("--workdir", type=Path, required=True, help="data and checkpoints (large; not committed)")
    p.add_argument("--results", type=Path, help="the JSON files (default bench/results/cil-SETTING-SIZE[-seedS])")
    p.add_argument("--methods", default=",".join(METHODS),
                   help="comma-separated rows, each METHOD[:filter=on|off][:replay=S][:theta=T][:buffer=N] "
                        "(default: every method as it is)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--base-model", type=Path, help="the step-0 car model (default: the shipped one)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--jobs", type=int, default=2, help="simulator processes")
    p.add_argument("--device", default="cpu", help="where the steps and the scoring run: cpu, cuda, cuda:N or auto")
    args = p.parse_args(argv)

    import torch

    from edge_omen.train.device import resolve_device

    torch.set_num_threads(max(1, args.threads))
    cfg = RunConfig(args.setting, size(args.size), args.seed, tuple(args.methods.split(",")), args.workdir,
                    args.results or results_folder(args.setting, args.size, args.seed), args.base_model,
                    max(1, args.jobs), resolve_device(args.device))
    stop = threading.Event()
    undo = stop_on_signals(stop)
    try:
        r = run_experiment(cfg, stop)
    finally:
        undo()
    return {"bench": "cil", "setting": cfg.setting, "size": cfg.size.name, "seed": cfg.seed,
            "methods": list(cfg.methods), "ran": len(r.ran), "kept": len(r.kept), "wall_s": r.wall_s,
            "results": str(cfg.results)}


def report(argv: list[str]) -> dict:
    from edge_omen import durable
    from edge_omen.experiments.report import render

    p = argparse.ArgumentParser(prog="bench/cil.py report", description="tables and pictures of results folders")
    p.add_argument("--results", type=Path, nargs="+", required=True, help="folders bench/cil.py wrote")
    p.add_argument("--out", type=Path, required=True, help="the Markdown file; pictures are written beside it")
    args = p.parse_args(argv)
    text, pictures = render(args.results, args.out)
    durable.atomic_write(args.out, text)
    return {"bench": "cil_report", "out": str(args.out), "pictures": [str(p) for p in pictures]}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        out = report(argv[1:]) if argv[:1] == ["report"] else run(argv)
    except EdgeOmenError as e:
        print(f"cil: error: {e}", file=sys.stderr)
        return e.exit_code
    except SystemExit as e:  # argparse
        return int(e.code) if isinstance(e.code, int) else EXIT_USAGE
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
