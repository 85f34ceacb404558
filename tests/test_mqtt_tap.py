"""The MQTT tap against a real broker (mosquitto; amqtt as the fallback):
events, calls matched by id, malformed calls, only the named topics, the
broker taken away and brought back, no thread left behind. No mocks; every
wait is a bounded poll."""

from __future__ import annotations

import getpass
import json
import logging
import os
import signal
import socket
import threading
import time
from typing import Any, Callable, Iterator

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from candiag.errors import AdapterError
from candiag.model.types import ConnectionType
from candiag.sources import ChannelSink, ChannelTap, tap_class, watched_topics
from candiag.sources.broker import (
    BrokerProcess, MosquittoBroker, find_mosquitto, free_port, make_broker,
)
from candiag.sources import mqttwire
from candiag.sources.channel import call_pair, correlation_id
from candiag.sources.mqtt import MqttTap
from candiag.waker import Waker

from .mqtt_fixtures import (  # noqa: F401  (fixtures)
    NO_MOSQUITTO, BrokerAddress, amqtt_broker, mosquitto, mosquitto_restartable,
)

EVENT = "robot/event/MotionDelta"
OTHER_EVENT = "robot/event/Odometry"
CALL = "robot/call/can/drive"
REQUEST, RESPONSE = call_pair(CALL)
WAIT_S = 10.0


# -- helpers ------------------------------------------------------------------
class RecordingSink:
    """Every sink call as a tuple (kind, now, ...), thread-safe, with a
    bounded wait for a condition on the records."""

    def __init__(self, fail_on: bytes | None = None) -> None:
        self.records: list[tuple[Any, ...]] = []
        self.fail_on = fail_on
        self._cond = threading.Condition()

    def _add(self, *record: Any) -> None:
        with self._cond:
            self.records.append(record)
            self._cond.notify_all()

    def on_event(self, now: float, topic: str, payload: bytes) -> None:
        self._add("event", now, topic, payload)
        if self.fail_on is not None and payload == self.fail_on:
            raise RuntimeError("sink bug")

    def on_call_request(self, now: float, topic: str, corr_id: Any) -> None:
        self._add("request", now, topic, corr_id)

    def on_call_response(self, now: float, topic: str, corr_id: Any) -> None:
        self._add("response", now, topic, corr_id)

    def on_channel(self, now: float, connected: bool, reason: str) -> None:
        self._add("channel", now, connected, reason)

    def on_malformed(self, now: float, topic: str, reason: str) -> None:
        self._add("malformed", now, topic, reason)

    def on_gap(self, now: float, reason: str) -> None:
        self._add("gap", now, reason)

    def of(self, kind: str) -> list[tuple[Any, ...]]:
        with self._cond:
            return [r for r in self.records if r[0] == kind]

    def channel(self) -> list[bool]:
        return [r[2] for r in self.of("channel")]

    def wait(self, predicate: Callable[[RecordingSink], bool], timeout_s: float = WAIT_S) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: predicate(self), timeout_s):
                raise AssertionError(f"not within {timeout_s} s; records: {self.records}")


def poll(predicate: Callable[[], bool], timeout_s: float = WAIT_S, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    step = 0.005
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(step)
        step = min(step * 2, 0.05)


class Publisher:
    """A service's side: a plain paho client publishing QoS 0."""

    def __init__(self, host: str, port: int) -> None:
        self.client = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
        self.client.reconnect_delay_set(0.05, 0.2)  # type: ignore[arg-type]  (a quick close)
        self.client.connect(host, port)
        self.client.loop_start()

    def send(self, topic: str, payload: bytes | str) -> None:
        self.client.publish(topic, payload).wait_for_publish(WAIT_S)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


@pytest.fixture
def publish() -> Iterator[Callable[[Any], Publisher]]:
    made: list[Publisher] = []

    def make(broker: Any) -> Publisher:
        made.append(Publisher(broker.host, broker.port))
        return made[-1]

    yield make
    for pub in made:
        pub.close()


@pytest.fixture
def tap_for() -> Iterator[Callable[..., tuple[MqttTap, RecordingSink]]]:
    """Make a tap on a broker, started and (by default) waited up; stopped
    at the end of the test."""
    taps: list[MqttTap] = []

    def make(broker: Any, events: tuple[str, ...] = (EVENT,), calls: tuple[str, ...] = (CALL,),
             sink: RecordingSink | None = None, wait_up: bool = True,
             **kwargs: Any) -> tuple[MqttTap, RecordingSink]:
        sink = sink or RecordingSink()
        kwargs.setdefault("reconnect_min_s", 0.05)
        kwargs.setdefault("reconnect_max_s", 0.4)
        tap = MqttTap(broker.host, broker.port, events, calls, sink, **kwargs)
        taps.append(tap)
        tap.start()
        if wait_up:
            sink.wait(lambda s: s.channel() == [True])
        return tap, sink

    yield make
    for tap in taps:
        tap.stop()


# -- the convention, pure -----------------------------------------------------
@pytest.mark.parametrize("payload, corr_id", [
    (b'{"id": "a1", "speed": 3}', "a1"), (b'{"id": 42}', 42), (b'{"id": 0}', 0),
    ('{"id": "ü"}'.encode(), "ü"),
])
def test_correlation_id_is_the_json_objects_id(payload: bytes, corr_id: Any) -> None:
    assert correlation_id(payload) == corr_id


@pytest.mark.parametrize("payload, reason", [
    (b"", "not JSON: Expecting value: line 1 column 1 (char 0)"),
    (b"speed=3", "not JSON: Expecting value: line 1 column 1 (char 0)"),
    (b"\xff\xfe\xfd", "not JSON:"),
    (b"[1, 2]", "not a JSON object: list"),
    (b'"id"', "not a JSON object: str"),
    (b'{"speed": 3}', "no id"),
    (b'{"id": null}', "id is neither a string nor an integer: None"),
    (b'{"id": 1.5}', "id is neither a string nor an integer: 1.5"),
    (b'{"id": true}', "id is neither a string nor an integer: True"),
    (b'{"id": {"n": 1}}', "id is neither a string nor an integer: {'n': 1}"),
])
def test_correlation_id_refuses_with_the_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(ValueError) as info:
        correlation_id(payload)
    assert str(info.value).startswith(reason)


def test_json_object_is_json_loads_on_random_payloads() -> None:
    """The fast path (json.loads' scanner called directly) against the
    plain json.loads on mutated payloads: the same object or the same
    reason, every time (UTF-16/32, BOM, trailing data, NaN, surrogates)."""
    import json
    import random

    from candiag.sources.channel import json_object

    def plain(payload: bytes) -> tuple[str, str]:
        try:
            doc = json.loads(payload)
        except ValueError as exc:
            return "error", f"not JSON: {exc}"
        if not isinstance(doc, dict):
            return "error", f"not a JSON object: {type(doc).__name__}"
        return "ok", repr(doc)  # (repr: NaN is not equal to itself)

    def fast(payload: bytes) -> tuple[str, str]:
        try:
            return "ok", repr(json_object(payload))
        except ValueError as exc:
            return "error", str(exc)

    seeds = [b'{"id": "a1", "speed": 3}', b'{"id": 42}', b"{}", b'{"a": [1, {"b": null}]} \n',
             b'{"id": 1} x', b'{"id": 1}{"id": 2}', b'{"id": "\xed\xa0\x80"}',
             '{"id": "\u00fc"}'.encode("utf-16-le"), '{"id": 1}'.encode("utf-32"),
             b'\xef\xbb\xbf{"id": 1}', b'{"id": NaN}', b'{"id": 1e400}', b"{", b' {"id": 1}',
             b'{"id": 1}\t\r\n ', b'{"id": 1}\x0c', b'{"id": "\\ud800"}', b'{"id":\x001}']
    alphabet = b'{}[]":,0123456789.eE+- \t\nabcnulltruefalse\\u\x00\xff\xc3\xbc'
    rng = random.Random(15)
    payloads = list(seeds)
    for _ in range(20000):
        p = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(0, 3)):
            i = rng.randint(0, len(p))
            op = rng.random()
            if op < 0.4:
                p[i:i] = bytes([rng.choice(alphabet)])
            elif p and op < 0.7:
                del p[min(i, len(p) - 1)]
            elif p:
                p[min(i, len(p) - 1)] = rng.choice(alphabet)
        payloads.append(bytes(p))
    assert [fast(p) for p in payloads] == [plain(p) for p in payloads]


