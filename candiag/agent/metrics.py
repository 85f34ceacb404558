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

import gzip
import logging
import math
import re
import socket
import threading
from functools import partial
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from typing import Any, Callable, Iterable
from urllib.parse import parse_qs, unquote, urlsplit

from prometheus_client.core import (CounterMetricFamily, GaugeMetricFamily,
                                    HistogramMetricFamily, Metric)
from prometheus_client.exposition import choose_encoder, generate_latest, gzip_accepted
from prometheus_client.openmetrics.exposition import ALLOWUTF8, UNDERSCORES
from prometheus_client.openmetrics.exposition import generate_latest as om_generate_latest
from prometheus_client.registry import CollectorRegistry
from prometheus_client.utils import floatToGoString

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


def exposition(report: dict) -> str:
    """The report in Prometheus' text format (node_exporter's textfile
    collector reads it)."""
    return render(families(report)).decode()


#: a name that every escaping scheme of prometheus_client's underscores and
#: allow-utf-8 leaves as it is (no ':' either: OpenMetrics' sample names
#: are escaped as label names); every name of :func:`families` is one
_PLAIN_NAME = re.compile(r"[a-zA-Z_][a-zA-Z0-9_]*\Z")
_RENDERED_TYPES = ("gauge", "counter", "histogram")
_VALUES = {0.0: "0.0", 1.0: "1.0"}  # most samples (one-hot states; -0.0 is not "0.0")


class Exposition:
    """Writes what prometheus_client's ``generate_latest`` writes for
    metric families (Prometheus' text format 0.0.4, or OpenMetrics 1.0.0;
    names escaped with underscores), byte for byte, at a fraction of its
    cost: OpenMetrics' writer escapes every sample's name a character at a
    time (2.6 ms a scrape of the robot, against 0.2-0.4 ms here).

    For what :func:`families` makes (gauges, counters, histograms; plain
    names; no units, timestamps or exemplars); anything else goes through
    prometheus_client's writer itself. It keeps each series' line up to its
    value from one rendering to the next (a scrape names the series the
    last one did, only the values are new), at most ``max_series`` of them.
    tests/test_metrics_render.py holds it against prometheus_client."""

    def __init__(self, max_series: int = 10_000) -> None:
        self.max_series = max_series
        self._prefixes: dict[tuple, str] = {}  # (sample name, label names, values) -> line start

    def render(self, metrics: Iterable[Metric], openmetrics: bool = False) -> bytes:
        metrics = list(metrics)
        if not all(m.type in _RENDERED_TYPES and not m.unit and _PLAIN_NAME.match(m.name)
                   for m in metrics):
            return _by_library(om_generate_latest if openmetrics else generate_latest, metrics)
        prefixes = self._prefixes
        if len(prefixes) > self.max_series:
            prefixes.clear()
        out: list[str] = []
        for m in metrics:
            name, doc = m.name, m.documentation.replace("\\", r"\\").replace("\n", r"\n")
            if openmetrics:
                doc = doc.replace('"', r'\"')
            elif m.type == "counter":
                name += "_total"
            out.append(f"# HELP {name} {doc}\n# TYPE {name} {m.type}\n")
            for s in m.samples:
                if s.timestamp is not None or s.exemplar is not None:
                    return _by_library(om_generate_latest if openmetrics else generate_latest,
                                       metrics)
                labels = s.labels
                key = (s.name, *labels, *labels.values())
                prefix = prefixes.get(key)
                if prefix is None:
                    prefix = prefixes[key] = _line_start(s.name, labels)
                value = _VALUES.get(s.value)
                if value is None or (value == "0.0" and math.copysign(1.0, s.value) < 0):
                    value = floatToGoString(s.value)
                out.append(prefix + value + "\n")
        if openmetrics:
            out.append("# EOF\n")
        return "".join(out).encode()


def _line_start(name: str, labels: dict[str, str]) -> str:
    if not labels:
        return name + " "
    text = ",".join(['{}="{}"'.format(k, v.replace("\\", r"\\").replace("\n", r"\n")
                                       .replace('"', r'\"'))
                     for k, v in sorted(labels.items())])
    return f"{name}{{{text}}} "


def render(metrics: Iterable[Metric], openmetrics: bool = False) -> bytes:
    """``metrics`` as prometheus_client writes them (:class:`Exposition`)."""
    return Exposition().render(metrics, openmetrics)


