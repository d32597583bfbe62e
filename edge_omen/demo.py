"""The end-to-end demonstration on the simulated world, through the real parts, in order:

1. the fleet simulates its data: the base data D^0 (cars labelled), held-out validation and test sets
   (every class labelled), and sequences labelled for the new class only (pedestrian);
2. the fleet chooses the first replay buffer from D^0 by motion-query variance with the base model,
   signs a base pack (model, buffer, validation set, segmenter) and a pedestrian class pack;
3. the vehicle's daemon records simulated drives into its bounded store, takes the base pack in
   (provisioning), then the class pack while driving; when the vehicle parks, the trainer runs the
   OMEN step, the gate and the trial, and the new model is committed with a new buffer;
4. as the contrast, the same step with plain fine-tuning (same data, same epochs), offline;
5. all three models are scored on the test set: mAP_f per class and overall, and FPP for the cars.

Sizes: `tiny` (a pipeline check for tests: the tiny rig and an untrained tiny model, with the gate
relaxed, so the numbers mean nothing), `quick` (about 5 minutes on a 2-core AMD EPYC) and `full`, the default
(about 50 there, 50.9 measured on 2026-12-22; longer on the 2-core Intel Xeon).
"""

from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2

from . import durable
from .config import load_config
from .errors import EdgeOmenError, Unavailable
from .viz.picture import write_picture

if TYPE_CHECKING:
    from .daemon.jobs import Job

log = logging.getLogger("edge_omen.demo")

NEW_CLASS = "pedestrian"
SEEDS = {"base": 1000, "validation": 1001, "validation_new": 1004, "test": 1002, "new": 1003}


@dataclass(frozen=True)
class DemoSize:
    name: str
    sim_preset: str
    keyframes: int  # per generated sequence
    base_sequences: int  # D^0: the first buffer is chosen among these
    buffer: int  # N_replay
    validation: int  # the gate's held-out sets
    test: int  # the report's
    new_sequences: int  # the class pack's
    epochs: tuple[int, int]  # stage 1, stage 2
    drive_s: float  # simulated driving before the vehicle parks
    parked_s: float
    speed: float  # simulated seconds per wall-clock second
    relaxed_gate: bool = False
    fleet_masks: bool = False  # the fleet sends the old classes' masks with the pack, instead of the vehicle segmenting
    stall_s: float = 900.0  # the step may go this long without progress (not a total: slower CPUs take longer)
    expected_minutes: int = 0  # what a person is told to expect (measured on a 2-core AMD EPYC)


SIZES = {
    "tiny": DemoSize("tiny", "tiny", 8, 3, 2, 2, 2, 2, (1, 1), 20.0, 7200.0, 20.0, relaxed_gate=True, fleet_masks=True,
                     stall_s=600, expected_minutes=5),
    "quick": DemoSize("quick", "surround", 24, 6, 4, 3, 3, 8, (2, 1), 40.0, 7200.0, 4.0, expected_minutes=5),
    "full": DemoSize("full", "surround", 40, 30, 10, 8, 8, 30, (4, 1), 60.0, 36000.0, 2.0, expected_minutes=50),
}


def shipped_base_model() -> Path:
    """The base car model the repository ships (docs/model.md)."""
    from .model import shipped

    return shipped.base_model_path()


def _generate(out: Path, n: int, seed: int, size: DemoSize, classes: tuple[str, ...]) -> list[Path]:
    from .sim.generate import DatasetSpec, generate_dataset
    from .sim.rig import preset

    spec = DatasetSpec(out, n, seed, preset(size.sim_preset), classes=classes, keyframes=size.keyframes)
    return sorted(Path(s.path) for s in generate_dataset(spec, overwrite=True))


