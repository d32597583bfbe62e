import os
import socket

from edge_omen.daemon.notify import Notifier


def test_messages_reach_a_fake_notify_socket(tmp_path):
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(path)
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled and n.watchdog_interval_s == 2.0
        n.ready("recording, buffer 30/30")
        n.watchdog()
        n.status("step: stage 1 40%\nsecond line")
        n.stopping()
        got = [s.recv(4096).decode() for _ in range(4)]
    assert got == ["READY=1\nSTATUS=recording, buffer 30/30", "WATCHDOG=1", "STATUS=step: stage 1 40% second line",
                   "STOPPING=1\nSTATUS=stopping"]


def test_abstract_socket_and_no_socket():
    name = f"@edge-omen-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind("\0" + name[1:])
        assert Notifier({"NOTIFY_SOCKET": name}).ready("up")
        assert s.recv(100) == b"READY=1\nSTATUS=up"
    quiet = Notifier({})
    assert not quiet.enabled and not quiet.ready("up") and quiet.watchdog_interval_s is None
    other = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_interval_s is None  # the watchdog is another process's
