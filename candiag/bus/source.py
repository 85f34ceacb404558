"""The live frame source: one python-can Bus per model bus, read in a thread
of its own, every frame routed to the observers (candiag.observers.frames).

It never dies and never busy-loops because of the bus:

- ENETDOWN (the interface is down) is reported to the bus-state observers as
  the interface going down; the source keeps polling slowly and reports the
  interface up again at the first frame.
- ENODEV (the adapter is gone) and any other bus error close the Bus and
  reopen it with exponential backoff.
- A reader thread that dies anyway is noticed by :meth:`FrameSource.check`
  (the agent calls it every tick), reported and restarted.

Observers get the monotonic arrival time. Where the interface stamps frames
with the wall clock at reception (socketcan and udp_multicast: the kernel's
SO_TIMESTAMP; virtual: the sender's time), that stamp gives the arrival, as
the age of the frame at reading subtracted from the monotonic read time. An
adapter whose clock is off the host's by a steady amount (over
:data:`OFFSET_MIN_S`), or drifts slowly, is taken as it is: ages then count
from the youngest frame of the last one to two seconds
(:class:`ArrivalClock`). A stamp more than
:data:`STAMP_TRUST_S` from the wall clock (an adapter counting from its own
start) and an age over :data:`MAX_AGE_S` fall back to the read time. A
reader that was held up therefore does not see a burst of frames as
babbling.

With ``coalesce_s`` the reader drains every frame waiting, routes the batch
under one lock, then sleeps ``coalesce_s`` before it waits again: at a few
hundred frames per second one wake-up carries several frames, which is most
of the saving (a wake-up, a lock, a select per frame). A batch of
:data:`MAX_BATCH` frames means the bus is busy: no sleep then; on a busy
bus the sleep shortens so that half a batch gathers. While frames
wait, :attr:`FrameSource.horizon` says up to when everything has been
routed; the agent evaluates this bus's observers there, not at ``now``, so a
frame that arrived but is not read yet never looks missing.
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from typing import Any, Callable

import can

from ..errors import AdapterError
from ..model.types import Component, Model, ObserverType
from ..observers.frames import FrameRouter
from ..waker import Waker, next_beat
from .drain import RecvDrain, MulticastDrain, drain_for

logger = logging.getLogger(__name__)

BusFactory = Callable[..., can.BusABC]

#: frames read in one go at most before they are routed
MAX_BATCH = 256
#: a frame older than this (after the adapter's offset) is stamped when read
MAX_AGE_S = 0.5
#: a stamp further than this from the wall clock is not the wall clock at all
STAMP_TRUST_S = 10.0
#: an adapter clock off by less than this is taken as right (what a frame's
#: youngest age shows then may as well be the reader's own delay)
OFFSET_MIN_S = 0.02


class ArrivalClock:
    """Monotonic arrival times from frame stamps (see the module's
    docstring). ``arrival(now, age)``: ``now`` the monotonic read time,
    ``age`` the wall clock at reading minus the frame's stamp."""

    WINDOW_S = 1.0

    def __init__(self) -> None:
        self.floor = 0.0           # the youngest age of the last two windows
        self._window_min = STAMP_TRUST_S
        self._window_end: float | None = None

    def arrival(self, now: float, age: float) -> float:
        if not -STAMP_TRUST_S < age < STAMP_TRUST_S:
            return now
        if age < self._window_min:
            self._window_min = age
        end = self._window_end
        if end is None:
            self.floor, self._window_end = age, now + self.WINDOW_S
        elif now >= end:  # a new window: the floor follows the adapter's drift
            self.floor = self._window_min
            self._window_min, self._window_end = age, now + self.WINDOW_S
        elif age < self.floor:
            self.floor = age
        floor = self.floor
        if floor > OFFSET_MIN_S or floor < -OFFSET_MIN_S:  # less: a read delay, not an offset
            age -= floor
        return now - age if 0.0 <= age < MAX_AGE_S else now


def bus_kwargs(component: Component, can_filters: list[dict] | None = None) -> dict[str, Any]:
    """python-can constructor arguments for a model bus."""
    p = component.params
    kwargs: dict[str, Any] = {"interface": p["interface"], "channel": p["channel"],
                              "bitrate": p.get("bitrate")}
    if p.get("fd"):
        kwargs["fd"] = True
    kwargs.update(dict(p.get("options") or {}))
    if p["interface"] == "virtual":
        kwargs.pop("bitrate", None)
        kwargs.setdefault("receive_own_messages", False)
    if can_filters:
        kwargs["can_filters"] = can_filters
    return kwargs


