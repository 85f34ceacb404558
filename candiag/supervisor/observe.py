"""Backend ``observe``: a service candiag watches but never restarts.

Its process is found by ``pid_file`` (a file holding the pid), else by
``match``, else by its ``run`` argv, else by a process named like the
component. It is never signalled: :meth:`ObservedService.start` and
:meth:`ObservedService.stop` raise :class:`NotRestartableError` (the
planner lists such services under ``cannot_restart``).

``match`` rule: a process matches if its name equals ``match`` or
``match`` is a substring of its command line joined by spaces.

Only a process of the agent's own user, or of the service's ``user`` in the
model, is ever taken for a service (:func:`owner_uids`): another user's
process with the same command line is passed over (``not adopted:`` in
the log, once per process). The one exception is the process the agent
launched itself (``launched``: its pid, found by the process backend's
record of its launch), which may have changed its user since (mosquitto,
started by root, runs as ``mosquitto``).
"""

from __future__ import annotations

import logging
import posixpath
from typing import Callable, Collection, Iterable, Sequence

from ..model.types import Component
from . import (
    NotRestartableError, ReadyCheck, ServiceState, StartResult, StopResult, SupervisorError,
)
from .os_effects import Effects, ProcInfo

logger = logging.getLogger(__name__)


def _argv_matches(cmdline: Sequence[str], argv: Sequence[str]) -> bool:
    if not cmdline or not argv:
        return False
    # a program given by its path is that program (another virtualenv's python
    # running the same module is another service); by its name, any on PATH
    program = cmdline[0] == argv[0] if posixpath.isabs(argv[0]) else \
        posixpath.basename(cmdline[0]) == posixpath.basename(argv[0])
    if tuple(cmdline[1:]) == tuple(argv[1:]) and program:
        return True
    return tuple(cmdline[1:]) == tuple(argv)  # a script run by its #! interpreter


def _text_matches(info: ProcInfo, match: str) -> bool:
    return info.name == match or match in " ".join(info.cmdline)


def owner_uids(component: Component, user_id: Callable[[str | None], int]) -> frozenset[int]:
    """Whose processes may be taken for ``component``: the agent's user and
    the model's ``user`` (a name or a numeric uid), by ``user_id``
    (:meth:`Effects.user_id`). Raises :class:`SupervisorError` for a user
    this system does not know."""
    uids = {user_id(None)}
    user = component.params.get("user")
    if user is not None:
        text = str(user)
        try:
            uids.add(user_id(text))
        except KeyError:
            raise SupervisorError(f"unknown user: service={component.id} user={text}") from None
    return frozenset(uids)


#: (pid, uid) of processes passed over and logged (bounded)
_NOT_ADOPTED: set[tuple[int, int | None]] = set()


def find_process(processes: Iterable[ProcInfo], *, argv: Sequence[str] | None = None,
                 match: str | None = None, name: str | None = None,
                 uids: Collection[int] | None = None,
                 launched: int | None = None) -> ProcInfo | None:
    """The process that is the service: by ``match`` if given, else by
    ``argv``, else by ``name`` (exact process name), and, with ``uids``,
    run by one of them or the one whose pid is ``launched``. Of several,
    the one whose parent does not match too (the service, not its
    children), then the lowest pid."""
    found = []
    for info in _hits(processes, argv, match, name):
        if uids is not None and info.uid not in uids and info.pid != launched:
            if (info.pid, info.uid) not in _NOT_ADOPTED:
                if len(_NOT_ADOPTED) > 1024:
                    _NOT_ADOPTED.clear()
                _NOT_ADOPTED.add((info.pid, info.uid))
                logger.warning("not adopted: pid=%d uid=%s cmdline=%s expected_uids=%s", info.pid,
                               info.uid, " ".join(info.cmdline)[:200],
                               ",".join(map(str, sorted(uids))))
            continue
        found.append(info)
    if not found:
        return None
    pids = {info.pid for info in found}
    roots = [info for info in found if info.ppid not in pids] or found
    return min(roots, key=lambda info: info.pid)


def _hits(processes: Iterable[ProcInfo], argv: Sequence[str] | None, match: str | None,
          name: str | None) -> Iterable[ProcInfo]:
    for info in processes:
        if match is not None:
            hit = _text_matches(info, match)
        elif argv:
            hit = _argv_matches(info.cmdline, argv)
        elif name is not None:
            hit = info.name == name
        else:
            hit = False
        if hit:
            yield info


class ObservedService:
    """A service that runs on its own; candiag only finds its pid."""

    def __init__(self, component: Component, *, effects: Effects, log_dir: str = "",
                 grace_s: float = 0.0) -> None:
        self.id = component.id
        self.effects = effects
        self.pid_file = component.params.get("pid_file")
        self.match = component.params.get("match")
        run = component.params.get("run")
        self.argv: tuple[str, ...] | None = tuple(run) if run else None  # type: ignore[arg-type]
        self.uids = owner_uids(component, effects.user_id)
        self._last: int | None = None
        self._seen = False

    @property
    def state(self) -> ServiceState:
        if self.pid() is not None:
            return ServiceState.RUNNING
        return ServiceState.EXITED if self._seen else ServiceState.STOPPED

    def pid(self) -> int | None:
        pid = self._from_pid_file()
        if pid is None and (self.match is not None or self.argv or self.pid_file is None):
            info = find_process(self.effects.processes(), argv=self.argv, match=self.match,
                                name=self.id if self.match is None and not self.argv else None,
                                uids=self.uids)
            pid = info.pid if info is not None else None
        if pid != self._last:
            if pid is not None:
                logger.info("found: service=%s pid=%d by=%s", self.id, pid, self._how(pid))
                self._seen = True
            else:
                logger.warning("lost: service=%s pid=%d", self.id, self._last)
            self._last = pid
        return pid

    def _how(self, pid: int) -> str:
        return "pid_file" if self.pid_file and self._from_pid_file() == pid else (
            "match" if self.match else "cmdline" if self.argv else "name")

    def _from_pid_file(self) -> int | None:
        if not self.pid_file:
            return None
        text = self.effects.read_text(str(self.pid_file))
        try:
            pid = int((text or "").split()[0])
        except (ValueError, IndexError):
            return None
        return pid if pid > 0 and self.effects.alive(pid) else None

    def is_running(self) -> bool:
        return self.pid() is not None

    def start(self, ready: ReadyCheck | None = None) -> StartResult:
        raise NotRestartableError(f"not restartable: service={self.id} backend=observe")

    def stop(self) -> StopResult:
        raise NotRestartableError(f"not restartable: service={self.id} backend=observe")
