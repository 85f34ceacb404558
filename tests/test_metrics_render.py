"""The agent's own exposition writer and HTTP endpoint against
prometheus_client's: the same bytes for every report and every format a
scraper can ask for, and the same answers to what else an HTTP client may
send (OPTIONS, other methods, ``/favicon.ico``, ``name[]``, gzip); a silent
connection or a failing report does not end the endpoint.

Reports come from the real :class:`Agent` of models/robot.yaml (fake clock,
frames through its own router, as tests/test_metrics.py feeds them), and one
is made hostile by hand: label values with quotes, backslashes, newlines
and non-ASCII, values that Go writes with an exponent, -0.0, NaN, infinity.
"""

from __future__ import annotations

import copy
import gzip
import http.client
import socket
import threading

import can
import pytest
from prometheus_client.exposition import choose_encoder, generate_latest
from prometheus_client.openmetrics.exposition import generate_latest as om_generate_latest
from prometheus_client.registry import CollectorRegistry

from candiag.agent.metrics import Exposition, MetricsServer, _Families, answer, families, render

from .test_metrics import _agent, feed

#: what scrapers send: Prometheus 2.x and 3.x, curl, a browser, text 1.0.0 and
#: the escaping schemes (dots and values are prometheus_client's to write)
ACCEPTS = [
    None, "", "*/*", "text/html,application/xhtml+xml,*/*;q=0.8",
    "application/openmetrics-text;version=1.0.0,application/openmetrics-text;version=0.0.1;"
    "q=0.75,text/plain;version=0.0.4;q=0.5,*/*;q=0.1",
    "application/openmetrics-text;version=1.0.0;escaping=allow-utf-8;q=0.6,"
    "application/openmetrics-text;version=0.0.1;q=0.5,text/plain;version=1.0.0;"
    "escaping=allow-utf-8;q=0.4,text/plain;version=0.0.4;q=0.3,*/*;q=0.2",
    "application/openmetrics-text", "application/openmetrics-text;version=2.0.0",
    "application/openmetrics-text;version=1.0.0;escaping=underscores",
    "application/openmetrics-text;version=1.0.0;escaping=dots",
    "application/openmetrics-text;version=1.0.0;escaping=values",
    "text/plain;version=1.0.0", "text/plain;version=1.0.0;escaping=allow-utf-8",
    "text/plain;version=1.0.0;escaping=dots", "text/plain;version=0.0.4",
]


@pytest.fixture
def agent(robot, tmp_path):
    agent = _agent(robot, tmp_path)
    yield agent
    agent.log.close()


def by_library(encoder, report: dict) -> bytes:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Families(families(report)))
    return encoder(registry)


def reports(agent) -> list[dict]:
    """The robot's report as it changes: fresh, fed, an error frame, a
    silent drive, and a hostile copy."""
    out = [agent.report()]
    feed(agent, 1.0)
    out.append(agent.report())
    agent.routers["can0"].route(agent.clock_.now, can.Message(
        arbitration_id=0x004, data=[0, 0x10, 0, 0, 0, 0, 0, 0], is_error_frame=True,
        is_extended_id=False))
    feed(agent, 3.0, drive=False)
    out.append(agent.report())
    hostile = copy.deepcopy(out[-1])
    odd = 'a "quoted"\\back\nslash é ü'
    hostile["components"][odd] = "service"
    hostile["observers"][0]["id"] = odd
    hostile["observers"][1]["id"] = ""
    hostile["nodes"][0]["heartbeat_age_s"] = -0.0
    hostile["nodes"][1]["heartbeat_age_s"] = float("nan")
    hostile["agent"]["loop_lag_s"] = float("inf")
    hostile["services"] = [{"id": odd, "cpu_s": 12345678.9, "rss_bytes": 36_012_032},
                           {"id": "tiny", "cpu_s": 1e-7, "rss_bytes": 1e22}]
    out.append(hostile)
    return out


def test_render_writes_prometheus_clients_bytes_for_every_report(agent):
    for report in reports(agent):
        assert render(families(report)) == by_library(generate_latest, report)
        assert render(families(report), openmetrics=True) == by_library(om_generate_latest, report)
    text = render(families(report)).decode()
    assert 'observer="a \\"quoted\\"\\\\back\\nslash é ü"' in text  # (the hostile one is there)
    assert 'candiag_service_rss_bytes{service="tiny"} 1e+22' in text


def test_an_exposition_kept_between_scrapes_writes_each_one_afresh(agent):
    writer = Exposition(max_series=100)  # the robot has 204 series: cleared as it goes
    for report in reports(agent) + reports(agent)[::-1]:  # values change, series come and go
        for openmetrics, encoder in ((True, om_generate_latest), (False, generate_latest)):
            assert writer.render(families(report), openmetrics) == by_library(encoder, report)
        assert len(writer._prefixes) <= 100 + sum(len(f.samples) for f in families(report))


