"""An MQTT broker process for tests and the demo, on 127.0.0.1.

:class:`MosquittoBroker` runs the ``mosquitto`` binary (Debian package
``mosquitto``) with a generated config file::

    listener PORT 127.0.0.1
    allow_anonymous true
    persistence false

:class:`AmqttBroker` is the fallback where there is no mosquitto binary: the
pure-Python amqtt broker (``pip install amqtt``) in a child process, with an
equivalent YAML config. :func:`make_broker` picks the first one available.
Both bind a free port when none is given, keep it across :meth:`stop` and
:meth:`start` (so a test can take the broker away and bring it back), write
the broker's output to ``<workdir>/<name>.log`` and wait, polling, until
the port accepts connections. ``.name`` says which broker it is.

Log lines: ``broker started: name=... broker=HOST:PORT pid=N``,
``broker stopped: name=... broker=... exit=N``.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..errors import AdapterError

logger = logging.getLogger(__name__)

HOST = "127.0.0.1"
#: Where Debian puts the binary (``/usr/sbin`` is not on every PATH).
MOSQUITTO_PATHS = ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto")
#: How many lines of its log a failed start reports.
LOG_TAIL_LINES = 10


def find_mosquitto() -> str | None:
    """The mosquitto binary on PATH or in ``/usr/sbin``, or None."""
    found = shutil.which("mosquitto")
    if found:
        return found
    return next((path for path in MOSQUITTO_PATHS if os.access(path, os.X_OK)), None)


def amqtt_available() -> bool:
    """Whether the amqtt package is importable by this interpreter."""
    return importlib.util.find_spec("amqtt") is not None


def free_port(host: str = HOST) -> int:
    """A TCP port free on ``host`` now (the kernel's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def accepts(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """Whether ``host:port`` accepts a TCP connection now."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


class BrokerProcess:
    """One broker child process; subclasses say how it is configured and
    run. ``workdir`` holds the config and log (a temporary folder, removed
    by :meth:`close`, when not given)."""

    name = "broker"

    def __init__(self, port: int | None = None, workdir: str | os.PathLike[str] | None = None,
                 host: str = HOST) -> None:
        self.host = host
        self.port = port if port is not None else free_port(host)
        self._own_workdir = workdir is None
        self.workdir = Path(workdir) if workdir is not None else Path(
            tempfile.mkdtemp(prefix=f"candiag-{self.name}-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.log_path = self.workdir / f"{self.name}.log"
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self.is_running() else None

    def is_running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    # -- to be given by a subclass --------------------------------------------
    def argv(self) -> list[str]:
        raise NotImplementedError

    def write_config(self) -> None:
        raise NotImplementedError

    # -- running --------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        """Start the broker and return once its port accepts connections.
        Raises AdapterError (with the tail of its log) when it exits or does
        not listen within ``timeout_s``."""
        if self.is_running():
            return
        if accepts(self.host, self.port):
            raise AdapterError(f"port in use: broker={self.address} accepts connections before"
                               f" {self.name} starts")
        self.write_config()
        with open(self.log_path, "ab") as log:
            log.write(f"--- candiag: starting {self.name} on {self.address}\n".encode())
            log.flush()
            try:
                self._proc = subprocess.Popen(self.argv(), stdin=subprocess.DEVNULL, stdout=log,
                                              stderr=subprocess.STDOUT, cwd=self.workdir)
            except OSError as exc:
                raise AdapterError(f"cannot start {self.name}: broker={self.address}: {exc}") \
                    from exc
        deadline = time.monotonic() + timeout_s
        poll_s = 0.005
        while not accepts(self.host, self.port):
            code = self._proc.poll()
            if code is not None:
                raise AdapterError(f"{self.name} exited: broker={self.address} exit={code}\n"
                                   f"{self.log_tail()}")
            if time.monotonic() >= deadline:
                self.kill()
                raise AdapterError(f"{self.name} not listening: broker={self.address} after "
                                   f"{timeout_s} s\n{self.log_tail()}")
            time.sleep(poll_s)
            poll_s = min(poll_s * 2, 0.1)
        logger.info("broker started: name=%s broker=%s pid=%d", self.name, self.address,
                    self._proc.pid)

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout_s``; waits until it is gone."""
        self._end(signal.SIGTERM, timeout_s)

    def kill(self) -> None:
        """SIGKILL (a broker that dies without closing its connections
        cleanly)."""
        self._end(signal.SIGKILL, 5.0)

    def _end(self, sig: signal.Signals, timeout_s: float) -> None:
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        logger.info("broker stopped: name=%s broker=%s exit=%s", self.name, self.address,
                    proc.returncode)
        self._proc = None

    def close(self) -> None:
        """Stop, and remove the temporary workdir (if this object made it)."""
        self.stop()
        if self._own_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def log_tail(self, lines: int = LOG_TAIL_LINES) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def __enter__(self) -> BrokerProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.address} running={self.is_running()}>"


class MosquittoBroker(BrokerProcess):
    """The ``mosquitto`` binary (``binary`` defaults to :func:`find_mosquitto`).
    Logs go to its stderr (captured in the log file), so that mosquitto,
    dropping root to its own user, needs no writable file."""

    name = "mosquitto"

    def __init__(self, port: int | None = None, workdir: str | os.PathLike[str] | None = None,
                 host: str = HOST, binary: str | None = None) -> None:
        self.binary = binary or find_mosquitto()
        if self.binary is None:
            raise AdapterError("no mosquitto binary: install the Debian package mosquitto")
        super().__init__(port, workdir, host)
        self.config_path = self.workdir / "mosquitto.conf"

    def write_config(self) -> None:
        self.config_path.write_text(
            f"listener {self.port} {self.host}\n"
            "allow_anonymous true\n"
            "persistence false\n"
            # no Nagle delay: a message right after another to the same
            # subscriber would otherwise wait ~40 ms (and look like a late event)
            "set_tcp_nodelay true\n"
            "log_dest stderr\n"
            "log_type error\nlog_type warning\nlog_type notice\nlog_type information\n")

    def argv(self) -> list[str]:
        return [self.binary, "-c", str(self.config_path)]  # type: ignore[list-item]


class AmqttBroker(BrokerProcess):
    """The amqtt broker (MQTT 3.1.1, pure Python) run by this interpreter
    as ``python -m amqtt.scripts.broker_script``. No persistence: amqtt
    keeps sessions in memory only."""

    name = "amqtt"

    def __init__(self, port: int | None = None, workdir: str | os.PathLike[str] | None = None,
                 host: str = HOST) -> None:
        if not amqtt_available():
            raise AdapterError("no amqtt: install it with pip install amqtt")
        super().__init__(port, workdir, host)
        self.config_path = self.workdir / "amqtt.yaml"

    def write_config(self) -> None:
        self.config_path.write_text(
            "listeners:\n"
            "  default:\n"
            "    type: tcp\n"
            f"    bind: {self.host}:{self.port}\n"
            "plugins:\n"
            "  amqtt.plugins.authentication.AnonymousAuthPlugin:\n"
            "    allow_anonymous: true\n")

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "amqtt.scripts.broker_script", "-c", str(self.config_path)]


#: Broker name -> class, in the order :func:`make_broker` tries them.
BROKERS: dict[str, type[BrokerProcess]] = {"mosquitto": MosquittoBroker, "amqtt": AmqttBroker}


def available_brokers() -> list[str]:
    """The names of the brokers this machine can run, mosquitto first."""
    found = []
    if find_mosquitto() is not None:
        found.append("mosquitto")
    if amqtt_available():
        found.append("amqtt")
    return found


def make_broker(port: int | None = None, workdir: str | os.PathLike[str] | None = None,
                prefer: tuple[str, ...] = ("mosquitto", "amqtt")) -> BrokerProcess:
    """The first broker of ``prefer`` that this machine can run (not yet
    started). Raises AdapterError when none can."""
    available = available_brokers()
    for name in prefer:
        if name in available:
            return BROKERS[name](port, workdir)
    raise AdapterError(f"no MQTT broker: tried {', '.join(prefer)}; install the Debian package"
                       " mosquitto (or pip install amqtt)")
