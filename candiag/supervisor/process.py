"""Backend ``process``: candiag launches the service's argv itself.

The service runs in its own session and process group (so that a stop
reaches its children too), with the model's ``env`` merged onto the agent's
environment, in ``cwd``, its stdout and stderr appended to
``<log_dir>/<id>.log`` after a line marking each start. It is polled, never
waited for with SIGCHLD: each poll reaps it once it has ended.

A service restarted outside candiag is found again by its command line (or
by ``match``, as for observe), and then stopped by signals like any other.

Each launch is recorded in ``<log_dir>/<id>.launched`` (the pid and its
start time in clock ticks since boot), so that an agent started again after
its predecessor died takes what that one launched for its own even where the
process runs as another user by now (a daemon dropping root: mosquitto runs
as ``mosquitto``), and never a later process given the same pid.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, NoReturn

from ..model.types import Component
from . import (
    Lifecycle, ReadyCheck, ServiceState, StartError, StartResult, StopError, StopResult,
    SupervisorError,
)
from .observe import find_process, owner_uids
from .os_effects import Effects

logger = logging.getLogger(__name__)

#: How many lines of its log a failed start reports.
LOG_TAIL_LINES = 10


class ProcessService:
    """One service launched by candiag. ``poll_s`` is the first poll
    interval while waiting (it doubles up to ``max_poll_s``); ``kill_wait_s``
    how long a group may linger after SIGKILL before candiag gives up."""

    def __init__(self, component: Component, *, effects: Effects, log_dir: str,
                 grace_s: float = 0.1, poll_s: float = 0.002, max_poll_s: float = 0.02,
                 kill_wait_s: float = 5.0) -> None:
        run = component.params.get("run")
        if not run:
            raise SupervisorError(f"no command: service={component.id} backend=process needs run")
        self.id = component.id
        self.argv: tuple[str, ...] = tuple(run)  # type: ignore[arg-type]
        self.cwd = component.params.get("cwd")
        self.env: dict[str, str] = dict(component.params.get("env") or {})  # type: ignore[call-overload]
        self.match = component.params.get("match")
        self.uids = owner_uids(component, effects.user_id)
        self.stop_delays_s = tuple(component.repair.stop_delays_s)
        self.start_timeout_s = component.repair.start_timeout_s
        self.log_path = str(Path(log_dir) / f"{component.id}.log")
        self.launch_path = str(Path(log_dir) / f"{component.id}.launched")
        self.effects = effects
        self.grace_s = grace_s
        self.poll_s = poll_s
        self.max_poll_s = max_poll_s
        self.kill_wait_s = kill_wait_s
        self._life = Lifecycle(self.id)
        self._pid: int | None = None
        self._pgid: int | None = None
        self._owned = False  # spawned by this object (its exit status is ours)

    # -- looking --------------------------------------------------------------
    @property
    def state(self) -> ServiceState:
        self._refresh()
        return self._life.state

    def pid(self) -> int | None:
        self._refresh()
        return self._pid

    def is_running(self) -> bool:
        return self.pid() is not None

    def _refresh(self) -> None:
        """Notice an exit; find the service again if it runs without us."""
        if self._pid is not None and not self.effects.alive(self._pid):
            code = self.effects.exit_code(self._pid) if self._owned else None
            if self._life.state is ServiceState.RUNNING:
                self._life.to(ServiceState.EXITED)
                logger.warning("exited: service=%s pid=%d code=%s expected=no", self.id, self._pid,
                               "?" if code is None else code)
            self._pid = None
        if self._pid is None and self._life.state not in (ServiceState.STARTING,
                                                          ServiceState.STOPPING):
            info = find_process(self.effects.processes(), argv=self.argv, match=self.match,
                                uids=self.uids, launched=self._launched())
            if info is not None:
                self._pid, self._pgid, self._owned = info.pid, self.effects.pgid_of(info.pid), False
                self._life.to(ServiceState.RUNNING)
                logger.info("found: service=%s pid=%d by=%s", self.id, info.pid,
                            "match" if self.match else "cmdline")

    def _launched(self) -> int | None:
        """The pid of the process the last launch recorded, while that
        process runs."""
        try:
            pid, started = map(int, (self.effects.read_text(self.launch_path) or "").split())
        except (ValueError, OSError):
            return None  # none, or torn by an agent that died writing it
        return pid if self.effects.started(pid) == started else None

    def _record_launch(self, pid: int) -> None:
        started = self.effects.started(pid)
        if started is None:
            return  # already gone: the start fails
        try:
            self.effects.write_text(self.launch_path, f"{pid} {started}\n")
        except OSError as exc:  # only a later agent's adoption is lost
            logger.warning("launch not recorded: service=%s path=%s error=%s", self.id,
                           self.launch_path, exc)

    # -- starting -------------------------------------------------------------
    def start(self, ready: ReadyCheck | None = None) -> StartResult:
        """Spawn the service and wait until it is up: alive for ``grace_s``,
        or ``ready()`` true, within ``start_timeout_s``. Raises
        :class:`StartError` if it exits meanwhile (with its exit status and
        the last lines of its log) or is not up in time (then it is
        stopped)."""
        if self.is_running():
            logger.info("running: service=%s pid=%s already=yes", self.id, self._pid)
            return StartResult(self.id, self._pid, 0.0, "already running")
        self._life.to(ServiceState.STARTING)
        t0 = self.effects.now()
        try:
            pid = self.effects.spawn(self.argv, cwd=self.cwd, env=self.env,
                                     log_path=self.log_path,
                                     banner=f"start: service={self.id} argv={list(self.argv)}")
        except OSError as exc:
            self._life.to(ServiceState.FATAL)
            logger.error("start failed: service=%s error=%s", self.id, exc)
            raise StartError(self.id, f"cannot spawn {self.argv[0]}: {exc}") from exc
        self._pid, self._pgid, self._owned = pid, pid, True
        logger.info("spawned: service=%s pid=%d", self.id, pid)
        self._record_launch(pid)
        deadline = t0 + self.start_timeout_s
        interval = self.poll_s
        while True:
            code = self.effects.exit_code(pid)
            if code is not None:
                return self._failed_start(t0, f"exited during start with exit code {code}", code)
            now = self.effects.now()
            try:
                up = ready() if ready is not None else now - t0 >= min(self.grace_s,
                                                                       self.start_timeout_s)
            except Exception as exc:  # a broken check fails the start, not the agent
                self._kill_quietly()
                return self._failed_start(t0, f"ready check raised {exc!r}", None)
            if up and self.effects.alive(pid):
                self._life.to(ServiceState.RUNNING)
                took = now - t0
                by = "ready" if ready is not None else "grace"
                logger.info("running: service=%s pid=%d after_ms=%.0f by=%s", self.id, pid,
                            took * 1000, by)
                return StartResult(self.id, pid, took, by)
            if now >= deadline:
                self._kill_quietly()
                return self._failed_start(
                    t0, f"not ready within {self.start_timeout_s:g} s (start_timeout_s)", None)
            self.effects.sleep(min(interval, max(0.0, deadline - now)))
            interval = min(interval * 2, self.max_poll_s)

    def _failed_start(self, t0: float, reason: str, code: int | None) -> NoReturn:
        if self._pgid is not None and self.effects.group_alive(self._pgid):
            self._escalate(None, self._pgid)  # its children outlived it: take them down too
        self._life.to(ServiceState.FATAL)
        tail = [line for line in self.effects.tail(self.log_path, LOG_TAIL_LINES + 1)
                if not line.startswith("--- ")][-LOG_TAIL_LINES:]
        logger.error("start failed: service=%s pid=%s after_ms=%.0f reason=%s", self.id,
                     self._pid, (self.effects.now() - t0) * 1000, reason)
        self._pid = self._pgid = None
        raise StartError(self.id, reason, exit_code=code, log_tail=tail)

    def _kill_quietly(self) -> None:
        if self._pid is not None:
            self._escalate(self._pid, self._pgid)

    # -- stopping -------------------------------------------------------------
    def stop(self) -> StopResult:
        """SIGINT to the process group, then SIGTERM after
        ``stop_delays_s[0]``, then SIGKILL after ``stop_delays_s[1]``;
        returns as soon as the group is gone. Raises :class:`StopError` if
        it survives SIGKILL by ``kill_wait_s``."""
        self._refresh()
        pid, pgid = self._pid, self._pgid
        if pid is None and (pgid is None or not self.effects.group_alive(pgid)):
            self._life.to(ServiceState.STOPPED)
            return StopResult(self.id, already_stopped=True)
        self._life.to(ServiceState.STOPPING)
        result = self._escalate(pid, pgid)
        if result.gave_up:
            self._life.to(ServiceState.FATAL)
            raise StopError(f"gave up: service={self.id} pgid={pgid} still running after SIGKILL",
                            result)
        self._pid = None
        self._pgid = None
        self._life.to(ServiceState.STOPPED)
        return result

    def _escalate(self, pid: int | None, pgid: int | None) -> StopResult:
        # Never signal our own group (a service found by cmdline may share it).
        group = pgid is not None and pgid > 1 and pgid != self.effects.own_pgid()
        target = pgid if group else pid
        if target is None:
            return StopResult(self.id, already_stopped=True)

        def gone() -> bool:
            if group:
                if pid is not None:
                    self.effects.alive(pid)  # reap the leader first
                return not self.effects.group_alive(target)
            return not self.effects.alive(target)

        d_int, d_term = self.stop_delays_s
        t0 = self.effects.now()
        sent: list[tuple[str, float]] = []
        for signame, wait in (("SIGINT", d_int), ("SIGTERM", d_term), ("SIGKILL", self.kill_wait_s)):
            at = self.effects.now() - t0
            delivered = (self.effects.killpg(target, signame) if group
                         else self.effects.kill(target, signame))
            if not delivered:
                break
            sent.append((signame, at))
            logger.info("sent: service=%s signal=%s %s=%d", self.id, signame,
                        "pgid" if group else "pid", target)
            if self._wait_gone(gone, wait):
                break
        else:
            took = self.effects.now() - t0
            logger.error("gave up: service=%s %s=%d after_ms=%.0f signal=SIGKILL", self.id,
                         "pgid" if group else "pid", target, took * 1000)
            return StopResult(self.id, tuple(sent), took, "SIGKILL", gave_up=True)
        took = self.effects.now() - t0
        code = self.effects.exit_code(pid) if (self._owned and pid is not None) else None
        last = sent[-1][0] if sent else None
        logger.info("stopped: service=%s signal=%s after_ms=%.0f code=%s", self.id, last or "-",
                    took * 1000, "?" if code is None else code)
        return StopResult(self.id, tuple(sent), took,
                          last if last not in (None, "SIGINT") else None,
                          already_stopped=not sent, exit_code=code)

    def _wait_gone(self, gone: Callable[[], bool], wait: float) -> bool:
        deadline = self.effects.now() + wait
        interval = self.poll_s
        while True:
            if gone():
                return True
            now = self.effects.now()
            if now >= deadline:
                return False
            self.effects.sleep(min(interval, deadline - now))
            interval = min(interval * 2, self.max_poll_s)
