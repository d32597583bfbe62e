import pytest

from edge_omen.config import DaemonConfig
from edge_omen.daemon.parked import ParkedRule
from edge_omen.record.vehicle_state import VehicleState

S = 10**9
PARKED = VehicleState(t_ns=1, speed_mps=0.0, yaw_rate_rps=0.0, gear="P", ignition=False, charging=True, soc=0.3)


def test_holds_only_after_the_hold_time_and_resets_when_driving():
    rule = ParkedRule(DaemonConfig(hold_s=30))
    assert rule.evaluate(PARKED, 0).ready is False and rule.evaluate(PARKED, 0).parked
    assert not rule.evaluate(PARKED, 29 * S).ready
    assert rule.evaluate(PARKED, 31 * S).ready
    drive = VehicleState(t_ns=2, speed_mps=3.0, gear="D", ignition=True, charging=False, soc=0.8)
    v = rule.evaluate(drive, 32 * S)
    assert not v.parked and v.why_not == ("gear D", "speed 3.0")
    assert not rule.evaluate(PARKED, 33 * S).ready  # the hold starts again


@pytest.mark.parametrize("power, state, ok", [
    ("charging", PARKED, True),
    ("charging", PARKED.__class__(**{**PARKED.__dict__, "charging": False, "soc": 0.9}), False),
    ("charging_or_soc", PARKED.__class__(**{**PARKED.__dict__, "charging": False, "soc": 0.9}), True),
    ("charging_or_soc", PARKED.__class__(**{**PARKED.__dict__, "charging": False, "soc": 0.2}), False),
    ("any", PARKED.__class__(**{**PARKED.__dict__, "charging": False, "soc": 0.0}), True),
])
def test_power_policy(power, state, ok):
    assert ParkedRule(DaemonConfig(power=power, hold_s=0)).evaluate(state, 0).ready is ok


def test_no_state_is_not_parked():
    assert ParkedRule(DaemonConfig(hold_s=0)).evaluate(None, 0).why_not == ("no vehicle state yet",)
    assert "ignition on" in ParkedRule(DaemonConfig(require_ignition_off=True)).check(
        PARKED.__class__(**{**PARKED.__dict__, "ignition": True}))
