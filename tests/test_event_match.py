"""What a valid event looks like: an observer's ``match``. A message that
does not match is counted as malformed, never as the event, so a stray
publisher on the topic cannot hide a dead producer."""

from __future__ import annotations

import json
import textwrap
import threading

import pytest

from candiag.agent.wiring import ObserverSink
from candiag.model import parse_model
from candiag.model.types import ObserverState
from candiag.monitor import Monitor
from candiag.sources.channel import event_mismatch
from candiag.sources.mqtt import MqttTap

from .mqtt_fixtures import BrokerAddress, mosquitto  # noqa: F401  (fixture)
from .test_mqtt_tap import Publisher, poll

MODEL = textwrap.dedent("""\
    brokers: {mqtt: {host: 127.0.0.1, port: 1883}}
    services: {Motion: {run: [m]}, Vision: {run: [v]}, WM: {run: [w]}}
    connections:
      MotionDelta: {type: event, from: Motion, to: [WM], via: mqtt, topic: %(topic)s/md}
      Seen: {type: event, from: Vision, to: [WM], via: mqtt, topic: %(topic)s/seen}
      World: {type: event, from: WM, to: [], via: mqtt, topic: %(topic)s/world}
    observers:
      md: {type: periodic_event, event: MotionDelta, max_gap_ms: 150, match: {source: Motion}}
      md_any: {type: periodic_event, event: MotionDelta, max_gap_ms: 150}
      world: {type: conditional_event, event: World, after: Seen, within_ms: 100, match: [seq]}
    """)


@pytest.mark.parametrize("payload, match, reason", [
    (b'{"source": "Motion", "dx": 1}', {"source": "Motion"}, None),
    (b'{"source": "Motion", "seq": 4}', ["seq"], None),
    (b'{"source": "Sonar"}', {"source": "Motion"}, 'source is "Sonar", expected "Motion"'),
    (b'{"dx": 1}', {"source": "Motion"}, "no source"),
    (b'{"dx": 1}', ["seq"], "no seq"),
    (b'{"on": 1}', {"on": True}, "on is 1, expected true"),
    (b'{"n": 1.0}', {"n": 1}, None),
    (b"hello", {"source": "Motion"}, "not JSON: Expecting value: line 1 column 1 (char 0)"),
    (b"[1]", ["seq"], "not a JSON object: list"),
])
def test_event_mismatch_says_why(payload, match, reason):
    assert event_mismatch(payload, match) == reason


def _sink(topic: str = "t"):
    model = parse_model(MODEL % {"topic": topic}, "m.yaml")
    monitor = Monitor(model, 0.5)
    monitor.reset(0.0)
    return model, monitor, ObserverSink(model, monitor.logics, threading.Lock(), "mqtt")


def test_a_stray_publisher_does_not_hide_a_dead_producer(caplog):
    """Fake clock: Motion publishes until 1.0 s, then only a stray client
    does; the observer with a match sees Motion stop, the one without is
    fooled (as every observer was before)."""
    _model, monitor, sink = _sink()
    t = 0.0
    while t < 2.0:
        t = round(t + 0.05, 3)
        if t <= 1.0:
            sink.on_event(t, "t/md", json.dumps({"source": "Motion", "dx": t}).encode())
        sink.on_event(t, "t/md", b'{"dx": 0}')  # the stray one, every 50 ms
        monitor.tick(t)
        if t == 1.0:
            assert monitor.states()["md"] is ObserverState.OK
    states = monitor.states()
    assert states["md"] is ObserverState.VIOLATED
    assert states["md_any"] is ObserverState.OK
    assert sink.malformed == 40  # once a stray message, though one observer took it
    warnings = [r.getMessage() for r in caplog.records if r.name == "candiag.agent.wiring"]
    assert warnings == ["event not matching: broker=mqtt observer=md topic=t/md reason=no source"
                        " (counted as malformed, not as the event; further ones at DEBUG)"]


def test_a_conditional_observer_takes_only_a_matching_answer():
    _model, monitor, sink = _sink()
    sink.on_event(1.0, "t/seen", b"{}")  # the trigger: any payload
    sink.on_event(1.02, "t/world", b'{"no": "seq"}')  # not the answer
    monitor.tick(1.2)
    assert monitor.states()["world"] is ObserverState.VIOLATED
    sink.on_event(2.0, "t/seen", b"{}")
    sink.on_event(2.02, "t/world", b'{"seq": 7}')  # (answers the trigger at 1.0 too: late)
    sink.on_event(3.0, "t/seen", b"{}")
    sink.on_event(3.02, "t/world", b'{"seq": 8}')
    monitor.tick(3.05)
    assert monitor.states()["world"] is ObserverState.OK
    assert sink.malformed == 1


def test_through_the_tap_a_message_that_does_not_match_is_malformed(mosquitto: BrokerAddress,
                                                                  request):
    """The real tap on a real broker feeds the sink the payload as sent."""
    topic = f"test/{request.node.name}"
    _model, monitor, sink = _sink(topic)
    tap = MqttTap(mosquitto.host, mosquitto.port, [f"{topic}/md"], [], sink,
                  reconnect_min_s=0.05, reconnect_max_s=0.4)
    tap.start()
    pub = Publisher(mosquitto.host, mosquitto.port)
    try:
        poll(lambda: sink.connected is True, what="the tap up")
        pub.send(f"{topic}/md", b'{"source": "Sonar"}')
        pub.send(f"{topic}/md", b'{"source": "Motion"}')
        poll(lambda: tap.stats()["events"] == 2, what="both messages")
        assert sink.malformed == 1
        assert monitor.logics["md"].count == 1 and monitor.logics["md_any"].count == 2
    finally:
        pub.close()
        tap.stop()


def test_a_gap_of_the_taps_making_resets_the_brokers_observers_only():
    """What the observers made of a loss the tap caused is no evidence: they
    are reset (unknown, watching afresh) and the agent hears of it."""
    model = parse_model(MODEL % {"topic": "t"} + "  other: {type: alive, service: WM}\n",
                        "m.yaml")
    monitor = Monitor(model, 0.5)
    monitor.reset(0.0)
    reports = []
    sink = ObserverSink(model, monitor.logics, threading.Lock(), "mqtt",
                        on_report=lambda verb, fields: reports.append((verb, fields)),
                        monitor=monitor)
    monitor.tick(1.0)  # no MotionDelta for 1 s: violated
    assert monitor.states()["md"] is ObserverState.VIOLATED
    sink.on_gap(1.0, "tap failed")
    states = monitor.states()
    assert {o: states[o] for o in ("md", "md_any", "world")} == \
        dict.fromkeys(("md", "md_any", "world"), ObserverState.UNKNOWN)
    assert monitor.logics["md"].started == 1.0 and monitor.logics["other"].started == 0.0
    assert reports == [("channel gap", {"broker": "mqtt", "reason": "tap failed",
                                        "reset": ["md", "md_any", "world"]})]
