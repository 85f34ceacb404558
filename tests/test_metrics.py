"""Prometheus metrics from a real agent's health report: names, labels and
values (parsed back with prometheus_client's own parser), the HTTP endpoint,
``candiag status --openmetrics`` over the control socket, and ``status``
finding a running demo without options.

The agent is the real :class:`Agent` of models/robot.yaml with a fake clock;
frames go through its own frame router as its bus reader would hand them
over, and its core diagnoses and is told of a repair, so nothing sleeps.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import socket
import urllib.request
from pathlib import Path

import can
import pytest
from prometheus_client.parser import text_string_to_metric_families

from candiag.agent.control import ControlServer
from candiag.agent.metrics import MetricsServer, exposition
from candiag.agent.runner import Agent
from candiag.cli import main
from candiag.errors import CandiagError

HB_DRIVE, HB_SONAR, UNWATCHED = 0x702, 0x703, 0x123
STEP = 0.125  # exact in binary: gaps land in known buckets


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


#: the robot's bus and nodes alone: a silent drive is the only fault
NODES_ONLY = """
name: nodes
buses:
  can0: {interface: virtual, channel: metrics-test, bitrate: 500000}
nodes:
  drive: {node_id: 2, bus: can0, heartbeat_ms: 100}
  sonar: {node_id: 3, bus: can0, heartbeat_ms: 100}
observers:
  drive_heartbeat: {type: heartbeat, node: drive, mandatory: true}
  sonar_heartbeat: {type: heartbeat, node: sonar, mandatory: true, states: [pre_operational]}
