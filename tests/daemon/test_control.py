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
