"""The health report as Prometheus metrics (``candiag run --metrics
HOST:PORT``, ``candiag status --openmetrics``).

One pure translation, :func:`families`, from the report object (what
``candiag status --json`` prints) to metric families; the agent's endpoint
and ``status --openmetrics`` both serve it, so they say the same. Names
follow Prometheus' rules: the ``candiag_`` prefix, base units (seconds,
bytes), ``_total`` on counters, ratios 0..1, and labels from the model only
(components, observers, CAN ids the model watches), never from the wire.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable, Iterable, Iterator

from prometheus_client.core import (CounterMetricFamily, GaugeMetricFamily,
                                    HistogramMetricFamily, Metric)
from prometheus_client.exposition import generate_latest, start_wsgi_server
from prometheus_client.registry import CollectorRegistry

from ..errors import CandiagError
from ..model.types import NMTState, ObserverState
from ..observers.busstate import CONTROLLER_STATES, ERROR_CLASSES

logger = logging.getLogger(__name__)

OBSERVER_STATES = tuple(s.value for s in ObserverState)
NMT_STATES = tuple(s.value for s in NMTState)
REPAIR_RESULTS = ("ok", "failed")
#: every class from the start, at 0 until the first: rate() sees the first one
ERROR_CLASS_NAMES = tuple(ERROR_CLASSES.values())


def families(report: dict) -> list[Metric]:
    """The metric families of one health report."""
    out: list[Metric] = []

    def gauge(name: str, doc: str, labels: Iterable[str] = ()) -> GaugeMetricFamily:
        family = GaugeMetricFamily(name, doc, labels=list(labels))
        out.append(family)
        return family

    def counter(name: str, doc: str, labels: Iterable[str] = ()) -> CounterMetricFamily:
        family = CounterMetricFamily(name, doc, labels=list(labels))
        out.append(family)
        return family

    gauge("candiag_healthy", "1 when every observer is ok and the agent is watching, else 0"
          ).add_metric([], 1.0 if report.get("healthy") else 0.0)
    states = gauge("candiag_observer_state", "1 for the state each observer is in, 0 for the others",
                   ["observer", "type", "state"])
    for o in report.get("observers", ()):
        for state in OBSERVER_STATES:
            states.add_metric([o["id"], o["type"], state], 1.0 if o["state"] == state else 0.0)

    agent = report.get("agent") or {}
    abnormal = set(agent.get("abnormal") or ())
    components = report.get("components") or {}
    ab = gauge("candiag_component_abnormal", "1 for a component of the diagnosis being repaired or "
               "not yet recovered, else 0", ["component", "kind"])
    for cid, kind in components.items():
        ab.add_metric([cid, kind], 1.0 if cid in abnormal else 0.0)
    if agent:
        repairs = counter("candiag_repairs", "repairs ended, by the diagnosed component and result",
                          ["component", "result"])
        done = agent.get("repairs") or {}
        for cid in components:
            for result in REPAIR_RESULTS:
                repairs.add_metric([cid, result], float((done.get(cid) or {}).get(result, 0)))
        counter("candiag_diagnoses", "diagnoses run").add_metric([], float(agent.get("diagnoses", 0)))
        if agent.get("loop_lag_s") is not None:
            gauge("candiag_agent_loop_lag_seconds", "how late the agent's loop woke last, past "
                  "its wait").add_metric([], float(agent["loop_lag_s"]))

    _buses(report.get("buses", ()), gauge, counter, out)
    _nodes(report.get("nodes", ()), gauge, counter)
    _services(report.get("services", ()), gauge, counter)
    connected = gauge("candiag_channel_connected", "1 while the tap is connected to the broker",
                      ["broker"])
    for broker, channel in sorted((report.get("channel") or {}).items()):
        connected.add_metric([broker], 1.0 if channel.get("connected") else 0.0)
    return out


def _buses(buses: Iterable[dict], gauge: Callable, counter: Callable, out: list[Metric]) -> None:
    frames = counter("candiag_can_frames", "frames seen on the bus (error frames apart)", ["bus"])
    bits = counter("candiag_can_bits", "bits on the wire, estimated (for the load over a window)",
                   ["bus"])
    bitrate = gauge("candiag_can_bitrate_bits_per_second", "the bus's bit rate", ["bus"])
    load = gauge("candiag_can_bus_load_ratio", "bus load since the agent started (0..1)", ["bus"])
    errors = counter("candiag_can_error_frames", "error frames by class (linux/can/error.h)",
                     ["bus", "class"])
    state = gauge("candiag_can_bus_state", "1 for the CAN controller's state, 0 for the others",
                  ["bus", "state"])
    gaps = HistogramMetricFamily("candiag_can_frame_gap_seconds",
                                 "gaps between frames of each CAN id the model watches",
                                 labels=["bus", "id"])
    out.append(gaps)
    for b in buses:
        bus = b["id"]
        bitrate.add_metric([bus], float(b["bitrate"]))
        if "frames" in b:
            frames.add_metric([bus], float(b["frames"]))
            bits.add_metric([bus], float(b.get("bits", 0)))
            load.add_metric([bus], b["load_percent"] / 100.0)
        if "frames" in b:
            seen = b.get("error_frames_by_class_total") or {}
            for cls in (*ERROR_CLASS_NAMES, *sorted(set(seen) - set(ERROR_CLASS_NAMES))):
                errors.add_metric([bus, cls], float(seen.get(cls, 0)))
        current = b.get("controller_state")
        if current is not None:
            for name in CONTROLLER_STATES:
                state.add_metric([bus, name], 1.0 if name == current else 0.0)
        for entry in b.get("ids") or ():
            hist = entry.get("gap_histogram")
            if hist:
                buckets = [(_bound(le), float(n)) for le, n in hist["buckets"]]
                gaps.add_metric([bus, entry["id"]], buckets, hist["sum_s"])


def _bound(le: Any) -> str:
    return le if isinstance(le, str) else repr(float(le))


def _nodes(nodes: Iterable[dict], gauge: Callable, counter: Callable) -> None:
    age = gauge("candiag_canopen_heartbeat_age_seconds", "time since the node's last heartbeat",
                ["node"])
    nmt = gauge("candiag_canopen_nmt_state", "1 for the NMT state of the node's last heartbeat, "
                "0 for the others", ["node", "state"])
    emcy = counter("candiag_canopen_emcy", "emergency messages since the observer's last reset",
                   ["node"])
    for n in nodes:
        node = n["id"]
        if n.get("heartbeat_age_s") is not None:
            age.add_metric([node], float(n["heartbeat_age_s"]))
        if "nmt_state" in n:
            for name in NMT_STATES:
                nmt.add_metric([node, name], 1.0 if n["nmt_state"] == name else 0.0)
        if n.get("emcy_count") is not None:
            emcy.add_metric([node], float(n["emcy_count"]))


def _services(services: Iterable[dict], gauge: Callable, counter: Callable) -> None:
    cpu = counter("candiag_service_cpu_seconds", "CPU time of the service's process", ["service"])
    rss = gauge("candiag_service_rss_bytes", "resident memory of the service's process",
                ["service"])
    for s in services:
        if s.get("cpu_s") is not None:
            cpu.add_metric([s["id"]], float(s["cpu_s"]))
        if s.get("rss_bytes") is not None:
            rss.add_metric([s["id"]], float(s["rss_bytes"]))


class ReportCollector:
    """A prometheus_client collector over a callable that returns the report."""

    def __init__(self, report: Callable[[], dict]) -> None:
        self._report = report

    def collect(self) -> Iterator[Metric]:
        yield from families(self._report())


def registry_for(report: Callable[[], dict]) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ReportCollector(report))
    return registry


def exposition(report: dict) -> str:
    """The report in Prometheus' text format (node_exporter's textfile
    collector reads it)."""
    return generate_latest(registry_for(lambda: report)).decode()


class MetricsServer:
    """The agent's HTTP endpoint (``/metrics``, any path): Prometheus text,
    or OpenMetrics when the scraper asks for it. A thread of its own; each
    scrape builds the report once."""

    def __init__(self, host: str, port: int, report: Callable[[], dict]) -> None:
        self.host, self.port = host, port
        self.registry = registry_for(report)
        self._server: Any = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        try:
            self._server, self._thread = start_wsgi_server(self.port, self.host, self.registry)
        except OSError as exc:
            raise CandiagError(f"cannot serve metrics on {self.host}:{self.port}: "
                               f"{exc.strerror or exc}") from exc
        self.port = self._server.server_port  # the one chosen where 0 was asked

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
