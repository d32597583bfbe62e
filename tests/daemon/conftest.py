import socket

import pytest

from edge_omen.config import load_config


@pytest.fixture
def daemon_config(tmp_path):
    """A daemon on the tiny simulated vehicle, parked all along (and recording all the same, which a
    parked vehicle does not by default), with everything under tmp_path."""
    state = tmp_path / "state"
    sets = [f"paths.state_dir={state}", f"store.root={state}/store", f"packs.inbox={state}/inbox",
            f"packs.trust_dir={tmp_path}/trust", f"packs.quarantine_dir={state}/quarantine",
            f"packs.outbox={state}/outbox", f"daemon.metrics_file={state}/edge_omen.prom",
            "sim.preset=tiny", "sim.speed=20", "sim.plan=parked", "record.while_parked=true", "sequence.duration_s=4",
            "daemon.hold_s=0", "daemon.power=any", "daemon.tick_s=0.1"]
    (tmp_path / "trust").mkdir()
    return load_config(env={}, overrides=sets), sets


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(5)
    yield path, s
    s.close()