def vehicle_overrides(state: Path, trust: Path, size: DemoSize) -> list[str]:
    """The simulated vehicle's configuration (also written to vehicle.toml for the inspect commands)."""
    sets = [f"paths.state_dir={state}", f"store.root={state}/store", f"packs.inbox={state}/inbox",
            f"packs.trust_dir={trust}", f"packs.quarantine_dir={state}/quarantine", f"packs.outbox={state}/outbox",
            f"daemon.metrics_file={state}/edge_omen.prom", f"sim.preset={size.sim_preset}", f"sim.speed={size.speed}",
            "sim.parked_speed=1",
            f"sim.scenario=drive:{size.drive_s:g},parked:{size.parked_s:g},drive:3600", "sequence.duration_s=10",
            "daemon.hold_s=2", "daemon.power=any", "daemon.tick_s=0.2", f"daemon.replay_size={size.buffer}",
            "daemon.trial_sequences=2"]
    if size.relaxed_gate:
        sets += ["daemon.gate_min_new_map_f=0", "daemon.gate_max_fpp=100", "daemon.trial_min_agreement=0",
                 "daemon.trial_max_latency_ratio=10"]
    return sets


def _write_vehicle_toml(path: Path, sets: list[str]) -> None:
    sections: dict[str, list[str]] = {}
    for s in sets:
        key, _, value = s.partition("=")
        section, _, name = key.partition(".")
        sections.setdefault(section, []).append(f"{name} = {json.dumps(_typed(value))}")
    text = "# The demo's simulated vehicle: `edge-omen --config THIS status` and friends read it.\n"
    text += "".join(f"\n[{sec}]\n" + "\n".join(lines) + "\n" for sec, lines in sections.items())
    durable.atomic_write(path, text)


def _typed(v: str) -> Any:
    """A --set value as the TOML type it stands for: the file's values are not parsed from text."""
    if v in ("true", "false"):
        return v == "true"
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def _wait(what: str, cond: Callable[[], bool], timeout_s: float, tick: Callable[[], None] | None = None,
          failed: Callable[[], str | None] | None = None, progress: Callable[[], object] | None = None,
          interval_s: float = 0.2) -> None:
    """Until `cond()`. With `progress`, `timeout_s` counts from its value's last change, so work that moves
    is waited for however slow the machine (the full step took over twice as long on an Intel Xeon as on
    the AMD EPYC it was sized on) and only a stalled one is given up."""
    deadline = time.monotonic() + timeout_s
    seen = progress() if progress else None
    while time.monotonic() < deadline:
        if cond():
            return
        why = failed() if failed else None
        if why:
            raise EdgeOmenError(f"the demo stopped waiting for {what}: {why}")
        if tick:
            tick()
        time.sleep(interval_s)
        if progress and (now := progress()) != seen:
            seen, deadline = now, time.monotonic() + timeout_s
    if progress:
        raise Unavailable(f"the demo gave up on {what}: no progress for {timeout_s:g} s (last: {seen})")
    raise Unavailable(f"the demo timed out waiting for {what} after {timeout_s:g} s")


def drove_off(job: Job, size: DemoSize, workdir: Path) -> str | None:
    """Why waiting for the step is over, when it is: the scenario parks once, so a step the next drive
    preempted would wait for ever."""
    if job.state != "preempted":
        return None
    return (f"the vehicle drove off after its {size.parked_s / 60:g}-minute parked spell with the step still at "
            f"{job.phase} {job.progress:.0%} (this machine is slower than the demo's size allows); the job resumes "
            f"when the vehicle parks: `edge-omen --config {workdir / 'vehicle.toml'} jobs show {job.id}`")


