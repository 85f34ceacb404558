"""The agent's control socket: a Unix stream socket, owner-only (0600),
one JSON request line in, one JSON answer line out.

Requests: ``{"cmd": "status"}`` -> the health report object.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
from pathlib import Path
from typing import Callable

from ..errors import CandiagError

logger = logging.getLogger(__name__)


def default_socket_path() -> Path:
    runtime = os.environ.get("XDG_RUNTIME_DIR") or ("/run" if os.geteuid() == 0 else "/tmp")
    return Path(os.environ.get("CANDIAG_SOCKET", Path(runtime) / "candiag.sock"))


class ControlServer:
    def __init__(self, path: str | Path, handler: Callable[[dict], dict]) -> None:
        self.path = Path(path)
        self.handler = handler
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._bound = False

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            if answers(self.path):
                raise CandiagError(f"another agent (or demo) answers on {self.path}")
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)  # born 0600: never world- or group-writable
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        sock.listen(8)
        sock.settimeout(0.2)
        self._sock = sock
        self._bound = True
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
        if self._bound:  # never remove the socket of another agent
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            self._bound = False

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                logger.exception("control accept failed")
                continue
            with conn:
                try:
                    conn.settimeout(2.0)
                    request = json.loads(_read_line(conn) or "{}")
                    answer = self.handler(request if isinstance(request, dict) else {})
                except Exception as exc:  # noqa: BLE001 - a bad client must not hurt the agent
                    logger.warning("control request failed: error=%s", exc)
                    answer = {"error": str(exc)}
                try:
                    conn.sendall((json.dumps(answer, default=str) + "\n").encode())
                except OSError:
                    pass


def _read_line(conn: socket.socket, limit: int = 65536) -> str:
    data = b""
    while b"\n" not in data and len(data) < limit:
        chunk = conn.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\n", 1)[0].decode()


def answers(path: str | Path) -> bool:
    """Whether an agent (or a demo) answers on ``path``."""
    try:
        query(path, {"cmd": "ping"}, timeout=0.5)
        return True
    except CandiagError:
        return False


def query(path: str | Path, request: dict, timeout: float = 5.0) -> dict:
    """Ask a running agent. Raises CandiagError when none answers."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        sock.connect(str(path))
        sock.sendall((json.dumps(request) + "\n").encode())
        line = _read_line(sock, limit=16 * 1024 * 1024)
    except OSError as exc:
        raise CandiagError(f"no agent answers on {path}: {exc.strerror or exc}") from exc
    finally:
        sock.close()
    try:
        return json.loads(line)
    except json.JSONDecodeError as exc:
        raise CandiagError(f"the agent on {path} sent no valid answer") from exc
