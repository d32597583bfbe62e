import math

import cantools
import pytest

from edge_omen.config import CanConfig
from edge_omen.errors import BadInput
from edge_omen.record.odometry import OdometryPose
from edge_omen.record.vehicle_state import VehicleState, VehicleStateDecoder
from edge_omen.sequence.records import CanFrame

DBC = """VERSION ""
BS_:
BU_: ECU
BO_ 256 Motion: 8 ECU
 SG_ VehicleSpeed : 0|16@1+ (0.01,0) [0|655.35] "m/s" ECU
 SG_ YawRate : 16|16@1- (0.0001,0) [-3.2768|3.2767] "rad/s" ECU
 SG_ SteeringAngle : 32|16@1- (0.001,0) [-32.768|32.767] "rad" ECU
BO_ 512 Powertrain: 8 ECU
 SG_ Gear : 0|3@1+ (1,0) [0|3] "" ECU
 SG_ Ignition : 3|1@1+ (1,0) [0|1] "" ECU
 SG_ Charging : 4|1@1+ (1,0) [0|1] "" ECU
 SG_ StateOfCharge : 8|8@1+ (0.5,0) [0|100] "%" ECU
VAL_ 512 Gear 0 "P" 1 "R" 2 "N" 3 "D" ;
"""


@pytest.fixture
def decoder(tmp_path):
    (tmp_path / "v.dbc").write_text(DBC)
    return VehicleStateDecoder(CanConfig(dbc=str(tmp_path / "v.dbc"))), cantools.database.load_string(DBC)


def test_state_decodes_as_the_dbc_says(decoder):
    dec, db = decoder
    motion = db.get_message_by_name("Motion")
    power = db.get_message_by_name("Powertrain")
    dec.feed(CanFrame(1, motion.frame_id, motion.encode({"VehicleSpeed": 12.34, "YawRate": -0.25, "SteeringAngle": 0.1})))
    s = dec.feed(CanFrame(2, power.frame_id, power.encode({"Gear": "P", "Ignition": 1, "Charging": 1,
                                                            "StateOfCharge": 80})))
    assert s == VehicleState(t_ns=2, speed_mps=pytest.approx(12.34), yaw_rate_rps=pytest.approx(-0.25),
                             steering_rad=pytest.approx(0.1), gear="P", ignition=True, charging=True, soc=0.8)
    assert dec.feed(CanFrame(3, 0x7FF, b"\x00")) is None  # not a frame the state is in


def test_missing_signal_and_bad_dbc_are_named(tmp_path):
    (tmp_path / "v.dbc").write_text(DBC)
    with pytest.raises(BadInput, match="has no signal 'Speed' \\(\\[can\\] speed_signal\\)"):
        VehicleStateDecoder(CanConfig(dbc=str(tmp_path / "v.dbc"), speed_signal="Speed"))
    (tmp_path / "bad.dbc").write_text("this is not a dbc")
    with pytest.raises(BadInput):
        VehicleStateDecoder(CanConfig(dbc=str(tmp_path / "bad.dbc")))
    with pytest.raises(BadInput, match="DBC file not found"):
        VehicleStateDecoder(CanConfig(dbc=str(tmp_path / "none.dbc")))


def test_odometry_integrates_a_circle():
    poses = []
    odo = OdometryPose(poses.append)
    v, w = 5.0, 0.5  # radius 10 m
    steps = 1000
    period = 2 * math.pi / w
    for k in range(steps + 1):
        odo.feed(VehicleState(t_ns=int(k * period / steps * 1e9), speed_mps=v, yaw_rate_rps=w))
    last = poses[-1].pose
    assert last.translation[0] == pytest.approx(0.0, abs=0.05) and last.translation[1] == pytest.approx(0.0, abs=0.05)
    half = min(poses, key=lambda p: abs(p.t_ns - period / 2 * 1e9)).pose
    assert half.translation[1] == pytest.approx(20.0, abs=0.3)  # the far side of the circle
    assert all(b.t_ns - a.t_ns >= 50_000_000 for a, b in zip(poses, poses[1:]))
