"""MQTT tap throughput: messages per second the tap delivers to its sink
from one local publisher.

    .venv/bin/python benchmarks/mqtt_tap.py [--seconds 3] [--broker mosquitto|amqtt]
                                            [--paced 1000] [--runs events,calls,paced,cpu]
                                            [--cpu-rate 200] [--cpu-seconds 10]
                                            [--coalesce 0,0.02] [--batch 0.2]
                                            [--stamps looks,arrivals] [--json]

A broker is started on 127.0.0.1 (candiag.sources.broker: mosquitto, or
amqtt where there is none). One paho publisher, in a process of its own,
sends QoS 0 messages for ``--seconds``: as fast as it can in bursts of
``--burst`` (waiting for the last of each burst to be written, so paho's
queue stays bounded), first events on one event topic, then call requests
(JSON with an id) on one call; then events paced at ``--paced`` per second
for the latency at a load the tap keeps up with. The sink counts and, for
every 100th event, records the latency from the publisher's
``time.monotonic()`` in the payload to the sink's ``now`` (one monotonic
clock for the whole machine). Reported per run: sent, delivered (QoS 0: a
broker may drop under overload), delivered/s from the first send to the
last delivery, latency p50/p99 (under saturation this is queueing).

The ``cpu`` run is the robot's load: the topics the robot model's observers
name (``models/robot.yaml``: its events and both topics of its calls, a
request then its response), published round-robin at a steady
``--cpu-rate`` messages/s, once per ``--coalesce`` value. After one second
of warm-up, the tap's thread (the one thread ``start()`` adds) is measured
for ``--cpu-seconds`` on its own CPU clock (``pthread_getcpuclockid``, the
clock ``time.thread_time`` reads inside the thread): its CPU time over the
wall time, in % of one core. With ``--batch`` (the agent: 0.2 s, with
``--coalesce 0.05``) the tap reads only every ``--batch`` seconds, its
messages stamped once per ``--stamps`` mode: by looks every ``coalesce``
(FIONREAD), or by the kernel's arrival of each segment (a packet ring: needs
root); the latency is then the stamps' error, from the publish to the stamp.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import paho.mqtt.client as paho  # noqa: E402
from paho.mqtt.enums import CallbackAPIVersion  # noqa: E402

from candiag.model import load_model  # noqa: E402
from candiag.sources.broker import make_broker  # noqa: E402
from candiag.sources.channel import watched_topics  # noqa: E402
from candiag.sources.mqtt import MqttTap  # noqa: E402

EVENT = "bench/event/tick"
CALL = "bench/call/step"
SAMPLE_EVERY = 100
ROBOT_MODEL = Path(__file__).resolve().parents[1] / "models" / "robot.yaml"
WARMUP_S = 1.0


class CountingSink:
    def __init__(self) -> None:
        self.delivered = 0
        self.latencies: list[float] = []
        self.last_at = 0.0
        self.up = threading.Event()

    def _count(self, now: float, payload: bytes | None) -> None:
        self.delivered += 1
        self.last_at = now
        if payload is not None and self.delivered % SAMPLE_EVERY == 0:
            self.latencies.append(now - json.loads(payload)["t"])

    def on_event(self, now: float, topic: str, payload: bytes) -> None:
        self._count(now, payload)

    def on_call_request(self, now: float, topic: str, corr_id: object) -> None:
        self._count(now, None)

    def on_call_response(self, now: float, topic: str, corr_id: object) -> None:
        self._count(now, None)

    def on_channel(self, now: float, connected: bool, reason: str) -> None:
        if connected:
            self.up.set()

    def on_malformed(self, now: float, topic: str, reason: str) -> None:
        raise AssertionError(f"malformed: {topic} {reason}")


@contextlib.contextmanager
def _publisher(host: str, port: int) -> Iterator[paho.Client]:
    """A connected paho client with its network loop running."""
    pub = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
    pub.connect(host, port)
    pub.loop_start()
    try:
        yield pub
    finally:
        pub.disconnect()
        pub.loop_stop()


def publish(host: str, port: int, topic: str, seconds: float, burst: int, rate: float,
            out: "multiprocessing.Queue[tuple[int, float, float]]") -> None:
    """The publisher process: bursts as fast as it can (``rate`` 0) or
    paced at ``rate`` messages/s; reports (sent, start, end)."""
    with _publisher(host, port) as pub:
        sent = 0
        t0 = time.monotonic()
        end = t0 + seconds
        while (now := time.monotonic()) < end:
            if rate:
                due = t0 + sent / rate
                if due > now:
                    time.sleep(due - now)
            info = None
            for _ in range(1 if rate else burst):
                info = pub.publish(topic, json.dumps({"id": sent, "t": time.monotonic()}))
                sent += 1
            assert info is not None
            info.wait_for_publish(10)
        t1 = time.monotonic()
    out.put((sent, t0, t1))


def publish_mix(host: str, port: int, topics: list[tuple[str, bool]], seconds: float,
                rate: float, out: "multiprocessing.Queue[tuple[int, float, float]]") -> None:
    """The publisher process of the ``cpu`` run: ``topics`` (topic, is a
    call message) round-robin at ``rate`` messages/s, robot-like JSON."""
    with _publisher(host, port) as pub:
        sent = 0
        t0 = time.monotonic()
        end = t0 + seconds
        while (now := time.monotonic()) < end:
            due = t0 + sent / rate
            if due > now:
                time.sleep(due - now)
            topic, is_call = topics[sent % len(topics)]
            doc: dict[str, object] = {"seq": sent, "t": time.monotonic(), "v": 0.25, "w": -0.1}
            if is_call:
                doc["id"] = f"bench-{sent // 2}"
            pub.publish(topic, json.dumps(doc)).wait_for_publish(10)
            sent += 1
        t1 = time.monotonic()
    out.put((sent, t0, t1))


def thread_cpu_s(threads: list[threading.Thread]) -> float:
    """CPU seconds the ``threads`` have used, on their own clocks."""
    total = 0.0
    for thread in threads:
        assert thread.ident is not None
        total += time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
    return total


def run_cpu(host: str, port: int, seconds: float, rate: float,
            coalesce_s: float, batch_s: float = 0.0,
            stamps: str | None = None) -> dict[str, object]:
    """The robot's topics at a steady ``rate``: the tap thread's CPU."""
    model = load_model(ROBOT_MODEL)
    events, calls = watched_topics(model, broker="mqtt")
    topics = [(topic, False) for topic in events]
    for call in calls:
        topics += [(call + "/request", True), (call + "/response", True)]
    sink = CountingSink()
    before = set(threading.enumerate())
    kwargs: dict[str, object] = {"coalesce_s": coalesce_s} if coalesce_s else {}
    if batch_s and coalesce_s:
        kwargs.update(batch_s=batch_s, arrivals=stamps == "arrivals")
    tap = MqttTap(host, port, events, calls, sink, **kwargs)
    tap.start()
    if not sink.up.wait(10):
        raise SystemExit("the tap did not come up")
    threads = [t for t in threading.enumerate() if t not in before]
    out: multiprocessing.Queue[tuple[int, float, float]] = multiprocessing.Queue()
    proc = multiprocessing.Process(target=publish_mix, args=(
        host, port, topics, WARMUP_S + seconds + 0.5, rate, out))
    proc.start()
    time.sleep(WARMUP_S)
    cpu0, wall0, n0 = thread_cpu_s(threads), time.monotonic(), sink.delivered
    time.sleep(seconds)
    cpu1, wall1, n1 = thread_cpu_s(threads), time.monotonic(), sink.delivered
    sent, _t0, _t1 = out.get(timeout=seconds + 30)
    proc.join()
    deadline = time.monotonic() + 2
    while sink.delivered < sent and time.monotonic() < deadline:
        time.sleep(0.01)
    stats = tap.stats()
    stamped_by = tap.stamped_by
    tap.stop()
    lat = sorted(sink.latencies)
    result: dict[str, object] = {
        "kind": f"robot mix at {rate:g}/s" + (f", coalesce {coalesce_s:g} s" if coalesce_s else "")
                + (f", batch {batch_s:g} s stamped by {tap.stamped_by}" if "batch_s" in kwargs else ""),
        "sent": sent, "delivered": sink.delivered, "threads": len(threads),
        "measured_s": round(wall1 - wall0, 3), "measured_messages": n1 - n0,
        "cpu_percent": round((cpu1 - cpu0) / (wall1 - wall0) * 100, 3),
        "sink_errors": stats["sink_errors"], "malformed": stats["malformed"],
        "stamped_by": stamped_by,
    }
    if lat:
        result["latency_p50_ms"] = round(statistics.median(lat) * 1e3, 2)
        result["latency_p99_ms"] = round(lat[min(len(lat) - 1, int(len(lat) * 0.99))] * 1e3, 2)
    return result


def run(host: str, port: int, kind: str, seconds: float, burst: int,
        rate: float = 0.0) -> dict[str, object]:
    sink = CountingSink()
    # a topic per run: a broker's backlog from the run before is not counted
    run_id = f"/{kind}-{int(rate)}"
    events, calls = ([EVENT + run_id], []) if kind == "events" else ([], [CALL + run_id])
    topic = events[0] if kind == "events" else calls[0] + "/request"
    tap = MqttTap(host, port, events, calls, sink)
    tap.start()
    if not sink.up.wait(10):
        raise SystemExit("the tap did not come up")
    out: multiprocessing.Queue[tuple[int, float, float]] = multiprocessing.Queue()
    proc = multiprocessing.Process(target=publish,
                                   args=(host, port, topic, seconds, burst, rate, out))
    proc.start()
    sent, t0, t1 = out.get(timeout=seconds + 30)
    proc.join()
    # the tail: until all arrived or nothing arrived for 0.5 s (at most 10 s)
    last, quiet_since = -1, time.monotonic()
    drain_end = time.monotonic() + 10
    while time.monotonic() < drain_end and sink.delivered < sent:
        if sink.delivered != last:
            last, quiet_since = sink.delivered, time.monotonic()
        elif time.monotonic() - quiet_since > 0.5:
            break
        time.sleep(0.01)
    stats = tap.stats()
    tap.stop()
    span = max(sink.last_at - t0, t1 - t0)
    lat = sorted(sink.latencies)
    result: dict[str, object] = {
        "kind": kind + (f" at {rate:g}/s" if rate else ""), "sent": sent,
        "delivered": sink.delivered, "span_s": round(span, 3),
        "delivered_per_s": round(sink.delivered / span),
        "sink_errors": stats["sink_errors"], "malformed": stats["malformed"],
        "stamped_by": stamped_by,
    }
    if lat:
        result["latency_p50_ms"] = round(statistics.median(lat) * 1e3, 2)
        result["latency_p99_ms"] = round(lat[min(len(lat) - 1, int(len(lat) * 0.99))] * 1e3, 2)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--burst", type=int, default=200)
    parser.add_argument("--broker", choices=["mosquitto", "amqtt"])
    parser.add_argument("--paced", type=float, default=1000.0,
                        help="rate (messages/s) of the latency run")
    parser.add_argument("--runs", default="events,calls,paced,cpu",
                        help="which runs, in order (comma-separated: events, calls, paced, cpu)")
    parser.add_argument("--cpu-rate", type=float, default=200.0,
                        help="rate (messages/s) of the cpu run")
    parser.add_argument("--cpu-seconds", type=float, default=10.0,
                        help="how long the cpu run measures")
    parser.add_argument("--coalesce", default="0,0.02",
                        help="the tap's coalesce_s for the cpu run (comma-separated; one run each)")
    parser.add_argument("--batch", type=float, default=0.0,
                        help="the tap's batch_s for the cpu run (the agent: 0.2 with --coalesce 0.05)")
    parser.add_argument("--stamps", default="looks,arrivals",
                        help="with --batch: how the batches are stamped (comma-separated)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    unknown = set(args.runs.split(",")) - {"events", "calls", "paced", "cpu"}
    if unknown:
        parser.error(f"unknown runs: {', '.join(sorted(unknown))}")
    prefer = (args.broker,) if args.broker else ("mosquitto", "amqtt")
    broker = make_broker(prefer=prefer)
    with broker:
        results = []
        for name in args.runs.split(","):
            if name == "paced":
                results.append(run(broker.host, broker.port, "events", args.seconds,
                                   args.burst, rate=args.paced))
            elif name == "cpu":
                for coalesce_s in (float(c) for c in args.coalesce.split(",")):
                    modes = args.stamps.split(",") if args.batch and coalesce_s else [None]
                    for stamps in modes:
                        results.append(run_cpu(broker.host, broker.port, args.cpu_seconds,
                                               args.cpu_rate, coalesce_s, args.batch, stamps))
            else:
                results.append(run(broker.host, broker.port, name, args.seconds, args.burst))
    if args.json:
        print(json.dumps({"broker": broker.name, "results": results}, indent=2))
        return 0
    print(f"broker: {broker.name} on 127.0.0.1, one publisher, QoS 0, {args.seconds} s each")
    for r in results:
        latency = (f"  latency p50={r['latency_p50_ms']} ms p99={r['latency_p99_ms']} ms"
                   if "latency_p50_ms" in r else "")
        if "cpu_percent" in r:
            print(f"{r['kind']} sent={r['sent']} delivered={r['delivered']} "
                  f"-> tap thread {r['cpu_percent']:.2f} % of a core "
                  f"({r['measured_messages']} messages in {r['measured_s']} s){latency}")
            continue
        print(f"{r['kind']:15s} sent={r['sent']} delivered={r['delivered']} "
              f"-> {r['delivered_per_s']} msg/s{latency}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
