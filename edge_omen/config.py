"""The one configuration object: TOML file, then EDGE_OMEN_* environment variables, then flags.

Each section is a frozen dataclass; a field's `metadata` may bound it (`min`, `max`). Values are
validated once here, so the rest of the code can trust them. Unknown sections or keys, wrong types and
out-of-range values are errors that name the key, the value and what is accepted.

Environment variables use a double underscore between section and key:
`EDGE_OMEN_SEQUENCE__FLUSH_INTERVAL_S=0.5`. Flags use `--set sequence.flush_interval_s=0.5`.
"""

from __future__ import annotations

import dataclasses
import datetime
import errno
import math
import os
import re
import stat
import sys
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

from .errors import ConfigError

ENV_PREFIX = "EDGE_OMEN_"
ENV_CONFIG_FILE = "EDGE_OMEN_CONFIG"
# EDGE_OMEN_* variables that are not configuration keys (datasets/nuscenes/devkit.py's interpreter)
ENV_NOT_CONFIG = (ENV_CONFIG_FILE, "EDGE_OMEN_NUSCENES_PYTHON")
MAX_FILE_BYTES = 1024 * 1024
INT_MAX = 2**63 - 1  # what SQLite, struct and the kernel take


def _bounded(default: Any, lo: float | None = None, hi: float | None = None, doc: str = "") -> Any:
    return field(default=default, metadata={"min": lo, "max": hi, "doc": doc})


def _numbers(length: int, default: Any = dataclasses.MISSING, doc: str = "") -> Any:
    return field(default=default, metadata={"length": length, "doc": doc})


@dataclass(frozen=True)
class SequenceConfig:
    """How sequence files are cut and written."""

    keyframe_hz: float = _bounded(2.0, 0.1, 100.0, "keyframes per second (nuScenes: 2)")
    duration_s: float = _bounded(20.0, 1.0, 3600.0, "length of one sequence file")
    flush_interval_s: float = _bounded(1.0, 0.05, 60.0, "recorded time between flush + fsync")
    chunk_bytes: int = _bounded(1024 * 1024, 4096, 256 * 1024 * 1024, "MCAP chunk size")
    compression: Literal["zstd", "none"] = "zstd"


@dataclass(frozen=True)
class PathsConfig:
    """Where the vehicle's state lives."""

    state_dir: Path = Path("~/.local/state/edge-omen")


MiB = 1024**2
GiB = 1024**3


@dataclass(frozen=True)
class StoreConfig:
    """Where sequences are kept and how much room they may take (see edge_omen/store/retention.py)."""

    root: Path = Path("~/.local/state/edge-omen/store")
    quota_bytes: int = _bounded(20 * GiB, 1, None, "the store never holds more than this")
    free_low_bytes: int = _bounded(5 * GiB, 0, None, "evict when the filesystem has less free than this")
    free_high_bytes: int = _bounded(8 * GiB, 0, None, "... and keep evicting until this much is free")
    reserve_bytes: int = _bounded(4 * MiB, 0, GiB, "space held back for the catalog to evict on a full disk")

    def __post_init__(self) -> None:
        if self.free_high_bytes < self.free_low_bytes:
            raise ConfigError(f"store.free_high_bytes ({self.free_high_bytes}) is below store.free_low_bytes "
                              f"({self.free_low_bytes})", "the high watermark must be at least the low one")


@dataclass(frozen=True)
class CameraConfig:
    """One camera of the rig: where frames come from and its calibration (rectified pinhole)."""

    name: str  # CAM_FRONT, ...; also its frame id
    source: str  # "v4l2:/dev/video0", "file:drive.mp4", "rtsp://...", "spool:/run/edge-omen/cam_front"
    width: int = _bounded(dataclasses.MISSING, 1, 65_535, "pixels of the frames the source gives")
    height: int = _bounded(dataclasses.MISSING, 1, 65_535, "pixels of the frames the source gives")
    K: tuple[float, ...] = _numbers(9, doc="intrinsics, 3x3 row-major, for width x height")
    translation: tuple[float, ...] = _numbers(3, doc="camera position in base_link, metres")
    yaw_deg: float = _bounded(0.0, -360.0, 360.0, "viewing direction about +z, 0 = forward, 90 = left")
    pitch_down_deg: float = _bounded(0.0, -90.0, 90.0, "tilt below the horizon")
    fps: float = _bounded(12.0, 0.1, 120.0, "capture rate the source is read at")
    mjpeg: bool = True  # take JPEG bytes straight from a V4L2 device when it offers MJPG
    jpeg_quality: int = _bounded(90, 10, 100, "when frames must be encoded here")


