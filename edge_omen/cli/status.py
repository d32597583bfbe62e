"""`edge-omen status`: what the vehicle is doing (from the daemon, or from the store when it is not running)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from ..config import load_config
from ..daemon.control import NotRunning, request
from ..errors import Unavailable
from .output import add_json_flag, emit, human_bytes

NAME = "status"
AUDIENCE = "engineer"
HELP = "what the vehicle is doing: recording, parked rule, store, buffer, model, job"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, description=HELP)
    add_json_flag(p)
    p.set_defaults(func=cmd_status)


def offline_status(cfg: Any) -> dict[str, Any]:
    """The same shape as the daemon's, from files: no live recording or vehicle state."""
    from ..daemon.footprint import footprint
    from ..daemon.service import last_job
    from ..daemon.trainer import jobs_for, registry_for
    from ..store.store import Store

    with Store.from_config(cfg, read_only=True) as store:
        active = registry_for(cfg, must_exist=True).active()
        jobs = jobs_for(cfg, store)
        running = jobs.running()
        return {"daemon": "not running", "recording": None, "vehicle": None, "parked": None,
                "store": dataclasses.asdict(store.usage()),
                "disk": footprint(cfg),
                "buffer": {"size": len({p.sequence_id for p in store.catalog.pins(reason="replay")}),
                           "target": cfg.daemon.replay_size},
                "model": None if active is None else {"version": active.version, "classes": list(active.classes)},
                "job": None if running is None else {"id": running.id, "pack": running.pack_id,
                                                     "phase": running.phase, "progress": running.progress},
                "queue": [dataclasses.asdict(j) for j in jobs.all() if j.state in ("queued", "preempted")],
                "last_job": last_job(jobs), "last_rejection": None, "error": None, "events": []}


def cmd_status(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, overrides=args.overrides)
    try:
        result = {"daemon": "running", **request(cfg.paths.state_dir.expanduser() / "control.sock", "status")}
    except NotRunning:
        result = offline_status(cfg)
    except Unavailable as e:  # one runs but does not answer us: say so, and show what the store says
        result = {**offline_status(cfg), "daemon": f"unreachable ({e})"}
    emit(args, result, _text)
    return 0


def _text(s: dict[str, Any]) -> str:
    lines = [f"daemon: {s['daemon']}"]
    if s["recording"]:
        r = s["recording"]
        now = f"paused ({r['paused']})" if r.get("paused") else r["open_sequence"] or "idle"
        lines.append(f"recording: {now}; {r['sequences_finished']} sequences, "
                     f"{r['keyframes']} keyframes; dropped {r['frames_dropped']} frames, {r['can_dropped']} CAN"
                     + (f"; SKIPPED {r['keyframes_no_pose']} keyframes without a pose, {r['keyframes_incomplete']} "
                        "missing a camera" if r["keyframes_no_pose"] or r["keyframes_incomplete"] else ""))
    if s["parked"]:
        p = s["parked"]
        lines.append("parked: " + ("yes, ready to train" if p["ready"] else ("yes" if p["parked"] else "no"))
                     + (f" ({', '.join(p['why_not'])})" if p["why_not"] else ""))
    st = s["store"]
    lines.append(f"store: {st['sequences']} sequences, {human_bytes(st['held_bytes'])} of {human_bytes(st['quota_bytes'])}"
                 f" ({human_bytes(st['pinned_bytes'])} pinned"
                 + (f", {human_bytes(st['quarantine_bytes'])} in quarantine/" if st.get("quarantine_bytes") else "")
                 + f"), {human_bytes(st['free_bytes'])} free"
                 + "".join(f"; ALARM {k}: {v}" for k, v in st["alarms"].items()))
    if s.get("disk"):
        d = s["disk"]
        m, r = d["models"], d["refused_packs"]
        lines.append(f"beside the store: models {_n(m['versions'], 'version')}, {human_bytes(m['bytes'])} (keeps the "
                     f"active and {m['keep']} earlier); step work {human_bytes(d['jobs_bytes'])}; refused packs "
                     f"{r['packs']}, {human_bytes(r['bytes'])} (keeps {r['max_packs']}, {human_bytes(r['max_bytes'])})")
    lines.append(f"buffer: {s['buffer']['size']}/{s['buffer']['target']}")
    m = s["model"]
    lines.append(f"model: {m['version']} ({', '.join(m['classes'])})" if m else "model: none (not provisioned)")
    j = s["job"]
    lines.append(f"job: {j['id']} for {j['pack']}, {j['phase'] or 'starting'} {j['progress']:.0%}" if j else "job: none")
    if s["queue"]:
        lines.append("queued: " + ", ".join(f"{q['id']} ({q['pack_id']}, {q['state']})" for q in s["queue"]))
    lj = s.get("last_job")
    if lj:
        lines.append(f"last step: job {lj['id']} for {lj['pack']}: {lj['state']}"
                     + (f" ({lj['model']})" if lj["model"] else "") + (f" — {lj['reason']}" if lj["reason"] else ""))
    if s["last_rejection"]:
        r = s["last_rejection"]
        lines.append(f"last rejected pack: {r['pack']} ({r['code']}): {r['reason']}")
    if s.get("error"):
        lines.append(f"error (retried every tick): {s['error']}")
    lines += [f"  {e}" for e in s["events"][-5:]]
    return "\n".join(lines)


def _n(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"
