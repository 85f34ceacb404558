"""The one object through which the supervisor touches the OS.

Every effect of starting and stopping a service goes through an
:class:`Effects` object: reading the clock, sleeping, spawning, signalling
a process group, polling and reaping, listing processes, running
``systemctl``, reading a pid file or a log, writing the record of what was
launched. :class:`OsEffects` does it for
real (subprocess, os, signal, psutil); :class:`RecordingEffects` records
every call, runs a fake clock and scripted fake processes, so that the
backends' logic (escalation timing, start criteria, plan execution) is
tested without a process or a sleep.

Signals are named by string (``"SIGINT"``); errors are the OS's own
(``OSError`` and children), translated by the backends into
:class:`candiag.supervisor.SupervisorError`.
"""

from __future__ import annotations

import datetime
import os
import pwd
import signal
import subprocess
import time
from dataclasses import dataclass, field, replace
from typing import Iterator, Mapping, Protocol, Sequence

import psutil

from ..paths import make_dirs, open_append

__all__ = [
    "Effects", "FakeBehaviour", "OsEffects", "ProcInfo", "RecordingEffects", "RunResult",
]


@dataclass(frozen=True)
class RunResult:
    """What a short command (``systemctl ...``) returned."""

    returncode: int
    stdout: str = ""
    stderr: str = ""


@dataclass(frozen=True)
class ProcInfo:
    """One process as a search by name or command line sees it."""

    pid: int
    ppid: int
    name: str
    cmdline: tuple[str, ...]
    uid: int | None = None  # its real user id (None: not known, never adopted)


def user_id(name: str | None = None) -> int:
    """The agent's (effective) user id, or that of the user ``name`` (a
    name or a number); KeyError for a user this system does not know."""
    if name is None:
        return os.geteuid()
    return int(name) if name.isdigit() else pwd.getpwnam(name).pw_uid


def all_processes() -> Iterator[ProcInfo]:
    """Every live process but this one, as a search by name or command
    line sees it (with its real user id)."""
    me = os.getpid()
    for proc in psutil.process_iter(["pid", "ppid", "name", "cmdline", "status", "uids"]):
        info = proc.info
        if info["pid"] == me or info["status"] == psutil.STATUS_ZOMBIE:
            continue
        uids = info["uids"]
        yield ProcInfo(info["pid"], info["ppid"] or 0, info["name"] or "",
                       tuple(info["cmdline"] or ()), uids.real if uids is not None else None)


#: indexes into stat_fields(): the state, user and system CPU ticks, the
#: thread count, the start time (clock ticks since boot), resident pages
STAT_STATE, STAT_UTIME, STAT_STIME, STAT_THREADS, STAT_STARTTIME, STAT_RSS = 0, 11, 12, 17, 19, 21


def stat_fields(stat: bytes) -> list[bytes]:
    """The fields of a /proc/PID/stat line from the state on (proc(5)'s
    third field), after the name in parentheses, which may hold anything,
    spaces and parentheses too."""
    return stat[stat.rindex(b")") + 2:].split()


class Effects(Protocol):
    """The OS as the supervisor sees it. Pids and process-group ids are
    ints; a process that is a zombie counts as gone."""

    def now(self) -> float:
        """Monotonic seconds."""

    def sleep(self, seconds: float) -> None: ...

    def spawn(self, argv: Sequence[str], *, cwd: str | None, env: Mapping[str, str],
              log_path: str, banner: str) -> int:
        """Start ``argv`` in a new session (its own process group), with
        ``env`` merged onto the agent's environment, stdout and stderr
        appended to ``log_path`` after a line ``banner``. Returns the pid."""

    def alive(self, pid: int) -> bool:
        """The process exists and is not a zombie (reaps it if it is ours)."""

    def exit_code(self, pid: int) -> int | None:
        """Exit status of a child we spawned once it has ended (negative:
        killed by that signal), else None."""

    def group_alive(self, pgid: int) -> bool:
        """Some member of the process group exists and is not a zombie."""

    def pgid_of(self, pid: int) -> int | None: ...

    def own_pgid(self) -> int: ...

    def killpg(self, pgid: int, signame: str) -> bool:
        """Signal a whole process group; False if it no longer exists."""

    def kill(self, pid: int, signame: str) -> bool:
        """Signal one process; False if it no longer exists."""

    def reap(self) -> dict[int, int]:
        """Collect every child of ours that ended: pid -> exit status."""

    def processes(self) -> list[ProcInfo]:
        """Every live process but the agent itself."""

    def started(self, pid: int) -> int | None:
        """When the process started, in clock ticks since boot (the kernel's
        count, which no clock update moves), None if it is gone: with the
        pid, which process it is, as no later one given its pid started
        then."""

    def user_id(self, name: str | None = None) -> int:
        """The agent's user id, or the user ``name``'s (KeyError: no such user)."""

    def run(self, argv: Sequence[str], timeout_s: float) -> RunResult:
        """Run a short command to completion (raises OSError, TimeoutError)."""

    def read_text(self, path: str) -> str | None:
        """A small file's text, or None if it does not exist."""

    def write_text(self, path: str, text: str) -> None:
        """Replace a small file's text (raises OSError; never through a
        symbolic link)."""

    def tail(self, path: str, lines: int) -> list[str]:
        """The last ``lines`` lines of a (log) file, [] if it is missing."""


