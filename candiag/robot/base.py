"""A small service framework for the emulated robot: MQTT, workers, faults.

A :class:`RobotService` is one process of the robot's control software. It
talks MQTT 3.1.1 (paho) to the broker at ``CANDIAG_MQTT_HOST`` /
``CANDIAG_MQTT_PORT`` (default ``127.0.0.1:1883``); paho's network thread
connects in the background and reconnects by itself (0.05 s doubling to 0.5 s),
subscribing again on every connect. The call convention is candiag's
(:mod:`candiag.sources.channel`): an event is a publish on its topic; a call
is a JSON object ``{"id": ID, ...}`` on ``<topic>/request`` answered on
``<topic>/response`` with the same id. An unanswered call times out
(:data:`CALL_TIMEOUT_S`); a server that cannot answer stays silent.

Threads: the main thread (it only waits for SIGINT/SIGTERM, blocked in
``sigwait``), paho's network thread (it runs every handler of an incoming
event or request, holding :attr:`RobotService.lock`), and one thread per
*worker* (``worker(name, period, step)``: a fixed-rate loop; period 0: a loop that paces
itself, e.g. a CAN reader). Nothing else starts threads, so a service runs
exactly ``2 + len(workers)`` threads.

Locks: :attr:`RobotService.lock` guards the service's state; the io lock
guards publishing. The code takes them in that order (state, then io);
never make a call while holding :attr:`RobotService.lock`.

Fault triggers (pulled, not pushed): publish JSON ``{"fault": NAME, ...}``
(not retained; retained triggers are ignored) on ``candiag/inject/<Name>``,
``<Name>`` being the model's service id (``Motion``, ``CAN``, ...). The
service answers on ``candiag/inject/<Name>/ack`` with ``{"fault": NAME,
"ok": true|false, "error": ..., "pid": PID}``. Faults:

``crash``         SIGKILL itself (``{"code": N}``: ``os._exit(N)`` instead).
``deadlock``      a real deadlock: worker 0 takes the state lock then the io
                  lock, worker 1 the io lock then the state lock (a barrier
                  forces the unlucky interleaving); every other worker and
                  paho's thread then block on the state lock at their next
                  step or message. CPU time stops advancing; the thread
                  count stays.
``hang_thread``   one worker blocks forever (``{"thread": NAME}``, default
                  worker 0); the others go on.
``lose_threads``  the last ``n`` workers (``{"n": N}``, default 1) exit.
``silent``        stop one output: ``{"output": TOPIC_OR_NAME}`` (an event
                  topic, a call topic, or a connection name of the model:
                  ``MotionDelta``, ``CAN_2``, ``SYNC``, ...).
``slow``          ``{"factor": K}``: every period times K, and every answer
                  delayed by (K-1) x :data:`SLOW_ANSWER_S`.
``clear``         undo ``silent`` and ``slow``.

Stopping: SIGINT or SIGTERM stops the workers, disconnects and exits 0
within about 100 ms. A service whose workers are stuck (deadlock,
hang_thread) cannot be stopped cleanly: after SIGINT it logs ``stop
stuck:`` and goes on waiting; SIGTERM then ends it with exit status 1.

Log lines start with a verb: ``started:``, ``connected:``, ``disconnected:``,
``fault injected:``, ``fault refused:``, ``stopping:``, ``stopped:``, ``stop
stuck:``, ``worker failed:``, ``worker exited:``.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Mapping

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode

from ..errors import CandiagError

logger = logging.getLogger(__name__)

ENV_MQTT_HOST = "CANDIAG_MQTT_HOST"
ENV_MQTT_PORT = "CANDIAG_MQTT_PORT"
DEFAULT_MQTT_HOST = "127.0.0.1"
DEFAULT_MQTT_PORT = 1883

INJECT_PREFIX = "candiag/inject/"
REQUEST_SUFFIX = "/request"
RESPONSE_SUFFIX = "/response"

#: How long a call waits for its answer.
CALL_TIMEOUT_S = 0.1
#: How long a stop waits for the workers before it calls them stuck.
STOP_TIMEOUT_S = 0.3
#: The per-factor delay of an answer under the ``slow`` fault.
SLOW_ANSWER_S = 0.01
#: Seconds between two ``worker failed:`` lines of one worker.
ERROR_LOG_S = 5.0
KEEPALIVE_S = 10

FAULTS = ("crash", "deadlock", "hang_thread", "lose_threads", "silent", "slow", "clear")

Json = dict[str, Any]
Handler = Callable[[Json], None]
Server = Callable[[Json], "Json | None"]


def _no_delay(_client: paho.Client, _userdata: Any, sock: Any) -> None:
    """Small messages go out at once: Nagle's algorithm with the peer's
    delayed ACKs holds a publish for about 40 ms otherwise."""
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except (OSError, AttributeError):
        pass  # not a TCP socket (a unix socket, a websocket wrapper)


class ServiceError(CandiagError):
    """A service cannot start (a bad setting, a bus that does not open)."""


def broker_from_env(env: Mapping[str, str] = os.environ) -> tuple[str, int]:
    """The broker's host and port from ``CANDIAG_MQTT_HOST``/``_PORT``."""
    host = env.get(ENV_MQTT_HOST) or DEFAULT_MQTT_HOST
    raw = env.get(ENV_MQTT_PORT) or str(DEFAULT_MQTT_PORT)
    try:
        port = int(raw)
    except ValueError:
        raise ServiceError(f"bad {ENV_MQTT_PORT}: expected a port number, got {raw!r}") from None
    return host, port