def kernel_filters(model: Model, router: FrameRouter) -> list[dict] | None:
    """Filters for exactly the watched ids, or None when the bus-state
    observer needs every frame (silence, load)."""
    if any(o.type is ObserverType.BUS_STATE and o.component == router.bus
           for o in model.observers.values()):
        return None
    if not router.watched_ids:
        return None
    return [{"can_id": cob_id, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
            for cob_id, ext in router.watched_ids]


def open_bus(component: Component, factory: BusFactory = can.Bus, **extra: Any) -> can.BusABC:
    kwargs = bus_kwargs(component)
    kwargs.update(extra)
    try:
        return factory(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise AdapterError(f"cannot open bus {component.id} ({kwargs.get('interface')} "
                           f"{kwargs.get('channel')}): {exc}") from exc


class FrameSource:
    """Reads one bus and routes its frames under ``lock`` (shared with the
    monitor's tick)."""

    POLL_S = 0.05
    DOWN_POLL_S = 0.2
    BACKOFF_MIN_S = 0.1
    BACKOFF_MAX_S = 5.0

    def __init__(self, model: Model, bus_id: str, router: FrameRouter, lock: threading.Lock,
                 clock: Callable[[], float] = time.monotonic, factory: BusFactory = can.Bus,
                 on_report: Callable[[str, dict], None] | None = None,
                 coalesce_s: float = 0.0, beat_phase_s: float | None = None) -> None:
        if not 0.0 <= coalesce_s < 1.0:
            raise AdapterError(f"bad coalesce_s {coalesce_s!r}: expected 0 <= seconds < 1")
        self.model = model
        self.coalesce_s = coalesce_s
        self.component = model.components[bus_id]
        self.router = router
        self.lock = lock
        self.clock = clock
        self.factory = factory
        self.on_report = on_report or (lambda verb, fields: None)
        self.filters = kernel_filters(model, router)
        self.bus: can.BusABC | None = None
        self._drain: RecvDrain | MulticastDrain | None = None  # reads what waits on self.bus
        self.down = False
        self.reopens = 0
        self.restarts = 0
        self.errors = 0
        self._stop = threading.Event()
        self._wake = Waker()  # ends a sleep between batches (flush, stop)
        self._thread: threading.Thread | None = None
        self._bus_lock = threading.Lock()
        self._horizon: float | None = None  # None: nothing waits to be routed
        self._last_drain: float | None = None
        self.stamps = ArrivalClock()
        self._skip_before: float | None = None
        self.skipped = 0  # frames received before a stall's end, not routed
        self._malformed_before = 0  # counted by the readers closed since
        #: where not busy, the reader wakes on the beat of the monotonic clock
        #: (waker.next_beat: every coalesce_s, this far past it); None: each
        #: sleep coalesce_s from the end of the batch
        self.beat_phase_s = beat_phase_s

    @property
    def malformed(self) -> int:
        """Datagrams skipped that were no frame (udp_multicast: see
        :class:`~candiag.bus.drain.MulticastDrain`), since the start."""
        drain = self._drain
        return self._malformed_before + (drain.malformed if drain is not None else 0)

    @property
    def horizon(self) -> float:
        """The time (of ``clock``) up to which every frame that reached the
        bus has been routed: ``clock()`` while the reader waits for frames,
        the start of its last drain while it sleeps between batches."""
        h = self._horizon
        return self.clock() if h is None else h

    # -- lifecycle ---------------------------------------------------------
    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"frames-{self.component.id}",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close()

    def flush(self) -> None:
        """Read what waits now instead of at the end of the sleep between
        batches (the agent, when a diagnosis is due: it needs every
        observer's input up to that moment)."""
        self._wake.wake()

    def skip_before(self, until: float) -> None:
        """The agent stalled until ``until`` (of ``clock``): frames the bus
        received before then, still waiting in the socket, are of a time
        nobody looked at; they are counted in ``skipped``, not routed (read
        late, they would be stamped when read: a burst)."""
        self._skip_before = until

    def check(self) -> bool:
        """Restart a reader thread that died; True if it was alive."""
        if self._stop.is_set() or (self._thread is not None and self._thread.is_alive()):
            return True
        self.restarts += 1
        self._report("reader restarted", {"bus": self.component.id, "restarts": self.restarts})
        self.start()
        return False

    def reopen(self) -> None:
        """Close and reopen the Bus (the bus repair calls this)."""
        self._close()

    def send(self, msg: can.Message) -> None:
        bus = self.bus
        if bus is None:
            raise AdapterError(f"bus {self.component.id} is not open")
        bus.send(msg)

    # -- the reader ------------------------------------------------------------
    def _report(self, verb: str, fields: dict) -> None:
        logger.warning("%s: %s", verb, " ".join(f"{k}={v}" for k, v in fields.items()))
        try:
            self.on_report(verb, fields)
        except Exception:  # noqa: BLE001 - a report must not kill the reader
            logger.exception("report failed: verb=%s", verb)

    def _open(self) -> RecvDrain | MulticastDrain:
        """The reader of the bus, opened if it is not (its ``bus`` is the
        bus): the two are taken together, under the lock, so that a close
        between them never hands the loop a bus without its reader."""
        with self._bus_lock:
            if self._drain is None:
                extra = {"can_filters": self.filters} if self.filters else {}
                self.bus = open_bus(self.component, self.factory, **extra)
                self._drain = drain_for(self.bus)
            return self._drain

    def _close(self) -> None:
        with self._bus_lock:
            bus, self.bus = self.bus, None
            drain, self._drain = self._drain, None
        if drain is not None:
            self._malformed_before += drain.malformed
            drain.close()
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing a broken bus may fail too
                logger.debug("bus shutdown failed: bus=%s", self.component.id, exc_info=True)

    def interface_up(self) -> bool | None:
        """For socketcan: is the interface administratively up (IFF_UP in
        /sys/class/net/CH/flags)? None where it cannot be told."""
        if self.component.params["interface"] != "socketcan":
            return None
        try:
            with open(f"/sys/class/net/{self.component.params['channel']}/flags") as f:
                return bool(int(f.read().strip(), 16) & 0x1)
        except (OSError, ValueError):
            return None

    def _set_down(self, down: bool) -> None:
        if down == self.down:
            return
        with self.lock:
            self.router.interface_down(self.clock(), down)
        self._report("interface down" if down else "interface up", {"bus": self.component.id})
        self.down = down  # last: whoever polls it sees the observers already told

    def _run(self) -> None:
        backoff = self.BACKOFF_MIN_S
        route, clock, lock, wall = self.router.route, self.clock, self.lock, time.time
        arrival = self.stamps.arrival
        coalesce = self.coalesce_s
        while not self._stop.is_set():
            try:
                drain = self._open()  # (once a batch, not per frame)
            except AdapterError as exc:
                self.errors += 1
                self._report("bus open failed", {"bus": self.component.id, "error": exc,
                                                 "retry_s": backoff})
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.BACKOFF_MAX_S)
                continue
            batch: list[tuple[float, can.Message]] = []
            drained_at: float | None = None
            try:
                # after a sleep, what came meanwhile first: until it is routed
                # the horizon stays where the last drain ended
                read = drain.read
                msg = read() if coalesce else None
                if msg is None:
                    self._horizon = None  # waiting: everything so far is routed
                    msg = drain.wait(self.POLL_S)
                    if msg is not None:
                        self._horizon = clock()  # held there until this frame is routed
                offset = wall() - clock()  # once a batch: the frames' ages on our clock
                skip = self._skip_before
                while msg is not None:
                    now = clock()
                    age = now + offset - msg.timestamp
                    if skip is not None and now - age < skip and age < STAMP_TRUST_S:
                        self.skipped += 1
                    else:
                        if skip is not None:  # (frames come in order: the rest is after it)
                            skip = self._skip_before = None
                        batch.append((arrival(now, age), msg))
                    if not coalesce or len(batch) >= MAX_BATCH:
                        break
                    drained_at = now  # what arrives from here on is not read yet
                    msg = read()
            except (can.CanError, OSError, ValueError) as exc:
                self._deliver(batch)
                self._horizon = None  # nothing more will be read from this bus for now
                self.errors += 1
                if getattr(exc, "error_code", None) == errno.ENETDOWN:
                    self._set_down(True)  # the socket stays bound: poll slowly until it is up
                    self._stop.wait(self.DOWN_POLL_S)
                    continue
                # ENODEV (adapter gone) and anything else: a new Bus, with backoff
                self._report("bus lost", {"bus": self.component.id, "error": exc, "retry_s": backoff})
                self._close()
                self.reopens += 1
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.BACKOFF_MAX_S)
                continue
            if not batch:
                if self.down and self.interface_up() is True:
                    self._set_down(False)
                continue
            backoff = self.BACKOFF_MIN_S
            if self.down:
                self._set_down(False)
            if len(batch) == 1:
                with lock:
                    route(*batch[0])
            else:
                self._deliver(batch)
            if not coalesce:
                self._horizon = None
            elif len(batch) >= MAX_BATCH:  # more wait: read on at once
                self._horizon = batch[-1][0]
                self._last_drain = drained_at
            else:
                self._horizon = drained_at  # held there while frames may wait unread
                sleep = self._sleep_for(len(batch), drained_at)
                if sleep >= coalesce and self.beat_phase_s is not None:  # not busy: on the beat
                    sleep = next_beat(coalesce, self.beat_phase_s) - time.monotonic()
                self._wake.sleep(sleep)

    def _sleep_for(self, frames: int, drained_at: float | None) -> float:
        """The sleep before the next batch: ``coalesce_s``, or less on a busy
        bus, so that about half a batch (MAX_BATCH / 2 frames) gathers at
        the rate the last one came at. The socket's receive buffer holds
        that many (a full 1 Mbit/s bus: some 8,500 frames/s, a 15 ms sleep),
        where a fixed 100 ms sleep would overflow it."""
        last, self._last_drain = self._last_drain, drained_at
        if last is None or drained_at is None or drained_at <= last:
            return self.coalesce_s
        rate = frames / (drained_at - last)
        return min(self.coalesce_s, (MAX_BATCH / 2) / rate) if rate > 0 else self.coalesce_s

    def _deliver(self, batch: list[tuple[float, can.Message]]) -> None:
        if not batch:
            return
        route = self.router.route
        with self.lock:
            for at, msg in batch:
                route(at, msg)