_TAIL_BYTES = 16384


class OsEffects:
    """The real thing: subprocess, os, signal and psutil.

    Keeps the :class:`subprocess.Popen` of every child it spawned, so that
    :meth:`alive`, :meth:`exit_code`, :meth:`group_alive` and :meth:`reap`
    collect their exit status and no zombie is left. It does not become a
    child subreaper: grandchildren that outlive a service are reparented to
    init, and if init does not reap them (some container inits don't) they
    stay zombies, which :meth:`group_alive` counts as gone."""

    def __init__(self) -> None:
        self._children: dict[int, subprocess.Popen[bytes]] = {}
        self._codes: dict[int, int] = {}

    # -- time --------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    # -- processes ---------------------------------------------------------
    def spawn(self, argv: Sequence[str], *, cwd: str | None, env: Mapping[str, str],
              log_path: str, banner: str) -> int:
        full_env = dict(os.environ)
        full_env.update(env)
        directory = os.path.dirname(log_path)
        if directory:
            make_dirs(directory)
        stamp = datetime.datetime.now().astimezone().isoformat(timespec="milliseconds")
        with os.fdopen(open_append(log_path), "ab") as log:  # never through a planted link
            log.write(f"--- {stamp} {banner}\n".encode())
            log.flush()
            proc = subprocess.Popen(
                list(argv), cwd=cwd, env=full_env, stdin=subprocess.DEVNULL,
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True, close_fds=True,
            )
        self._children[proc.pid] = proc
        self._codes.pop(proc.pid, None)
        return proc.pid

    def _poll(self, pid: int) -> int | None:
        proc = self._children.get(pid)
        if proc is None:
            return self._codes.get(pid)
        code = proc.poll()
        if code is not None:
            del self._children[pid]
            self._codes[pid] = code
        return code

    def alive(self, pid: int) -> bool:
        if pid in self._children:
            return self._poll(pid) is None
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            return False

    def exit_code(self, pid: int) -> int | None:
        return self._poll(pid)

    def group_alive(self, pgid: int) -> bool:
        self.reap()
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            pass  # exists, not ours to signal: look at its members
        for pid in psutil.pids():
            try:
                if os.getpgid(pid) != pgid:
                    continue
                if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                    return True
            except (OSError, psutil.Error):
                continue
        return False

    def pgid_of(self, pid: int) -> int | None:
        try:
            return os.getpgid(pid)
        except OSError:
            return None

    def own_pgid(self) -> int:
        return os.getpgrp()

    def killpg(self, pgid: int, signame: str) -> bool:
        try:
            os.killpg(pgid, signal.Signals[signame])
        except ProcessLookupError:
            return False
        return True

    def kill(self, pid: int, signame: str) -> bool:
        try:
            os.kill(pid, signal.Signals[signame])
        except ProcessLookupError:
            return False
        return True

    def reap(self) -> dict[int, int]:
        ended = {}
        for pid in list(self._children):
            code = self._poll(pid)
            if code is not None:
                ended[pid] = code
        return ended

    def processes(self) -> list[ProcInfo]:
        return list(all_processes())

    def started(self, pid: int) -> int | None:
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                return int(stat_fields(f.read())[STAT_STARTTIME])
        except (OSError, ValueError, IndexError):
            return None

    def user_id(self, name: str | None = None) -> int:
        return user_id(name)

    # -- commands and files -------------------------------------------------
    def run(self, argv: Sequence[str], timeout_s: float) -> RunResult:
        try:
            done = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout_s,
                                  stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired as exc:
            raise TimeoutError(f"{' '.join(argv)} took longer than {timeout_s:g} s") from exc
        return RunResult(done.returncode, done.stdout, done.stderr)

    def read_text(self, path: str) -> str | None:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                return f.read(_TAIL_BYTES)
        except FileNotFoundError:
            return None

    def write_text(self, path: str, text: str) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC | os.O_NOFOLLOW,
                     0o640)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)

    def tail(self, path: str, lines: int) -> list[str]:
        try:
            with open(path, "rb") as f:
                f.seek(0, os.SEEK_END)
                size = f.tell()
                f.seek(max(0, size - _TAIL_BYTES))
                data = f.read()
        except FileNotFoundError:
            return []
        return data.decode("utf-8", errors="replace").splitlines()[-lines:] if lines > 0 else []


