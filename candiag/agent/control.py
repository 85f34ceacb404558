"""The agent's control socket: a Unix stream socket, owner-only (0600),
one JSON request line in, one JSON answer line out.

Requests: ``{"cmd": "status"}`` -> the health report object.

The server takes up to :data:`MAX_CLIENTS` connections at once in one
thread, none blocking another: a request line must be in, and its answer
out, within :data:`CLIENT_TIMEOUT_S` of the connection, else the client is
dropped; with the table full the oldest is dropped for a new one. At
start it removes a stale socket at its path, but never a file that is not a
socket, nor a socket on which an agent answers.

The client (:func:`query`) trusts only a server that runs as its own user
or as root (``SO_PEERCRED``), and takes nothing but a JSON object for an
answer.
"""

from __future__ import annotations

import json
import logging
import os
import selectors
import socket
import stat
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import CandiagError
from ..paths import check_path, private_dir, private_runtime_dir, runtime_dir, trusted_uids
from ..waker import Waker

logger = logging.getLogger(__name__)

#: connections served at once; a new one past it drops the oldest
MAX_CLIENTS = 16
#: from its connection to its answer sent, at most (else it is dropped)
CLIENT_TIMEOUT_S = 1.0
#: the longest request line taken
REQUEST_LIMIT = 65536


def default_socket_path() -> Path:
    return Path(os.environ.get("CANDIAG_SOCKET", runtime_dir() / "candiag.sock"))


@dataclass
class _Client:
    conn: socket.socket
    deadline: float
    inbox: bytearray = field(default_factory=bytearray)
    outbox: bytes | None = None


class ControlServer:
    def __init__(self, path: str | Path, handler: Callable[[dict], dict], *,
                 max_clients: int = MAX_CLIENTS, client_timeout_s: float = CLIENT_TIMEOUT_S) -> None:
        self.path = Path(path)
        self.handler = handler
        self.max_clients, self.client_timeout_s = max_clients, client_timeout_s
        #: clients dropped (too slow, or pushed out by a newer one)
        self.dropped = 0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        #: ends the server's wait for stop(): it sleeps while no client is connected
        self._waker: Waker | None = None
        self._bound = False

    def start(self) -> None:
        parent = self.path.parent
        if parent == private_runtime_dir():
            private_dir(parent)
        else:
            parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        check_path(self.path, "control socket")
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)  # born 0600: never world- or group-writable
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        sock.listen(64)
        sock.setblocking(False)
        self._sock = sock
        self._bound = True
        self._waker = Waker()
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()

    def _remove_stale(self) -> None:
        """Unlink what sits at the path if it is a socket no agent answers on."""
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise CandiagError(f"{self.path} exists and is not a socket: not removing it "
                               f"(choose another --socket)")
        if _answers(self.path):
            raise CandiagError(f"another agent (or demo) answers on {self.path}")
        self.path.unlink()

    def stop(self) -> None:
        self._stop.set()
        if self._waker is not None:
            self._waker.wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._waker is not None and (self._thread is None or not self._thread.is_alive()):
            self._waker.close()
            self._waker = None
        if self._sock is not None:
            self._sock.close()
        if self._bound:  # never remove the socket of another agent
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            self._bound = False

    def _serve(self) -> None:
        assert self._sock is not None and self._waker is not None
        waker = self._waker
        with selectors.DefaultSelector() as selector:
            selector.register(self._sock, selectors.EVENT_READ, None)
            # stop() wakes the wait: with no client connected the server
            # sleeps until a connection or stop(), never on a timer
            selector.register(waker.fileno(), selectors.EVENT_READ, waker)
            clients: dict[socket.socket, _Client] = {}
            try:
                while not self._stop.is_set():
                    now = time.monotonic()
                    wait = min((c.deadline - now for c in clients.values()), default=None)
                    for key, _ in selector.select(None if wait is None else max(0.0, wait)):
                        if key.data is None:
                            self._accept(selector, clients)
                        elif key.data is waker:
                            waker.drain()
                        elif key.fileobj in clients:
                            self._step(selector, clients, key.data)
                    now = time.monotonic()
                    for client in [c for c in clients.values() if now >= c.deadline]:
                        logger.debug("control client dropped: too slow")
                        self._drop(selector, clients, client)
            finally:
                for client in list(clients.values()):
                    self._drop(selector, clients, client, counted=False)

    def _accept(self, selector: selectors.BaseSelector, clients: dict) -> None:
        assert self._sock is not None
        try:
            conn, _ = self._sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            if not self._stop.is_set():
                logger.exception("control accept failed")
            return
        if len(clients) >= self.max_clients:  # the oldest has waited longest for nothing
            self._drop(selector, clients, min(clients.values(), key=lambda c: c.deadline))
        conn.setblocking(False)
        client = _Client(conn, time.monotonic() + self.client_timeout_s)
        clients[conn] = client
        selector.register(conn, selectors.EVENT_READ, client)

    def _step(self, selector: selectors.BaseSelector, clients: dict, client: _Client) -> None:
        try:
            if client.outbox is None:
                chunk = client.conn.recv(4096)
                client.inbox += chunk
                if chunk and b"\n" not in client.inbox and len(client.inbox) < REQUEST_LIMIT:
                    return
                client.outbox = self._answer(bytes(client.inbox))
                selector.modify(client.conn, selectors.EVENT_WRITE, client)
            sent = client.conn.send(client.outbox)
            client.outbox = client.outbox[sent:]
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(selector, clients, client, counted=False)
            return
        if not client.outbox:
            self._drop(selector, clients, client, counted=False)

    def _answer(self, data: bytes) -> bytes:
        try:
            request = json.loads(data.split(b"\n", 1)[0].decode() or "{}")
            answer = self.handler(request if isinstance(request, dict) else {})
        except Exception as exc:  # noqa: BLE001 - a bad client must not hurt the agent
            logger.warning("control request failed: error=%s", exc)
            answer = {"error": str(exc)}
        return (json.dumps(answer, default=str) + "\n").encode()

    def _drop(self, selector: selectors.BaseSelector, clients: dict, client: _Client,
              counted: bool = True) -> None:
        self.dropped += counted
        selector.unregister(client.conn)
        del clients[client.conn]
        client.conn.close()


