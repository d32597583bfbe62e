"""A table row: a method, optionally with one or more ablation toggles (the paper's Tables V-IX).

    omen                        the method as it is
    omen:filter=off             OMEN without the segmenter filter
    omen:replay=random          another replay strategy (continual.replay.STRATEGIES)
    omen:theta=0.2              another proposal threshold
    omen:theta=auto             θ per old class, calibrated on the replay buffer (continual.calibration)
    omen:buffer=12              another N_replay

The row's text is also its folder name in the results and the work directory.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..continual.methods import METHODS, Method, resolve
from ..errors import UsageError

KEYS = ("filter", "replay", "theta", "buffer")


@dataclass(frozen=True)
class Row:
    name: str  # as written: the folder name and the table label
    method: str
    filter: bool | None = None  # None: the method's own
    replay_strategy: str | None = None
    theta: float | None = None
    calibrate_theta: bool = False
    replay_size: int | None = None  # None: the size's N_replay

    def resolved(self) -> Method:
        return resolve(self.method, self.filter, self.replay_strategy)


def parse_row(text: str) -> Row:
    method, *toggles = text.split(":")
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}", "methods are " + ", ".join(METHODS))
    kw: dict[str, object] = {}
    for t in toggles:
        key, _, value = t.partition("=")
        if key not in KEYS or not value:
            raise UsageError(f"row {text!r}: bad toggle {t!r}", "toggles are " + ", ".join(f"{k}=VALUE" for k in KEYS))
        try:
            if key == "filter":
                if value not in ("on", "off"):
                    raise ValueError("on or off")
                kw["filter"] = value == "on"
            elif key == "replay":
                kw["replay_strategy"] = value
            elif key == "theta" and value == "auto":
                kw["calibrate_theta"] = True
            elif key == "theta":
                kw["theta"] = float(value)
            else:
                kw["replay_size"] = int(value)
        except ValueError as e:
            raise UsageError(f"row {text!r}: {key}={value!r} is not valid ({e})") from None
    if not re.fullmatch(r"[A-Za-z0-9.=:_-]+", text):
        raise UsageError(f"row {text!r} has characters a folder name should not have")
    row = Row(text, method, **kw)  # type: ignore[arg-type]
    m = row.resolved()  # a toggle the method cannot take (a filter without pseudo-labels, replay for joint) fails here
    if row.calibrate_theta and m.pseudo_labels == "none":
        raise UsageError(f"row {text!r}: {method} makes no pseudo-labels, so it has no θ to calibrate")
    return row


def parse_rows(texts: list[str] | tuple[str, ...]) -> tuple[Row, ...]:
    rows = tuple(parse_row(t) for t in texts)
    names = [r.name for r in rows]
    if not rows or len(set(names)) != len(names):
        raise UsageError(f"rows must be distinct and not empty: {names}")
    return rows
