import re
import shutil
import subprocess
from pathlib import Path

import pytest

from edge_omen.config import load_config

REPO = Path(__file__).parents[2]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_units_verify_cleanly_and_are_hardened():
    proc = subprocess.run([str(REPO / "deploy" / "verify-units.sh")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    scores = dict(re.findall(r"^verify-units: (.+) exposure ([0-9.]+) ", proc.stdout, re.M))
    assert scores.keys() == {"edge-omen.service", "edge-omen-trainer.service",
                             "edge-omen-trainer.service with deploy/trainer-gpu.conf"}, proc.stdout
    assert float(scores["edge-omen.service"]) <= 2.0 and float(scores["edge-omen-trainer.service"]) <= 1.0
    assert float(scores["edge-omen-trainer.service with deploy/trainer-gpu.conf"]) <= 1.0  # no network there either


def test_the_gpu_drop_in_opens_the_gpus_devices_and_nothing_else():
    """What deploy/trainer-gpu.conf changes in the trainer unit (verify-units.sh checks it parses)."""
    conf = (REPO / "deploy" / "trainer-gpu.conf").read_text()
    keys = [line.split("=")[0] for line in conf.splitlines() if "=" in line and not line.startswith("#")]
    assert sorted(set(keys)) == ["DeviceAllow", "DevicePolicy", "PrivateDevices", "ProcSubset", "SystemCallFilter"]
    assert "DeviceAllow=char-nvidia* rw" in conf and "DevicePolicy=closed" in conf
    assert "SystemCallFilter=~@privileged" in conf  # the filter is narrowed, not dropped


def test_units_keep_what_the_vehicle_needs():
    daemon = (REPO / "systemd" / "edge-omen.service").read_text()
    trainer = (REPO / "systemd" / "edge-omen-trainer.service").read_text()
    assert "Type=notify" in daemon and "NotifyAccess=main" in daemon and "WatchdogSec=" in daemon
    assert "RestrictAddressFamilies=AF_UNIX AF_CAN AF_NETLINK" in daemon and "PrivateNetwork" not in daemon
    assert "DeviceAllow=char-video4linux rw" in daemon
    for key in ("MemoryMax=", "IOSchedulingClass=idle", "Nice=19", "OOMPolicy=", "PrivateNetwork=yes"):
        assert key in trainer


@pytest.mark.parametrize("name", ["vehicle.toml", "sim-vehicle.toml"])
def test_example_configs_are_valid(name):
    cfg = load_config(REPO / "deploy" / "configs" / name, env={})
    assert cfg.store.root == Path("/var/lib/edge-omen/store")
    if name == "vehicle.toml":
        assert [c.name for c in cfg.record.cameras][0] == "CAM_FRONT" and len(cfg.record.cameras) == 6
        assert cfg.can.interface == "socketcan" and cfg.pose.source == "gnss"


@pytest.mark.skipif(shutil.which("useradd") is None, reason="useradd is not installed here")
def test_install_into_a_staging_root_is_idempotent_and_uninstalls(tmp_path):
    root = tmp_path / "root"
    run = lambda *a: subprocess.run([str(REPO / "deploy" / "install.sh"), "--root", str(root), *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=600)
    first = run("--pip-args", "--no-deps")
    assert first.returncode == 0, first.stderr
    assert "created user edge-omen" in first.stdout
    passwd = (root / "etc" / "passwd").read_text()
    assert passwd.startswith("edge-omen:") and "/usr/sbin/nologin" in passwd
    assert "video:" in (root / "etc" / "group").read_text() and "edge-omen" in (root / "etc" / "group").read_text()
    for unit in ("edge-omen.service", "edge-omen-trainer.service", "edge-omen-trainer.path"):
        assert (root / "etc/systemd/system" / unit).read_text() == (REPO / "systemd" / unit).read_text()
    assert (root / "opt/edge-omen/venv/bin/edge-omen").exists()
    assert oct((root / "etc/edge-omen/trust").stat().st_mode & 0o777) == "0o750"
    cfg = root / "etc/edge-omen/edge-omen.toml"
    cfg.write_text(cfg.read_text() + "\n# edited by the integrator\n")
    assert not (root / "etc/systemd/system/edge-omen-trainer.service.d").exists()  # no GPU unless asked
    second = run("--pip-args", "--no-deps", "--gpu")
    assert second.returncode == 0 and "created user" not in second.stdout
    assert (root / "etc/systemd/system/edge-omen-trainer.service.d/gpu.conf").read_text() == \
        (REPO / "deploy" / "trainer-gpu.conf").read_text()
    assert cfg.read_text().endswith("# edited by the integrator\n")  # kept
    assert [ln.split(":")[0] for ln in (root / "etc/passwd").read_text().splitlines()] == ["edge-omen"]
    gone = run("--uninstall")
    assert gone.returncode == 0
    assert not (root / "opt/edge-omen").exists() and not list((root / "etc/systemd/system").iterdir())
    assert cfg.exists() and not (root / "etc/passwd").read_text().startswith("edge-omen:")
    assert run("--purge").returncode == 0 and not (root / "etc/edge-omen").exists()