def run_demo(workdir: Path, size: DemoSize, say: Callable[[str], None] = print,
             base_model: Path | None = None, segmenter: Path | None = None) -> dict[str, Any]:
    from .continual.step import StepSpec, choose_buffer, run_step
    from .daemon.notify import Notifier
    from .daemon.service import Daemon
    from .packs import keys
    from .packs.build import PayloadFile, build_pack, push
    from .packs.manifest import NewClass

    t0 = time.monotonic()
    if size.name != "tiny":
        base_model = base_model or shipped_base_model()  # before any work: it names what is missing
    workdir = durable.make_dirs(workdir)
    fleet, vehicle_dir = workdir / "fleet", workdir / "vehicle"
    for d in (fleet, vehicle_dir, workdir / "contrast"):
        shutil.rmtree(d, ignore_errors=True)
    say(f"[1/5] the fleet simulates its data ({size.sim_preset} rig, {size.keyframes} keyframes per sequence)")
    data = {
        "base": _generate(fleet / "data" / "base", size.base_sequences, SEEDS["base"], size, ("car",)),
        # the gate's held-out drives: the base pack's labelled for the cars, the class pack's for the pedestrians
        "validation": _generate(fleet / "data" / "validation-car", size.validation, SEEDS["validation"], size,
                                ("car",)),
        "validation_new": _generate(fleet / "data" / f"validation-{NEW_CLASS}", size.validation,
                                    SEEDS["validation_new"], size, (NEW_CLASS,)),
        "test": _generate(fleet / "data" / "test", size.test, SEEDS["test"], size, ("car", NEW_CLASS)),
        "new": _generate(fleet / "data" / NEW_CLASS, size.new_sequences, SEEDS["new"], size, (NEW_CLASS,)),
    }
    if size.name == "tiny":
        from .model.shipped import untrained_tiny_car

        base_model = base_model or untrained_tiny_car(fleet / "base_car_tiny.pt")
    assert base_model is not None
    segmenter = segmenter or _shipped_segmenter()

    say(f"[2/5] the fleet chooses the first replay buffer ({size.buffer} of {size.base_sequences} drives, by "
        f"motion-query variance) and signs a base pack and a {NEW_CLASS} pack")
    choices = choose_buffer(base_model, data["base"], None, ["car"], ["car"], size.buffer)
    kp = keys.generate(fleet / "keys")
    trust = durable.make_dirs(vehicle_dir / "trust")
    shutil.copy(kp.public_path, trust / kp.public_path.name)
    base_files = [PayloadFile(base_model, "model")] + [PayloadFile(c.sequence, "replay") for c in choices] + \
                 [PayloadFile(p, "validation") for p in data["validation"]]
    if segmenter is not None:
        base_files.append(PayloadFile(segmenter, "segmenter"))
    durable.make_dirs(fleet / "packs")
    build_pack(fleet / "packs" / "base.pack", kind="base", pack_id="base-1", version=1, key=kp.private_path,
               classes=("car",), files=base_files)
    new_pack = fleet / "packs" / f"{NEW_CLASS}.pack"
    new_files = [PayloadFile(p, "train") for p in data["new"]] + \
                [PayloadFile(p, "validation") for p in data["validation_new"]]
    if size.fleet_masks or segmenter is None:  # the fleet's "large segmenter" of the simulation: ground truth
        new_files += [PayloadFile(m, "masks", sequence_sha256=m.stem) for m in _fleet_masks(fleet, data["new"])]
    build_pack(new_pack, kind="class", pack_id=f"{NEW_CLASS}-1", version=2, key=kp.private_path, classes=("car",),
               new_classes=(NewClass(NEW_CLASS, "PEDESTRIAN", ("human.pedestrian.adult",)),), files=new_files,
               training={"epochs_stage1": size.epochs[0], "epochs_stage2": size.epochs[1]})

    say("[3/5] the vehicle: the daemon records simulated drives, takes the packs in, and steps while parked")
    state = vehicle_dir / "state"
    sets = vehicle_overrides(state, trust, size)
    _write_vehicle_toml(workdir / "vehicle.toml", sets)
    cfg = load_config(env={}, overrides=sets)
    daemon = Daemon(cfg, None, sets, notifier=Notifier({}))
    daemon.start()
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            try:
                daemon.tick()
            except EdgeOmenError as e:
                log.error("event=demo_tick_failed error=%s", e)
            stop.wait(cfg.daemon.tick_s)

    thread = threading.Thread(target=loop, name="daemon-loop")
    thread.start()
    vehicle = daemon.session.sources["sim"]
    try:
        def rejected() -> str | None:
            r = daemon.last_rejection
            return None if r is None else f"the vehicle refused {r['pack']} ({r['code']}): {r['reason']}"

        push(fleet / "packs" / "base.pack", cfg.packs.inbox)
        _wait("provisioning", lambda: daemon.registry.active_version() is not None, 120, failed=rejected)
        say(f"      provisioned: model {daemon.registry.active_version()}, buffer of {len(choices)} drives")
        _wait("a recorded drive", lambda: daemon.session.recorder.stats.sequences_finished >= 1, 300)
        push(new_pack, cfg.packs.inbox)
        _wait("the pack", lambda: bool(daemon.jobs.all()), 120, failed=rejected)
        say(f"      {NEW_CLASS} pack accepted while driving; the step waits for the vehicle to park")
        last = [""]

        def step_progress() -> str:
            """The step's state, phase and percent, said whenever it changes while running."""
            j = daemon.jobs.get(daemon.jobs.all()[0].id)
            now = f"{j.state} {j.phase or ''} {j.progress:.0%}"
            if now != last[0] and j.state == "running":
                say(f"      step: {now}")
                last[0] = now
            return now

        _wait("the step", lambda: daemon.jobs.all()[0].state in ("done", "failed"), size.stall_s,
              failed=lambda: drove_off(daemon.jobs.all()[0], size, workdir), progress=step_progress)
        job = daemon.jobs.all()[0]
        vehicle.next_segment()  # and the vehicle drives off again
        _wait("the next drive", lambda: daemon.session.vehicle_state is not None
              and daemon.session.vehicle_state.gear == "D", 120)
        status = daemon.status()
    finally:
        stop.set()
        thread.join()
        daemon.shutdown()
    reason = (job.result or {}).get("reason")
    if job.state != "done" and not (job.model and daemon.registry.model_path(job.model).is_file()):
        raise EdgeOmenError(f"the step failed before it made a model: {reason}",
                            f"see `edge-omen --config {workdir / 'vehicle.toml'} jobs show {job.id}`")
    candidate = daemon.registry.model_path(job.model)
    if job.state == "done":
        omen_row = "OMEN (committed on the vehicle)"
    else:  # the vehicle did its job: the candidate does not drive; it is still scored below, for the record
        omen_row = "OMEN (refused by the vehicle)"
        say(f"      the vehicle refused {job.model} and keeps {daemon.registry.active_version()}: {reason}")

    say("[4/5] the contrast: the same step with plain fine-tuning (same data, same epochs)")
    contrast = run_step(StepSpec(model=base_model, new=data["new"], new_classes=(NEW_CLASS,), replay=[],
                                 replay_labels=None, workdir=workdir / "contrast", method="forgetting",
                                 epochs_stage1=size.epochs[0], epochs_stage2=size.epochs[1]))

    say(f"[5/5] scoring all three models on {len(data['test'])} held-out test drives")
    rows, pictures = _score(workdir, {"before (base model)": base_model, omen_row: candidate,
                                      "plain fine-tuning": contrast.checkpoint}, data["test"])
    before_car = rows[0]["car"]
    for r in rows:
        r["FPP_car"] = (before_car - r["car"]) * 100.0 if r is not rows[0] else 0.0
    result = {
        "size": size.name, "workdir": str(workdir), "wall_s": round(time.monotonic() - t0, 1),
        "model": {"version": job.model, "state": daemon.registry.slot(job.model).state,
                  "classes": list(daemon.registry.slot(job.model).classes)},
        "committed": job.state == "done", "refused_because": None if job.state == "done" else reason,
        "active": daemon.registry.active_version(),
        "buffer": {"size": status["buffer"]["size"], "target": size.buffer},
        "gate": (job.result or {}).get("gate"), "trial": (job.result or {}).get("trial"),
        "step": (job.result or {}).get("step", {}).get("phase_seconds"),
        "table": rows, "contrast": rows[2], "pictures": pictures,
        "inspect": [f"edge-omen --config {workdir / 'vehicle.toml'} {c}" for c in
                    ("status", "model ls", "buffer ls", "jobs ls", "store ls", "store du")],
    }
    durable.atomic_write_json(workdir / "result.json", result)
    durable.atomic_write(workdir / "table.md", table_markdown(rows))
    return result


