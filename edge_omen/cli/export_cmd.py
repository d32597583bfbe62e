"""`edge-omen export nuscenes`: sequences -> a nuScenes-format dataset the devkit loads (docs/nuscenes.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .output import add_json_flag, emit, table

NAME = "export"
AUDIENCE = "researcher"
HELP = "export sequences as a public dataset format (nuScenes), optionally checked with its devkit"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from ..datasets.nuscenes.exporter import DEFAULT_SPLIT, DEFAULT_VERSION

    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="export_command", required=True, metavar="DATASET")
    n = s.add_parser("nuscenes", help="v1.0 tables, camera images, a custom split of every exported scene")
    n.add_argument("--sequences", nargs="+", type=Path, required=True, metavar="DIR_OR_FILE")
    n.add_argument("--out", type=Path, required=True, metavar="DIR", help="the dataroot to write")
    n.add_argument("--version", default=DEFAULT_VERSION, metavar="NAME", type=_folder_name,
                   help=f"name of the table folder (default {DEFAULT_VERSION})")
    n.add_argument("--split-name", default=DEFAULT_SPLIT, metavar="NAME",
                   help=f"the custom split holding every exported scene (default {DEFAULT_SPLIT})")
    n.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
    n.add_argument("--check", action="store_true",
                   help="load the export with the nuScenes devkit (its own environment, `make nuscenes-env`), "
                        "compare it with the sequences and score perturbed ground truth with both the devkit and "
                        "edge-omen; exit 77 if they disagree")
    n.add_argument("--seed", type=int, default=0, help="with --check: seed of the perturbed predictions")
    add_json_flag(n)
    n.set_defaults(func=cmd_nuscenes)


def cmd_nuscenes(args: argparse.Namespace) -> int:
    from ..datasets.nuscenes.exporter import ExportSpec, export_nuscenes
    from ..sequence.find import find_sequences

    files = find_sequences(args.sequences)
    if args.check:
        from ..datasets.nuscenes.devkit import require_python

        require_python()  # before writing anything
    res = export_nuscenes(ExportSpec(tuple(files), args.out, args.version, args.split_name, args.overwrite))
    result: dict[str, Any] = {"out": res.out, "version": res.version, "split": res.split_name,
                              "scenes": len(res.scenes), "tables": res.tables, "images": res.images,
                              "image_bytes": res.image_bytes, "boxes_without_category": res.boxes_without_category,
                              "elapsed_s": round(res.seconds, 3), "check": None}
    ok = True
    if args.check:
        result["check"], ok = _check(args, files, res)
    emit(args, result, _text)
    if not ok:
        from ..errors import VerificationError

        raise VerificationError("the devkit's reading or scores of the export differ from edge-omen's",
                                "see the check above")
    return 0


def _check(args: argparse.Namespace, files: list[Path], res: Any) -> tuple[dict[str, Any], bool]:
    from ..datasets.nuscenes.check import check_export
    from ..datasets.nuscenes.parity import compare, perturbed_predictions
    from ..datasets.nuscenes.submission import read_scene

    scenes = [read_scene(p) for p in files]
    preds = perturbed_predictions([s.frames for s in scenes], seed=args.seed)
    parity, (dump,) = compare(Path(res.out), res.version, res.split_name, scenes, preds,
                              extra_tasks=[{"task": "dump"}])
    check = check_export(Path(res.out), res.version, files, dump)
    parity_d = parity.to_dict()
    ok = check.ok() and parity.max_ap_difference <= 1e-9 and parity.max_amota_difference <= 1e-9
    return {"ok": ok, "roundtrip": vars(check), "parity": parity_d}, ok


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.2f}"


def _text(r: dict[str, Any]) -> str:
    lines = [f"exported {r['scenes']} scenes ({r['tables']['sample']} samples, {r['tables']['sample_annotation']} "
             f"annotations, {r['images']} images) to {r['out']}/{r['version']} in {r['elapsed_s']:.1f} s; "
             f"custom split {r['split']!r} in {r['version']}/splits.json"]
    if r["boxes_without_category"]:
        lines.append(f"{r['boxes_without_category']} boxes of classes nuScenes has no category for were left out")
    c = r["check"]
    if c:
        rt = c["roundtrip"]
        lines.append(f"devkit reading: {rt['samples']} samples, {rt['annotations']} annotations; largest differences: "
                     f"centre {rt['max_centre_error_m']:.2g} m, yaw {rt['max_yaw_error_rad']:.2g} rad, "
                     f"projection {rt['max_projection_error_px']:.2g} px, velocity {rt['max_velocity_error_m_s']:.2g} m/s"
                     + ("" if not rt["problems"] else f"; problems: {'; '.join(rt['problems'][:5])}"))
        rows = [[k, v["num_gt_project"], _pct(v["project_ap"]), _pct(v["devkit_ap"]), _pct(v["project_amota"]),
                 _pct(v["devkit_amota"])] for k, v in c["parity"]["per_class"].items()]
        p = c["parity"]
        rows.append(["mean", "", _pct(p["mAP"]["project"]), _pct(p["mAP"]["devkit"]), _pct(p["AMOTA"]["project"]),
                     _pct(p["AMOTA"]["devkit"])])
        lines.append(table(rows, ["class", "GT", "AP edge-omen", "AP devkit", "AMOTA edge-omen", "AMOTA devkit"]))
        lines.append("check " + ("passed" if c["ok"] else "FAILED"))
    return "\n".join(lines)


def _folder_name(text: str) -> str:
    from ..datasets.nuscenes.exporter import is_folder_name

    if not is_folder_name(text):
        raise argparse.ArgumentTypeError(f"must be a folder name (letters, digits, '.', '-', '_'), not a path: {text!r}")
    return text