@dataclass(frozen=True)
class RecordConfig:
    """The drive recorder (edge_omen/record)."""

    vehicle: str = "sim-vehicle"  # part of every recorded sequence id
    source: Literal["sim", "sensors"] = "sim"  # the simulated vehicle, or the cameras/CAN/pose below
    frame_hz: float = _bounded(2.0, 0.1, 120.0, "camera frames kept per second (keyframes: sequence.keyframe_hz)")
    gap_s: float = _bounded(2.0, 0.1, 600.0, "no camera frame for this long ends the sequence")
    camera_queue_frames: int = _bounded(256, 8, 100_000, "frames buffered before camera frames are dropped")
    can_queue_frames: int = _bounded(200_000, 1000, 10_000_000, "CAN frames buffered before CAN is dropped")
    # JPEG gains nothing from zstd, which costs the recorder half its headroom (bench/recorder.py)
    compression: Literal["zstd", "none"] = "none"
    # Off: recording pauses while the vehicle stands in park (gear P, still) and resumes as it shifts out
    # (record/pause.py): a parked day is one view for hours, and the step trains on the CPU meanwhile.
    while_parked: bool = False
    cameras: tuple[CameraConfig, ...] = ()


@dataclass(frozen=True)
class CanConfig:
    """The CAN bus (python-can) and how vehicle state is decoded from it."""

    interface: str = "virtual"  # any python-can interface (socketcan on the vehicle), or "replay"
    channel: str = "can0"
    bitrate: int = _bounded(500_000, 10_000, 8_000_000, "bits per second")
    fd: bool = False
    replay_log: str = ""  # candump .log, .asc or .blf, with interface = "replay"
    replay_realtime: bool = True  # replay with the log's timing (False: as fast as possible)
    dbc: str = ""  # DBC for vehicle state; empty = the simulated vehicle's
    # Signal names in the DBC that carry the vehicle state (edge_omen/record/vehicle_state.py).
    speed_signal: str = "VehicleSpeed"  # m/s
    yaw_rate_signal: str = "YawRate"  # rad/s, counter-clockwise positive
    steering_signal: str = "SteeringAngle"  # rad
    gear_signal: str = "Gear"  # value table with P, R, N, D
    ignition_signal: str = "Ignition"  # 0/1
    charging_signal: str = "Charging"  # 0/1
    soc_signal: str = "StateOfCharge"  # percent


@dataclass(frozen=True)
class SimVehicleConfig:
    """The simulated vehicle as a live source for the recorder and the daemon (record.source = "sim")."""

    preset: str = "surround"  # camera rig (edge_omen/sim/rig.py)
    seed: int = _bounded(0, 0, None, "worlds are sampled from (seed, segment index)")
    speed: float = _bounded(1.0, 0.01, 1000.0, "simulated seconds per wall-clock second")
    parked_speed: float = _bounded(0.0, 0.0, 1000.0, "the same while recording is paused in park; 0: as speed")
    segment_s: float = _bounded(60.0, 5.0, 3600.0, "length of one simulated drive before a new world")
    plan: Literal["sampled", "drive", "parked", "park_then_drive", "drive_then_park"] = "sampled"
    # A scripted day instead: "drive:60,parked:900,drive:60" (plan:seconds, in order; the last repeats).
    scenario: str = ""

    def __post_init__(self) -> None:
        scenario_items(self.scenario)



SIM_PLANS = ("drive", "parked", "park_then_drive", "drive_then_park")


def scenario_items(text: str) -> list[tuple[str, float]]:
    """'drive:60,parked:900' -> [("drive", 60.0), ("parked", 900.0)], or ConfigError naming the bad item."""
    items = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        plan, _, secs = part.partition(":")
        try:
            seconds = float(secs)
        except ValueError:
            seconds = -1.0
        if plan not in SIM_PLANS or not 1.0 <= seconds <= 86400.0:
            raise ConfigError(f"sim.scenario item {part!r} is invalid",
                              f"expected plan:seconds with plan one of {', '.join(SIM_PLANS)} and 1..86400 s")
        items.append((plan, seconds))
    return items


@dataclass(frozen=True)
class PoseConfig:
    """Where the ego pose comes from."""

    source: Literal["sim", "odometry", "gnss"] = "sim"  # odometry: CAN speed + yaw rate
    nmea: str = ""  # gnss: an NMEA log file or serial device