@pytest.mark.parametrize("accept", ACCEPTS)
def test_every_accept_header_gets_what_prometheus_client_would_answer(agent, accept):
    for report in reports(agent):
        status, headers, body = answer(lambda: report, "/metrics", accept, None)
        encoder, content_type = choose_encoder(accept or "")
        assert (status, headers) == (200, [("Content-Type", content_type)])
        assert body == by_library(encoder, report)


def test_what_render_does_not_write_itself_goes_through_prometheus_client(agent):
    from prometheus_client.core import GaugeMetricFamily, InfoMetricFamily

    metrics = families(agent.report())
    odd = [GaugeMetricFamily("candiag_temperature", "with a unit", unit="celsius", value=21.5),
           InfoMetricFamily("candiag_build", "an info metric", value={"version": "1"}),
           GaugeMetricFamily("candiag:recorded", "a colon", value=1.0)]
    for extra in odd:
        registry = CollectorRegistry(auto_describe=False)
        registry.register(_Families([*metrics, extra]))
        assert render([*metrics, extra]) == generate_latest(registry), extra.name
        assert render([*metrics, extra], openmetrics=True) == om_generate_latest(registry), extra.name


# -- the endpoint ---------------------------------------------------------------------
@pytest.fixture
def server(agent):
    feed(agent, 0.5)
    server = MetricsServer("127.0.0.1", 0, agent.report)
    server.start()
    yield server
    server.stop()


def request(server: MetricsServer, method: str, path: str = "/metrics",
            headers: dict | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    try:
        conn.request(method, path, headers=headers or {})
        reply = conn.getresponse()
        return reply.status, dict(reply.getheaders()), reply.read()
    finally:
        conn.close()


def test_gzip_where_accepted_and_the_same_text_inside(agent, server):
    status, headers, body = request(server, "GET", headers={"Accept-Encoding": "gzip"})
    assert (status, headers["Content-Encoding"]) == (200, "gzip")
    assert int(headers["Content-Length"]) == len(body)
    assert gzip.decompress(body) == by_library(generate_latest, agent.report())
    status, headers, body = request(server, "GET", headers={"Accept-Encoding": "identity"})
    assert "Content-Encoding" not in headers and body == by_library(generate_latest, agent.report())


def test_other_methods_favicon_and_name_selection_are_answered_as_prometheus_client_does(agent, server):
    status, headers, body = request(server, "OPTIONS")
    assert (status, headers["Allow"], body) == (200, "OPTIONS,GET", b"")
    for method in ("POST", "PUT", "DELETE", "HEAD"):
        status, headers, body = request(server, method)
        assert (status, headers["Allow"]) == (405, "OPTIONS,GET"), method
        if method != "HEAD":  # (a HEAD answer has no body)
            assert body == f"# HTTP 405 Method Not Allowed: {method}; use OPTIONS or GET\n".encode()
    assert request(server, "GET", "/favicon.ico")[::2] == (200, b"")
    status, _, body = request(server, "GET", "/anything?name[]=candiag_healthy&name[]=candiag_can_frames_total")
    registry = CollectorRegistry(auto_describe=False, support_collectors_without_names=True)
    registry.register(_Families(families(agent.report())))
    wanted = generate_latest(registry.restricted_registry(["candiag_healthy", "candiag_can_frames_total"]))
    assert (status, body) == (200, wanted)
    assert body.count(b"# TYPE") == 2


def test_a_silent_connection_is_dropped_and_the_next_scrape_answered(agent):
    server = MetricsServer("127.0.0.1", 0, agent.report, request_timeout_s=0.2)
    server.start()
    try:
        silent = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        assert request(server, "GET")[0] == 200  # after the silent one timed out
        assert silent.recv(100) == b""  # closed without an answer
        silent.close()
        half = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        half.sendall(b"GET /metrics HTTP/1.0\r\nAccept: text/pl")  # and never the rest
        assert request(server, "GET")[0] == 200
        half.close()
    finally:
        server.stop()


def test_a_failing_report_is_a_500_and_the_endpoint_goes_on(agent, caplog):
    calls = []

    def report() -> dict:
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return agent.report()

    server = MetricsServer("127.0.0.1", 0, report)
    server.start()
    try:
        assert request(server, "GET")[0] == 500
        assert "metrics scrape failed" in caplog.text and "boom" in caplog.text
        assert request(server, "GET")[0] == 200
        bad = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        bad.sendall(b"GET /" + b"x" * 70_000 + b" HTTP/1.0\r\n\r\n")  # http.server's limit
        assert bad.recv(100).startswith(b"HTTP/1.0 414 ")
        bad.close()
        assert request(server, "GET")[0] == 200
    finally:
        server.stop()


def test_stop_ends_the_serving_thread_and_frees_the_port(agent):
    server = MetricsServer("127.0.0.1", 0, agent.report)
    server.start()
    assert request(server, "GET")[0] == 200
    server.stop()
    assert not [t for t in threading.enumerate() if t.name == "metrics"]
    again = MetricsServer("127.0.0.1", server.port, agent.report)  # free at once
    again.start()
    try:
        assert request(again, "GET")[0] == 200
    finally:
        again.stop()
