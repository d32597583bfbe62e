import os
import pwd
import shutil
import tempfile
from pathlib import Path

import pytest

from edge_omen.daemon.control import ControlServer, request
from edge_omen.errors import EdgeOmenError, Unavailable


@pytest.fixture
def server(tmp_path):
    run = Path(tempfile.mkdtemp(prefix="edge-omen-sock-", dir="/tmp"))  # reachable by other users
    run.chmod(0o755)
    srv = ControlServer(run / "control.sock", {"status": lambda req: {"recording": True},
                                                    "echo": lambda req: req.get("x"),
                                                    "fail": lambda req: (_ for _ in ()).throw(EdgeOmenError("nope"))})
    srv.start()
    yield srv
    srv.stop()
    shutil.rmtree(run, ignore_errors=True)


def test_requests_and_errors(server):
    assert request(server.path, "status") == {"recording": True}
    assert request(server.path, "echo", x=[1, 2]) == [1, 2]
    with pytest.raises(EdgeOmenError, match="nope"):
        request(server.path, "fail")
    with pytest.raises(EdgeOmenError, match="bad request; commands: echo, fail, status"):
        request(server.path, "frobnicate")
    assert oct(server.path.stat().st_mode & 0o777) == "0o660"


def test_no_daemon_is_unavailable(tmp_path):
    with pytest.raises(Unavailable, match="the daemon is not running"):
        request(tmp_path / "none.sock", "status")


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to drop to another uid")
def test_a_peer_of_another_uid_is_refused(server):
    nobody = pwd.getpwnam("nobody")
    os.chmod(server.path, 0o666)  # let the socket file through, so it is SO_PEERCRED that refuses
    pid = os.fork()
    if pid == 0:  # the child drops to nobody and asks
        try:
            os.setgroups([])
            os.setgid(nobody.pw_gid)
            os.setuid(nobody.pw_uid)
            try:
                request(server.path, "status")
                os._exit(1)  # answered: wrong
            except EdgeOmenError as e:
                os._exit(0 if "permission denied" in str(e) else 2)
        except BaseException:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0 and server.refused == 1
    assert request(server.path, "status") == {"recording": True}  # root still gets an answer


def _one_shot_server(path, reply: bytes, read_first: bool = False):
    """A listener that answers its first connection with `reply` and closes it."""
    import socket
    import threading
    lsock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    lsock.bind(str(path))
    lsock.listen()
    closed = threading.Event()

    def serve():
        conn, _ = lsock.accept()
        if read_first:
            conn.recv(65536)
        if reply:
            conn.sendall(reply)
        conn.close()
        lsock.close()
        closed.set()

    threading.Thread(target=serve, daemon=True).start()
    return closed


def test_an_answer_given_before_the_request_is_read_still_reaches_the_client(tmp_path, monkeypatch):
    """The refusal race CI hit: the daemon replied and closed before the client had sent, so the send
    broke with EPIPE; the reply is still in the client's queue and must be what the user sees."""
    import socket
    import threading

    from edge_omen.daemon import control
    closed = _one_shot_server(tmp_path / "c.sock", b'{"ok": false, "error": "permission denied: not yours"}\n')

    class LateSender(socket.socket):
        def sendall(self, data, *a):
            if threading.current_thread() is threading.main_thread():  # the client, not the server
                assert closed.wait(5)
            return super().sendall(data, *a)

    monkeypatch.setattr(control.socket, "socket", LateSender)
    with pytest.raises(EdgeOmenError, match="permission denied: not yours"):
        request(tmp_path / "c.sock", "status")


def test_a_daemon_that_closes_without_an_answer_is_a_clear_error(tmp_path):
    _one_shot_server(tmp_path / "a.sock", b"", read_first=True)
    with pytest.raises(Unavailable, match="closed the control connection without a usable answer to 'status'"):
        request(tmp_path / "a.sock", "status")
    _one_shot_server(tmp_path / "b.sock", b"")  # closed with the request unread: reset, or EOF if before the send
    with pytest.raises(Unavailable, match="b.sock broke: Connection reset|without a usable answer"):
        request(tmp_path / "b.sock", "status")


def test_a_daemon_that_never_answers_times_out_clearly(tmp_path):
    import socket
    lsock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    lsock.bind(str(tmp_path / "c.sock"))
    lsock.listen()
    try:
        with pytest.raises(Unavailable, match="did not answer 'status' within 0.2 s"):
            request(tmp_path / "c.sock", "status", timeout_s=0.2)
    finally:
        lsock.close()


def test_status_says_unreachable_rather_than_stopped_when_the_daemon_does_not_answer(tmp_path, capsys):
    from edge_omen.cli import main
    from edge_omen.store.store import Store

    Store(tmp_path / "store", quota_bytes=10**9).close()
    (tmp_path / "state" / "models").mkdir(parents=True)
    _one_shot_server(tmp_path / "state" / "control.sock", b"", read_first=True)
    code = main(["--set", f"store.root={tmp_path}/store", "--set", f"paths.state_dir={tmp_path}/state", "status"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert out.splitlines()[0].startswith("daemon: unreachable (the daemon closed the control connection without")
    assert "store: 0 sequences" in out