def _fleet_masks(fleet: Path, sequences: list[Path]) -> list[Path]:
    from .continual.masks import ground_truth_masks
    from .store.store import file_sha256

    folder = durable.make_dirs(fleet / "masks")
    return [ground_truth_masks(p, ["car"], folder / f"{file_sha256(p)}.npz") for p in sequences]


def _shipped_segmenter() -> Path | None:
    from .config import SegmentConfig

    path = SegmentConfig().model
    return Path(path) if path and Path(path).exists() else None


def _busiest_keyframe(test: list[Path], range_m: float = 40.0) -> tuple[Path, int]:
    """The test keyframe with the most ground-truth objects near the ego: the picture worth looking at."""
    from .sequence.reader import SequenceReader

    best = (-1, test[0], 0)
    for path in test:
        for pos, kf in enumerate(SequenceReader(path).keyframes(with_images=False)):
            n = sum(max(abs(b.center[0]), abs(b.center[1])) < range_m for b in kf.boxes or ())
            if n > best[0]:
                best = (n, path, pos)
    return best[1], best[2]


def _score(workdir: Path, models: dict[str, Path], test: list[Path]) -> tuple[list[dict[str, Any]], list[str]]:
    """Each model's scores on the test drives, and the pictures (`_pictures`)."""
    from .model.checkpoint import load_checkpoint
    from .train.evaluation import evaluate_model

    rows = []
    for name, path in models.items():
        s = evaluate_model(load_checkpoint(path)[0], test, classes=["car", NEW_CLASS]).summary()
        rows.append({"model": name, "car": s["car"]["mAP_f"], NEW_CLASS: s[NEW_CLASS]["mAP_f"],
                     "All": s["All"]["mAP_f"], "car_AP": s["car"]["AP"], f"{NEW_CLASS}_AP": s[NEW_CLASS]["AP"]})
    return rows, _pictures(workdir, models, test)