"""


def _agent(model, tmp_path):
    clock = Clock()
    agent = Agent(model, event_log=tmp_path / "events.jsonl", socket_path=None,
                  log_dir=tmp_path / "logs", clock=clock)
    agent.clock_ = clock
    agent.core.start(clock.now)
    return agent


@pytest.fixture
def agent(robot, tmp_path):
    agent = _agent(robot, tmp_path)
    yield agent
    agent.log.close()


@pytest.fixture
def nodes_agent(tmp_path):
    from candiag.model import load_model

    path = tmp_path / "nodes.yaml"
    path.write_text(NODES_ONLY)
    agent = _agent(load_model(path), tmp_path)
    yield agent
    agent.log.close()


def frame(cob_id: int, *data: int) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=list(data), is_extended_id=False)


def feed(agent: Agent, seconds: float, *, drive: bool = True) -> int:
    """Heartbeats (drive operational, sonar pre-operational) and one unwatched
    frame every STEP; the frames routed."""
    router, n = agent.routers["can0"], 0
    for _ in range(round(seconds / STEP)):
        agent.clock_.now += STEP
        msgs = [frame(HB_SONAR, 0x7F), frame(UNWATCHED, 1, 2)] + ([frame(HB_DRIVE, 0x05)] if drive else [])
        for msg in msgs:
            router.route(agent.clock_.now, msg)
        n += len(msgs)
        with agent.lock:
            agent.core.tick(agent.clock_.now)
    return n


def samples(text: str) -> dict[str, list]:
    """name -> [(labels, value)] of every sample, parsed by prometheus_client."""
    out: dict[str, list] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out.setdefault(s.name, []).append((s.labels, s.value))
    return out


def value(got: dict, name: str, **labels: str) -> float:
    matches = [v for lab, v in got.get(name, []) if all(lab.get(k) == x for k, x in labels.items())]
    assert len(matches) == 1, (name, labels, got.get(name))
    return matches[0]


def test_every_name_follows_prometheus_rules_and_every_label_comes_from_the_model(agent, robot):
    feed(agent, 1.0)
    text = exposition(agent.report())
    families = list(text_string_to_metric_families(text))
    names = {f.name for f in families}
    for needed in ("candiag_healthy", "candiag_observer_state", "candiag_component_abnormal",
                   "candiag_repairs", "candiag_diagnoses", "candiag_can_frames",
                   "candiag_can_bus_load_ratio", "candiag_can_error_frames",
                   "candiag_can_bus_state", "candiag_canopen_heartbeat_age_seconds",
                   "candiag_canopen_nmt_state", "candiag_canopen_emcy",
                   "candiag_can_frame_gap_seconds", "candiag_service_cpu_seconds",
                   "candiag_service_rss_bytes", "candiag_channel_connected",
                   "candiag_agent_loop_lag_seconds"):
        assert needed in names, needed
    for f in families:
        assert f.name.startswith("candiag_")
        if f.type == "counter":
            assert all(s.name.endswith("_total") for s in f.samples), f.name
    # the unwatched id seen on the wire makes no series: only the model's ids
    ids = {s.labels["id"] for f in families for s in f.samples if "id" in s.labels}
    assert ids and f"0x{UNWATCHED:03X}" not in ids
    assert ids <= {f"0x{c.cob_id:03X}" for c in robot.connections.values() if c.cob_id is not None}
    components = {s.labels["component"] for f in families for s in f.samples
                  if "component" in s.labels}
    assert components == set(robot.components)


def test_values_are_the_reports(agent):
    routed = feed(agent, 2.0)
    agent.clock_.now += 0.375  # no heartbeat since
    report = agent.report()
    got = samples(exposition(report))

    assert value(got, "candiag_canopen_heartbeat_age_seconds", node="drive") == pytest.approx(0.375)
    for node, nmt in (("drive", "operational"), ("sonar", "pre_operational")):
        one_hot = {lab["state"]: v for lab, v in got["candiag_canopen_nmt_state"] if lab["node"] == node}
        assert one_hot == {"bootup": 0, "stopped": 0, "operational": 0, "pre_operational": 0,
                           nmt: 1}
    for o in report["observers"]:  # one series per state, 1 for the one it is in
        one_hot = {lab["state"]: v for lab, v in got["candiag_observer_state"]
                   if lab["observer"] == o["id"]}
        assert one_hot == {s: float(s == o["state"]) for s in ("ok", "violated", "unknown")}
        assert {lab["type"] for lab, _ in got["candiag_observer_state"] if lab["observer"] == o["id"]} \
            == {o["type"]}
    assert value(got, "candiag_healthy") == 0  # the services are not there
    assert value(got, "candiag_can_frames_total", bus="can0") == routed
    (bus,) = report["buses"]
    assert value(got, "candiag_can_bus_load_ratio", bus="can0") == pytest.approx(bus["load_percent"] / 100)
    assert 0 < value(got, "candiag_can_bus_load_ratio", bus="can0") < 1
    # 16 gaps of 125 ms between the drive's 17 heartbeats: all in (0.1, 0.25]
    assert value(got, "candiag_can_frame_gap_seconds_bucket", bus="can0", id="0x702", le="0.1") == 0
    assert value(got, "candiag_can_frame_gap_seconds_bucket", bus="can0", id="0x702", le="0.25") == 15
    assert value(got, "candiag_can_frame_gap_seconds_bucket", bus="can0", id="0x702", le="+Inf") == 15
    assert value(got, "candiag_can_frame_gap_seconds_count", bus="can0", id="0x702") == 15
    assert value(got, "candiag_can_frame_gap_seconds_sum", bus="can0", id="0x702") == pytest.approx(15 * STEP)
    assert value(got, "candiag_canopen_emcy_total", node="drive") == 0
    # no service runs here: diagnosed already, and nothing repaired yet
    assert value(got, "candiag_diagnoses_total") == report["agent"]["diagnoses"] >= 1
    assert value(got, "candiag_repairs_total", component="drive", result="ok") == 0


def test_an_error_frame_shows_by_class_and_as_the_controller_state(agent):
    feed(agent, 0.5)
    passive = can.Message(arbitration_id=0x004, data=[0, 0x10, 0, 0, 0, 0, 0, 0],
                          is_error_frame=True, is_extended_id=False)
    agent.routers["can0"].route(agent.clock_.now, passive)
    got = samples(exposition(agent.report()))
    assert value(got, "candiag_can_error_frames_total", bus="can0", **{"class": "controller"}) == 1
    one_hot = {lab["state"]: v for lab, v in got["candiag_can_bus_state"]}
    assert one_hot == {"error_active": 0, "error_warning": 0, "error_passive": 1, "bus_off": 0,
                       "down": 0}


def test_a_silent_node_is_diagnosed_abnormal_and_its_repair_counted(nodes_agent):
    agent = nodes_agent
    feed(agent, 1.0)
    feed(agent, 3.0, drive=False)  # the drive goes silent: diagnosed, a repair planned
    got = samples(exposition(agent.report()))
    assert value(got, "candiag_diagnoses_total") >= 1
    assert value(got, "candiag_component_abnormal", component="drive", kind="canopen_node") == 1
    assert value(got, "candiag_component_abnormal", component="sonar", kind="canopen_node") == 0
    assert value(got, "candiag_canopen_heartbeat_age_seconds", node="drive") > 2
    with agent.lock:
        agent.core.repair_done(agent.clock_.now, True)
    got = samples(exposition(agent.report()))
    assert value(got, "candiag_repairs_total", component="drive", result="ok") == 1
    assert value(got, "candiag_repairs_total", component="drive", result="failed") == 0


def test_the_endpoint_serves_text_or_openmetrics_and_a_busy_port_is_a_clear_error(agent):
    feed(agent, 0.5)
    server = MetricsServer("127.0.0.1", 0, agent.report)
    server.start()
    try:
        url = f"http://127.0.0.1:{server.port}/metrics"
        with urllib.request.urlopen(url, timeout=5) as answer:
            text = answer.read().decode()
            assert answer.headers["Content-Type"].startswith("text/plain")
        assert text == exposition(agent.report())  # the fake clock stands still
        request = urllib.request.Request(url, headers={"Accept": "application/openmetrics-text"})
        with urllib.request.urlopen(request, timeout=5) as answer:
            om = answer.read().decode()
        assert om.endswith("# EOF\n") and "candiag_repairs_total{" in om
        busy = MetricsServer("127.0.0.1", server.port, agent.report)
        with pytest.raises(CandiagError, match=rf"cannot serve metrics on 127.0.0.1:{server.port}: "):
            busy.start()
    finally:
        server.stop()
    with pytest.raises(OSError):  # stopped: nothing listens there any more
        socket.create_connection(("127.0.0.1", server.port), timeout=1).close()


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def test_status_openmetrics_prints_what_the_endpoint_serves(agent, tmp_path):
    feed(agent, 0.5)
    control = ControlServer(tmp_path / "agent.sock", agent._handle)
    control.start()
    try:
        code, out, _err = _cli("status", "--openmetrics", "--socket", str(tmp_path / "agent.sock"))
    finally:
        control.stop()
    assert code == 1  # as status: not healthy
    assert out == exposition(agent.report())


def test_status_without_options_finds_a_running_demo(agent, tmp_path, monkeypatch):
    import tempfile

    from candiag.demo.run import demo_socket_path

    feed(agent, 0.5)
    monkeypatch.delenv("CANDIAG_SOCKET", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))  # no agent's socket there
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the demo's, under TMPDIR
    demo = ControlServer(demo_socket_path(),
                         lambda req: {"pong": True} if req.get("cmd") == "ping" else agent.report())
    demo.start()
    try:
        code, out, err = _cli("status", "--openmetrics")
    finally:
        demo.stop()
    assert (code, err) == (1, "")
    assert 'candiag_canopen_nmt_state{node="drive",state="operational"} 1.0' in out
    code, _out, err = _cli("status")  # no agent and no demo: the agent's socket is named
    assert code == 2 and str(tmp_path / "run" / "candiag.sock") in err


@pytest.mark.parametrize("bad", ["9100", ":9100", "host:", "host:99999", "host:x"])
def test_a_bad_metrics_address_is_a_usage_error(bad, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["run", "models/robot.yaml", "--metrics", bad])
    assert exit_.value.code == 2
    assert "--metrics: expected " in capsys.readouterr().err


# -- the Grafana dashboard (packaging/grafana) ------------------------------------
DASHBOARD = Path(__file__).resolve().parents[1] / "packaging" / "grafana" / "candiag-dashboard.json"
#: labels that Prometheus adds when it scrapes
SCRAPE_LABELS = {"instance", "job"}


def dashboard_queries() -> list[str]:
    """Every PromQL expression of the dashboard: panels, annotations, variables."""
    dash = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", ())]
    exprs += [a["expr"] for a in dash["annotations"]["list"] if "expr" in a]
    exprs += [v["definition"] for v in dash["templating"]["list"] if v["type"] == "query"]
    return exprs


def test_every_dashboard_query_names_metrics_and_labels_the_agent_serves(agent):
    feed(agent, 1.0)
    labels: dict[str, set[str]] = {}  # sample name -> its labels (none where no sample yet)
    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count"), "gauge": ("",)}
    for family in text_string_to_metric_families(exposition(agent.report())):
        for suffix in suffixes[family.type]:
            labels.setdefault(family.name + suffix, set())
        for s in family.samples:
            labels[s.name].update(s.labels)
    queries = dashboard_queries()
    assert len(queries) >= 15
    seen = set()
    for expr in queries:
        names = re.findall(r"\bcandiag_[a-z0-9_]+", expr)
        assert names, expr
        for name in names:
            assert name in labels, f"{name} (in {expr}) is not served"
            seen.add(name)
        for name, selector in re.findall(r"\b(candiag_[a-z0-9_]+)\{([^}]*)\}", expr):
            used = set(re.findall(r"(\w+)\s*(?:=~|!~|!=|=)", selector))
            if labels[name]:  # (the services' are checked on the demo, test_system_prometheus)
                assert used - SCRAPE_LABELS <= labels[name], (name, used, expr)
        known = set().union(*(labels[n] for n in names)) | SCRAPE_LABELS
        if all(labels[n] for n in names):
            for group in re.findall(r"\bby \(([^)]*)\)", expr):
                assert {g.strip() for g in group.split(",")} <= known, (group, expr)
    # the dashboard shows what the issue asks: health, bus, nodes, repairs over time
    for needed in ("candiag_healthy", "candiag_can_bits_total", "candiag_can_error_frames_total",
                   "candiag_canopen_heartbeat_age_seconds", "candiag_canopen_nmt_state",
                   "candiag_repairs_total"):
        assert needed in seen, needed
