"""The MQTT tap: paho-mqtt (3.1.1) watching the topics a model names.

:class:`MqttTap` subscribes (QoS 0) to the event topics and to both topics
of each call (``<topic>/request``, ``<topic>/response``), and never
publishes. paho's network loop runs in its own thread (``loop_start``);
every callback there is guarded, so nothing raises into paho. When the
broker goes away paho reconnects with exponential backoff
(``reconnect_min_s`` doubling up to ``reconnect_max_s``); the tap
subscribes again on every connect and tells the sink once per transition:
``on_channel(now, True, "subscribed")`` when the subscription is
acknowledged, ``on_channel(now, False, reason)`` when the connection is lost
or, before it was ever up, when the first attempt fails.

Log lines (``candiag.sources.mqtt``): ``channel up: broker=HOST:PORT``,
``channel lost: broker=... reason=...``, ``channel down: broker=...
reason=...`` (never up yet), ``subscribe refused: broker=... topic=...``,
``sink failed: callback=... errors=N`` (with traceback, at most one ERROR
line per ``sink_error_log_s``; the others at DEBUG). Nothing per message
above DEBUG; paho's own log goes to ``candiag.sources.mqtt.paho`` at DEBUG.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from typing import Any, Callable, Iterable

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode

from ..errors import AdapterError
from .channel import ChannelSink, call_pair, correlation_id

logger = logging.getLogger(__name__)

#: The counters of :meth:`MqttTap.stats`.
STAT_KEYS = ("messages", "events", "requests", "responses", "malformed",
             "sink_errors", "ups", "losses", "connect_failures")


class MqttTap:
    """Watch ``event_topics`` and the calls ``call_topics`` on the broker at
    ``host:port`` and feed ``sink``. ``clock`` stamps every sink call
    (monotonic seconds). ``client_id`` defaults to
    ``candiag-tap-<pid>-<random>``; the session is clean, so nothing is
    queued for the tap while it is away. ``keepalive_s`` bounds how long a
    silent (hung) broker goes unnoticed (about 1.5 times it)."""

    def __init__(self, host: str, port: int, event_topics: Iterable[str],
                 call_topics: Iterable[str], sink: ChannelSink,
                 clock: Callable[[], float] = time.monotonic, client_id: str | None = None,
                 reconnect_min_s: float = 0.1, reconnect_max_s: float = 2.0, *,
                 keepalive_s: int = 10, sink_error_log_s: float = 10.0) -> None:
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
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.keepalive_s = keepalive_s
        self.sink_error_log_s = sink_error_log_s

        self._requests: dict[str, str] = {}
        self._responses: dict[str, str] = {}
        for call in self.call_topics:
            request, response = call_pair(call)
            self._requests[request] = call
            self._responses[response] = call
        self._events = frozenset(self.event_topics)
        self.subscriptions: tuple[str, ...] = tuple(dict.fromkeys(
            [*self.event_topics, *self._requests, *self._responses]))

        self._lock = threading.Lock()
        self._counts = dict.fromkeys(STAT_KEYS, 0)
        self._up: bool | None = None  # None: never connected yet
        self._sub_mid: int | None = None
        self._last_sink_log: float | None = None
        self._quiet_sink_errors = 0
        self._started = False
        self._stopped = False
        self._client = self._make_client()

    # -- lifecycle ------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            raise AdapterError(f"tap already started: broker={self.broker}")
        self._started = True
        try:
            self._client.connect_async(self.host, self.port, keepalive=self.keepalive_s)
        except (OSError, ValueError) as exc:
            raise AdapterError(f"cannot connect: broker={self.broker}: {exc}") from exc
        if self._client.loop_start() != MQTTErrorCode.MQTT_ERR_SUCCESS:
            raise AdapterError(f"cannot start the network loop: broker={self.broker}")

    def stop(self) -> None:
        """Disconnect and join paho's thread (it notices within about a
        second even while waiting to reconnect)."""
        if not self._started or self._stopped:
            self._stopped = True
            return
        self._stopped = True
        self._client.disconnect()
        self._client.loop_stop()

    def __enter__(self) -> MqttTap:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def connected(self) -> bool:
        """Whether the tap is connected and subscribed now."""
        return self._up is True

    def stats(self) -> dict[str, int]:
        """``messages`` received in all; of them ``events``, ``requests``,
        ``responses`` and ``malformed`` (call payloads skipped); ``sink_errors``
        (exceptions the sink raised); ``ups`` and ``losses`` (transitions
        reported to the sink); ``connect_failures`` (attempts that failed,
        the first one and every retry)."""
        with self._lock:
            return dict(self._counts)

    # -- paho -----------------------------------------------------------------
    def _make_client(self) -> paho.Client:
        client = paho.Client(CallbackAPIVersion.VERSION2, client_id=self.client_id,
                             protocol=paho.MQTTv311, clean_session=True)
        paho_log = _DebugOnly(logging.getLogger(__name__ + ".paho"))
        client.enable_logger(paho_log)  # type: ignore[arg-type]
        # paho annotates the delays as int but computes with floats
        client.reconnect_delay_set(self.reconnect_min_s, self.reconnect_max_s)  # type: ignore
        client.on_connect = self._on_connect
        client.on_connect_fail = self._on_connect_fail
        client.on_disconnect = self._on_disconnect
        client.on_subscribe = self._on_subscribe
        client.on_message = self._on_message
        return client

    def _on_connect(self, client: paho.Client, _userdata: Any, _flags: Any,
                    reason_code: Any, _properties: Any) -> None:
        try:
            if reason_code.is_failure:
                self._down(f"connect refused: {reason_code}")
                return
            if not self.subscriptions:
                self._up_now()
                return
            result, mid = client.subscribe([(topic, 0) for topic in self.subscriptions])
            if result != MQTTErrorCode.MQTT_ERR_SUCCESS:
                self._down(f"subscribe failed: {paho.error_string(result)}")
                return
            self._sub_mid = mid
        except Exception:  # never into paho's thread
            logger.exception("tap failed: broker=%s callback=on_connect", self.broker)

    def _on_subscribe(self, _client: paho.Client, _userdata: Any, mid: int,
                      reason_codes: list[Any], _properties: Any) -> None:
        try:
            if mid != self._sub_mid:
                return
            for topic, code in zip(self.subscriptions, reason_codes):
                if code.is_failure:
                    logger.warning("subscribe refused: broker=%s topic=%s reason=%s",
                                   self.broker, topic, code)
            self._up_now()
        except Exception:
            logger.exception("tap failed: broker=%s callback=on_subscribe", self.broker)

    def _on_connect_fail(self, _client: paho.Client, _userdata: Any) -> None:
        try:
            self._count("connect_failures")
            self._down("connect failed")
        except Exception:
            logger.exception("tap failed: broker=%s callback=on_connect_fail", self.broker)

    def _on_disconnect(self, _client: paho.Client, _userdata: Any, flags: Any,
                       reason_code: Any, _properties: Any) -> None:
        try:
            self._sub_mid = None
            if self._stopped:
                return
            if flags.is_disconnect_packet_from_server:
                reason = f"disconnected by broker: {reason_code}"
            elif str(reason_code) == "Unspecified error":
                reason = "connection lost"
            else:
                reason = str(reason_code)
            self._down(reason)
        except Exception:
            logger.exception("tap failed: broker=%s callback=on_disconnect", self.broker)

    def _on_message(self, _client: paho.Client, _userdata: Any, message: paho.MQTTMessage) -> None:
        try:
            now = self.clock()
            topic = message.topic
            payload = message.payload
            logger.debug("message: broker=%s topic=%s bytes=%d", self.broker, topic, len(payload))
            self._count("messages")
            if topic in self._events:
                self._count("events")
                self._feed("on_event", now, topic, payload)
            call = self._requests.get(topic)
            if call is not None:
                self._call("requests", "on_call_request", now, call, topic, payload)
            call = self._responses.get(topic)
            if call is not None:
                self._call("responses", "on_call_response", now, call, topic, payload)
        except Exception:
            logger.exception("tap failed: broker=%s callback=on_message", self.broker)

    # -- feeding the sink -----------------------------------------------------
    def _call(self, counter: str, callback: str, now: float, call: str, topic: str,
              payload: bytes) -> None:
        try:
            corr_id = correlation_id(payload)
        except ValueError as exc:
            self._count("malformed")
            logger.debug("malformed: broker=%s topic=%s reason=%s", self.broker, topic, exc)
            self._feed("on_malformed", now, topic, str(exc))
            return
        self._count(counter)
        self._feed(callback, now, call, corr_id)

    def _up_now(self) -> None:
        if self._up is True or self._stopped:
            return
        self._up = True
        self._count("ups")
        logger.info("channel up: broker=%s topics=%d", self.broker, len(self.subscriptions))
        self._feed("on_channel", self.clock(), True, "subscribed")

    def _down(self, reason: str) -> None:
        if self._up is False or self._stopped:
            return
        verb = "lost" if self._up else "down"
        self._up = False
        self._count("losses")
        logger.warning("channel %s: broker=%s reason=%s", verb, self.broker, reason)
        self._feed("on_channel", self.clock(), False, reason)

    def _feed(self, callback: str, *args: Any) -> None:
        try:
            getattr(self.sink, callback)(*args)
        except Exception:
            with self._lock:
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

    def _count(self, key: str) -> None:
        with self._lock:
            self._counts[key] += 1


class _DebugOnly:
    """paho's log at DEBUG whatever its level: paho logs ERROR on every
    failed reconnect, and the tap says what matters itself."""

    def __init__(self, target: logging.Logger) -> None:
        self.target = target

    def log(self, _level: int, msg: str, *args: Any) -> None:
        self.target.debug(msg, *args)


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
