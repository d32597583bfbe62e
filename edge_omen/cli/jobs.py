"""`edge-omen jobs`: the incremental steps — queued, running, preempted, done — and cancelling one."""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

from ..config import load_config
from .arguments import count
from .output import add_json_flag, emit, table

NAME = "jobs"
AUDIENCE = "engineer"
HELP = "incremental steps: ls, show, cancel"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    s = p.add_subparsers(dest="jobs_command", required=True, metavar="SUBCOMMAND")
    ls = s.add_parser("ls", help="every incremental step: pack, state, phase, progress, attempts, model")
    ls.set_defaults(func=cmd_ls)
    show = s.add_parser("show", help="one step: every field of its record (result and error included)")
    show.add_argument("job", type=count)
    show.set_defaults(func=cmd_show)
    cancel = s.add_parser("cancel", help="give up a queued or preempted step (a running one: stop it first)")
    cancel.add_argument("job", type=count)
    cancel.add_argument("--reason", default="cancelled by an operator")
    cancel.set_defaults(func=cmd_cancel)
    for sp in (ls, show, cancel):
        add_json_flag(sp)


def _jobs(args: argparse.Namespace, read_only: bool = True):  # type: ignore[no-untyped-def]
    from ..daemon.trainer import jobs_for
    from ..store.store import Store

    cfg = load_config(args.config, overrides=args.overrides)
    store = Store.from_config(cfg, must_exist=True, read_only=read_only)
    return store, jobs_for(cfg, store)


def cmd_ls(args: argparse.Namespace) -> int:
    store, jobs = _jobs(args)
    with store:
        rows = [dataclasses.asdict(j) for j in jobs.all()]
    emit(args, rows, lambda rs: table([[r["id"], r["pack_id"], r["state"], r["phase"] or "-", f"{r['progress']:.0%}",
                                        r["attempts"], r["model"] or "-"] for r in rs],
                                      ["job", "pack", "state", "phase", "progress", "attempts", "model"])
         if rs else "(no jobs)")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    store, jobs = _jobs(args)
    with store:
        d = dataclasses.asdict(jobs.get(args.job))
    emit(args, d, job_text)
    return 0


def job_text(d: dict[str, Any]) -> str:
    """One job for a person: where it is, what each phase cost, what the filter, the gate and the trial
    found (`--json` gives every field as stored)."""
    r = d.get("result") or {}
    step, gate, trial = r.get("step") or {}, r.get("gate"), r.get("trial")
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(d["updated_ns"] / 1e9))
    running = d["state"] not in ("done", "failed", "cancelled") and d["phase"]
    lines = [f"job {d['id']} for pack {d['pack_id']}: {d['state']}"
             + (f" at {d['phase']} {d['progress']:.0%}" if running else "") + (f", model {d['model']}" if d["model"] else ""),
             f"attempts {d['attempts']}" + (f" ({d['crashes']} ended in a crash)" if d.get("crashes") else "")
             + f"; last change {when}; work directory {d['workdir']}"]
    if r.get("reason"):
        lines.append(f"reason: {r['reason']}")
    seconds = {**(step.get("phase_seconds") or {}), **{k: v["seconds"] for k, v in (("gate", gate), ("trial", trial))
                                                      if v and "seconds" in v}}
    if seconds:
        lines += ["", table([[k, f"{v:.1f}"] for k, v in seconds.items()], ["phase", "seconds"])]
    if step.get("peak_rss_mb"):
        lines.append(f"peak RSS of the step: {step['peak_rss_mb']:.0f} MB"
                     + (f", on {step['device']}" if step.get("device") else "")
                     + (f" (at most {step['device_peak_mb']:.0f} MB allocated there)" if step.get("device_peak_mb")
                        else ""))
    for stage, plan in (step.get("memory_plan") or {}).items():
        lines.append(f"memory plan of {stage}: micro-batch {plan['micro_batch_size']} of {plan['batch_size']}, "
                     f"floor {plan['floor_mb']:.0f} MB, predicted {plan['predicted_mb']:.0f} MB "
                     f"of the {plan['budget_mb']:.0f} MB budget")
    if step.get("filter"):
        keys = list(next(iter(step["filter"].values())))
        lines += ["", "pseudo-labels of the old classes (the filter):",
                  table([[c, *(v.get(k, 0) for k in keys)] for c, v in step["filter"].items()], ["class", *keys])]
    if gate:
        lines += ["", f"gate: {'passed' if gate['passed'] else 'failed'}, old classes lost {gate['fpp']:.1f} points"
                  " of mAP_f on the held-out validation sets"]
        rows = [[c, f"{v['before']:.3f}", f"{v['after']:.3f}"] for c, v in gate["old"].items()]
        rows += [[f"{c} (new)", "-", f"{v:.3f}"] for c, v in gate["new"].items()]
        if rows:
            lines.append(table(rows, ["class", "mAP_f before", "mAP_f after"]))
        lines += [f"  - {why}" for why in gate["reasons"]]
    if trial:
        lines += ["", f"trial: {'passed' if trial['passed'] else 'failed'} on {trial['keyframes']} recent keyframes",
                  f"  {trial['new_ms']:.0f} ms per keyframe against the active model's {trial['active_ms']:.0f}; "
                  f"agrees on {trial['agreement']:.0%} of its {trial['compared']} confident old-class detections"]
        lines += [f"  - {why}" for why in trial["reasons"]]
    if step.get("buffer"):
        new = sum(1 for b in step["buffer"] if b.get("origin") == "new")
        lines += ["", f"replay buffer chosen: {len(step['buffer'])} sequences, {new} of them from this pack"]
    return "\n".join(lines)


def cmd_cancel(args: argparse.Namespace) -> int:
    from ..errors import BadInput

    store, jobs = _jobs(args, read_only=False)
    with store:
        if jobs.get(args.job).state == "running":
            raise BadInput(f"job {args.job} is running", "stop the daemon's trainer first (it is preempted when "
                                                          "the vehicle drives)")
        d = dataclasses.asdict(jobs.cancel(args.job, args.reason))
    emit(args, d, lambda d: f"job {d['id']} cancelled")
    return 0