# -- the recording fake ------------------------------------------------------


@dataclass(frozen=True)
class FakeBehaviour:
    """How a fake process behaves. ``exits_on`` maps a signal to the seconds
    it takes to exit after it (SIGKILL always exits at once); a signal not
    in it is ignored. ``exits_after`` makes it end on its own that many
    seconds after spawn with ``exit_code``. ``output`` is written to its log.
    ``survives_kill`` models a process stuck in the kernel (state D)."""

    exits_on: Mapping[str, float] = field(default_factory=lambda: {"SIGINT": 0.01})
    exits_after: float | None = None
    exit_code: int = 0
    output: tuple[str, ...] = ()
    survives_kill: bool = False


@dataclass
class _FakeProcess:
    pid: int
    pgid: int
    info: ProcInfo
    behaviour: FakeBehaviour
    spawned: bool
    started: int = 0  # the fake clock's ms at its start
    ends_at: float | None = None
    code: int | None = None


class RecordingEffects:
    """A recording fake of :class:`OsEffects` with a fake clock.

    ``calls`` lists every effect as a tuple (``("spawn", argv, cwd, env,
    log_path)``, ``("killpg", pgid, "SIGINT")``, ``("kill", pid, "SIGTERM")``,
    ``("run", argv)``, ``("write", path)``); ``timed_calls`` the same with
    the fake time first.
    Reading the clock, sleeping and polling are not recorded. Script it with
    :meth:`add_behaviour` (for the next spawns), :meth:`add_process` (a
    process not spawned by us), :meth:`script_run` and ``files``."""

    def __init__(self, start: float = 1000.0, first_pid: int = 4000) -> None:
        self.time = start
        self.calls: list[tuple] = []
        self.timed_calls: list[tuple[float, tuple]] = []
        self.files: dict[str, str] = {}
        self.logs: dict[str, list[str]] = {}
        #: user name -> uid, for a model's ``user``
        self.users: dict[str, int] = {"root": 0, "nobody": 65534}
        self._next_pid = first_pid
        self._behaviours: list[FakeBehaviour] = []
        self._procs: dict[int, _FakeProcess] = {}
        self._run: dict[tuple[str, ...], list[RunResult]] = {}

    # -- scripting ---------------------------------------------------------
    def add_behaviour(self, *behaviours: FakeBehaviour) -> None:
        """The next spawns behave like these, in order (then the default)."""
        self._behaviours.extend(behaviours)

    def add_process(self, cmdline: Sequence[str], *, name: str | None = None, pid: int | None = None,
                    behaviour: FakeBehaviour | None = None, uid: int | None = None) -> int:
        """A live process that candiag did not start (found by name/cmdline),
        run by ``uid`` (default: the agent's user)."""
        pid = pid if pid is not None else self._new_pid()
        info = ProcInfo(pid, 1, name if name is not None else os.path.basename(cmdline[0]),
                        tuple(cmdline), os.geteuid() if uid is None else uid)
        self._procs[pid] = _FakeProcess(pid, pid, info, behaviour or FakeBehaviour(),
                                        spawned=False, started=round(self.time * 1000))
        return pid

    def set_user(self, pid: int, uid: int) -> None:
        """The process changes its user now (a daemon dropping root)."""
        proc = self._procs[pid]
        proc.info = replace(proc.info, uid=uid)

    def end_process(self, pid: int, code: int = 0) -> None:
        """The process ends now (it crashed, or someone else stopped it)."""
        proc = self._procs[pid]
        proc.ends_at, proc.code = self.time, code

    def script_run(self, argv: Sequence[str], *results: RunResult) -> None:
        """Results for successive runs of ``argv`` (the last one repeats)."""
        self._run[tuple(argv)] = list(results)

    def signals(self) -> list[tuple[str, int, str]]:
        """Just the signals sent: (``"killpg"``/``"kill"``, target, name)."""
        return [c for c in self.calls if c[0] in ("killpg", "kill")]

    # -- internals ---------------------------------------------------------
    def _new_pid(self) -> int:
        self._next_pid += 1
        return self._next_pid

    def _record(self, *call: object) -> None:
        self.calls.append(call)
        self.timed_calls.append((self.time, call))

    def _live(self, proc: _FakeProcess) -> bool:
        return proc.ends_at is None or proc.ends_at > self.time

    # -- the Effects protocol ----------------------------------------------
    def now(self) -> float:
        return self.time

    def sleep(self, seconds: float) -> None:
        self.time += max(0.0, seconds)

    def spawn(self, argv: Sequence[str], *, cwd: str | None, env: Mapping[str, str],
              log_path: str, banner: str) -> int:
        self._record("spawn", tuple(argv), cwd, dict(env), log_path)
        behaviour = self._behaviours.pop(0) if self._behaviours else FakeBehaviour()
        pid = self._new_pid()
        info = ProcInfo(pid, os.getpid(), os.path.basename(argv[0]), tuple(argv), os.geteuid())
        proc = _FakeProcess(pid, pid, info, behaviour, spawned=True,
                            started=round(self.time * 1000))
        if behaviour.exits_after is not None:
            proc.ends_at, proc.code = self.time + behaviour.exits_after, behaviour.exit_code
        self._procs[pid] = proc
        self.logs.setdefault(log_path, []).extend([f"--- {banner}", *behaviour.output])
        return pid

    def alive(self, pid: int) -> bool:
        proc = self._procs.get(pid)
        return proc is not None and self._live(proc)

    def exit_code(self, pid: int) -> int | None:
        proc = self._procs.get(pid)
        if proc is None or not proc.spawned or self._live(proc):
            return None
        return proc.code

    def group_alive(self, pgid: int) -> bool:
        return any(p.pgid == pgid and self._live(p) for p in self._procs.values())

    def pgid_of(self, pid: int) -> int | None:
        proc = self._procs.get(pid)
        return proc.pgid if proc is not None and self._live(proc) else None

    def own_pgid(self) -> int:
        return 1

    def _signal(self, procs: list[_FakeProcess], signame: str) -> bool:
        live = [p for p in procs if self._live(p)]
        for proc in live:
            if signame == "SIGKILL":
                delay = None if proc.behaviour.survives_kill else 0.0
            else:
                delay = proc.behaviour.exits_on.get(signame)
            if delay is None:
                continue
            ends_at = self.time + delay
            if proc.ends_at is None or ends_at < proc.ends_at:
                code = -9 if signame == "SIGKILL" else -signal.Signals[signame].value
                proc.ends_at, proc.code = ends_at, code
        return bool(live)

    def killpg(self, pgid: int, signame: str) -> bool:
        self._record("killpg", pgid, signame)
        return self._signal([p for p in self._procs.values() if p.pgid == pgid], signame)

    def kill(self, pid: int, signame: str) -> bool:
        self._record("kill", pid, signame)
        return self._signal([p for p in self._procs.values() if p.pid == pid], signame)

    def reap(self) -> dict[int, int]:
        return {p.pid: p.code for p in self._procs.values()
                if p.spawned and not self._live(p) and p.code is not None}

    def processes(self) -> list[ProcInfo]:
        return [p.info for p in self._procs.values() if self._live(p)]

    def started(self, pid: int) -> int | None:
        proc = self._procs.get(pid)
        return proc.started if proc is not None and self._live(proc) else None

    def user_id(self, name: str | None = None) -> int:
        if name is None:
            return os.geteuid()
        return int(name) if name.isdigit() else self.users[name]

    def run(self, argv: Sequence[str], timeout_s: float) -> RunResult:
        self._record("run", tuple(argv))
        results = self._run.get(tuple(argv))
        if not results:
            return RunResult(0)
        return results.pop(0) if len(results) > 1 else results[0]

    def read_text(self, path: str) -> str | None:
        return self.files.get(path)

    def write_text(self, path: str, text: str) -> None:
        self._record("write", path)
        self.files[path] = text

    def tail(self, path: str, lines: int) -> list[str]:
        return self.logs.get(path, [])[-lines:] if lines > 0 else []