def _pictures(workdir: Path, models: dict[str, Path], test: list[Path]) -> list[str]:
    """Each model's bird's-eye view of the busiest test keyframe (`bev-I.png`, every prediction the
    tracker reports), and the views side by side (`bev.png`)."""
    from .model.checkpoint import load_checkpoint
    from .model.inference import predict_sequence
    from .sequence.map_points import keyframe_points
    from .viz.bev import draw_bev

    seq, pos = _busiest_keyframe(test)
    pictures, panels = [], []
    for i, (name, path) in enumerate(models.items()):
        for j, (kf, preds) in enumerate(predict_sequence(load_checkpoint(path)[0], seq)):
            if j == pos:  # the tracker has seen the keyframes before
                break
        img = draw_bev(kf.boxes or (), preds, title=f"{name}: {seq.stem} keyframe {kf.index}",
                       map_points=keyframe_points(kf, 60.0))
        out = workdir / f"bev-{i}.png"
        write_picture(out, img)
        pictures.append(str(out))
        panels.append(img)
    write_picture(workdir / "bev.png", cv2.hconcat(panels))
    return pictures + [str(workdir / "bev.png")]


def table_markdown(rows: list[dict[str, Any]]) -> str:
    pct = lambda v: "—" if v != v else f"{v * 100:.1f}"  # noqa: E731
    lines = ["| model | car mAP_f | pedestrian mAP_f | All mAP_f | FPP (car, points) |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['model']} | {pct(r['car'])} | {pct(r[NEW_CLASS])} | {pct(r['All'])} | {r['FPP_car']:.1f} |")
    return "\n".join(lines) + "\n"