def _read_line(conn: socket.socket, limit: int = REQUEST_LIMIT) -> str:
    data = b""
    while b"\n" not in data and len(data) < limit:
        chunk = conn.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\n", 1)[0].decode(errors="replace")


def _answers(path: Path) -> bool:
    try:
        query(path, {"cmd": "ping"}, timeout=0.5)
        return True
    except CandiagError:
        return False


def query(path: str | Path, request: dict, timeout: float = 5.0) -> dict:
    """Ask a running agent: its answer, a JSON object. Raises
    CandiagError when none answers, when the process answering runs as
    another user than this one or root, or when the answer is no JSON
    object."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        _connect(sock, str(path), time.monotonic() + timeout)
        _check_peer(sock, path)
        sock.sendall((json.dumps(request) + "\n").encode())
        line = _read_line(sock, limit=16 * 1024 * 1024)
    except OSError as exc:
        raise CandiagError(f"no agent answers on {path}: {exc.strerror or exc}") from exc
    finally:
        sock.close()
    try:
        answer = json.loads(line)
    except json.JSONDecodeError:
        answer = None
    if not isinstance(answer, dict):
        raise CandiagError(f"the agent on {path} sent no valid answer (a JSON object): "
                           f"{line[:80]!r}")
    return answer


def _connect(sock: socket.socket, path: str, deadline: float) -> None:
    """connect(), retried while the server's backlog is full: a Unix socket
    with a timeout answers EAGAIN at once then, where a blocking one would
    wait for the server to accept (it drops idle clients within a second)."""
    while True:
        try:
            sock.connect(path)
            return
        except BlockingIOError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.01)


def _check_peer(sock: socket.socket, path: str | Path) -> None:
    """The server runs as this user or as root (``SO_PEERCRED``), else
    CandiagError: an impostor's socket is never trusted."""
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, _gid = struct.unpack("3i", creds)
    if uid not in trusted_uids():
        raise CandiagError(f"not trusting the process on {path}: it runs as uid {uid} (pid {pid}), "
                           f"neither this user (uid {os.geteuid()}) nor root")