def test_call_pair_names_request_and_response() -> None:
    assert call_pair("robot/call/x") == ("robot/call/x/request", "robot/call/x/response")


@pytest.mark.parametrize("events, calls, message", [
    (["robot/+/x"], [], "bad event topic: expected no wildcard, got 'robot/+/x'"),
    ([], ["robot/#"], "bad call topic: expected no wildcard, got 'robot/#'"),
    ([""], [], "bad event topic: expected a non-empty topic, got ''"),
    ("robot/event/x", [], "bad event topics: expected a list of topics, got 'robot/event/x'"),
])
def test_tap_refuses_topics_it_cannot_watch_exactly(events: Any, calls: Any, message: str) -> None:
    with pytest.raises(AdapterError) as info:
        MqttTap("127.0.0.1", 1, events, calls, RecordingSink())
    assert str(info.value) == message


def test_tap_subscribes_to_each_named_topic_once() -> None:
    tap = MqttTap("127.0.0.1", 1, [EVENT, OTHER_EVENT, EVENT], [CALL, CALL], RecordingSink())
    assert tap.subscriptions == (EVENT, OTHER_EVENT, REQUEST, RESPONSE)


def test_tap_and_sink_meet_the_protocols() -> None:
    sink = RecordingSink()
    assert isinstance(sink, ChannelSink)
    assert isinstance(MqttTap("127.0.0.1", 1, [EVENT], [], sink), ChannelTap)
    assert tap_class("mqtt") is MqttTap
    with pytest.raises(AdapterError, match=r"unknown middleware: 'corba' \(known: mqtt\)"):
        tap_class("corba")


def test_watched_topics_are_those_the_observers_name(robot) -> None:
    events, calls = watched_topics(robot)
    assert "robot/event/MotionDelta" in events and "robot/call/motion" in calls
    named = {o.connection for o in robot.observers.values()} | {
        o.params.get("after") for o in robot.observers.values()}
    for conn in robot.connections.values():
        if conn.type is ConnectionType.EVENT and conn.topic:
            assert (conn.topic in events) == (conn.id in named), conn.id
        if conn.type is ConnectionType.CALL and conn.topic:
            assert (conn.topic in calls) == (conn.id in named), conn.id
    assert len(events) == len(set(events)) and len(calls) == len(set(calls))
    assert watched_topics(robot, broker="mqtt") == (events, calls)
    assert watched_topics(robot, broker="no-such-broker") == ([], [])


# -- against mosquitto --------------------------------------------------------
def test_a_tap_watches_the_whole_robot_model(mosquitto: BrokerAddress, tap_for, publish,
                                             robot) -> None:
    events, calls = watched_topics(robot, broker="mqtt")
    tap, sink = tap_for(mosquitto, events=events, calls=calls)
    assert len(tap.subscriptions) == len(events) + 2 * len(calls)
    pub = publish(mosquitto)
    for topic in events:
        pub.send(topic, b"{}")
    for n, topic in enumerate(calls):
        pub.send(topic + "/request", json.dumps({"id": n}))
        pub.send(topic + "/response", json.dumps({"id": n}))
    sink.wait(lambda s: len(s.of("response")) == len(calls))
    assert [e[2] for e in sink.of("event")] == events
    assert [(r[2], r[3]) for r in sink.of("request")] == list(zip(calls, range(len(calls))))


def test_events_arrive_with_monotonic_times(mosquitto: BrokerAddress, tap_for, publish) -> None:
    before = time.monotonic()
    tap, sink = tap_for(mosquitto)
    pub = publish(mosquitto)
    for n in range(20):
        pub.send(EVENT, json.dumps({"n": n}))
    sink.wait(lambda s: len(s.of("event")) == 20)
    after = time.monotonic()
    events = sink.of("event")
    assert [json.loads(e[3])["n"] for e in events] == list(range(20))
    assert {e[2] for e in events} == {EVENT}
    times = [e[1] for e in events]
    assert times == sorted(times) and before <= times[0] and times[-1] <= after
    assert tap.stats()["events"] == 20 and tap.stats()["messages"] == 20


def test_the_injected_clock_stamps_everything(mosquitto: BrokerAddress, tap_for, publish) -> None:
    ticks = iter(range(1000, 100000))
    tap, sink = tap_for(mosquitto, clock=lambda: float(next(ticks)))
    publish(mosquitto).send(EVENT, b"x")
    sink.wait(lambda s: len(s.of("event")) == 1)
    assert sink.of("channel")[0][1] == 1000.0
    assert sink.of("event")[0][1] > 1000.0


def test_a_call_request_and_its_response_are_matched_by_id(
        mosquitto: BrokerAddress, tap_for, publish) -> None:
    tap, sink = tap_for(mosquitto)
    pub = publish(mosquitto)
    pub.send(REQUEST, json.dumps({"id": "a1", "speed": 0.5}))
    pub.send(REQUEST, json.dumps({"id": 7}))
    pub.send(RESPONSE, json.dumps({"id": 7, "ok": True}))
    pub.send(RESPONSE, json.dumps({"id": "a1", "ok": False}))
    sink.wait(lambda s: len(s.of("response")) == 2)
    requests = {r[3]: r for r in sink.of("request")}
    responses = {r[3]: r for r in sink.of("response")}
    assert set(requests) == set(responses) == {"a1", 7}
    for corr_id in ("a1", 7):
        assert requests[corr_id][2] == responses[corr_id][2] == CALL
        assert requests[corr_id][1] <= responses[corr_id][1]
    assert sink.of("event") == [] and sink.of("malformed") == []
    assert tap.stats()["requests"] == 2 and tap.stats()["responses"] == 2