@dataclass(frozen=True)
class PacksConfig:
    """Label packs: where they arrive, whom to trust, and how big they may be (edge_omen/packs)."""

    inbox: Path = Path("~/.local/state/edge-omen/inbox")  # the fleet's transport drops packs here
    trust_dir: Path = Path("~/.local/state/edge-omen/trust")  # public keys (*.pub) packs may be signed by
    quarantine_dir: Path = Path("~/.local/state/edge-omen/quarantine")  # rejected packs, with a reason file
    quarantine_max_bytes: int = _bounded(2 * GiB, 0, None, "refused pack files kept, oldest dropped first")
    quarantine_max_packs: int = _bounded(20, 0, None, "refusals kept (pack file and reason), oldest dropped first")
    outbox: Path = Path("~/.local/state/edge-omen/outbox")  # one JSON report per pack, for the fleet
    outbox_max_rejections: int = _bounded(100, 0, None, "reports of refused inbox files kept, oldest removed first")
    max_pack_bytes: int = _bounded(8 * GiB, 1, None, "a larger pack file is refused unread")
    max_member_bytes: int = _bounded(4 * GiB, 1, None, "largest single payload file")
    max_unpacked_bytes: int = _bounded(16 * GiB, 1, None, "decompressed size cap (stops decompression bombs)")
    max_members: int = _bounded(20_000, 1, None, "payload files per pack")


@dataclass(frozen=True)
class DaemonConfig:
    """The vehicle service (edge_omen/daemon): when it may train, how it gates, where it talks."""

    require_park_gear: bool = True
    max_speed_mps: float = _bounded(0.1, 0.0, 5.0, "standing still")
    require_ignition_off: bool = False
    power: Literal["charging", "charging_or_soc", "any"] = "charging_or_soc"
    min_soc: float = _bounded(0.5, 0.0, 1.0, "battery state of charge that allows training without charging")
    hold_s: float = _bounded(30.0, 0.0, 3600.0, "parked this long before a step starts")
    preempt_timeout_s: float = _bounded(60.0, 1.0, 3600.0, "the trainer must checkpoint and stop within this")
    max_trainer_crashes: int = _bounded(3, 1, 100, "a job fails after its trainer dies this often in a row")
    tick_s: float = _bounded(1.0, 0.05, 60.0, "main loop period")
    # process: the daemon runs the trainer as its child; systemd: it writes <state_dir>/jobs/request and
    # edge-omen-trainer.path starts edge-omen-trainer.service (its own memory cap and idle scheduling)
    trainer_launch: Literal["process", "systemd"] = "process"
    trainer_nice: int = _bounded(19, 0, 19, "CPU niceness of the trainer process")
    memory_budget_mb: int = _bounded(4096, 64, 1_000_000, "the trainer's peak resident memory")
    # 0: as many as the cores other processes leave free, re-read every few seconds (train/threads.py);
    # N: exactly N (bit-repeatable training, but beside a busy process N > 1 threads collapse)
    trainer_threads: int = _bounded(0, 0, 256, "CPU threads of the trainer (0: follow the free cores)")
    pseudo_label_theta: float = _bounded(0.3, 0.0, 0.99, "old-class detections above this become pseudo-labels")
    # true: per old class, the θ that best separates the old model's detections on the labelled replay
    # buffer (continual/calibration.py); pseudo_label_theta is then the fallback for a class it cannot tell
    calibrate_theta: bool = False
    gate_max_fpp: float = _bounded(5.0, 0.0, 100.0, "old classes' mAP_f may drop by at most this (points)")
    gate_min_new_map_f: float = _bounded(0.05, 0.0, 1.0, "each new class must reach this mAP_f")
    trial_min_agreement: float = _bounded(0.7, 0.0, 1.0, "old-class detections the new model must agree on")
    trial_max_latency_ratio: float = _bounded(1.5, 1.0, 10.0, "new model's inference time over the active one's")
    trial_sequences: int = _bounded(3, 1, 100, "recent drives the trial runs both models on")
    keep_models: int = _bounded(3, 0, 100, "earlier models kept for a rollback besides the active one")
    replay_size: int = _bounded(30, 1, 1000, "sequences in the replay buffer")
    # where the trainer runs the models (step, gate, trial): cpu, cuda, cuda:N, or auto (a GPU if torch sees
    # one). Parked, a vehicle's GPU is free of the driving stack; the segmenter runs on the CPU either way
    trainer_device: str = "cpu"
    # on a GPU, torch's share of its memory (step, gate and trial), so that whatever else runs there keeps the
    # rest; a keyframe that does not fit trains again at half the micro-batch (train/device_memory.py)
    trainer_device_memory_mb: int = _bounded(0, 0, 10_000_000, "GPU memory the trainer may allocate (0: all of it)")
    notify_command: str = ""  # run after a model switch with (version, path), e.g. to tell the driving stack
    socket_group: str = ""  # group allowed on the control socket (default: the service's own)
    metrics_file: Path = Path("~/.local/state/edge-omen/edge_omen.prom")  # node_exporter textfile

    def __post_init__(self) -> None:
        if not re.fullmatch(r"auto|cpu|cuda(:[0-9]+)?", self.trainer_device.strip().lower()):
            raise ConfigError(f"daemon.trainer_device {self.trainer_device!r} is not a device",
                              "use auto, cpu, cuda or cuda:N")


