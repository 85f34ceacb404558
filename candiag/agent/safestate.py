"""Safe-state commands: what the agent runs for a component it gave up
(the model's ``repair.safe_state``, an argv).

Each command runs in a thread of its own (``candiag-safe-state-COMP``), so
the agent's loop goes on watching while it runs: it is started without a
shell, in a session of its own, with stdin from /dev/null and its output
appended to ``LOG_DIR/COMP.safe-state.log``; after :attr:`SafeState.timeout_s`
its process group is killed. Whatever goes wrong (no such program, an argv
the OS refuses, a non-zero exit, a signal, the timeout, a bug of ours) is
reported, never raised: the event ``safe state`` (exit 0) or ``safe state
failed`` (with ``error``), and :meth:`SafeState.status` for the health
report.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

from ..paths import make_dirs, open_append

logger = logging.getLogger(__name__)

Emit = Callable[[str, dict], None]


class SafeState:
    #: how long a safe-state command may run before it is killed (seconds)
    timeout_s = 30.0

    def __init__(self, emit: Emit, log_dir: str | Path) -> None:
        self.emit = emit
        self.log_dir = Path(log_dir)
        self._lock = threading.Lock()
        self._status: dict[str, dict] = {}
        self._threads: list[threading.Thread] = []

    def run(self, component: str, argv: Sequence[str]) -> None:
        """Start ``argv`` for ``component``; returns at once."""
        with self._lock:
            self._status[component] = {"state": "running", "argv": list(argv), "pid": None}
        thread = threading.Thread(target=self._run, args=(component, list(argv)),
                                  name=f"candiag-safe-state-{component}", daemon=True)
        self._threads.append(thread)
        thread.start()

    def status(self) -> dict[str, dict]:
        """Per component: ``state`` (running, done, failed), ``argv``,
        ``pid``, and once ended ``exit`` or ``error``."""
        with self._lock:
            return {comp: dict(entry) for comp, entry in self._status.items()}

    def join(self, timeout_s: float) -> list[str]:
        """Wait up to ``timeout_s`` in all for the commands; the components
        whose command still runs."""
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        return sorted(c for c, e in self.status().items() if e["state"] == "running")

    # -- the command's thread -------------------------------------------------
    def _run(self, component: str, argv: list[str]) -> None:
        fields: dict = {"component": component, "argv": argv}
        try:
            code = self._execute(component, argv)
        except Exception as exc:  # noqa: BLE001 - any failure is reported, never raised
            if not isinstance(exc, (OSError, ValueError, subprocess.SubprocessError, TimeoutError)):
                logger.exception("safe state crashed: component=%s", component)
            self._ended(component, "safe state failed", {**fields, "error": _reason(exc)})
            return
        if code == 0:
            self._ended(component, "safe state", {**fields, "exit": 0})
        else:
            error = f"killed by {_signal_name(-code)}" if code < 0 else f"exit status {code}"
            self._ended(component, "safe state failed", {**fields, "exit": code, "error": error})

    def _execute(self, component: str, argv: list[str]) -> int:
        if not argv:
            raise ValueError("empty command")
        out: int | object = subprocess.DEVNULL
        try:
            make_dirs(self.log_dir)
            out = open_append(self.log_dir / f"{component}.safe-state.log")
        except OSError as exc:  # a full disk must not keep the robot from its safe state
            logger.warning("safe state output not logged: component=%s error=%s", component, exc)
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    close_fds=True)
        finally:
            if isinstance(out, int):
                os.close(out)
        with self._lock:
            self._status[component]["pid"] = proc.pid
        try:
            return proc.wait(timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except OSError:
                proc.kill()
            proc.wait()
            raise TimeoutError(f"still running after {self.timeout_s:g} s: killed") from None

    def _ended(self, component: str, verb: str, fields: dict) -> None:
        with self._lock:
            entry = self._status[component]
            entry["state"] = "done" if verb == "safe state" else "failed"
            entry.update({k: fields[k] for k in ("exit", "error") if k in fields})
        try:
            self.emit(verb, fields)
        except Exception:  # noqa: BLE001 - reporting must not kill the thread quietly
            logger.exception("safe state report failed: component=%s", component)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        name = f": {exc.filename}" if exc.filename else ""
        return f"{exc.strerror}{name}"
    return str(exc) or type(exc).__name__


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"