def _by_library(encoder: Callable, metrics: list[Metric]) -> bytes:
    """``encoder``, one of prometheus_client's, on ``metrics``."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Families(metrics))
    return encoder(registry)


class _Families:
    def __init__(self, metrics: list[Metric]) -> None:
        self._metrics = metrics

    def collect(self) -> list[Metric]:
        return self._metrics


#: a connection that has not sent its request by then is dropped (one
#: scrape at a time: a client that connects and says nothing holds the
#: next one up this long at most)
REQUEST_TIMEOUT_S = 2.0
#: gzip where the scraper accepts it (Prometheus does), at level 1: a
#: tenth of level 9's CPU (0.04 ms against 0.5 ms for the robot's 22 KB)
#: for a few hundred bytes more on the wire
GZIP_LEVEL = 1


def answer(report: Callable[[], dict], path: str, accept: str | None, accept_encoding: str | None,
           writer: Exposition | None = None) -> tuple[HTTPStatus, list[tuple[str, str]], bytes]:
    """The answer to a GET of ``path``: what prometheus_client's WSGI app
    answers (any path; ``/favicon.ico`` empty; ``name[]`` selects samples;
    the format from the Accept header, gzip where accepted). Where that app
    answered ``name[]`` with nothing (its registry could not see the
    collector's names), this selects those samples."""
    url = urlsplit(path)
    if unquote(url.path) == "/favicon.ico":
        return HTTPStatus.OK, [], b""
    encoder, content_type = choose_encoder(accept or "")
    metrics = families(report())
    names = parse_qs(url.query).get("name[]")
    if names:
        metrics = [m for m in map(partial(_restricted, set(names)), metrics) if m is not None]
    body = _encode(encoder, metrics, writer or Exposition())
    headers = [("Content-Type", content_type)]
    if gzip_accepted(accept_encoding or ""):
        body = gzip.compress(body, compresslevel=GZIP_LEVEL)
        headers.append(("Content-Encoding", "gzip"))
    return HTTPStatus.OK, headers, body


def _restricted(names: set[str], metric: Metric) -> Metric | None:
    samples = [s for s in metric.samples if s.name in names]
    if not samples:
        return None
    out = Metric(metric.name, metric.documentation, metric.type)
    out.samples = samples
    return out


def _encode(encoder: Callable, metrics: list[Metric], writer: Exposition) -> bytes:
    """``encoder`` (prometheus_client's choice for the Accept header) on
    ``metrics``: by ``writer`` where it writes the same bytes (text or
    OpenMetrics, underscores or allow-utf-8 escaping, which leave plain
    names alone), else by ``encoder`` itself."""
    func, options = getattr(encoder, "func", encoder), getattr(encoder, "keywords", {})
    if options.get("escaping", UNDERSCORES) in (UNDERSCORES, ALLOWUTF8) \
            and set(options) <= {"escaping", "version"}:
        if func is generate_latest and "version" not in options:
            return writer.render(metrics)
        if func is om_generate_latest:
            return writer.render(metrics, openmetrics=True)
    return _by_library(encoder, metrics)


class _Handler(BaseHTTPRequestHandler):
    """One HTTP/1.0 request: the connection closes after the answer (a
    kept-alive one would hold the only serving thread between scrapes)."""

    server_version = "candiag"
    disable_nagle_algorithm = True  # the body right after the headers, not at their ACK
    report: Callable[[], dict]
    exposition: Exposition

    def do_GET(self) -> None:  # noqa: N802 - http.server's names
        try:
            status, headers, body = answer(self.report, self.path, self.headers.get("Accept"),
                                           self.headers.get("Accept-Encoding"), self.exposition)
        except Exception:  # noqa: BLE001 - a failed scrape must not end the endpoint
            logger.exception("metrics scrape failed")
            self.send_error(HTTPStatus.INTERNAL_SERVER_ERROR)
            return
        self._send(status, headers, body)

    def do_OPTIONS(self) -> None:  # noqa: N802
        self._send(HTTPStatus.OK, [("Allow", "OPTIONS,GET")], b"")

    def __getattr__(self, name: str) -> Any:
        if name.startswith("do_"):  # any other method, as prometheus_client answers it
            return self._not_allowed
        raise AttributeError(name)

    def _not_allowed(self) -> None:
        self._send(HTTPStatus.METHOD_NOT_ALLOWED, [("Allow", "OPTIONS,GET")],
                   f"# HTTP 405 Method Not Allowed: {self.command}; use OPTIONS or GET\n".encode())

    def _send(self, status: HTTPStatus, headers: list[tuple[str, str]], body: bytes) -> None:
        self.send_response(status)
        for key, value in headers:
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        logger.debug("metrics: %s " + format, self.address_string(), *args)


class MetricsServer:
    """The agent's HTTP endpoint (``/metrics``, any path): Prometheus text,
    or OpenMetrics when the scraper asks for it. One thread of its own,
    asleep in ``accept`` between scrapes (no poll, no thread per request);
    each scrape builds the report once and writes it (:class:`Exposition`)."""

    def __init__(self, host: str, port: int, report: Callable[[], dict], *,
                 request_timeout_s: float = REQUEST_TIMEOUT_S) -> None:
        self.host, self.port = host, port
        self._handler = type("Handler", (_Handler,), {"report": staticmethod(report),
                                                      "exposition": Exposition(),
                                                      "timeout": request_timeout_s})
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

    def start(self) -> None:
        try:
            family, _, _, _, address = socket.getaddrinfo(
                self.host, self.port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
            sock = socket.socket(family, socket.SOCK_STREAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(address)
                sock.listen(16)
            except OSError:
                sock.close()
                raise
        except OSError as exc:
            raise CandiagError(f"cannot serve metrics on {self.host}:{self.port}: "
                               f"{exc.strerror or exc}") from exc
        self._sock = sock
        self._stopping.clear()
        self.port = sock.getsockname()[1]  # the one chosen where 0 was asked
        self._thread = threading.Thread(target=self._serve, args=(sock,), name="metrics",
                                        daemon=True)
        self._thread.start()

    def _serve(self, sock: socket.socket) -> None:
        while True:
            try:
                conn, peer = sock.accept()
            except OSError as exc:
                if self._stopping.is_set():
                    return
                logger.warning("metrics accept failed: error=%s", exc)
                self._stopping.wait(1.0)  # (out of file descriptors: not a busy loop)
                continue
            try:
                self._handler(conn, peer, self)
                conn.shutdown(socket.SHUT_WR)
            except OSError as exc:  # the scraper went away
                logger.debug("metrics connection failed: peer=%s error=%s", peer, exc)
            except Exception:  # noqa: BLE001 - one bad request must not end the endpoint
                logger.exception("metrics request failed: peer=%s", peer)
            finally:
                conn.close()

    def stop(self) -> None:
        if self._sock is not None:
            self._stopping.set()
            try:
                self._sock.shutdown(socket.SHUT_RDWR)  # ends the accept (Linux)
            except OSError:
                pass
            self._sock.close()
            self._sock = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