@dataclass(frozen=True)
class LogConfig:
    level: Literal["debug", "info", "warning", "error"] = "info"


@dataclass(frozen=True)
class SegmentConfig:
    """The open-vocabulary segmenter (a YOLO-seg ONNX export) the pseudo-label filter asks for masks."""

    model: Path = Path(__file__).parent / "segment" / "models" / "sim_segmenter.onnx"
    runtime: Literal["opencv", "onnxruntime"] = "opencv"
    score_threshold: float = _bounded(0.25, 0.0, 1.0, "keep detections scoring above this (Ultralytics conf)")
    nms_iou: float = _bounded(0.7, 0.0, 1.0, "NMS IoU threshold, v8-layout models only (Ultralytics iou)")
    threads: int = _bounded(2, 1, 64, "CPU threads of the segmenter's runtime")


@dataclass(frozen=True)
class Config:
    sequence: SequenceConfig = SequenceConfig()
    paths: PathsConfig = PathsConfig()
    store: StoreConfig = StoreConfig()
    record: RecordConfig = RecordConfig()
    can: CanConfig = CanConfig()
    pose: PoseConfig = PoseConfig()
    sim: SimVehicleConfig = SimVehicleConfig()
    packs: PacksConfig = PacksConfig()
    daemon: DaemonConfig = DaemonConfig()
    log: LogConfig = LogConfig()
    segment: SegmentConfig = SegmentConfig()


def load_config(
    path: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    overrides: list[str] | None = None,
) -> Config:
    """Build the Config from defaults, then the TOML file, then the environment, then `--set` flags."""
    env = os.environ if env is None else env
    layers: list[tuple[str, bool, dict[str, dict[str, Any]]]] = []  # (origin, values are text, layer)
    given_by = "--config" if path else f"${ENV_CONFIG_FILE}"
    path = path or env.get(ENV_CONFIG_FILE) or None
    if path is not None:
        layers.append((str(path), False, _read_toml(Path(path), given_by)))
    layers.append(("environment", True, _env_layer(env)))
    layers.append(("--set", True, _flag_layer(overrides or [])))

    sections: dict[str, dict[str, Any]] = {}
    for origin, text, layer in layers:
        for section, values in layer.items():
            cls = _section_class(section, origin)
            for key, value in values.items():
                f = _field(cls, section, key, origin)
                sections.setdefault(section, {})[key] = _coerce(cls, f, value, f"{section}.{key}", origin, text)
    return Config(**{name: _section_class(name, "")(**vals) for name, vals in sections.items()})


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """Plain, TOML-shaped view (for `edge-omen config show`)."""
    out: dict[str, dict[str, Any]] = {}
    for f in dataclasses.fields(cfg):
        out[f.name] = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(getattr(cfg, f.name)).items()}
    return out


def _read_toml(path: Path, given_by: str = "--config") -> dict[str, dict[str, Any]]:
    try:
        raw = _read_file(path)
    except FileNotFoundError:
        if given_by == "--config":
            raise ConfigError(f"config file not found: {path}", "pass an existing file with --config") from None
        raise ConfigError(f"config file not found: {path} (from {given_by})",
                          f"set {given_by} to an existing file, or unset it") from None
    except OSError as e:  # a directory, no permission, an I/O error
        raise ConfigError(f"cannot read config file {path}: {e.strerror}", "pass a readable TOML file") from None
    try:
        data = tomllib.loads(raw.decode("utf-8-sig"))  # -sig: drops the byte-order mark some editors write
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: not UTF-8 text (at byte offset {e.start})",
                          "save the file as UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}") from None
    except ValueError:  # int() refuses over sys.get_int_max_str_digits() digits
        raise ConfigError(f"{path}: a number in it is too large (over {sys.get_int_max_str_digits()} digits)",
                          "no setting takes a number that long") from None
    except RecursionError:
        raise ConfigError(f"{path} is not valid TOML: its arrays or tables nest too deeply") from None
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: top-level key {section!r} must be a [section] table", _known_sections())
    return data


