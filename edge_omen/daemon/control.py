"""The control socket: a Unix stream socket, one JSON request and one JSON reply per connection.

Who may talk is decided by the kernel's word, not the client's: SO_PEERCRED gives the peer's uid and
gid, and only root, the service's own user, and members of the allowed group get an answer. The
socket file is mode 0660. The CLI uses it when the daemon runs and reads the store directly otherwise.
"""

from __future__ import annotations

import grp
import json
import logging
import os
import socket
import socketserver
import struct
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import EdgeOmenError, Unavailable

log = logging.getLogger("edge_omen.control")

MAX_REQUEST_BYTES = 64 * 1024
REQUEST_TIMEOUT_S = 10.0
Handler = Callable[[dict[str, Any]], Any]


class NotRunning(Unavailable):
    """No daemon listens: the caller reads the store directly. Other Unavailables mean one runs but
    could not be reached, which the caller should say rather than report it as stopped."""


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end, from the kernel."""
    data = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", data)


def _groups_of(pid: int) -> set[int]:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Groups:"):
                return {int(g) for g in line.split()[1:]}
    except OSError:
        pass
    return set()


class ControlServer:
    def __init__(self, path: str | os.PathLike[str], handlers: dict[str, Handler], group: str = "") -> None:
        self.path = Path(path)
        self.handlers = handlers
        self.uid = os.getuid()
        self.gid = grp.getgrnam(group).gr_gid if group else os.getgid()
        self.refused = 0
        self._server: socketserver.UnixStreamServer | None = None
        self._thread: threading.Thread | None = None

    def allowed(self, pid: int, uid: int, gid: int) -> bool:
        return uid in (0, self.uid) or gid == self.gid or self.gid in _groups_of(pid)

    def start(self) -> None:
        outer = self

        class _Handle(socketserver.StreamRequestHandler):
            timeout = REQUEST_TIMEOUT_S  # a peer that connects and never writes must not hold a thread

            def handle(self) -> None:
                pid, uid, gid = peer_credentials(self.request)
                # Read the request even from a peer we refuse: closing with it unread would make the
                # kernel reset the connection, and the peer would see a broken pipe, not the reason.
                try:
                    line = self.rfile.readline(MAX_REQUEST_BYTES)
                except OSError:
                    return
                if not outer.allowed(pid, uid, gid):
                    outer.refused += 1
                    log.warning("event=control_refused pid=%d uid=%d gid=%d", pid, uid, gid)
                    self._reply({"ok": False, "error": "permission denied: not the service's user or group"})
                    return
                try:
                    req = json.loads(line)
                    cmd = req["cmd"]
                    handler = outer.handlers[cmd]
                except (ValueError, KeyError, TypeError):
                    self._reply({"ok": False, "error": f"bad request; commands: {', '.join(sorted(outer.handlers))}"})
                    return
                try:
                    self._reply({"ok": True, "result": handler(req)})
                except EdgeOmenError as e:
                    self._reply({"ok": False, "error": str(e), "exit_code": e.exit_code})
                except Exception as e:  # the loop boundary: a handler bug must not kill the socket
                    log.exception("event=control_handler_failed cmd=%s", cmd)
                    self._reply({"ok": False, "error": f"internal error: {e!r}"})

            def _reply(self, obj: dict[str, Any]) -> None:
                try:
                    self.wfile.write((json.dumps(obj, default=str) + "\n").encode())
                except OSError:  # the peer left before the answer: nothing to tell it
                    pass

        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()  # a stale socket from a previous run
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._server = socketserver.ThreadingUnixStreamServer(str(self.path), _Handle)
        self._server.daemon_threads = True
        os.chmod(self.path, 0o660)
        self._thread = threading.Thread(target=self._server.serve_forever, name="control-socket", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def request(path: str | os.PathLike[str], cmd: str, timeout_s: float = 10.0, **args: Any) -> Any:
    """Ask the daemon; NotRunning if there is none, Unavailable if it cannot be reached."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as e:
            raise NotRunning(f"the daemon is not running (no control socket at {path}): {e.strerror}") from None
        except PermissionError:
            raise Unavailable(f"permission denied on the control socket {path}",
                              "run as the service's user or a member of its group") from None
        except TimeoutError:
            raise Unavailable(f"the daemon did not accept a control connection within {timeout_s:g} s",
                              "see `journalctl -u edge-omen` for what it is doing") from None
        try:
            s.sendall((json.dumps({"cmd": cmd, **args}) + "\n").encode())
        except (BrokenPipeError, ConnectionResetError):
            pass  # the daemon answered and closed without reading our request: its answer says why
        data = b""
        try:
            while not data.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
        except TimeoutError:
            raise Unavailable(f"the daemon did not answer {cmd!r} within {timeout_s:g} s on {path}",
                              "see `journalctl -u edge-omen` for what it is doing") from None
        except OSError as e:
            raise Unavailable(f"the control connection to {path} broke: {e.strerror or e}") from None
    try:
        reply = json.loads(data)
    except ValueError:
        raise Unavailable(f"the daemon closed the control connection without a usable answer to {cmd!r}"
                          f" ({len(data)} bytes)", "see `journalctl -u edge-omen` for why") from None
    if not reply.get("ok"):
        err = EdgeOmenError(reply.get("error", "unknown error"))
        err.exit_code = reply.get("exit_code", 1)
        raise err
    return reply["result"]