@dataclass
class Worker:
    """One working thread: ``step`` every ``period_s`` (0: back to back)."""

    name: str
    step: Callable[[], None]
    period_s: float
    index: int
    thread: threading.Thread | None = None


class _Pending:
    __slots__ = ("event", "answer")

    def __init__(self) -> None:
        self.event = threading.Event()
        self.answer: Json | None = None


class Faults:
    """The fault switches of one service (read by its threads)."""

    def __init__(self) -> None:
        self.silent: set[str] = set()
        self.slow = 1.0
        self.hang: str | None = None
        self.lose = 0
        self.deadlock = False


class RobotService:
    """Base of the robot's services. A subclass sets :attr:`name` (its
    model id) and :attr:`outputs` (connection name -> topic or frame key,
    for ``silent``), and registers in :meth:`setup` its workers
    (:meth:`worker`), event handlers (:meth:`handle`), call servers
    (:meth:`serve`) and the calls it makes (:meth:`uses`)."""

    name: ClassVar[str] = "Service"
    outputs: ClassVar[Mapping[str, str]] = {}

    def __init__(self, host: str = DEFAULT_MQTT_HOST, port: int = DEFAULT_MQTT_PORT, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.host, self.port = host, int(port)
        self.clock = clock
        self.lock = threading.Lock()       # the service's state
        self._io_lock = threading.Lock()   # publishing
        self.faults = Faults()
        self._workers: list[Worker] = []
        self._handlers: dict[str, Handler] = {}
        self._servers: dict[str, Server] = {}
        self._pending: dict[str, _Pending] = {}
        self._pending_lock = threading.Lock()
        self._calls: set[str] = set()      # response topics of the calls we make
        self._ids = itertools.count(1)
        self._stopping = threading.Event()
        self._barrier = threading.Barrier(2)
        self._connected = False
        self.inject_topic = INJECT_PREFIX + self.name
        self.client = self._make_client()

    # -- for subclasses -----------------------------------------------------
    def setup(self) -> None:
        """Register workers, handlers and servers (called once, before any
        thread starts). Raise :class:`ServiceError` if the service cannot run."""

    def close(self) -> None:
        """Release what :meth:`setup` opened (called after a clean stop)."""

    def worker(self, name: str, period_s: float, step: Callable[[], None]) -> None:
        """Run ``step`` in a thread of its own every ``period_s`` (fixed
        rate, no catching up when late; 0: back to back, ``step`` paces
        itself). Workers are numbered in the order they are added."""
        self._workers.append(Worker(name, step, period_s, len(self._workers)))

    def handle(self, topic: str, handler: Handler) -> None:
        """Handle every event on ``topic`` (in paho's thread, holding
        :attr:`lock`)."""
        self._handlers[topic] = handler

    def serve(self, topic: str, server: Server) -> None:
        """Answer the call ``topic`` (in paho's thread, holding :attr:`lock`);
        ``server`` returns the answer's fields, or None to leave the call
        unanswered."""
        self._servers[topic] = server

    def silenced(self, output: str) -> bool:
        return output in self.faults.silent

    def publish(self, topic: str, doc: Json) -> bool:
        """Publish an event (QoS 0); False when silenced or not connected."""
        if topic in self.faults.silent:
            return False
        return self._mqtt_send(topic, doc)

    def call(self, topic: str, doc: Json | None = None,
             timeout_s: float = CALL_TIMEOUT_S) -> Json | None:
        """Call ``topic`` and wait for the answer (its fields), or None after
        ``timeout_s``. Never call this holding :attr:`lock`."""
        corr = f"{self.name}-{os.getpid()}-{next(self._ids)}"
        pending = _Pending()
        with self._pending_lock:
            self._pending[corr] = pending
        try:
            if not self._mqtt_send(topic + REQUEST_SUFFIX, {**(doc or {}), "id": corr}):
                return None
            pending.event.wait(timeout_s)
            return pending.answer
        finally:
            with self._pending_lock:
                self._pending.pop(corr, None)

    def uses(self, topic: str) -> None:
        """Declare a call this service makes (subscribes to its responses)."""
        self._calls.add(topic + RESPONSE_SUFFIX)

    def wait(self, seconds: float) -> bool:
        """Sleep unless stopping; True if the service is stopping."""
        return self._stopping.wait(seconds)

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    # -- MQTT -----------------------------------------------------------------
    def _make_client(self) -> paho.Client:
        client = paho.Client(CallbackAPIVersion.VERSION2,
                             client_id=f"robot-{self.name}-{os.getpid()}",
                             protocol=paho.MQTTv311, clean_session=True)
        # back within half a second of the broker: a repair of the broker must
        # not look like a fault of the services that are still backing off
        client.reconnect_delay_set(0.05, 0.5)  # type: ignore[arg-type]  (floats work)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.on_socket_open = _no_delay
        return client

    def _topics(self) -> list[str]:
        topics = [self.inject_topic, *self._handlers, *sorted(self._calls)]
        topics += [t + REQUEST_SUFFIX for t in self._servers]
        return list(dict.fromkeys(topics))

    def _on_connect(self, client: paho.Client, _u: Any, _f: Any, reason: Any, _p: Any) -> None:
        if reason.is_failure:
            logger.warning("disconnected: service=%s broker=%s:%d reason=%s", self.name,
                           self.host, self.port, reason)
            return
        client.subscribe([(topic, 0) for topic in self._topics()])
        self._connected = True
        logger.info("connected: service=%s broker=%s:%d", self.name, self.host, self.port)

    def _on_disconnect(self, _c: paho.Client, _u: Any, _f: Any, reason: Any, _p: Any) -> None:
        if self._connected and not self.stopping:
            logger.warning("disconnected: service=%s broker=%s:%d reason=%s", self.name,
                           self.host, self.port, reason)
        self._connected = False

    def _mqtt_send(self, topic: str, doc: Json) -> bool:
        payload = json.dumps(doc, separators=(",", ":"))
        with self._io_lock:
            info = self.client.publish(topic, payload, qos=0)
        return info.rc == MQTTErrorCode.MQTT_ERR_SUCCESS

    def _on_message(self, _c: paho.Client, _u: Any, message: paho.MQTTMessage) -> None:
        try:
            topic = message.topic
            if topic == self.inject_topic:
                if not message.retain:
                    self._inject(message.payload)
                return
            doc = json.loads(message.payload)
            if not isinstance(doc, dict):
                return
            if topic.endswith(RESPONSE_SUFFIX):
                with self._pending_lock:
                    pending = self._pending.get(str(doc.get("id")))
                if pending is not None:
                    pending.answer = doc
                    pending.event.set()
                return
            handler = self._handlers.get(topic)
            if handler is not None:
                with self.lock:
                    handler(doc)
                return
            if topic.endswith(REQUEST_SUFFIX):
                self._serve(topic[: -len(REQUEST_SUFFIX)], doc)
        except Exception:  # never into paho's thread
            logger.exception("handler failed: service=%s topic=%s", self.name, message.topic)

    def _serve(self, call: str, doc: Json) -> None:
        server = self._servers.get(call)
        corr = doc.get("id")
        if server is None or corr is None:
            return
        if self.faults.slow > 1.0:
            time.sleep((self.faults.slow - 1.0) * SLOW_ANSWER_S)
        with self.lock:
            answer = server(doc)
            if answer is None or call in self.faults.silent:
                return
            self._mqtt_send(call + RESPONSE_SUFFIX, {**answer, "id": corr})

    # -- faults ---------------------------------------------------------------
    def _inject(self, payload: bytes) -> None:
        try:
            doc = json.loads(payload)
            fault = doc.get("fault") if isinstance(doc, dict) else None
            if fault not in FAULTS:
                raise ValueError(f"unknown fault {fault!r} (known: {', '.join(FAULTS)})")
            if fault == "deadlock":
                # ack first: once the workers lock each other, the io lock a
                # publish needs may be held for ever
                if len(self._workers) < 2:
                    raise ValueError("a deadlock needs two workers")
                logger.warning("fault injected: service=%s fault=deadlock", self.name)
                self._mqtt_send(self.inject_topic + "/ack",
                                {"fault": fault, "ok": True, "pid": os.getpid()})
                self.faults.deadlock = True
                return
            self._apply(fault, doc)
        except (ValueError, TypeError, AttributeError) as exc:
            logger.warning("fault refused: service=%s error=%s", self.name, exc)
            self._mqtt_send(self.inject_topic + "/ack",
                       {"fault": None, "ok": False, "error": str(exc), "pid": os.getpid()})
            return
        logger.warning("fault injected: service=%s fault=%s args=%s", self.name, fault,
                       json.dumps({k: v for k, v in doc.items() if k != "fault"}))
        self._mqtt_send(self.inject_topic + "/ack", {"fault": fault, "ok": True, "pid": os.getpid()})

    def _apply(self, fault: str, doc: Json) -> None:
        f = self.faults
        if fault == "crash":
            logging.shutdown()
            if "code" in doc:
                os._exit(int(doc["code"]))
            os.kill(os.getpid(), signal.SIGKILL)
        elif fault == "hang_thread":
            name = doc.get("thread", self._workers[0].name if self._workers else None)
            if name not in {w.name for w in self._workers}:
                raise ValueError(f"no worker {name!r} (workers: "
                                 f"{', '.join(w.name for w in self._workers)})")
            f.hang = name
        elif fault == "lose_threads":
            n = int(doc.get("n", 1))
            if not 1 <= n <= len(self._workers):
                raise ValueError(f"n must be 1..{len(self._workers)}, got {n}")
            f.lose = n
        elif fault == "silent":
            output = str(doc.get("output", ""))
            key = self.outputs.get(output, output)
            if key not in set(self.outputs.values()):
                raise ValueError(f"no output {output!r} (outputs: {', '.join(self.outputs)})")
            f.silent.add(key)
        elif fault == "slow":
            factor = float(doc.get("factor", 2.0))
            if not 1.0 <= factor <= 100.0:
                raise ValueError(f"factor must be 1..100, got {factor}")
            f.slow = factor
        elif fault == "clear":
            f.silent.clear()
            f.slow = 1.0

    def _checkpoint(self, worker: Worker) -> bool:
        """Where a worker meets its faults, between two steps. False: exit."""
        f = self.faults
        if f.lose and worker.index >= len(self._workers) - f.lose:
            logger.warning("worker exited: service=%s worker=%s", self.name, worker.name)
            return False
        if f.hang == worker.name:
            stuck = threading.Lock()
            stuck.acquire()
            stuck.acquire()  # forever
        if f.deadlock:
            first, second = ((self.lock, self._io_lock) if worker.index == 0 else
                             (self._io_lock, self.lock) if worker.index == 1 else
                             (self.lock, None))
            with first:
                if second is not None:
                    self._barrier.wait()
                    with second:
                        pass
        with self.lock:  # every step touches the state
            return True

    def _work(self, worker: Worker) -> None:
        last_log = -ERROR_LOG_S
        next_at = self.clock()
        while not self.stopping:
            if not self._checkpoint(worker):
                return
            try:
                worker.step()
            except Exception:
                now = self.clock()
                if now - last_log >= ERROR_LOG_S:
                    logger.exception("worker failed: service=%s worker=%s", self.name,
                                     worker.name)
                    last_log = now
            if worker.period_s > 0:
                next_at += worker.period_s * self.faults.slow
                now = self.clock()
                if next_at < now:
                    next_at = now  # late: no burst to catch up
                self._stopping.wait(next_at - now)

    # -- life -----------------------------------------------------------------
    def start(self) -> None:
        """Set up, connect in the background and start the workers."""
        self.setup()
        self.client.connect_async(self.host, self.port, keepalive=KEEPALIVE_S)
        self.client.loop_start()
        for worker in self._workers:
            worker.thread = threading.Thread(target=self._work, args=(worker,),
                                             name=f"{self.name}-{worker.name}", daemon=True)
            worker.thread.start()
        logger.info("started: service=%s pid=%d workers=%s", self.name, os.getpid(),
                    ",".join(w.name for w in self._workers))

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> bool:
        """Stop the workers and disconnect; False if a worker is stuck (then
        nothing else is released)."""
        logger.info("stopping: service=%s", self.name)
        self._stopping.set()
        with self._pending_lock:
            for pending in self._pending.values():
                pending.event.set()
        deadline = self.clock() + timeout_s
        for worker in self._workers:
            if worker.thread is not None:
                worker.thread.join(max(0.0, deadline - self.clock()))
        stuck = [w.name for w in self._workers if w.thread is not None and w.thread.is_alive()]
        if stuck:
            logger.error("stop stuck: service=%s workers=%s", self.name, ",".join(stuck))
            return False
        if self._connected:
            self.client.disconnect()
            self.client.loop_stop()
        # else paho's (daemon) thread may sleep up to 1 s between reconnects: leave it
        self.close()
        logger.info("stopped: service=%s", self.name)
        return True

    def run(self) -> int:
        """Start, wait for SIGINT or SIGTERM, stop; the exit status."""
        signals = {signal.SIGINT, signal.SIGTERM}
        signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # every thread inherits it
        self.start()
        while True:
            sig = signal.sigwait(signals)
            if self._stopping.is_set():
                clean = False  # an earlier stop got stuck
            else:
                clean = self.stop()
            if clean:
                return 0
            if sig == signal.SIGTERM:
                logger.error("stopped: service=%s clean=no signal=SIGTERM", self.name)
                logging.shutdown()
                os._exit(1)
