"""The process source: one :class:`ProcessSample` per service per tick.

:class:`ProcessSource` finds each service's process and samples it for the
process observers (alive, threads, progress, memory).

Finding, in this order, each tick:

1. ``pid_of(service)``: the pid the supervisor knows (it also finds a
   service restarted outside candiag again by its command line);
2. the component's ``pid_file``, if it names a live process;
3. the process found by an earlier scan, while it lives;
4. a scan of every process (psutil), by the component's ``match``, else its
   ``run`` argv, else its id as the process name (the rule of
   :func:`candiag.supervisor.observe.find_process`). One scan serves every
   service missing at that tick, and scans are at most ``rescan_s`` apart:
   a scan costs milliseconds, a sample microseconds.

Sampling, one of two readers (``reader=``):

- ``proc`` (the default on Linux): one ``pread`` of ``/proc/PID/stat``,
  kept open from the first sample, gives the state (zombie or not), the
  thread count and the resident memory; the open file fails with ESRCH once
  the process is gone, even if its pid is reused meanwhile.
- ``psutil`` (anywhere psutil runs): ONE ``psutil.Process.oneshot()`` per
  process per tick (status, thread count; every ``rss_every`` ticks the
  resident memory and a pid-reuse check).

On this project's 2-core machine, 20 processes at 10 Hz cost about 0.3 %
of a core with ``proc`` and 1.1 % with ``psutil`` (two file opens a sample
and psutil's wrappers): ``benchmarks/processes.py`` prints both.

Where Linux gives pidfds (``os.pidfd_open``, Linux 5.3), the ``proc``
reader also keeps one per process; one ``poll`` over all of them says which
processes ended since the last sample. A service whose observers only ask
whether it lives (``alive``) is then read in full only every
``full_every`` samples (its thread count and CPU for the health report),
and its last sample is returned meanwhile, the same object; one that ended
is read at once (the pidfd turns readable when the last of its threads is
gone, which can be a moment after /proc shows it a zombie: a sample later).
A process just found is read in full at its first ``full_every`` samples
too: a service starting up spawns its threads then, and the report should
not show the thread count of its first instant for a second. Services with ``threads``, ``progress`` or ``memory``
observers are read at every sample.

The CPU time (user + system) is read, by either reader, from the process's
CPU clock (``clock_gettime`` on the clock id of the pid,
``CPUCLOCK_SCHED``: the kernel's nanosecond runtime of the whole thread
group), because the utime/stime of /proc and psutil's ``cpu_times`` have the
10 ms granularity of clock ticks: a healthy service using 1 % of a core
advances them only about once a second, so a 500 ms progress observer would
flap. Where the clock cannot be read (not Linux, another pid namespace) the
ticks are used. With a nanosecond clock any wake-up counts as progress: a
deadlock shows as such only when every thread of the process blocks.

``sample(now)`` takes the time as an argument (it only paces the scans) and
returns ``{service: ProcessSample | None}``; None means no process found.
Log lines: ``found: service=... pid=... by=...``, ``lost: service=...
pid=...``.
"""

from __future__ import annotations

import logging
import os
import select
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import psutil

from ..model.types import Component, Kind, Model, ObserverType
from ..observers.process import ProcessSample
from ..supervisor.observe import find_process, owner_uids
from ..supervisor.os_effects import (
    STAT_RSS, STAT_STATE, STAT_STIME, STAT_THREADS, STAT_UTIME, ProcInfo, all_processes,
    stat_fields, user_id,
)

logger = logging.getLogger(__name__)

__all__ = ["PROCESS_OBSERVERS", "READERS", "ProcessSource", "cpu_clock_id"]

#: Observers that are fed with process samples.
PROCESS_OBSERVERS = frozenset({ObserverType.ALIVE, ObserverType.THREADS, ObserverType.PROGRESS,
                               ObserverType.MEMORY})

_CPUCLOCK_SCHED = 2
_MB = 1024 * 1024
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
PROC = "/proc"
#: The samplers: ``proc`` (Linux: one pread of /proc/PID/stat, kept open)
#: and ``psutil`` (one oneshot(); anywhere psutil runs).
READERS = ("proc", "psutil")


