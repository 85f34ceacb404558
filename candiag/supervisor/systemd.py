"""Backend ``systemd``: the service is a unit that systemd runs.

Start is ``systemctl start UNIT``, then waiting (within
``start_timeout_s``) until ``systemctl show -p MainPID UNIT`` names a live
process for ``grace_s``, or a ready check is true. Stop is ``systemctl stop
UNIT``: systemd sends the unit's KillSignal and escalates to SIGKILL after
its TimeoutStopSec, so the paper's SIGINT/SIGTERM/SIGKILL ladder belongs in
the unit (``KillSignal=SIGINT``, ``TimeoutStopSec=``); candiag waits for
systemctl up to the sum of the model's stop delays plus a margin. Every
command is an argv run through the effects object.
"""

from __future__ import annotations

import logging
from typing import Sequence

from ..model.types import Component
from . import (
    Lifecycle, ReadyCheck, ServiceState, StartError, StartResult, StopError, StopResult,
    SupervisorError,
)
from .os_effects import Effects

logger = logging.getLogger(__name__)

#: Seconds added to the stop delays before candiag stops waiting for systemctl.
STOP_MARGIN_S = 5.0


class SystemdService:
    """A unit driven with systemctl. ``systemctl`` is the command prefix
    (``("systemctl", "--user")`` for a user unit)."""

    def __init__(self, component: Component, *, effects: Effects, log_dir: str = "",
                 grace_s: float = 0.1, poll_s: float = 0.02, max_poll_s: float = 0.2,
                 systemctl: Sequence[str] = ("systemctl",)) -> None:
        unit = component.params.get("unit")
        if not unit:
            raise SupervisorError(f"no unit: service={component.id} backend=systemd needs unit")
        self.id = component.id
        self.unit = str(unit)
        self.effects = effects
        self.grace_s = grace_s
        self.poll_s = poll_s
        self.max_poll_s = max_poll_s
        self.systemctl = tuple(systemctl)
        self.stop_delays_s = tuple(component.repair.stop_delays_s)
        self.start_timeout_s = component.repair.start_timeout_s
        self._life = Lifecycle(self.id)

    def _systemctl(self, *args: str, timeout_s: float) -> str:
        argv = (*self.systemctl, *args, self.unit)
        try:
            done = self.effects.run(argv, timeout_s)
        except OSError as exc:
            raise SupervisorError(f"systemctl failed: service={self.id} "
                                  f"argv={list(argv)}: {exc}") from exc
        if done.returncode != 0:
            detail = (done.stderr or done.stdout).strip() or f"exit code {done.returncode}"
            raise SupervisorError(f"systemctl failed: service={self.id} argv={list(argv)}: "
                                  f"{detail}")
        return done.stdout

    # -- looking --------------------------------------------------------------
    @property
    def state(self) -> ServiceState:
        running = self.is_running()
        if self._life.state is ServiceState.RUNNING and not running:
            self._life.to(ServiceState.EXITED)
        elif self._life.state in (ServiceState.STOPPED, ServiceState.EXITED,
                                  ServiceState.FATAL) and running:
            self._life.to(ServiceState.RUNNING)
        return self._life.state

    def pid(self) -> int | None:
        """The unit's MainPID, None if it has none (0) or it is not alive."""
        out = self._systemctl("show", "-p", "MainPID", timeout_s=5.0)
        for line in out.splitlines():
            key, _, value = line.partition("=")
            if key.strip() == "MainPID":
                try:
                    pid = int(value.strip())
                except ValueError:
                    return None
                return pid if pid > 0 and self.effects.alive(pid) else None
        return None

    def is_running(self) -> bool:
        return self.pid() is not None

    # -- starting and stopping -------------------------------------------------
    def start(self, ready: ReadyCheck | None = None) -> StartResult:
        t0 = self.effects.now()
        if self.state is ServiceState.RUNNING:
            logger.info("running: service=%s unit=%s already=yes", self.id, self.unit)
            return StartResult(self.id, self.pid(), 0.0, "already running")
        self._life.to(ServiceState.STARTING)
        try:
            self._systemctl("start", timeout_s=self.start_timeout_s)
        except SupervisorError as exc:
            self._life.to(ServiceState.FATAL)
            logger.error("start failed: service=%s unit=%s error=%s", self.id, self.unit, exc)
            raise StartError(self.id, str(exc)) from exc
        deadline = t0 + self.start_timeout_s
        interval = self.poll_s
        since: float | None = None  # when MainPID was first seen alive
        while True:
            now = self.effects.now()
            try:
                pid = self.pid()
            except SupervisorError as exc:
                self._life.to(ServiceState.FATAL)
                raise StartError(self.id, str(exc)) from exc
            if pid is not None and since is None:
                since = now
            if pid is None:
                since = None
            up = pid is not None and (ready() if ready is not None
                                      else now - (since or now) >= self.grace_s)
            if up:
                self._life.to(ServiceState.RUNNING)
                by = "ready" if ready is not None else "grace"
                logger.info("running: service=%s unit=%s pid=%d after_ms=%.0f by=%s", self.id,
                            self.unit, pid, (now - t0) * 1000, by)
                return StartResult(self.id, pid, now - t0, by)
            if now >= deadline:
                self._life.to(ServiceState.FATAL)
                reason = (f"no live MainPID within {self.start_timeout_s:g} s" if pid is None
                          else f"not ready within {self.start_timeout_s:g} s")
                logger.error("start failed: service=%s unit=%s reason=%s", self.id, self.unit,
                             reason)
                raise StartError(self.id, reason)
            self.effects.sleep(min(interval, deadline - now))
            interval = min(interval * 2, self.max_poll_s)

    def stop(self) -> StopResult:
        t0 = self.effects.now()
        if self.state is not ServiceState.STOPPED:
            self._life.to(ServiceState.STOPPING)
        try:  # even a unit that seems down: it may be in systemd's own restart loop
            self._systemctl("stop", timeout_s=sum(self.stop_delays_s) + STOP_MARGIN_S)
        except SupervisorError as exc:
            if self._life.state is ServiceState.STOPPING:
                self._life.to(ServiceState.FATAL)
            logger.error("gave up: service=%s unit=%s error=%s", self.id, self.unit, exc)
            raise StopError(str(exc)) from exc
        if self._life.state is not ServiceState.STOPPED:
            self._life.to(ServiceState.STOPPED)
        took = self.effects.now() - t0
        logger.info("stopped: service=%s unit=%s via=systemctl after_ms=%.0f", self.id, self.unit,
                    took * 1000)
        return StopResult(self.id, duration_s=took, via="systemctl")
