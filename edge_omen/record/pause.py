"""Recording pauses while the vehicle stands in park, and resumes the moment it shifts out.

A parked vehicle sees the same view for hours: recording it would fill the store with one scene that
teaches the model nothing, and take CPU from the step that trains while parked (training ran 1.3x
faster with the pause than beside the recording parked vehicle: docs/recording.md).
`record.while_parked` keeps recording on.
"""

from __future__ import annotations

from .recorder import Recorder
from .vehicle_state import VehicleState

STANDING_MPS = 0.1


def in_park(s: VehicleState) -> bool:
    return s.gear == "P" and s.speed_mps is not None and abs(s.speed_mps) <= STANDING_MPS


class ParkPause:
    """Fed every decoded vehicle state, from the CAN source's thread."""

    def __init__(self, recorder: Recorder, while_parked: bool) -> None:
        self.recorder = recorder
        self.enabled = not while_parked

    def feed(self, state: VehicleState | None) -> None:
        if not self.enabled or state is None:
            return
        if in_park(state):
            self.recorder.pause("the vehicle stands in park")
        else:
            self.recorder.resume()