def test_a_malformed_call_is_counted_and_skipped(mosquitto: BrokerAddress, tap_for,
                                                publish) -> None:
    tap, sink = tap_for(mosquitto)
    pub = publish(mosquitto)
    pub.send(REQUEST, b"speed=3")
    pub.send(REQUEST, json.dumps({"speed": 3}))
    pub.send(RESPONSE, b"[7]")
    pub.send(REQUEST, json.dumps({"id": 8}))
    sink.wait(lambda s: len(s.of("request")) == 1)
    assert [(m[2], m[3]) for m in sink.of("malformed")] == [
        (REQUEST, "not JSON: Expecting value: line 1 column 1 (char 0)"),
        (REQUEST, "no id"),
        (RESPONSE, "not a JSON object: list")]
    assert [r[3] for r in sink.of("request")] == [8] and sink.of("response") == []
    stats = tap.stats()
    assert (stats["malformed"], stats["requests"], stats["messages"], stats["sink_errors"]) == \
        (3, 1, 4, 0)


def test_oversized_messages_are_skipped_without_losing_the_connection(
        mosquitto_restartable: MosquittoBroker, tap_for, publish,
        caplog: pytest.LogCaptureFixture) -> None:
    """A retained 1 MiB message and a stream of larger ones, up to 5 MiB:
    each read and dropped, counted, reported once; the connection stays and
    the messages around them arrive (before, every retained 1 MiB message
    closed the connection, again at each reconnect)."""
    broker = mosquitto_restartable
    caplog.set_level(logging.DEBUG, logger="candiag.sources.mqtt")
    pub = publish(broker)
    pub.client.publish(EVENT, bytes(1 << 20), retain=True).wait_for_publish(WAIT_S)
    tap, sink = tap_for(broker)
    pub.send(EVENT, b"before")
    for n in range(5):
        pub.send(EVENT, bytes((1 << 20) + n * (1 << 20)))
    pub.send(EVENT, b"after")
    sink.wait(lambda s: [e[3] for e in s.of("event")] == [b"before", b"after"])
    stats = tap.stats()
    assert (stats["oversized"], stats["losses"], stats["ups"]) == (6, 0, 1)
    assert stats["messages"] == 8 and stats["events"] == 2 and stats["malformed"] == 6
    assert sink.channel() == [True] and tap.connected
    assert [m[2] for m in sink.of("malformed")] == [EVENT] * 6
    size = len(mqttwire.publish(EVENT, bytes(1 << 20)))  # the retained one, first
    assert sink.of("malformed")[0][3] == f"oversized: {size} bytes (at most 1048576)"
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert warnings == [f"oversized message skipped: broker=127.0.0.1:{broker.port} topic={EVENT}"
                        f" bytes={size} max=1048576 (counted; further"
                        " ones at DEBUG)"]
    pub.client.publish(EVENT, b"", retain=True).wait_for_publish(WAIT_S)  # (clear it)


class ArmedClock:
    """The monotonic clock, but for one call that raises once armed (a bug
    in the tap's thread, as the tap sees it)."""

    def __init__(self) -> None:
        self.armed = False

    def __call__(self) -> float:
        if self.armed:
            self.armed = False
            raise RuntimeError("a bug")
        return time.monotonic()


def test_a_loss_the_tap_caused_itself_is_a_gap_not_evidence(mosquitto: BrokerAddress, tap_for,
                                                           publish) -> None:
    """The tap's own fault drops the connection: its horizon holds at its
    last read until it is up again, and the sink then hears of the gap; a
    loss the broker caused is no gap (test_broker_loss_... below)."""
    clock = ArmedClock()
    tap, sink = tap_for(mosquitto, clock=clock, reconnect_min_s=0.3, reconnect_max_s=0.3)
    pub = publish(mosquitto)
    pub.send(EVENT, b"1")
    sink.wait(lambda s: len(s.of("event")) == 1)
    read_at = sink.of("event")[0][1]
    clock.armed = True
    pub.send(EVENT, b"2")  # its read raises: "tap failed"
    sink.wait(lambda s: s.channel() == [True, False])
    assert sink.of("channel")[1][3] == "tap failed"
    held = tap.horizon
    assert read_at <= held < sink.of("channel")[1][1]  # not the clock: the last read's
    sink.wait(lambda s: s.channel() == [True, False, True])
    (gap,) = sink.of("gap")
    assert gap[2] == "tap failed" and gap[1] >= sink.of("channel")[2][1]
    assert tap.horizon >= gap[1]  # up again: the horizon follows the clock
    stats = tap.stats()
    assert (stats["gaps"], stats["losses"], stats["ups"]) == (1, 1, 2)


def test_only_the_named_topics_are_delivered(mosquitto: BrokerAddress, tap_for, publish) -> None:
    tap, sink = tap_for(mosquitto)
    pub = publish(mosquitto)
    for topic in ("robot/event", EVENT + "X", EVENT + "/sub", OTHER_EVENT, CALL,
                  CALL + "/request/x", CALL + "/reply", "robot/call/can/drive2/request"):
        pub.send(topic, json.dumps({"id": 1}))
    pub.send(EVENT, b"sentinel")  # one publisher: delivered in order
    sink.wait(lambda s: len(s.of("event")) == 1)
    assert [r[0] for r in sink.records] == ["channel", "event"]
    assert tap.stats()["messages"] == 1


def test_the_tap_never_publishes(mosquitto: BrokerAddress, tap_for, publish) -> None:
    seen: list[str] = []
    spy = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
    subscribed = threading.Event()
    spy.on_message = lambda _c, _u, m: seen.append(m.topic)
    spy.on_subscribe = lambda *_a: subscribed.set()
    spy.on_connect = lambda c, *_a: c.subscribe("#", 0)
    spy.connect(mosquitto.host, mosquitto.port)
    spy.loop_start()
    try:
        assert subscribed.wait(WAIT_S)
        tap, sink = tap_for(mosquitto)
        pub = publish(mosquitto)
        pub.send(REQUEST, json.dumps({"id": 1}))
        pub.send(EVENT, b"x")
        sink.wait(lambda s: len(s.of("event")) == 1)
        poll(lambda: len(seen) >= 2, what="the spy saw the two messages")
        tap.stop()
        assert seen == [REQUEST, EVENT]
    finally:
        spy.disconnect()
        spy.loop_stop()


def test_sink_exceptions_are_logged_counted_and_kept_from_the_tap_thread(
        mosquitto: BrokerAddress, tap_for, publish, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="candiag.sources.mqtt")
    tap, sink = tap_for(mosquitto, sink=RecordingSink(fail_on=b"boom"))
    pub = publish(mosquitto)
    pub.send(EVENT, b"boom")
    pub.send(EVENT, b"boom")
    pub.send(EVENT, b"fine")
    sink.wait(lambda s: len(s.of("event")) == 3)
    assert tap.stats()["sink_errors"] == 2 and tap.connected
    failures = [r for r in caplog.records if r.getMessage().startswith("sink failed:")]
    assert len(failures) == 1  # at most one ERROR line per sink_error_log_s
    assert failures[0].levelno == logging.ERROR and failures[0].exc_info is not None
    assert "RuntimeError: sink bug" in caplog.text


