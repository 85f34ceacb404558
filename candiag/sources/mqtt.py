"""The MQTT tap: a passive MQTT 3.1.1 subscriber on a plain TCP socket.

:class:`MqttTap` subscribes (QoS 0) to the event topics and to both topics
of each call (``<topic>/request``, ``<topic>/response``), and never
publishes. One thread of its own (``candiag-mqtt-HOST:PORT``) connects,
subscribes, reads and feeds the sink; every sink call there is guarded, so
nothing the sink raises stops it. When the broker goes away (or never
answers) the tap connects again with exponential backoff (``reconnect_min_s``
doubling up to ``reconnect_max_s``, back to the minimum once the channel was
up); it subscribes again on every connect and tells the sink once per
transition: ``on_channel(now, True, "subscribed")`` when the subscription is
acknowledged, ``on_channel(now, False, reason)`` when the connection is lost
or, before it was ever up, when the first attempt fails.

What it speaks (:mod:`.mqttwire`): CONNECT (clean session, keepalive, client
id), CONNACK, one SUBSCRIBE of all its topics at QoS 0, SUBACK (a refused
topic is logged), PUBLISH received, PINGREQ/PINGRESP, DISCONNECT on
:meth:`MqttTap.stop`. A QoS 1 or 2 PUBLISH (which a broker must not send a
QoS 0 subscriber) is delivered but never acknowledged; PUBACK, PUBREC,
PUBREL, PUBCOMP, UNSUBACK and acknowledgements out of turn are skipped;
both are counted in :attr:`MqttTap.unexpected`. A PUBLISH over 1 MiB is
read and dropped (up to MQTT's own limit, 256 MiB) without buffering it:
counted in ``oversized``, logged once, and on a watched topic told to the
sink as malformed; the connection stays. Anything else from the broker (a
bad packet, any other packet over 1 MiB, a packet type a server never
sends) is a protocol error: the connection is closed, reported lost with
the reason, and made again. A loss the tap caused itself (``tap failed``,
a bug of its own) is no evidence against the broker: until the channel is
up again the tap's :attr:`~MqttTap.horizon` holds at its last read, and then
the sink hears of the gap (``on_gap``).

Why not paho-mqtt (which the tap used before, and the robot's services and
the tests' publishers still use): the tap needs a sliver of MQTT, and
paho's general client costs a lot per message (it reads each packet's fixed
header with several ``recv()`` calls, builds an ``MQTTMessage``, runs its
topic matcher). At the robot's ~200 messages/s paho's thread took 2.6-4.0 %
of a core (``benchmarks/mqtt_tap.py``, the ``cpu`` run), more than the whole
agent may use (2 %). This tap reads what is there in one ``recv()`` and
decodes every packet of it by slicing: 1.3-1.8 % of a core at the same
load, 0.84-1.0 % with ``coalesce_s=0.02`` (most of it the cost of waking a
thread; docs/event-channel.md has the figures).

Log lines (``candiag.sources.mqtt``): ``channel up: broker=HOST:PORT
topics=N``, ``channel lost: broker=... reason=...``, ``channel down:
broker=... reason=...`` (never up yet), ``oversized message skipped:
broker=... topic=... bytes=N max=M`` (once), ``subscribe refused: broker=...
topic=... reason=...``, ``unexpected packets: broker=... first=...`` (at most
once per connection), ``sink failed: broker=... callback=... errors=N
quiet=M`` (with traceback, at most one ERROR line per ``sink_error_log_s``;
the others at DEBUG), ``tap failed: broker=...`` (a bug of the tap's own,
with traceback; it connects again). Nothing per message above DEBUG.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import socket
import struct
import threading
import time
import uuid
from typing import Any, Callable, Iterable

try:  # FIONREAD: the batches' marks (_gather); elsewhere the tap reads at every look
    import fcntl
    import termios
except ImportError:  # pragma: no cover - not POSIX
    pass

from ..errors import AdapterError
from ..monitor import STALL_S
from ..waker import Waker, next_beat
from . import mqttwire as wire
from .arrivals import ArrivalRing, open_ring
from .channel import ChannelSink, call_pair, correlation_id

logger = logging.getLogger(__name__)

#: The counters of :meth:`MqttTap.stats`.
STAT_KEYS = ("messages", "events", "requests", "responses", "malformed", "oversized",
             "sink_errors", "ups", "losses", "gaps", "connect_failures")

#: One ``recv()``.
READ_SIZE = 65536
#: At most this much is read per wake-up, so a flood cannot starve the
#: keepalive or :meth:`MqttTap.stop` (the rest is read right after).
READ_BUDGET = 4 << 20
#: How long the connect and each acknowledgement may take without a keepalive.
NO_KEEPALIVE_WAIT_S = 10.0

_POLLIN = select.POLLIN | select.POLLPRI | select.POLLHUP | select.POLLERR
# the session's states
_CONNACK, _SUBACK, _UP = 0, 1, 2
_PUBLISH, _PINGRESP, _OVERSIZED = wire.PUBLISH, wire.PINGRESP, wire.OVERSIZED


class _Closed(Exception):
    """The connection ends; the message is the reason."""


class MqttTap:
    """Watch ``event_topics`` and the calls ``call_topics`` on the broker at
    ``host:port`` and feed ``sink``. ``clock`` stamps every sink call
    (monotonic seconds). ``client_id`` defaults to
    ``candiag-tap-<pid>-<random>``; the session is clean, so nothing is
    queued for the tap while it is away. ``keepalive_s`` bounds how long a
    silent (hung) broker goes unnoticed (about 1.5 times it): the tap sends
    PINGREQ when it sent nothing for ``keepalive_s`` (on a beat, with the
    batch before that, ``beat_phase_s``) and drops a connection
    on which nothing came for 1.5 × ``keepalive_s`` (the TCP connect and
    each acknowledgement are held to the same bound; 0 turns the keepalive
    off, the bound is then 10 s). It may be fractional (the broker is told
    the next whole second).

    Every message read in one wake-up (one ``recv()`` normally) is stamped
    with one ``now``, taken before reading. With ``coalesce_s`` > 0 the tap
    waits that long after each wake-up before looking at the socket again,
    so that at a few hundred messages a second one wake-up takes several
    (each stamped up to ``coalesce_s`` late; none is lost, the kernel keeps
    them). With ``batch_s`` as well, it reads only every ``batch_s``, each
    message stamped by the kernel's arrival of the TCP segment that
    completed it (``arrivals``: :mod:`.arrivals`, :meth:`_take_arrivals`),
    or where that cannot be had by the first look, every ``coalesce_s``,
    that found it whole (:meth:`_gather`).

    :attr:`horizon` is the tap's clock time up to which every message that
    reached the socket has been fed to the sink: the ``now`` of the last
    wake-up, or the clock itself while nothing is waiting in the socket (or
    the channel is not up: nothing can be pending). It never decreases. An
    observer of the tap's messages is evaluated at ``min(now, horizon)``,
    so that a message waiting (coalesced) in the socket is not taken for a
    missing one."""

    def __init__(self, host: str, port: int, event_topics: Iterable[str],
                 call_topics: Iterable[str], sink: ChannelSink,
                 clock: Callable[[], float] = time.monotonic, client_id: str | None = None,
                 reconnect_min_s: float = 0.1, reconnect_max_s: float = 2.0, *,
                 keepalive_s: float = 10, sink_error_log_s: float = 10.0,
                 coalesce_s: float = 0.0, batch_s: float = 0.0,
                 arrivals: bool | None = None, beat_phase_s: float | None = None) -> None:
        self.host = host
        self.port = int(port)
        self.broker = f"{host}:{self.port}"
        self.event_topics = _unique(event_topics, "event")
        self.call_topics = _unique(call_topics, "call")
        self.sink = sink
        self.clock = clock
        self.client_id = client_id or f"candiag-tap-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise AdapterError(f"bad reconnect delays: min={reconnect_min_s} max={reconnect_max_s}"
                               " (need 0 < min <= max)")
        if not 0 <= keepalive_s <= 0xFFFF:
            raise AdapterError(f"bad keepalive: {keepalive_s!r} (need 0 <= keepalive_s <= 65535)")
        for name, value in (("coalesce_s", coalesce_s), ("batch_s", batch_s)):
            if not 0 <= value < math.inf:
                raise AdapterError(f"bad {name}: {value!r} (need 0 <= {name})")
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.keepalive_s = keepalive_s
        self.sink_error_log_s = sink_error_log_s
        self.coalesce_s = coalesce_s
        #: with coalesce_s: read and feed only every batch_s, the messages
        #: stamped by arrivals or by looks meanwhile (see _read)
        self.batch_s = batch_s
        #: where set, a batch ends on the beat of the monotonic clock
        #: (waker.next_beat: every batch_s, this far past it) rather than
        #: batch_s after the last read
        self.beat_phase_s = beat_phase_s
        #: batches stamped by the kernel's arrival of each segment
        #: (:mod:`.arrivals`) rather than by looks, where the system gives it
        #: (None: on the default clock, which the kernel's stamps map onto)
        self.arrivals = (clock is time.monotonic) if arrivals is None else arrivals
        #: how this connection's batches are stamped: "arrivals", "looks",
        #: or None (no batches, or not connected)
        self.stamped_by: str | None = None

        self._requests: dict[str, str] = {}
        self._responses: dict[str, str] = {}
        for call in self.call_topics:
            request, response = call_pair(call)
            self._requests[request] = call
            self._responses[response] = call
        self._events = frozenset(self.event_topics)
        self.subscriptions: tuple[str, ...] = tuple(dict.fromkeys(
            [*self.event_topics, *self._requests, *self._responses]))
        # topic -> (an event?, the call it requests, the call it answers): one lookup a message
        self._routes: dict[str, tuple[bool, str | None, str | None]] = {
            topic: (topic in self._events, self._requests.get(topic), self._responses.get(topic))
            for topic in self.subscriptions}

        # written by the tap's thread only; stats() copies
        self._counts = dict.fromkeys(STAT_KEYS, 0)
        self._unexpected = 0
        self._up: bool | None = None  # None: never connected yet
        self._own_loss: str | None = None  # why the tap itself dropped the connection
        self._last_sink_log: float | None = None
        self._quiet_sink_errors = 0
        self._packet_id = 0
        # the connection's: where its handshake got to, its SUBSCRIBE's id, a warning given
        self._state = _CONNACK
        self._sub_id = 0
        self._warned_unexpected = False
        self._warned_oversized = False  # once per tap
        # the horizon: the last wake-up's now; _gen is odd while one is being read
        self._horizon = -math.inf
        self._horizon_seen = -math.inf
        self._gen = 0
        #: bytes received on this connection so far, and the marks taken while
        #: they gathered: (clock time, bytes received by then), oldest first
        self._rx = 0
        self._marks: list[tuple[float, int]] = []
        self._expected = math.inf
        self._sock: socket.socket | None = None
        self._ring: ArrivalRing | None = None
        self._lowat = 1  # the connection's SO_RCVLOWAT, as last set
        self._started = False
        self._stopped = False
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._waker: Waker | None = None  # ends any wait of the thread: stop(), flush()

    @property
    def _batched(self) -> bool:
        """Reads only every batch_s (see batch_s)."""
        return bool(self.coalesce_s and self.batch_s > self.coalesce_s)

    # -- lifecycle ------------------------------------------------------------
    def start(self) -> None:
        """Start the tap's thread; returns at once (the broker need not be
        up yet: the sink hears when the channel is)."""
        if self._started:
            raise AdapterError(f"tap already started: broker={self.broker}")
        try:
            self._waker = Waker()
        except OSError as exc:
            raise AdapterError(f"cannot start the tap: broker={self.broker}: {exc}") from exc
        self._started = True
        self._thread = threading.Thread(target=self._run, name=f"candiag-mqtt-{self.broker}",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Send DISCONNECT (when connected), close, and join the tap's
        thread, at once whatever it is doing (waiting to reconnect,
        connecting, reading). Reports nothing to the sink. Idempotent."""
        if not self._started or self._stopped:
            self._stopped = True
            return
        self._stopped = True
        self._stop_event.set()
        assert self._waker is not None
        self._waker.wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
            self._waker.close()

    def flush(self) -> None:
        """End a coalescing wait now: what waits in the socket is read at
        once (the agent, when a diagnosis is due). Nothing while not
        running."""
        if not self._started or self._stopped or self._waker is None:
            return
        self._waker.wake()

    def _woken(self) -> bool:
        """The waker is readable: drain it; whether stop() it was (a flush
        is not)."""
        assert self._waker is not None
        self._waker.drain()
        return self._stop_event.is_set()

    def __enter__(self) -> MqttTap:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def connected(self) -> bool:
        """Whether the tap is connected and subscribed now."""
        return self._up is True and not self._stopped

    @property
    def horizon(self) -> float:
        """The tap's clock time up to which every message that reached the
        socket has been fed to the sink (see the class docstring)."""
        now = self.clock()
        if self._own_loss is not None and not self._stopped:
            horizon = self._horizon  # down by a fault of its own: unseen is not unsent
        elif self._up is not True or self._stopped:
            horizon = now
        else:
            gen = self._gen
            horizon = self._horizon
            if not gen & 1 and self._socket_empty() and self._gen == gen:
                horizon = now  # idle and nothing waiting: all fed up to now
        if horizon < self._horizon_seen:
            return self._horizon_seen
        self._horizon_seen = horizon
        return horizon

    @property
    def unexpected(self) -> int:
        """Packets a broker should not send a QoS 0 subscriber: PUBLISH at
        QoS 1 or 2 (delivered, never acknowledged), PUBACK, PUBREC, PUBREL,
        PUBCOMP, UNSUBACK, and a CONNACK or SUBACK out of turn (skipped)."""
        return self._unexpected

    def stats(self) -> dict[str, int]:
        """``messages`` received in all; of them ``events``, ``requests``,
        ``responses``, ``malformed`` (call payloads skipped, and messages
        skipped as oversized on a watched topic) and ``oversized`` (PUBLISH
        packets over 1 MiB, read and dropped, on any topic); ``sink_errors``
        (exceptions the sink raised); ``ups`` and ``losses`` (transitions
        reported to the sink); ``gaps`` (losses the tap caused itself, told
        to the sink with ``on_gap`` once up again); ``connect_failures`` (attempts that failed
        before the channel was up, the first one and every retry: no TCP
        connection, refused, or no acknowledgement in time)."""
        return dict(self._counts)

    # -- the tap's thread -----------------------------------------------------
    def _run(self) -> None:
        delay = self.reconnect_min_s
        while not self._stop_event.is_set():
            try:
                was_up = self._connection()
            except Exception:  # a bug of ours: say so, and try again
                logger.exception("tap failed: broker=%s", self.broker)
                self._close()
                # the loss is the tap's own: its horizon holds until it is up
                # again, and then the sink hears of the gap (no evidence)
                self._own_loss = "tap failed"
                self._down("tap failed")
                was_up = False
            if self._stop_event.is_set():
                break
            if was_up:
                delay = self.reconnect_min_s
            if self._sleep(delay):
                break
            delay = min(delay * 2, self.reconnect_max_s)
        self._close()

    def _sleep(self, seconds: float) -> bool:
        """Wait ``seconds`` or until stop(); whether stopped."""
        assert self._waker is not None
        until = time.monotonic() + seconds
        while seconds > 0:
            if self._waker.sleep(seconds) and self._stop_event.is_set():
                return True
            seconds = until - time.monotonic()
        return self._stop_event.is_set()

    def _connection(self) -> bool:
        """One connection, from connect to its end; whether it was up."""
        try:
            sock = self._open()
        except OSError as exc:
            self._counts["connect_failures"] += 1
            logger.debug("connect failed: broker=%s error=%s", self.broker, exc)
            self._down("connect failed")
            return False
        if sock is None:  # stopped
            return False
        self._sock = sock
        self._state, self._sub_id, self._warned_unexpected = _CONNACK, 0, False
        try:
            reason = self._session(sock)
        finally:
            self._close()
        was_up = self._state == _UP
        if reason is None:
            return was_up
        if not was_up:
            self._counts["connect_failures"] += 1
        self._down(reason)
        return was_up

    def _open(self) -> socket.socket | None:
        """A TCP connection to the broker (None if stopped meanwhile)."""
        assert self._waker is not None
        deadline = time.monotonic() + self._answer_s()
        error: OSError = OSError(f"no address for {self.host}")
        for family, kind, proto, _name, address in socket.getaddrinfo(
                self.host, self.port, 0, socket.SOCK_STREAM):
            sock = socket.socket(family, kind, proto)
            try:
                sock.setblocking(False)
                self._open_ring(sock, family, address)
                code = sock.connect_ex(address)
                if code == errno.EINPROGRESS:
                    poller = select.poll()
                    poller.register(sock, select.POLLOUT)
                    poller.register(self._waker.fileno(), select.POLLIN)
                    ready = poller.poll(max(0.0, deadline - time.monotonic()) * 1e3)
                    if self._stop_event.is_set():
                        sock.close()
                        return None
                    if not ready:
                        raise TimeoutError(f"connect timed out after {self._answer_s():g} s")
                    code = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if code:
                    raise OSError(code, os.strerror(code))
                if family in (socket.AF_INET, socket.AF_INET6):
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                return sock
            except OSError as exc:
                sock.close()
                self._close_ring()
                error = exc
        raise error

    def _open_ring(self, sock: socket.socket, family: int, address: tuple) -> None:
        """With batches: bind ``sock`` to a port of its own and watch the
        segments that will come to it (:mod:`.arrivals`) before it
        connects, so that the ring sees the broker's SYN-ACK."""
        self._close_ring()
        if not (self.arrivals and self._batched) or family not in (socket.AF_INET, socket.AF_INET6):
            return
        try:
            sock.bind(("0.0.0.0" if family == socket.AF_INET else "::", 0))
            port = sock.getsockname()[1]
        except OSError as exc:  # (then connect binds, and the batches are looked at)
            logger.debug("no arrival ring: broker=%s error=%s", self.broker, exc)
            return
        self._ring = open_ring(family, address, port)

    def _close_ring(self) -> None:
        ring, self._ring = self._ring, None
        if ring is not None:
            ring.close()

    def _answer_s(self) -> float:
        """How long the broker may stay silent: 1.5 × keepalive."""
        return 1.5 * self.keepalive_s if self.keepalive_s else NO_KEEPALIVE_WAIT_S

    def _session(self, sock: socket.socket) -> str | None:
        """Handshake, then read until the connection ends: the reason, or
        None when stopped."""
        waker = self._waker
        assert waker is not None
        mono = time.monotonic
        keepalive = self.keepalive_s
        # on a beat, a PINGREQ due before the next batch's end goes with this
        # one's (a wake-up of its own every keepalive_s was one in ten)
        ping_at = keepalive - 1.5 * self.batch_s if self.beat_phase_s is not None and \
            self._batched and keepalive > 3 * self.batch_s else keepalive
        answer_s = self._answer_s()
        coalesce_s = self.coalesce_s
        sock_fd = sock.fileno()
        poller = select.poll()
        poller.register(sock, _POLLIN)
        poller.register(waker.fileno(), select.POLLIN)
        decoder = wire.Decoder()
        self._rx = 0
        self._lowat = 1  # (a new socket's SO_RCVLOWAT)
        self._marks.clear()
        self.stamped_by = "looks" if self._batched and self._ring is None else None
        try:
            self._send(sock, wire.connect(self.client_id, math.ceil(keepalive)))
            last_rx = last_tx = mono()
            coalesced = False  # just waited coalesce_s after a read: read again, no poll
            expected = math.inf  # when this thread meant to look again at the latest
            while True:
                t = mono()
                if t - expected > STALL_S:
                    # this thread was not running (the process stopped or
                    # starved): the broker's silence meanwhile is no evidence.
                    # It gets its answer time from now, after a PINGREQ.
                    logger.info("stalled: broker=%s ms=%.0f", self.broker, (t - expected) * 1e3)
                    last_rx, last_tx = t, -math.inf
                if self._state == _UP:
                    if keepalive:
                        if t - last_rx >= answer_s:
                            return f"keepalive timeout: nothing from the broker for {answer_s:g} s"
                        if t - last_tx >= ping_at:
                            self._send(sock, wire.PINGREQ_PACKET)
                            last_tx = t
                        timeout_ms: float | None = (
                            min(last_tx + keepalive, last_rx + answer_s) - t) * 1e3
                    else:
                        timeout_ms = None
                else:
                    if t - last_rx >= answer_s:
                        return (f"no {'CONNACK' if self._state == _CONNACK else 'SUBACK'}"
                                f" within {answer_s:g} s")
                    timeout_ms = (last_rx + answer_s - t) * 1e3
                if not coalesced:
                    expected = math.inf if timeout_ms is None else t + max(0.0, timeout_ms) / 1e3
                    self._low_water(sock, 1)  # (a batch's: any byte ends this wait)
                    ready = poller.poll(None if timeout_ms is None else max(0.0, timeout_ms))
                    if not ready:
                        continue
                    if len(ready) > 1 or ready[0][0] != sock_fd:
                        if self._woken():
                            return self._stopping(sock)
                        if not any(fd == sock_fd for fd, _ in ready):
                            continue  # a flush with nothing to read
                was_up = self._state == _UP
                if self._ring is not None:
                    self._take_arrivals(was_up)
                got = self._read(sock, decoder)
                coalesced = False
                if got:
                    last_rx = mono()
                    if self._state == _SUBACK and self._sub_id == 0:
                        self._send(sock, self._subscribe_packet())
                        last_tx = last_rx
                    # a whole read (got < 0: the budget was used up, read on at once) taken
                    # while up: let the next messages gather in the socket for coalesce_s,
                    # or for batch_s looking at them every coalesce_s
                    elif got > 0 and coalesce_s and was_up:
                        until = last_rx + self.batch_s if self.beat_phase_s is None \
                            else next_beat(self.batch_s, self.beat_phase_s)
                        if keepalive:
                            until = min(until, last_tx + keepalive)  # (a PINGREQ is due then)
                        if (self._wait_batch(sock, poller, until) if self._ring is not None
                                else self._gather(sock_fd, waker, until)):
                            return self._stopping(sock)
                        expected = self._expected
                        coalesced = True
        except _Closed as exc:
            return str(exc)
        except wire.ProtocolError as exc:
            return f"protocol error: {exc}"
        except OSError as exc:
            logger.debug("connection lost: broker=%s error=%s", self.broker, exc)
            return "connection lost"

    def _gather(self, fd: int, waker: Waker, until: float) -> bool:
        """Let messages gather in the socket after a read: ``coalesce_s``,
        or up to ``until`` (monotonic: a batch's end, the next PINGREQ)
        with a mark every ``coalesce_s``: the clock and the bytes received
        by then (FIONREAD), so that each message is stamped as if it had
        been read at the first look after it came (_read), while the
        messages are decoded and fed once a batch. A thread's wake-up costs
        little, its code run cold after a sleep a lot: at the robot's ~200
        messages/s, reading every 50 ms cost 0.57-0.60 % of a core.

        Ends early on a wake (stop() or a flush: read at once), a look that
        finds nothing new (nothing came: back to waiting on the socket), a
        stall (the session's loop says so) or many bytes waiting. Whether
        stopped. Leaves ``_expected`` (when this thread meant to look last)."""
        coalesce_s = self.coalesce_s
        mono = time.monotonic
        marks = self._marks
        while True:
            self._expected = mono() + coalesce_s
            if waker.sleep(coalesce_s):
                return self._stop_event.is_set()  # else a flush: read at once
            t = mono()
            if t - self._expected > STALL_S or t >= until - 0.002:
                return False  # (at the batch's end: what came since the last look is read now)
            pending = _pending(fd)
            if pending is None:  # cannot tell: read now, as without batches
                return False
            received = self._rx + pending
            if marks and received <= marks[-1][1] or not marks and not pending:
                return False  # nothing new since the last look: read what came
            marks.append((self.clock(), received))
            if pending >= READ_BUDGET // 2:
                return False

    def _wait_batch(self, sock: socket.socket, poller: select.poll, until: float) -> bool:
        """_gather where the kernel stamps each segment's arrival: no look,
        one sleep to ``until``, ended early by a wake (stop() or a flush)
        or by READ_SIZE bytes waiting (``SO_RCVLOWAT``: the ring holds some
        1,000 segments, a read every 64 KiB keeps it from filling). Whether
        stopped. Leaves ``_expected``."""
        self._expected = until
        timeout_ms = max(0.0, until - time.monotonic()) * 1e3
        self._low_water(sock, READ_SIZE)  # (if refused, a byte ends the wait, as without a batch)
        ready = poller.poll(timeout_ms)
        if any(fd != sock.fileno() for fd, _ in ready):
            return self._woken()
        return False

    def _low_water(self, sock: socket.socket, size: int) -> None:
        """``SO_RCVLOWAT``: the socket is readable once ``size`` bytes wait.
        Set where it changes only: batch after batch it stays at READ_SIZE,
        and the wait for a first byte puts it back to 1 (two system calls a
        batch otherwise)."""
        if size == self._lowat:
            return
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, size)
        except OSError as exc:
            logger.debug("SO_RCVLOWAT refused: broker=%s bytes=%d error=%s", self.broker, size, exc)
            return
        self._lowat = size

    def _take_arrivals(self, up: bool) -> None:
        """Before a read: the marks of the segments the ring saw since the
        last read. Once up, a ring that never saw the connection's SYN-ACK
        sees none of it (a NAT, a proxy between): closed, and the batches
        are looked at instead."""
        ring = self._ring
        assert ring is not None
        clock = self.clock
        offset = clock() - time.time()  # the kernel stamps on the wall clock
        ring.coverage.skip_to(self._rx)  # (what was read had come: no mark needed for it)
        marks = ring.take(offset)
        if not ring.synced:
            if up:
                logger.info("arrival stamps: broker=%s by looks (the connection's segments"
                            " are not seen)", self.broker)
                self._close_ring()
                self.stamped_by = "looks"
            return
        if marks:
            now = clock()
            last = self._marks[-1] if self._marks else (-math.inf, -1)
            for at, covered in marks:  # each within [the mark before, now]
                at = min(max(at, last[0]), now)
                if covered > last[1]:
                    last = (at, covered)
                    self._marks.append(last)
        if up and self.stamped_by is None:
            self.stamped_by = "arrivals"
            logger.info("arrival stamps: broker=%s by the kernel (packet ring)", self.broker)

    def _stopping(self, sock: socket.socket) -> None:
        """stop() was called: DISCONNECT if the broker took the CONNECT."""
        if self._state != _CONNACK:
            try:
                sock.send(wire.DISCONNECT_PACKET)
            except OSError:
                pass
        return None

    def _subscribe_packet(self) -> bytes:
        self._packet_id = self._packet_id % 0xFFFF + 1
        self._sub_id = self._packet_id
        return wire.subscribe(self._sub_id, self.subscriptions, qos=0)

    def _send(self, sock: socket.socket, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + self._answer_s()
        while view:
            try:
                view = view[sock.send(view):]
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not select.select([], [sock], [], remaining)[1]:
                    raise _Closed(f"send timed out after {self._answer_s():g} s") from None

    def _read(self, sock: socket.socket, decoder: wire.Decoder) -> int:
        """One wake-up: read what is there (at most READ_BUDGET), feed every
        message with one ``now`` (or, for what came by a mark, an arrival's
        or a look's, that mark's time), advance the horizon. Returns the bytes
        read (0: there were none), -1 when the budget ran out first (the
        horizon stays). Raises _Closed, ProtocolError or OSError when the
        connection ends."""
        self._gen += 1  # odd: reading
        try:
            # the stamp is taken before reading: all that reached the socket by then is fed
            now = self.clock() if self._state != _CONNACK else None
            debug = logger.isEnabledFor(logging.DEBUG)
            counts = self._counts
            routes = self._routes
            sink = self.sink
            # (a sink without them fails in _call, counted as the sink's error, as before)
            on_request = getattr(sink, "on_call_request", None)
            on_response = getattr(sink, "on_call_response", None)
            decode_publish = wire.decode_publish
            total = 0
            # a message is stamped by the first mark that covers its last byte
            # (the look, or the segment's arrival, that first had it whole:
            # _gather, _take_arrivals), the rest by now
            marks = self._marks
            mi, nm = 0, len(marks)
            try:
                while True:
                    try:
                        data = sock.recv(READ_SIZE)
                    except BlockingIOError:
                        break
                    if not data:
                        raise _Closed("connection lost")
                    self._rx += len(data)
                    read_all = len(data) < READ_SIZE  # a short read emptied the socket
                    for kind, flags, body in decoder.feed(data):
                        stamp = now
                        if mi < nm:
                            packet_end = decoder.end
                            while marks[mi][1] < packet_end:
                                mi += 1
                                if mi == nm:
                                    break
                            else:
                                stamp = marks[mi][0]
                        if kind == _PUBLISH:
                            topic, payload = decode_publish(flags, body)
                            if flags & 0x06:
                                self._skipped(f"PUBLISH QoS {flags >> 1 & 3} (never acknowledged)")
                            counts["messages"] += 1
                            if debug:
                                logger.debug("message: broker=%s topic=%s bytes=%d", self.broker,
                                             topic, len(payload))
                            route = routes.get(topic)
                            if route is None:
                                continue
                            if now is None:
                                now = self.clock()
                            if stamp is None:
                                stamp = now
                            event, request, response = route
                            if event:
                                counts["events"] += 1
                                try:
                                    sink.on_event(stamp, topic, payload)
                                except Exception:
                                    self._sink_failed("on_event")
                            if request is not None:
                                self._call("requests", on_request, "on_call_request", stamp,
                                           request, topic, payload)
                            if response is not None:
                                self._call("responses", on_response, "on_call_response", stamp,
                                           response, topic, payload)
                        elif kind == _OVERSIZED:
                            if now is None:
                                now = self.clock()
                            self._oversized(stamp if stamp is not None else now, decoder, body)
                        elif kind != _PINGRESP:
                            now = self._control(kind, body, now)
                    total += len(data)
                    if read_all:
                        break
                    if total >= READ_BUDGET:
                        return -1
            finally:  # what covers only bytes read is spent
                rx = self._rx
                while mi < nm and marks[mi][1] <= rx:
                    mi += 1
                del marks[:mi]
            if now is not None:
                self._horizon = now
            return total
        finally:
            self._gen += 1  # even: idle

    def _control(self, kind: int, body: bytes, now: float | None) -> float | None:
        """A packet other than PUBLISH and PINGRESP; returns ``now`` (taken
        if the channel came up)."""
        if kind == wire.CONNACK:
            _present, code = wire.decode_connack(body)
            if self._state != _CONNACK:
                self._skipped("CONNACK out of turn")
            elif code:
                raise _Closed(f"connect refused: {wire.connack_reason(code)}")
            elif self.subscriptions:
                self._state = _SUBACK  # the SUBSCRIBE goes out once this read is done
            else:
                now = self._came_up(now)
        elif kind == wire.SUBACK:
            packet_id, codes = wire.decode_suback(body)
            if self._state != _SUBACK or packet_id != self._sub_id:
                self._skipped("SUBACK out of turn")
                return now
            if len(codes) != len(self.subscriptions):
                raise wire.ProtocolError(f"bad SUBACK: {len(codes)} return codes for"
                                         f" {len(self.subscriptions)} topics")
            for topic, code in zip(self.subscriptions, codes):
                if code == wire.SUBACK_FAILURE:
                    logger.warning("subscribe refused: broker=%s topic=%s reason=failure (0x80)",
                                   self.broker, topic)
            now = self._came_up(now)
        elif kind in (wire.PUBACK, wire.PUBREC, wire.PUBREL, wire.PUBCOMP, wire.UNSUBACK):
            self._skipped(wire.PACKET_NAMES[kind])
        elif kind == wire.DISCONNECT:
            raise _Closed("disconnected by broker")
        else:
            name = wire.PACKET_NAMES.get(kind, f"reserved type {kind}")
            raise wire.ProtocolError(f"unexpected packet from the broker: {name}")
        return now

    def _oversized(self, now: float, decoder: wire.Decoder, head: bytes) -> None:
        """A PUBLISH over the decoder's bound, skipped (its rest is read
        and dropped): counted, logged once, and on a watched topic told to
        the sink as malformed (it is not the event)."""
        self._counts["messages"] += 1
        self._counts["oversized"] += 1
        topic = wire.oversized_topic(head)
        reason = f"oversized: {decoder.oversized} bytes (at most {decoder.max_packet})"
        if not self._warned_oversized:
            self._warned_oversized = True
            logger.warning("oversized message skipped: broker=%s topic=%s bytes=%d max=%d"
                           " (counted; further ones at DEBUG)", self.broker, topic,
                           decoder.oversized, decoder.max_packet)
        else:
            logger.debug("oversized message skipped: broker=%s topic=%s bytes=%d", self.broker,
                         topic, decoder.oversized)
        if topic is not None and topic in self._routes:
            self._counts["malformed"] += 1
            self._feed("on_malformed", now, topic, reason)

    def _came_up(self, now: float | None) -> float:
        if now is None:
            now = self.clock()
        self._state = _UP
        self._horizon = now
        if self._ring is not None:  # how this connection's batches are stamped, known now
            self._take_arrivals(True)
        self._up_now(now)
        return now

    def _skipped(self, what: str) -> None:
        self._unexpected += 1
        if not self._warned_unexpected:
            self._warned_unexpected = True
            logger.warning("unexpected packets: broker=%s first=%s (counted; further ones at"
                           " DEBUG)", self.broker, what)
        else:
            logger.debug("unexpected packet: broker=%s packet=%s", self.broker, what)

    def _socket_empty(self) -> bool:
        """Whether nothing waits to be read on the connection (from any
        thread; False when unsure). FIONREAD, not readability: while a
        batch gathers the socket is readable only past SO_RCVLOWAT."""
        sock = self._sock
        if sock is None:
            return False
        try:
            fd = sock.fileno()
        except (OSError, ValueError):
            return False
        if fd < 0:
            return False
        pending = _pending(fd)
        if pending is not None:
            return pending == 0
        try:
            return not select.select([sock], [], [], 0)[0]
        except (OSError, ValueError):  # closed meanwhile
            return False

    def _close(self) -> None:
        self._close_ring()
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    # -- feeding the sink -----------------------------------------------------
    def _call(self, counter: str, feed: Callable[[float, str, Any], None] | None, callback: str,
              now: float, call: str, topic: str, payload: bytes) -> None:
        """A call message: its correlation id to ``feed`` (the sink's
        ``callback``, bound once per read), or the message as malformed."""
        try:
            corr_id = correlation_id(payload)
        except ValueError as exc:
            self._counts["malformed"] += 1
            logger.debug("malformed: broker=%s topic=%s reason=%s", self.broker, topic, exc)
            self._feed("on_malformed", now, topic, str(exc))
            return
        self._counts[counter] += 1
        try:
            feed(now, call, corr_id)  # type: ignore[misc]
        except Exception:
            self._sink_failed(callback)

    def _up_now(self, now: float) -> None:
        if self._up is True or self._stopped:
            return
        self._up = True
        self._counts["ups"] += 1
        logger.info("channel up: broker=%s topics=%d", self.broker, len(self.subscriptions))
        self._feed("on_channel", now, True, "subscribed")
        if self._own_loss is not None:
            reason, self._own_loss = self._own_loss, None
            self._counts["gaps"] += 1
            self._feed("on_gap", now, reason)

    def _down(self, reason: str) -> None:
        if self._up is False or self._stopped:
            return
        verb = "lost" if self._up else "down"
        self._up = False
        self._counts["losses"] += 1
        logger.warning("channel %s: broker=%s reason=%s", verb, self.broker, reason)
        self._feed("on_channel", self.clock(), False, reason)

    def _feed(self, callback: str, *args: Any) -> None:
        try:
            getattr(self.sink, callback)(*args)
        except Exception:
            self._sink_failed(callback)

    def _sink_failed(self, callback: str) -> None:
        """Count and log the sink's exception being handled."""
        self._counts["sink_errors"] += 1
        errors = self._counts["sink_errors"]
        now = self.clock()
        if self._last_sink_log is None or now - self._last_sink_log >= self.sink_error_log_s:
            logger.error("sink failed: broker=%s callback=%s errors=%d quiet=%d",
                         self.broker, callback, errors, self._quiet_sink_errors, exc_info=True)
            self._last_sink_log = now
            self._quiet_sink_errors = 0
        else:
            self._quiet_sink_errors += 1
            logger.debug("sink failed: broker=%s callback=%s errors=%d",
                         self.broker, callback, errors, exc_info=True)


def _pending(fd: int) -> int | None:
    """The bytes waiting to be read on the socket ``fd`` (FIONREAD), None
    where that cannot be told."""
    try:
        return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
    except (OSError, NameError, struct.error) as exc:  # the tap reads at this look instead
        logger.debug("FIONREAD failed: fd=%d error=%s", fd, exc)
        return None


def _unique(topics: Iterable[str], kind: str) -> tuple[str, ...]:
    """The topics in order, once each; wildcards and empty topics refused
    (the tap watches exactly what the model names)."""
    if isinstance(topics, str):
        raise AdapterError(f"bad {kind} topics: expected a list of topics, got {topics!r}")
    seen: dict[str, None] = {}
    for topic in topics:
        if not isinstance(topic, str) or not topic or "\0" in topic:
            raise AdapterError(f"bad {kind} topic: expected a non-empty topic, got {topic!r}")
        if "+" in topic or "#" in topic:
            raise AdapterError(f"bad {kind} topic: expected no wildcard, got {topic!r}")
        seen[topic] = None
    return tuple(seen)