def cpu_clock_id(pid: int) -> int:
    """The clock id of process ``pid``'s CPU clock (Linux's
    ``MAKE_PROCESS_CPUCLOCK(pid, CPUCLOCK_SCHED)``, what
    ``clock_getcpuclockid`` returns)."""
    return ((~pid) << 3) | _CPUCLOCK_SCHED


@dataclass
class _Tracked:
    pid: int
    proc: psutil.Process | None   # reader "psutil"
    by: str
    clock: int | None            # the CPU clock id, None: not readable
    fd: int | None = None        # /proc/PID/stat, kept open (reader "proc")
    rss_mb: float = 0.0
    ticks: int = 0
    pidfd: int | None = None     # readable once the process ended
    last: ProcessSample | None = None  # the last full sample of it alive
    reads: int = 0               # full samples of it so far
    #: its end is told by its pidfd and only its life is asked: between full
    #: reads (once it has had full_every), its last sample stands
    quiet: bool = False


class ProcessSource:
    """Samples the processes of ``model``'s services (and of any component
    a process observer names). ``pid_of`` returns the supervisor's pid of a
    service, or None; it may be left out (observe-only).

    ``waker`` (a :class:`candiag.waker.Waker`): the pidfds are watched by
    it, so that the sleep of whoever samples ends the moment a process
    ends; each one is unwatched at the sample that sees it ended."""

    def __init__(self, model: Model, pid_of: Callable[[str], int | None] | None = None, *,
                 rescan_s: float = 1.0, rss_every: int = 10, reader: str | None = None,
                 processes: Callable[[], Iterable[ProcInfo]] | None = None,
                 full_every: int = 10, waker: Any = None) -> None:
        if reader is None:
            reader = "proc" if os.path.isdir(f"{PROC}/self/task") else "psutil"
        if reader not in READERS:
            raise ValueError(f"unknown reader {reader!r} (known: {', '.join(READERS)})")
        self.reader = reader
        ids = [c.id for c in model.components.values() if c.kind is Kind.SERVICE]
        ids += [o.component for o in model.observers.values()
                if o.type in PROCESS_OBSERVERS and o.component is not None]
        self.components: dict[str, Component] = {
            cid: model.components[cid] for cid in dict.fromkeys(ids)}
        self._uids = {cid: owner_uids(comp, user_id) for cid, comp in self.components.items()}
        self.pid_of = pid_of
        self.rescan_s = rescan_s
        #: services read in full at every sample: an observer judges more than life
        self.needs_stat = frozenset(
            o.component for o in model.observers.values()
            if o.type in (ObserverType.THREADS, ObserverType.PROGRESS, ObserverType.MEMORY)
            and o.component is not None)
        self.full_every = max(1, int(full_every))
        self._round = 0
        self._pidfds: dict[int, str] = {}  # pidfd -> service
        self._waker = waker
        self._pidpoll = select.poll()
        self.rss_every = max(1, rss_every)
        self._processes = processes or all_processes
        self._tracked: dict[str, _Tracked] = {}
        self._scanned: dict[str, int] = {}  # found by a scan: service -> pid
        self._last_scan: float | None = None
        self.scans = 0

    @property
    def services(self) -> tuple[str, ...]:
        return tuple(self.components)

    @property
    def ends_seen_at_once(self) -> bool:
        """Whether the end of every process being tracked is told by its
        pidfd (to the waker, at once): samples are then needed only for what
        observers judge beyond life (threads, progress, memory), not to
        notice that a process is gone."""
        return self._waker is not None and \
            all(t.pidfd is not None for t in self._tracked.values())

    # -- one tick -------------------------------------------------------------
    def sample(self, now: float) -> dict[str, ProcessSample | None]:
        found: dict[str, ProcessSample | None] = {}
        missing: list[str] = []
        self._round += 1
        full = self._round % self.full_every == 0
        ended = set()
        if self._pidfds:
            for fd, _ in self._pidpoll.poll(0):
                ended.add(self._pidfds[fd])
                if self._waker is not None:  # seen: it stays readable, and must not end every sleep
                    self._waker.unwatch(fd)
        for sid in self.components:
            tracked = self._tracked.get(sid)
            if tracked is not None:
                if tracked.quiet and tracked.reads >= self.full_every and not full \
                        and sid not in ended:
                    found[sid] = tracked.last  # alive, and only life is asked: as it was
                    continue
                # a process we read is the service's as long as it lives (the
                # stat file kept open fails once it is gone, even if its pid
                # is reused): the supervisor is asked again only then, which
                # for systemd is a systemctl call
                sample = self._sample_stat(tracked) if tracked.fd is not None \
                    else self._sample_psutil(tracked)
                if sample is not None and sample.alive:
                    found[sid] = sample
                    continue
            pid, by = self._known(sid)
            sample = self._sample(sid, pid, by) if pid is not None else None
            if sample is None or not sample.alive:
                missing.append(sid)  # a zombie is reported until a live one is found
            found[sid] = sample
        if missing and (self._last_scan is None or now - self._last_scan >= self.rescan_s):
            self._last_scan = now
            for sid, pid in self._scan(missing).items():
                sample = self._sample(sid, pid, self._scan_kind(sid))
                if sample is not None:
                    found[sid] = sample
        for sid in missing:
            if found[sid] is None:
                self._forget(sid)
        return found

    def _known(self, sid: str) -> tuple[int | None, str]:
        if self.pid_of is not None:
            try:
                pid = self.pid_of(sid)
            except Exception:  # the supervisor's trouble is not ours to raise
                logger.exception("pid_of failed: service=%s", sid)
                pid = None
            if pid is not None:
                return pid, "supervisor"
        pid_file = self.components[sid].params.get("pid_file")
        if pid_file:
            pid = _read_pid(str(pid_file))
            if pid is not None and psutil.pid_exists(pid):
                return pid, "pid_file"
        pid = self._scanned.get(sid)
        return (pid, self._scan_kind(sid)) if pid is not None else (None, "")

    def _scan_kind(self, sid: str) -> str:
        params = self.components[sid].params
        return "match" if params.get("match") else "cmdline" if params.get("run") else "name"

    def _scan(self, sids: list[str]) -> dict[str, int]:
        self.scans += 1
        procs = list(self._processes())
        hits: dict[str, int] = {}
        for sid in sids:
            params = self.components[sid].params
            match = params.get("match")
            run = params.get("run")
            info = find_process(procs, argv=tuple(run) if run else None,  # type: ignore[arg-type]
                                match=str(match) if match else None,
                                name=sid if not match and not run else None,
                                uids=self._uids[sid])
            if info is not None:
                hits[sid] = info.pid
                self._scanned[sid] = info.pid
        return hits

    # -- one process ------------------------------------------------------------
    def _track(self, sid: str, pid: int, by: str) -> _Tracked | None:
        tracked = self._tracked.get(sid)
        if tracked is not None and tracked.pid == pid:
            return tracked
        proc = None
        if self.reader == "psutil":
            try:
                proc = psutil.Process(pid)
            except psutil.Error:
                return None
        clock: int | None = cpu_clock_id(pid)
        try:
            time.clock_gettime(clock)  # type: ignore[arg-type]
        except (OSError, OverflowError, AttributeError):
            clock = None
        fd = pidfd = None
        if self.reader == "proc":
            try:
                fd = os.open(f"{PROC}/{pid}/stat", os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                return None
            pidfd = _pidfd_open(pid)
        if tracked is not None:
            self._close(tracked)
            logger.info("lost: service=%s pid=%d", sid, tracked.pid)
        logger.info("found: service=%s pid=%d by=%s", sid, pid, by)
        tracked = self._tracked[sid] = _Tracked(pid, proc, by, clock, fd, pidfd=pidfd,
                                                quiet=pidfd is not None and sid not in self.needs_stat)
        if pidfd is not None:
            self._pidfds[pidfd] = sid
            self._pidpoll.register(pidfd, select.POLLIN)
            if self._waker is not None:
                self._waker.watch(pidfd)
        return tracked

    def _forget(self, sid: str) -> None:
        self._scanned.pop(sid, None)
        tracked = self._tracked.pop(sid, None)
        if tracked is not None:
            self._close(tracked)
            logger.info("lost: service=%s pid=%d", sid, tracked.pid)

    def _close(self, tracked: _Tracked) -> None:
        if tracked.fd is not None:
            os.close(tracked.fd)
            tracked.fd = None
        if tracked.pidfd is not None:
            if self._waker is not None:
                self._waker.unwatch(tracked.pidfd)
            self._pidpoll.unregister(tracked.pidfd)
            del self._pidfds[tracked.pidfd]
            os.close(tracked.pidfd)
            tracked.pidfd = None

    def close(self) -> None:
        """Close the files kept open on /proc (idempotent)."""
        for tracked in self._tracked.values():
            self._close(tracked)
        self._tracked.clear()

    def __enter__(self) -> ProcessSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _sample(self, sid: str, pid: int, by: str) -> ProcessSample | None:
        tracked = self._track(sid, pid, by)
        if tracked is None:
            return None
        if tracked.fd is not None:
            return self._sample_stat(tracked)
        return self._sample_psutil(tracked)

    def _sample_stat(self, tracked: _Tracked) -> ProcessSample | None:
        """One ``pread`` of /proc/PID/stat, kept open: it fails with ESRCH
        once the process is gone, even if its pid has been reused."""
        try:
            data = os.pread(tracked.fd, 2048, 0)  # type: ignore[arg-type]
            fields = stat_fields(data)
            state = fields[STAT_STATE]
            if state in (b"Z", b"X", b"x"):
                return ProcessSample(tracked.pid, alive=False, zombie=state == b"Z")
            threads, rss_pages = int(fields[STAT_THREADS]), int(fields[STAT_RSS])
            if tracked.clock is not None:
                cpu = time.clock_gettime(tracked.clock)
            else:
                cpu = (int(fields[STAT_UTIME]) + int(fields[STAT_STIME])) / _CLOCK_TICKS
        except (OSError, ValueError, IndexError):
            return None
        tracked.last = ProcessSample(tracked.pid, alive=True, zombie=False, threads=threads,
                                     cpu_s=cpu, rss_mb=rss_pages * _PAGE / _MB)
        tracked.reads += 1
        return tracked.last

    def _sample_psutil(self, tracked: _Tracked) -> ProcessSample | None:
        """ONE ``psutil.Process.oneshot()``: status, threads, and every
        ``rss_every`` ticks the resident memory and a pid-reuse check."""
        proc, pid = tracked.proc, tracked.pid
        assert proc is not None
        due = tracked.ticks % self.rss_every == 0
        tracked.ticks += 1
        cpu: float | None = None
        try:
            with proc.oneshot():
                status = proc.status()
                if status in (psutil.STATUS_ZOMBIE, psutil.STATUS_DEAD):
                    return ProcessSample(pid, alive=False, zombie=status == psutil.STATUS_ZOMBIE)
                threads = proc.num_threads()
                if due:
                    if tracked.ticks > 1 and not proc.is_running():  # the pid was reused
                        return None
                    tracked.rss_mb = proc.memory_info().rss / _MB
                if tracked.clock is None:
                    times = proc.cpu_times()
                    cpu = times.user + times.system
        except psutil.ZombieProcess:
            return ProcessSample(pid, alive=False, zombie=True)
        except psutil.NoSuchProcess:
            return None
        except psutil.AccessDenied:
            return ProcessSample(pid, alive=True, threads=0, rss_mb=tracked.rss_mb)
        if cpu is None:
            try:
                cpu = time.clock_gettime(tracked.clock)  # type: ignore[arg-type]
            except OSError:
                return None  # ended since the oneshot
        return ProcessSample(pid, alive=True, zombie=False, threads=threads, cpu_s=cpu,
                             rss_mb=tracked.rss_mb)


def _pidfd_open(pid: int) -> int | None:
    """A pidfd of ``pid`` (close-on-exec), None where there is none."""
    try:
        return os.pidfd_open(pid)  # type: ignore[attr-defined]
    except (AttributeError, OSError):
        return None


def _read_pid(path: str) -> int | None:
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            pid = int(f.read(64).split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return pid if pid > 0 else None