def test_nothing_per_message_is_logged_above_debug(
        mosquitto: BrokerAddress, tap_for, publish, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="candiag")
    tap, sink = tap_for(mosquitto)
    pub = publish(mosquitto)
    for _ in range(10):
        pub.send(EVENT, b"x")
        pub.send(REQUEST, b"x")
    sink.wait(lambda s: len(s.of("malformed")) == 10 and len(s.of("event")) == 10)
    assert [r.getMessage() for r in caplog.records] == [
        f"channel up: broker={mosquitto.host}:{mosquitto.port} topics=3"]


@pytest.mark.parametrize("how", ["terminate", "kill"])
def test_broker_loss_is_reported_once_and_the_tap_reconnects_by_itself(
        mosquitto_restartable: MosquittoBroker, tap_for, publish, how: str,
        caplog: pytest.LogCaptureFixture) -> None:
    broker = mosquitto_restartable
    caplog.set_level(logging.INFO, logger="candiag.sources.mqtt")
    tap, sink = tap_for(broker)
    publish(broker).send(EVENT, b"before")
    sink.wait(lambda s: len(s.of("event")) == 1)

    broker.stop() if how == "terminate" else broker.kill()
    sink.wait(lambda s: s.channel() == [True, False])
    poll(lambda: tap.stats()["connect_failures"] >= 3, what="three failed reconnects")
    assert sink.channel() == [True, False] and not tap.connected
    assert sink.of("channel")[1][3] == "connection lost"

    broker.start()  # the same port
    sink.wait(lambda s: s.channel() == [True, False, True])
    publish(broker).send(EVENT, b"after")
    sink.wait(lambda s: len(s.of("event")) == 2)
    assert sink.of("event")[1][3] == b"after"
    assert sink.channel() == [True, False, True]
    assert sink.of("gap") == []  # the broker's loss: evidence, no gap
    stats = tap.stats()
    assert (stats["ups"], stats["losses"], stats["gaps"]) == (2, 1, 0)
    address = f"broker={broker.host}:{broker.port}"
    lines = [r.getMessage() for r in caplog.records if r.name == "candiag.sources.mqtt"]
    assert lines == [f"channel up: {address} topics=3",
                     f"channel lost: {address} reason=connection lost",
                     f"channel up: {address} topics=3"]


def test_a_broker_down_from_the_start_is_reported_once_then_up(tmp_path, tap_for, publish) -> None:
    if find_mosquitto() is None:
        pytest.skip(NO_MOSQUITTO)
    broker = MosquittoBroker(workdir=tmp_path)  # not started yet
    tap, sink = tap_for(broker, wait_up=False)
    try:
        sink.wait(lambda s: s.channel() == [False])
        poll(lambda: tap.stats()["connect_failures"] >= 2, what="two failed connects")
        assert sink.of("channel")[0][3] == "connect failed"
        broker.start()
        sink.wait(lambda s: s.channel() == [False, True])
        publish(broker).send(REQUEST, json.dumps({"id": "late"}))
        sink.wait(lambda s: len(s.of("request")) == 1)
    finally:
        tap.stop()
        broker.close()


def test_stop_leaves_no_thread_behind(mosquitto_restartable: MosquittoBroker) -> None:
    before = set(threading.enumerate())
    sink = RecordingSink()
    up = MqttTap(mosquitto_restartable.host, mosquitto_restartable.port, [EVENT], [CALL], sink)
    up.start()
    sink.wait(lambda s: s.channel() == [True])
    [thread] = set(threading.enumerate()) - before  # the tap's own thread
    assert thread.name == f"candiag-mqtt-{mosquitto_restartable.address}"
    up.stop()
    assert set(threading.enumerate()) == before
    up.stop()  # idempotent

    # and while waiting to reconnect to a broker that is gone
    mosquitto_restartable.stop()
    sink = RecordingSink()
    down = MqttTap(mosquitto_restartable.host, mosquitto_restartable.port, [EVENT], [], sink,
                   reconnect_min_s=2.0, reconnect_max_s=2.0)
    down.start()
    sink.wait(lambda s: s.channel() == [False])
    t0 = time.monotonic()
    down.stop()
    assert time.monotonic() - t0 < 1.5
    assert set(threading.enumerate()) == before
    assert sink.channel() == [False]  # stop() reports nothing


def test_make_broker_prefers_mosquitto(tmp_path) -> None:
    if find_mosquitto() is None:
        pytest.skip(NO_MOSQUITTO)
    broker = make_broker(workdir=tmp_path)
    assert broker.name == "mosquitto" and not broker.is_running()


def test_a_port_in_use_is_refused_before_starting(mosquitto: BrokerAddress, tmp_path) -> None:
    with pytest.raises(AdapterError, match=r"port in use: broker=127\.0\.0\.1:\d+ accepts"):
        MosquittoBroker(port=mosquitto.port, workdir=tmp_path).start()


def test_a_broker_that_cannot_start_says_why(tmp_path) -> None:
    if find_mosquitto() is None:
        pytest.skip(NO_MOSQUITTO)
    broker = MosquittoBroker(port=free_port(), workdir=tmp_path)
    bad = "no_such_option 1\n"
    broker.write_config = lambda: broker.config_path.write_text(bad)  # type: ignore
    with pytest.raises(AdapterError, match=r"(?s)mosquitto exited: broker=127\.0\.0\.1:\d+ "
                                           r"exit=\d+\n.*no_such_option"):
        broker.start()
    broker.close()


# -- the tap's own MQTT: refusals, the horizon, coalescing, silent and bad brokers
DYNSEC_PLUGINS = ("/usr/lib/x86_64-linux-gnu/mosquitto_dynamic_security.so",
                  "/usr/lib/aarch64-linux-gnu/mosquitto_dynamic_security.so",
                  "/usr/lib/mosquitto_dynamic_security.so",
                  "/usr/local/lib/mosquitto_dynamic_security.so")