def _read_file(path: Path) -> bytes:
    """The file's bytes, refusing what is not a regular file before reading: /dev/zero never ends and
    a FIFO blocks (hence O_NONBLOCK on open); a configuration is a few kilobytes, so a huge one is a mistake."""
    if "\0" in str(path):
        raise ConfigError(f"config file name {str(path)!r} contains a NUL byte", "pass the file's real path")
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
        if not stat.S_ISREG(mode):
            raise ConfigError(f"config file {path} is not a regular file (a device, pipe or socket)",
                              "pass a TOML file on disk")
        with os.fdopen(fd, "rb", closefd=False) as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"config file {path} is larger than {MAX_FILE_BYTES // 1024} KiB",
                          "a configuration is a few kilobytes: pass the right file")
    return raw


def _env_layer(env: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    layer: dict[str, dict[str, Any]] = {}
    for name, value in env.items():
        if not name.startswith(ENV_PREFIX) or name in ENV_NOT_CONFIG:
            continue
        section, sep, key = name[len(ENV_PREFIX):].lower().partition("__")
        if not sep:
            raise ConfigError(f"environment variable {name} is not of the form {ENV_PREFIX}SECTION__KEY")
        layer.setdefault(section, {})[key] = value
    return layer


def _flag_layer(overrides: list[str]) -> dict[str, dict[str, Any]]:
    layer: dict[str, dict[str, Any]] = {}
    for item in overrides:
        dotted, eq, value = item.partition("=")
        section, dot, key = dotted.strip().partition(".")
        if not eq or not dot:
            raise ConfigError(f"--set {item!r} is not of the form section.key=value")
        layer.setdefault(section, {})[key] = value.strip()
    return layer


def _known_sections() -> str:
    return "known sections: " + ", ".join(f.name for f in dataclasses.fields(Config))


def _section_class(section: str, origin: str) -> type:
    for f in dataclasses.fields(Config):
        if f.name == section:
            return typing.get_type_hints(Config)[section]
    raise ConfigError(f"{origin}: unknown config section [{section}]", _known_sections())


def _field(cls: type, section: str, key: str, origin: str) -> dataclasses.Field[Any]:
    for f in dataclasses.fields(cls):
        if f.name == key:
            return f
    known = ", ".join(f.name for f in dataclasses.fields(cls))
    raise ConfigError(f"{origin}: unknown key {section}.{key}", f"[{section}] accepts: {known}")


def _coerce(cls: type, f: dataclasses.Field[Any], value: Any, name: str, origin: str, text: bool) -> Any:
    """`value` checked against the field's type. Only `text` layers (environment, --set) have their strings
    parsed: TOML has types of its own, so `budget_mb = "500"` there is a mistake worth naming."""
    hint = typing.get_type_hints(cls)[f.name]
    shown = _shown(value)
    bad = lambda accepted: ConfigError(f"{origin}: {name} = {shown} is invalid", f"expected {accepted}")  # noqa: E731
    wrong = lambda accepted: bad(accepted if text else f"{accepted}, got {_kind(value)}")  # noqa: E731
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            accepted = "one of " + ", ".join(repr(c) for c in choices)
            raise bad(accepted) if isinstance(value, str) else wrong(accepted)
        return value
    if hint is bool:
        if isinstance(value, bool):
            return value
        if text and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
        raise wrong("true or false")
    if hint in (int, float):
        number = _number(value, hint, text, name, origin, f.metadata)
        if number is None:
            raise wrong(f"a number ({hint.__name__})")
        if not math.isfinite(number):
            raise bad("a finite number")
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if (lo is not None and number < lo) or (hi is not None and number > hi):
            raise bad(f"a value in [{lo}, {hi}]" if lo is not None and hi is not None
                      else f"at least {lo}" if lo is not None else f"at most {hi}")
        return number
    if hint in (Path, str):
        if not isinstance(value, str) or (hint is Path and not value):
            raise wrong("a path" if hint is Path else "a string")
        _refuse_nul(value, name, origin)
        return Path(value) if hint is Path else value
    if typing.get_origin(hint) is tuple:
        elem = typing.get_args(hint)[0]
        if dataclasses.is_dataclass(elem):
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                raise wrong(f"a list of tables ([[{name}]] in TOML)")
            return tuple(_build(elem, v, f"{name}[{i}]", origin) for i, v in enumerate(value))
        items = [s.strip() for s in value.split(",") if s.strip()] if isinstance(value, str) and text else value
        if not isinstance(items, list):
            raise wrong(f"a list of {elem.__name__}")
        if elem is str:
            if not all(isinstance(v, str) for v in items):
                raise bad("a list of strings")
            for v in items:
                _refuse_nul(v, name, origin)
            return tuple(items)
        numbers = tuple(_number(v, elem, text, f"{name}[{i}]", origin, {}) for i, v in enumerate(items))
        if None in numbers:
            i = numbers.index(None)
            raise bad(f"a list of numbers ({elem.__name__})" + ("" if text else f", got {_kind(items[i])} at [{i}]"))
        if not all(math.isfinite(v) for v in numbers):
            raise bad(f"a list of finite numbers ({elem.__name__})")
        length = f.metadata.get("length")
        if length is not None and len(numbers) != length:
            raise bad(f"exactly {length} numbers")
        return tuple(float(v) if elem is float else v for v in numbers)
    raise AssertionError(f"config field {name} has unsupported type {hint}")


def _number(value: Any, kind: type, text: bool, name: str, origin: str, bounds: Mapping[str, Any]) -> Any:
    """`value` as an int or float of `kind`, None when it is no such number, or ConfigError when it is too
    large to hold: float() of a 400-digit integer overflows, and code past here takes 64-bit integers."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)) or (isinstance(value, str) and not text):
        return None
    most = INT_MAX if kind is int else float(f"{sys.float_info.max:.3g}")
    lo = -most if bounds.get("min") is None else bounds["min"]
    hi = most if bounds.get("max") is None else bounds["max"]
    size = "small" if (value.strip().startswith("-") if isinstance(value, str) else value < 0) else "large"
    too_large = lambda: ConfigError(f"{origin}: {name} = {_shown(value)} is too {size}",  # noqa: E731
                                    f"expected a value in [{lo}, {hi}]")
    spelled = value.strip().lstrip("+-").lower() if isinstance(value, str) else ""
    try:
        number = kind(value) if isinstance(value, str) or kind is float else value
    except OverflowError:
        raise too_large() from None
    except ValueError:  # not a number, or int() of over sys.get_int_max_str_digits() digits
        if spelled.replace("_", "").isdigit():
            raise too_large() from None
        return None
    if kind is int and not isinstance(number, int):
        return None
    if (kind is int and abs(number) > INT_MAX) or (math.isinf(number) and spelled not in ("", "inf", "infinity")):
        raise too_large()  # float("1e400") is inf; only a spelled-out inf is "not finite"
    return number


def _refuse_nul(value: str, name: str, origin: str) -> None:
    """A NUL byte ends a C string: no path, device or name can hold one, and os calls would raise later."""
    if "\0" in value:
        raise ConfigError(f"{origin}: {name} = {_shown(value)} contains a NUL byte", "remove it from the value")


_TOML_KINDS = ((bool, "a boolean"), (int, "an integer"), (float, "a float"), (str, "a string"), (list, "a list"),
               (dict, "a table"), (datetime.datetime, "a date-time"), (datetime.date, "a date"),
               (datetime.time, "a time"))


def _kind(value: Any) -> str:
    """What TOML calls the type of `value`, for "expected a number, got a list"."""
    return next((kind for t, kind in _TOML_KINDS if isinstance(value, t)), type(value).__name__)


def _shown(value: Any) -> str:
    """`value` as a message quotes it: dates as TOML writes them, a long value cut short."""
    shown = value.isoformat() if isinstance(value, (datetime.date, datetime.time)) else repr(value)
    return shown if len(shown) <= 60 else f"{shown[:40]}... ({len(shown)} characters)"


def _build(cls: type, values: dict[str, Any], name: str, origin: str) -> Any:
    """One nested table (e.g. a camera) -> its dataclass, every key checked and coerced."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{origin}: unknown key {name}.{key}", f"accepted: {', '.join(known)}")
        out[key] = _coerce(cls, known[key], value, f"{name}.{key}", origin, text=False)
    missing = [k for k, f in known.items() if f.default is dataclasses.MISSING and k not in out]
    if missing:
        raise ConfigError(f"{origin}: {name} lacks {', '.join(missing)}", "these keys have no default")
    return cls(**out)