class ManualClock:
    """A clock the test sets."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class FakeBroker:
    """A plain TCP listener on 127.0.0.1 that plays the broker's side of
    each connection with ``script(conn, next_packet, n)`` (n: the
    connection's number, from 1); ``next_packet()`` is the next packet the
    tap sent, as (type, flags, body). After the script the connection stays
    open until the tap closes it."""

    def __init__(self, script: Callable[[socket.socket, Callable[[], tuple[int, int, bytes]], int],
                                        None]) -> None:
        self.script = script
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(0.05)
        self.host, self.port = self.server.getsockname()[:2]
        self.connections = 0
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = self.server.accept()
            except TimeoutError:
                continue
            self.connections += 1
            threading.Thread(target=self._play, args=(conn, self.connections), daemon=True).start()

    def _play(self, conn: socket.socket, n: int) -> None:
        conn.settimeout(WAIT_S)
        decoder = mqttwire.Decoder()
        pending: list[tuple[int, int, bytes]] = []

        def next_packet() -> tuple[int, int, bytes]:
            while not pending:
                data = conn.recv(65536)
                if not data:
                    raise EOFError
                pending.extend(decoder.feed(data))
            return pending.pop(0)

        with conn:
            try:
                self.script(conn, next_packet, n)
                while conn.recv(65536):
                    pass
            except (EOFError, OSError):
                pass

    def close(self) -> None:
        self._closed.set()
        self._thread.join()
        self.server.close()


def handshake(conn: socket.socket, next_packet: Callable[[], tuple[int, int, bytes]],
              codes: bytes | None = None) -> int:
    """A broker's CONNACK and SUBACK (all granted, or ``codes``); the
    number of topics subscribed."""
    kind, _, _ = next_packet()
    assert kind == mqttwire.CONNECT
    conn.sendall(b"\x20\x02\x00\x00")
    kind, flags, body = next_packet()
    assert (kind, flags) == (mqttwire.SUBSCRIBE, 2)
    n_topics, pos = 0, 2
    while pos < len(body):
        pos += 2 + int.from_bytes(body[pos:pos + 2], "big") + 1
        n_topics += 1
    conn.sendall(b"\x90" + mqttwire.encode_length(2 + n_topics) + body[:2] +
                 (codes if codes is not None else bytes(n_topics)))
    return n_topics


@pytest.fixture
def fake_broker() -> Iterator[Callable[..., FakeBroker]]:
    made: list[FakeBroker] = []

    def make(script: Any) -> FakeBroker:
        made.append(FakeBroker(script))
        return made[-1]

    yield make
    for broker in made:
        broker.close()


def test_a_refused_subscription_is_logged_and_the_rest_is_watched(
        tmp_path, tap_for, publish, caplog: pytest.LogCaptureFixture) -> None:
    if find_mosquitto() is None:
        pytest.skip(NO_MOSQUITTO)
    plugin = next((p for p in DYNSEC_PLUGINS if os.path.exists(p)), None)
    if plugin is None:  # mosquitto's ACL file does not refuse a SUBSCRIBE; its plugin does
        pytest.skip("no mosquitto_dynamic_security.so (the Debian package mosquitto has it)")
    broker = MosquittoBroker(workdir=tmp_path)
    dynsec = tmp_path / "dynamic-security.json"
    dynsec.write_text(json.dumps({
        "defaultACLAccess": {"publishClientSend": True, "publishClientReceive": True,
                             "subscribe": False, "unsubscribe": True},
        "clients": [], "groups": [{"groupname": "anonymous", "roles": [{"rolename": "events"}]}],
        "roles": [{"rolename": "events", "acls": [
            {"acltype": "subscribePattern", "topic": "robot/event/#", "allow": True}]}],
        "anonymousGroup": "anonymous"}))
    write_config = broker.write_config

    def write_dynsec_config() -> None:
        write_config()
        with open(broker.config_path, "a") as config:
            # (as root, mosquitto reads its plugin's file as the user it drops to, unless
            # that is root too: the test's folders are the test's user's alone)
            config.write(f"user {getpass.getuser()}\nplugin {plugin}\n"
                         f"plugin_opt_config_file {dynsec}\n")

    broker.write_config = write_dynsec_config  # type: ignore[method-assign]
    caplog.set_level(logging.INFO, logger="candiag.sources.mqtt")
    try:
        broker.start()
        tap, sink = tap_for(broker)
        pub = publish(broker)
        pub.send(REQUEST, json.dumps({"id": 1}))
        pub.send(EVENT, b"x")
        sink.wait(lambda s: len(s.of("event")) == 1)
        assert sink.of("request") == [] and tap.connected
        refused = [r for r in caplog.records if r.getMessage().startswith("subscribe refused:")]
        assert [(r.levelno, r.getMessage()) for r in refused] == [
            (logging.WARNING, f"subscribe refused: broker={broker.address} topic={topic}"
                              " reason=failure (0x80)") for topic in (REQUEST, RESPONSE)]
    finally:
        broker.close()


def test_the_horizon_follows_the_clock_while_nothing_waits(
        mosquitto_restartable: MosquittoBroker, tap_for, publish) -> None:
    broker = mosquitto_restartable
    clock = ManualClock(100.0)
    tap, sink = tap_for(broker, clock=clock)
    assert sink.of("channel")[0][1] == 100.0
    assert tap.horizon == 100.0
    clock.t = 150.0
    publish(broker).send(EVENT, b"a")
    sink.wait(lambda s: len(s.of("event")) == 1)
    assert sink.of("event")[0][1] == 150.0 and tap.horizon == 150.0
    clock.t = 160.0
    assert tap.horizon == 160.0  # idle, the socket empty: all is fed up to now

    broker.stop()
    sink.wait(lambda s: s.channel() == [True, False])
    clock.t = 300.0
    assert tap.horizon == 300.0  # down: nothing can be pending
    broker.start()
    sink.wait(lambda s: s.channel() == [True, False, True])
    clock.t = 310.0
    assert tap.horizon == 310.0
    tap.stop()
    clock.t = 320.0
    assert tap.horizon == 320.0


def test_the_horizon_waits_for_a_coalesced_message(mosquitto: BrokerAddress, tap_for,
                                                   publish) -> None:
    clock = ManualClock(100.0)
    unstarted = MqttTap(mosquitto.host, mosquitto.port, [EVENT], [], RecordingSink(), clock=clock)
    assert unstarted.horizon == 100.0
    tap, sink = tap_for(mosquitto, clock=clock, coalesce_s=1.5)
    pub = publish(mosquitto)
    clock.t = 200.0
    pub.send(EVENT, b"a")
    sink.wait(lambda s: len(s.of("event")) == 1)  # read; now the tap waits 1.5 s
    clock.t = 210.0
    pub.send(EVENT, b"b")
    time.sleep(0.3)  # b reached the tap's socket and waits there
    assert [e[3] for e in sink.of("event")] == [b"a"]
    assert tap.horizon == 200.0  # not 210: b is pending
    sink.wait(lambda s: len(s.of("event")) == 2)
    assert sink.of("event")[1][1] == 210.0 and tap.horizon == 210.0


def test_a_flush_reads_a_coalesced_message_at_once(mosquitto: BrokerAddress, tap_for,
                                                   publish) -> None:
    tap, sink = tap_for(mosquitto, coalesce_s=3.0)
    pub = publish(mosquitto)
    pub.send(EVENT, b"a")
    sink.wait(lambda s: len(s.of("event")) == 1)  # read; now the tap waits 3 s
    pub.send(EVENT, b"b")
    time.sleep(0.2)
    assert len(sink.of("event")) == 1
    t0 = time.monotonic()
    tap.flush()
    sink.wait(lambda s: len(s.of("event")) == 2)
    assert time.monotonic() - t0 < 1.0  # not the rest of the 3 s
    tap.flush()  # a flush with nothing to read: the tap goes on
    pub.send(EVENT, b"c")
    sink.wait(lambda s: len(s.of("event")) == 3)
    assert tap.connected and sink.channel() == [True]
    t0 = time.monotonic()
    tap.stop()
    assert time.monotonic() - t0 < 1.0


def test_coalescing_delivers_every_message_in_order_stamped_after_its_publish(
        mosquitto: BrokerAddress, tap_for, publish) -> None:
    tap, sink = tap_for(mosquitto, events=(EVENT, OTHER_EVENT), coalesce_s=0.05)
    pub = publish(mosquitto)
    sent = 300
    for n in range(sent):  # ~1.5 s at a few hundred a second, two topics
        topic = EVENT if n % 3 else OTHER_EVENT
        pub.client.publish(topic, json.dumps({"n": n, "t": time.monotonic()}))
        time.sleep(0.004)
    pub.send(EVENT, json.dumps({"n": sent, "t": time.monotonic()}))
    sink.wait(lambda s: len(s.of("event")) == sent + 1)
    events = sink.of("event")
    for topic in (EVENT, OTHER_EVENT):
        numbers = [json.loads(e[3])["n"] for e in events if e[2] == topic]
        assert numbers == sorted(numbers)  # in order per topic
    assert sorted(json.loads(e[3])["n"] for e in events) == list(range(sent + 1))  # none lost
    for event in events:
        assert event[1] >= json.loads(event[3])["t"]  # stamped at or after its publish
    stamps = [e[1] for e in events]
    assert stamps == sorted(stamps)
    assert len(set(stamps)) < sent / 3  # one stamp per wake-up, several messages each
    assert stamps[-1] <= tap.horizon <= time.monotonic()
    assert tap.stats()["events"] == sent + 1


def test_a_broker_that_never_answers_connect_is_reported_down_and_retried(
        fake_broker, tap_for, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="candiag.sources.mqtt")
    broker = fake_broker(lambda conn, next_packet, n: None)  # accepts, reads, never answers
    tap, sink = tap_for(broker, wait_up=False, keepalive_s=0.4)
    t0 = time.monotonic()
    sink.wait(lambda s: s.channel() == [False])
    assert 0.5 <= time.monotonic() - t0 < 3.0  # 1.5 x keepalive
    assert sink.of("channel")[0][3] == "no CONNACK within 0.6 s"
    poll(lambda: broker.connections >= 3 and tap.stats()["connect_failures"] >= 2,
         what="reconnected and failed again")
    assert sink.channel() == [False]  # reported once
    t0 = time.monotonic()
    tap.stop()  # while waiting for a CONNACK or to reconnect
    assert time.monotonic() - t0 < 0.5
    assert [r.getMessage() for r in caplog.records] == [
        f"channel down: broker=127.0.0.1:{broker.port} reason=no CONNACK within 0.6 s"]


def test_a_hung_broker_is_noticed_in_one_and_a_half_keepalives(
        mosquitto_restartable: MosquittoBroker, tap_for) -> None:
    broker = mosquitto_restartable
    tap, sink = tap_for(broker, keepalive_s=0.5)
    assert broker.pid is not None
    os.kill(broker.pid, signal.SIGSTOP)  # the connection stays, nothing answers
    try:
        t0 = time.monotonic()
        sink.wait(lambda s: s.channel() == [True, False])
        assert time.monotonic() - t0 < 2.0
        assert sink.of("channel")[1][3] == "keepalive timeout: nothing from the broker for 0.75 s"
    finally:
        os.kill(broker.pid, signal.SIGCONT)
    sink.wait(lambda s: s.channel() == [True, False, True])
    assert tap.stats()["losses"] == 1


def test_a_broker_breaking_the_protocol_is_lost_and_reconnected(
        fake_broker, tap_for, caplog: pytest.LogCaptureFixture) -> None:
    def script(conn: socket.socket, next_packet: Any, n: int) -> None:
        handshake(conn, next_packet)
        if n == 1:
            conn.sendall(mqttwire.publish(EVENT, b"first") + b"\x30\xff\xff\xff\xff\x01")

    caplog.set_level(logging.INFO, logger="candiag.sources.mqtt")
    broker = fake_broker(script)
    tap, sink = tap_for(broker, wait_up=False)
    sink.wait(lambda s: s.channel() == [True, False, True])
    assert sink.of("channel")[1][3] == \
        "protocol error: bad remaining length: a fifth byte (at most four, 2.2.3)"
    assert [e[3] for e in sink.of("event")] == [b"first"]  # what came before it is fed
    assert broker.connections == 2 and tap.stats()["losses"] == 1
    assert any(r.levelno == logging.WARNING and r.getMessage().startswith(
        f"channel lost: broker=127.0.0.1:{broker.port} reason=protocol error:")
        for r in caplog.records)


def test_unexpected_packets_are_counted_and_qos1_publishes_delivered_unacknowledged(
        fake_broker, tap_for, caplog: pytest.LogCaptureFixture) -> None:
    acked: list[tuple[int, int, bytes]] = []

    def script(conn: socket.socket, next_packet: Any, n: int) -> None:
        handshake(conn, next_packet)
        conn.sendall(b"\x62\x02\x00\x07"  # PUBREL
                     + mqttwire.publish(EVENT, b"q1", qos=1, packet_id=5)
                     + b"\x90\x03\x00\x63\x00"  # a SUBACK nobody asked for
                     + mqttwire.publish(EVENT, b"q0"))
        conn.settimeout(0.5)
        try:
            acked.append(next_packet())  # the tap sends nothing back
        except TimeoutError:
            pass

    caplog.set_level(logging.INFO, logger="candiag.sources.mqtt")
    broker = fake_broker(script)
    tap, sink = tap_for(broker)
    sink.wait(lambda s: len(s.of("event")) == 2)
    assert [e[3] for e in sink.of("event")] == [b"q1", b"q0"]
    poll(lambda: tap.unexpected == 3, what="three unexpected packets")
    time.sleep(0.6)
    assert acked == [] and tap.connected and sink.channel() == [True]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == [f"unexpected packets: broker=127.0.0.1:{broker.port} first=PUBREL"
                        " (counted; further ones at DEBUG)"]


def test_a_refused_connect_says_why(fake_broker, tap_for) -> None:
    def script(conn: socket.socket, next_packet: Any, n: int) -> None:
        next_packet()
        conn.sendall(b"\x20\x02\x00\x05")

    broker = fake_broker(script)
    tap, sink = tap_for(broker, wait_up=False)
    sink.wait(lambda s: s.channel() == [False])
    assert sink.of("channel")[0][3] == "connect refused: not authorized"
    poll(lambda: tap.stats()["connect_failures"] >= 2, what="retried")


# -- the fallback -------------------------------------------------------------
def test_amqtt_fallback_serves_the_tap(amqtt_broker: BrokerProcess, tap_for, publish) -> None:
    broker = amqtt_broker
    assert broker.name == "amqtt"
    tap, sink = tap_for(broker)
    pub = publish(broker)
    pub.send(OTHER_EVENT, b"unnamed")
    pub.send(REQUEST, json.dumps({"id": 3}))
    pub.send(RESPONSE, b"{}")
    pub.send(EVENT, b"x")
    sink.wait(lambda s: len(s.of("event")) == 1)
    assert [r[0] for r in sink.records] == ["channel", "request", "malformed", "event"]

    broker.stop()
    sink.wait(lambda s: s.channel() == [True, False])
    broker.start()
    sink.wait(lambda s: s.channel() == [True, False, True])
    publish(broker).send(EVENT, b"again")
    sink.wait(lambda s: len(s.of("event")) == 2)



# -- batches: looked at every coalesce_s, read every batch_s --------------------
def test_a_read_stamps_what_came_by_each_mark_with_the_marks_time() -> None:
    """_read with the marks _gather took: a message whose last byte came by
    a mark gets that mark's time, the rest the read's own; a packet split
    across two marks gets the later one (it was whole only then)."""
    clock = ManualClock(30.0)
    sink = RecordingSink()
    tap = MqttTap("127.0.0.1", 1, [EVENT], [], sink, clock=clock, coalesce_s=0.05, batch_s=0.2)
    a, b, c, d = (mqttwire.publish(EVENT, bytes([n]) * 5) for n in b"abcd")
    left, right = socket.socketpair()
    try:
        right.setblocking(False)
        left.sendall(a + b + c + d)
        tap._state = 2  # (up: _UP)
        tap._rx = 0
        # a came by 10.0; b and half of c by 20.0; the rest of c and d only later
        tap._marks[:] = [(10.0, len(a)), (20.0, len(a) + len(b) + len(c) // 2)]
        got = tap._read(right, mqttwire.Decoder())
        assert got == len(a + b + c + d)
        assert [(e[1], e[3]) for e in sink.of("event")] == [
            (10.0, b"aaaaa"), (20.0, b"bbbbb"), (30.0, b"ccccc"), (30.0, b"ddddd")]
        assert tap._marks == [] and tap._rx == got
        assert tap._horizon == 30.0
    finally:
        left.close()
        right.close()


def test_gathering_marks_each_look_that_found_more_and_stops_when_nothing_came() -> None:
    """_gather looks (FIONREAD) every coalesce_s: a mark (clock, bytes
    received by then) for each look that found more, back to the read at
    the first look that found nothing new; at once on a wake (a flush),
    and stopped on stop()."""
    clock = ManualClock(5.0)
    tap = MqttTap("127.0.0.1", 1, [EVENT], [], RecordingSink(), clock=clock,
                  coalesce_s=0.01, batch_s=10.0)
    left, right = socket.socketpair()
    waker = Waker()
    try:
        tap._rx = 7  # (read so far on this connection)
        left.sendall(b"x" * 100)
        t0 = time.monotonic()
        assert tap._gather(right.fileno(), waker, t0 + 10.0) is False
        assert tap._marks == [(5.0, 107)]  # one look found 100 bytes; the next, nothing new
        assert right.recv(1000) == b"x" * 100
        tap._marks.clear()
        tap._rx = 107
        t0 = time.monotonic()
        assert tap._gather(right.fileno(), waker, t0 + 10.0) is False
        assert tap._marks == []  # nothing came: back to waiting on the socket
        waker.wake()  # a flush: read at once
        assert tap._gather(right.fileno(), waker, t0 + 10.0) is False and tap._marks == []
        tap._stop_event.set()
        waker.wake()
        assert tap._gather(right.fileno(), waker, t0 + 10.0) is True
        assert time.monotonic() - t0 < 5.0
    finally:
        left.close()
        right.close()
        waker.close()


class TimedSink(RecordingSink):
    """A RecordingSink that also keeps when (monotonic) each event was fed."""

    def __init__(self) -> None:
        super().__init__()
        self.fed_at: list[float] = []

    def on_event(self, now: float, topic: str, payload: bytes) -> None:
        self.fed_at.append(time.monotonic())
        super().on_event(now, topic, payload)


def _ring_or_skip() -> None:
    from candiag.sources.arrivals import open_ring

    probe = open_ring(socket.AF_INET, ("127.0.0.1", 9), 9)
    if probe is None:
        pytest.skip("no packet ring here (needs CAP_NET_RAW)")
    probe.close()


@pytest.mark.parametrize("stamped_by", ["looks", "arrivals"])
def test_batches_feed_every_message_in_order_stamped_by_the_looks_not_the_reads(
        mosquitto: BrokerAddress, tap_for, publish, stamped_by: str) -> None:
    """coalesce_s 0.05, batch_s 0.5: the messages are fed a batch at a time
    (a few feeds), each stamped at or after its publish by the look that
    first saw it, or by its segment's arrival (many stamps), none lost, in
    order."""
    if stamped_by == "arrivals":
        _ring_or_skip()
    sink = TimedSink()
    tap, _ = tap_for(mosquitto, sink=sink, coalesce_s=0.05, batch_s=0.5,
                     arrivals=stamped_by == "arrivals")
    assert tap.stamped_by == stamped_by
    pub = publish(mosquitto)
    sent = 300
    for n in range(sent):  # ~1.5 s
        pub.client.publish(EVENT, json.dumps({"n": n, "t": time.monotonic()}))
        time.sleep(0.005)
    pub.send(EVENT, json.dumps({"n": sent, "t": time.monotonic()}))
    sink.wait(lambda s: len(s.of("event")) == sent + 1)
    events = sink.of("event")
    assert [json.loads(e[3])["n"] for e in events] == list(range(sent + 1))
    stamps = [e[1] for e in events]
    assert stamps == sorted(stamps)
    for event, fed in zip(events, sink.fed_at):
        assert json.loads(event[3])["t"] <= event[1] <= fed  # stamped between publish and feed
    reads = len({round(t, 3) for t in _clusters(sink.fed_at, 0.02)})
    # looks or arrivals, not reads, stamp: more stamps than feeds (looks: ~30
    # and ~4 on a quiet machine; arrivals: about one a message)
    assert len(set(stamps)) > reads, (len(set(stamps)), reads)
    assert stamps[-1] <= tap.horizon <= time.monotonic()
    assert tap.stamped_by == stamped_by


def test_on_a_beat_the_batches_are_read_on_it(mosquitto: BrokerAddress, tap_for, publish) -> None:
    """beat_phase_s: each batch ends on the beat of the monotonic clock
    (every batch_s, ``phase`` past it), not batch_s after the last read,
    and every message is still fed, in order."""
    sink = TimedSink()
    phase = (time.monotonic() + 0.1) % 0.2
    tap, _ = tap_for(mosquitto, sink=sink, coalesce_s=0.05, batch_s=0.2, beat_phase_s=phase)
    pub = publish(mosquitto)
    sent = 200
    for n in range(sent):  # ~1.4 s
        pub.client.publish(EVENT, json.dumps({"n": n}))
        time.sleep(0.007)
    pub.send(EVENT, json.dumps({"n": sent}))
    sink.wait(lambda s: len(s.of("event")) == sent + 1)
    assert [json.loads(e[3])["n"] for e in sink.of("event")] == list(range(sent + 1))
    reads = _clusters(sink.fed_at, 0.05)[1:-1]  # (the first before the beat, the last a flush's)
    assert len(reads) >= 4, reads
    late = [round((t - phase) % 0.2, 4) for t in reads]
    assert all(x < 0.05 for x in late), late  # read on the beat (a wake-up may be late)


def test_on_a_beat_the_keepalive_goes_with_a_batch(mosquitto: BrokerAddress, tap_for,
                                                   publish) -> None:
    """keepalive_s 2 on a beat of 0.2 s: each PINGREQ is sent at a batch's
    end, on the beat (not at a wake-up of its own 2 s after the last),
    before the keepalive runs out, and the broker keeps the connection."""
    phase = 0.01
    tap, sink = tap_for(mosquitto, sink=TimedSink(), coalesce_s=0.05, batch_s=0.2,
                        beat_phase_s=phase, keepalive_s=2)
    pings: list[float] = []
    send = tap._send

    def timed(sock, data):
        if data == mqttwire.PINGREQ_PACKET:
            pings.append(time.monotonic())
        send(sock, data)

    tap._send = timed
    pub = publish(mosquitto)
    end = time.monotonic() + 5.0
    while time.monotonic() < end:  # (a batch needs something to read)
        pub.client.publish(EVENT, b"{}")
        time.sleep(0.02)
    assert len(pings) >= 2, pings
    assert all((t - phase) % 0.2 < 0.05 for t in pings), [(t - phase) % 0.2 for t in pings]
    assert all(1.5 < b - a <= 2.0 for a, b in zip(pings, pings[1:])), pings
    assert sink.channel() == [True]


def _voluntary_switches(native_id: int) -> int:
    with open(f"/proc/self/task/{native_id}/status") as f:
        for line in f:
            if line.startswith("voluntary_ctxt_switches:"):
                return int(line.split()[1])
    raise AssertionError("no voluntary_ctxt_switches")


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs /proc")
def test_stamped_by_arrivals_the_tap_wakes_once_a_batch_not_at_every_look(
        mosquitto: BrokerAddress, tap_for, tmp_path) -> None:
    """The point of the ring: with coalesce_s 0.05 and batch_s 0.5 the tap
    looked 20 times a second; stamped by the kernel it sleeps a whole batch
    (2 wake-ups a second, and what a message's arrival ends). The
    messages come from another process, so that no thread of this one
    contends with the tap's."""
    _ring_or_skip()
    import subprocess
    import sys

    sink = TimedSink()
    tap, _ = tap_for(mosquitto, sink=sink, coalesce_s=0.05, batch_s=0.5, arrivals=True)
    script = ("import socket,sys,time\n"
              "from candiag.sources import mqttwire as w\n"
              "s=socket.create_connection((sys.argv[1],int(sys.argv[2])))\n"
              "s.sendall(w.connect('pub-arrivals',10));s.recv(4)\n"
              "end=time.monotonic()+2.5\n"
              "while time.monotonic()<end:\n"
              "  s.sendall(w.publish(sys.argv[3],b'{}'));time.sleep(0.01)\n"
              "s.sendall(w.DISCONNECT_PACKET);s.close()\n")
    pub = subprocess.Popen([sys.executable, "-c", script, mosquitto.host, str(mosquitto.port), EVENT])
    try:
        sink.wait(lambda s: len(s.of("event")) > 20)
        assert tap._thread is not None and tap._thread.native_id is not None
        before, t0 = _voluntary_switches(tap._thread.native_id), time.monotonic()
        time.sleep(1.5)
        per_s = (_voluntary_switches(tap._thread.native_id) - before) / (time.monotonic() - t0)
    finally:
        pub.wait(timeout=WAIT_S)
    assert tap.stamped_by == "arrivals"
    assert per_s < 8, f"{per_s:.1f} wake-ups/s (looks: 20)"
    stamps = [e[1] for e in sink.of("event")]
    assert len(set(stamps)) > len(stamps) / 2  # about one stamp a message (10 ms apart)


def test_a_ring_that_never_saw_the_connection_gives_way_to_looks() -> None:
    """A NAT or a proxy between: the ring sees none of the connection's
    segments (no SYN-ACK). Before the channel is up the tap waits; once up
    it closes the ring and looks instead. A synced ring's marks go to the
    tap within [the mark before, now], each further in the stream."""
    clock = ManualClock(50.0)
    tap = MqttTap("127.0.0.1", 1, [EVENT], [], RecordingSink(), clock=clock,
                  coalesce_s=0.05, batch_s=0.2, arrivals=True)

    class Ring:
        def __init__(self, synced: bool, marks: list) -> None:
            from candiag.sources.arrivals import Coverage

            self.coverage = Coverage()
            self.coverage.isn = 0 if synced else None
            self.marks, self.closed = marks, False

        @property
        def synced(self) -> bool:
            return self.coverage.isn is not None

        def take(self, offset: float) -> list:
            out, self.marks = self.marks, []
            return out

        def close(self) -> None:
            self.closed = True

    blind = Ring(False, [])
    tap._ring = blind
    tap._take_arrivals(up=False)
    assert tap._ring is blind and not blind.closed
    tap._take_arrivals(up=True)
    assert blind.closed and tap._ring is None and tap.stamped_by == "looks"

    seen = Ring(True, [(49.0, 10), (48.5, 20), (51.0, 30), (49.5, 30)])
    tap._ring, tap.stamped_by = seen, None
    tap._take_arrivals(up=True)
    assert tap._ring is seen and tap.stamped_by == "arrivals"
    # never before the mark before it, never after now, only further in the stream
    assert tap._marks == [(49.0, 10), (49.0, 20), (50.0, 30)]


def test_the_horizon_sees_bytes_waiting_below_the_batch_low_water_mark() -> None:
    """While a batch gathers, the tap's socket is readable only past
    SO_RCVLOWAT: the horizon must still see that bytes wait (FIONREAD),
    or a message sitting in the socket would pass for one not sent."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    client = socket.create_connection(server.getsockname())
    peer, _ = server.accept()
    tap = MqttTap("127.0.0.1", 1, [EVENT], [], RecordingSink())
    try:
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, 65536)
        tap._sock = client
        assert tap._socket_empty()
        peer.send(b"0123456789")
        time.sleep(0.02)
        assert not select_readable(client)  # readability says nothing yet
        assert not tap._socket_empty()
    finally:
        tap._sock = None
        for s in (client, peer, server):
            s.close()


def select_readable(sock: socket.socket) -> bool:
    import select

    return bool(select.select([sock], [], [], 0)[0])


def _clusters(times: list[float], gap: float) -> list[float]:
    """The first time of each run of ``times`` less than ``gap`` apart."""
    out: list[float] = []
    for t in times:
        if not out or t - last > gap:
            out.append(t)
        last = t
    return out


@pytest.mark.parametrize("name", ["coalesce_s", "batch_s"])
@pytest.mark.parametrize("value", [-0.1, float("inf"), float("nan")])
def test_bad_coalesce_and_batch_times_are_refused(name: str, value: float) -> None:
    with pytest.raises(AdapterError, match=f"bad {name}: "):
        MqttTap("127.0.0.1", 1, [EVENT], [], RecordingSink(), **{name: value})
